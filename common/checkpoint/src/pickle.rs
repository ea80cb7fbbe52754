//! A minimal, non-executing pickle reader for the streams `torch.save` writes.
//!
//! # Why not a crate
//! `serde-pickle` (the well-kept Rust pickle crate) refuses persistent ids (`BINPERSID`, which is
//! how every tensor storage of a `.pth` is referenced) and evaluates only a few whitelisted
//! globals; the crates that do read torch files are unmaintained scrapers. A `.pth` needs a small,
//! closed set of opcodes (protocol 2, which `torch.save` uses by default, plus the few protocol
//! 3/4 ones a `pickle_protocol=4` save adds), so this module implements exactly those.
//!
//! # What it does
//! It *never* calls anything: `GLOBAL` yields a [`Obj::Global`] naming the callable, `REDUCE` a
//! [`Obj::Call`] holding the callable and its argument tuple, `BUILD` records the state on the call,
//! and `BINPERSID` a [`Obj::PersId`]. Interpreting those (tensors, `OrderedDict`) is the caller's
//! job (`torch.rs`). The one exception is `collections.OrderedDict()` with no arguments, which
//! becomes a plain [`Obj::Dict`] so that `SETITEMS` can fill it as Python would.
//!
//! Objects live in an arena ([`Pickle::objs`]) addressed by [`Id`]; containers hold ids and the
//! memo stores ids, so an object that is memoized and later mutated (the usual pickle pattern:
//! `EMPTY_DICT`, `BINPUT`, ..., `SETITEMS`) is shared exactly as in Python, without reference
//! counting, cycles or recursive drops.
//!
//! # Hostile input
//! Every length is checked against the remaining input before anything is allocated, the number
//! of executed opcodes is capped ([`MAX_OPS`], which also bounds the arena, the stack and the memo),
//! and nothing recurses, so a crafted stream yields a [`PickleError`], never a panic, a stack
//! overflow or an out-of-memory abort.

use std::collections::HashMap;

/// Upper bound on executed opcodes: a state dict needs about 40 per tensor (the released
/// AlignDrive checkpoint, 2,160 tensors plus an optimizer state, needs under a million).
pub const MAX_OPS: usize = 32 * 1024 * 1024;

/// Index of an object in [`Pickle::objs`].
pub type Id = usize;

/// One unpickled object. Nothing is evaluated: calls and globals are kept symbolically.
#[derive(Clone, Debug, PartialEq)]
pub enum Obj {
    /// `None`.
    None,
    /// `True` / `False`.
    Bool(bool),
    /// An integer that fits in 64 bits.
    Int(i64),
    /// An integer wider than 64 bits (value not kept).
    BigInt,
    /// A float.
    Float(f64),
    /// A text string.
    Str(String),
    /// A byte string.
    Bytes(Vec<u8>),
    /// A tuple.
    Tuple(Vec<Id>),
    /// A list.
    List(Vec<Id>),
    /// A dict (also `collections.OrderedDict()`), in insertion order; a repeated key replaces the
    /// value in place as in Python, and is listed in `repeated_keys`.
    Dict {
        /// `(key, value)` pairs in insertion order.
        items: Vec<(Id, Id)>,
        /// Keys that a later `SETITEM` set again (a real `dict` never pickles that way).
        repeated_keys: Vec<Id>,
    },
    /// A set or frozenset.
    Set(Vec<Id>),
    /// A global reference `module.name` (not imported).
    Global {
        /// Module path, e.g. `torch._utils`.
        module: String,
        /// Attribute name, e.g. `_rebuild_tensor_v2`.
        name: String,
    },
    /// `callable(*args)` (`REDUCE`, `NEWOBJ`), not evaluated; `state` is what `BUILD` set.
    Call {
        /// The callable (normally a [`Obj::Global`]).
        callable: Id,
        /// The argument tuple.
        args: Id,
        /// The `BUILD` state, if any.
        state: Option<Id>,
    },
    /// A persistent id (`BINPERSID`): for torch, the storage descriptor tuple.
    PersId(Id),
}

/// Why a pickle stream could not be read.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum PickleError {
    /// The stream ended inside an opcode or before `STOP`.
    #[error("the pickle stream ends early at byte {offset} (truncated)")]
    Truncated {
        /// Byte offset where more input was needed.
        offset: usize,
    },
    /// An opcode outside the set `torch.save` emits.
    #[error(
        "unsupported pickle opcode 0x{opcode:02x} ({name}) at byte {offset}; only the opcodes \
         torch.save writes (protocol 2, plus protocol 3/4 framing) are read"
    )]
    UnsupportedOpcode {
        /// The opcode byte.
        opcode: u8,
        /// Its name in Python's `pickletools`, or `unknown`.
        name: &'static str,
        /// Byte offset.
        offset: usize,
    },
    /// An opcode found the stack, the mark stack or the memo in a state it cannot work with.
    #[error("malformed pickle at byte {offset}: {what}")]
    Malformed {
        /// Byte offset.
        offset: usize,
        /// What was wrong.
        what: String,
    },
    /// The stream executes more opcodes than any checkpoint needs.
    #[error("the pickle stream runs more than {MAX_OPS} opcodes (not a checkpoint, or hostile)")]
    TooLarge,
}

/// A parsed pickle: the object arena and the root object.
#[derive(Debug)]
pub struct Pickle {
    /// Every object created, addressed by [`Id`].
    pub objs: Vec<Obj>,
    /// The object `STOP` returned.
    pub root: Id,
}

impl Pickle {
    /// The object `id` refers to. Ids handed out by this arena are always valid.
    pub fn get(&self, id: Id) -> &Obj {
        &self.objs[id]
    }

    /// The string `id` holds, if it is a [`Obj::Str`].
    pub fn str(&self, id: Id) -> Option<&str> {
        match self.get(id) {
            Obj::Str(s) => Some(s),
            _ => None,
        }
    }

    /// The integer `id` holds, if it is an [`Obj::Int`].
    pub fn int(&self, id: Id) -> Option<i64> {
        match self.get(id) {
            Obj::Int(v) => Some(*v),
            _ => None,
        }
    }

    /// The items of a tuple (or list), if `id` is one.
    pub fn seq(&self, id: Id) -> Option<&[Id]> {
        match self.get(id) {
            Obj::Tuple(v) | Obj::List(v) => Some(v),
            _ => None,
        }
    }

    /// `(module, name)` if `id` is a [`Obj::Global`].
    pub fn global(&self, id: Id) -> Option<(&str, &str)> {
        match self.get(id) {
            Obj::Global { module, name } => Some((module, name)),
            _ => None,
        }
    }

    /// A short description of an object for error messages (`an int`, `a list`, a call's
    /// callable name), without recursing into it.
    pub fn describe(&self, id: Id) -> String {
        match self.get(id) {
            Obj::None => "None".into(),
            Obj::Bool(b) => format!("the bool {}", if *b { "True" } else { "False" }),
            Obj::Int(v) => format!("the int {v}"),
            Obj::BigInt => "a big int".into(),
            Obj::Float(v) => format!("the float {v}"),
            Obj::Str(s) if s.len() <= 40 => format!("the str {s:?}"),
            Obj::Str(_) => "a str".into(),
            Obj::Bytes(_) => "a bytes object".into(),
            Obj::Tuple(v) => format!("a tuple of {}", v.len()),
            Obj::List(v) => format!("a list of {}", v.len()),
            Obj::Dict { items, .. } => format!("a dict of {}", items.len()),
            Obj::Set(v) => format!("a set of {}", v.len()),
            Obj::Global { module, name } => format!("the global {module}.{name}"),
            Obj::Call { callable, .. } => match self.global(*callable) {
                Some((m, n)) => format!("an object built by {m}.{n}"),
                None => "an object built by a computed callable".into(),
            },
            Obj::PersId(_) => "a bare persistent id".into(),
        }
    }
}

/// `pickletools` name of an opcode byte, for messages.
fn opcode_name(op: u8) -> &'static str {
    match op {
        b'(' => "MARK",
        b'.' => "STOP",
        b'0' => "POP",
        b'1' => "POP_MARK",
        b'2' => "DUP",
        b'F' => "FLOAT",
        b'I' => "INT",
        b'J' => "BININT",
        b'K' => "BININT1",
        b'L' => "LONG",
        b'M' => "BININT2",
        b'N' => "NONE",
        b'P' => "PERSID",
        b'Q' => "BINPERSID",
        b'R' => "REDUCE",
        b'S' => "STRING",
        b'T' => "BINSTRING",
        b'U' => "SHORT_BINSTRING",
        b'V' => "UNICODE",
        b'X' => "BINUNICODE",
        b'a' => "APPEND",
        b'b' => "BUILD",
        b'c' => "GLOBAL",
        b'd' => "DICT",
        b'}' => "EMPTY_DICT",
        b'e' => "APPENDS",
        b'g' => "GET",
        b'h' => "BINGET",
        b'i' => "INST",
        b'j' => "LONG_BINGET",
        b'l' => "LIST",
        b']' => "EMPTY_LIST",
        b'o' => "OBJ",
        b'p' => "PUT",
        b'q' => "BINPUT",
        b'r' => "LONG_BINPUT",
        b's' => "SETITEM",
        b't' => "TUPLE",
        b')' => "EMPTY_TUPLE",
        b'u' => "SETITEMS",
        b'G' => "BINFLOAT",
        0x80 => "PROTO",
        0x81 => "NEWOBJ",
        0x82 => "EXT1",
        0x83 => "EXT2",
        0x84 => "EXT4",
        0x85 => "TUPLE1",
        0x86 => "TUPLE2",
        0x87 => "TUPLE3",
        0x88 => "NEWTRUE",
        0x89 => "NEWFALSE",
        0x8a => "LONG1",
        0x8b => "LONG4",
        b'B' => "BINBYTES",
        b'C' => "SHORT_BINBYTES",
        0x8c => "SHORT_BINUNICODE",
        0x8d => "BINUNICODE8",
        0x8e => "BINBYTES8",
        0x8f => "EMPTY_SET",
        0x90 => "ADDITEMS",
        0x91 => "FROZENSET",
        0x92 => "NEWOBJ_EX",
        0x93 => "STACK_GLOBAL",
        0x94 => "MEMOIZE",
        0x95 => "FRAME",
        0x96 => "BYTEARRAY8",
        0x97 => "NEXT_BUFFER",
        0x98 => "READONLY_BUFFER",
        _ => "unknown",
    }
}

/// The virtual machine state while parsing.
struct Vm<'a> {
    data: &'a [u8],
    pos: usize,
    /// Offset of the opcode being executed (for messages).
    at: usize,
    objs: Vec<Obj>,
    stack: Vec<Id>,
    marks: Vec<usize>,
    memo: HashMap<u64, Id>,
    /// Per dict: key -> position in its items (for Python's replace-on-repeat semantics).
    dict_index: HashMap<Id, HashMap<DictKey, usize>>,
}

/// A dict key as Python hashes it, for the key kinds checkpoints use.
#[derive(Clone, Debug, PartialEq, Eq, Hash)]
enum DictKey {
    Str(String),
    Int(i64),
    None,
}

impl<'a> Vm<'a> {
    fn truncated(&self) -> PickleError {
        PickleError::Truncated { offset: self.pos }
    }

    fn malformed(&self, what: impl Into<String>) -> PickleError {
        PickleError::Malformed {
            offset: self.at,
            what: what.into(),
        }
    }

    fn take(&mut self, n: usize) -> Result<&'a [u8], PickleError> {
        let end = self.pos.checked_add(n).ok_or_else(|| self.truncated())?;
        let s = self
            .data
            .get(self.pos..end)
            .ok_or_else(|| self.truncated())?;
        self.pos = end;
        Ok(s)
    }

    fn u8(&mut self) -> Result<u8, PickleError> {
        Ok(self.take(1)?[0])
    }

    fn le<const N: usize>(&mut self) -> Result<[u8; N], PickleError> {
        let mut a = [0u8; N];
        a.copy_from_slice(self.take(N)?);
        Ok(a)
    }

    fn len_u32(&mut self) -> Result<usize, PickleError> {
        Ok(u32::from_le_bytes(self.le()?) as usize)
    }

    fn len_u64(&mut self) -> Result<usize, PickleError> {
        usize::try_from(u64::from_le_bytes(self.le()?)).map_err(|_| self.truncated())
    }

    /// A text line (for `GLOBAL`), without its newline.
    fn line(&mut self) -> Result<&'a str, PickleError> {
        let rest = &self.data[self.pos.min(self.data.len())..];
        let n = rest
            .iter()
            .position(|&b| b == b'\n')
            .ok_or_else(|| self.truncated())?;
        let line = self.take(n + 1)?;
        std::str::from_utf8(&line[..n]).map_err(|_| self.malformed("GLOBAL name is not UTF-8"))
    }

    fn utf8(&self, b: &[u8]) -> Result<String, PickleError> {
        String::from_utf8(b.to_vec()).map_err(|_| self.malformed("string is not valid UTF-8"))
    }

    fn new_obj(&mut self, o: Obj) -> Id {
        self.objs.push(o);
        self.objs.len() - 1
    }

    fn push(&mut self, o: Obj) {
        let id = self.new_obj(o);
        self.stack.push(id);
    }

    fn pop(&mut self) -> Result<Id, PickleError> {
        // Never pop below the innermost mark: that would be a malformed stream.
        let floor = self.marks.last().copied().unwrap_or(0);
        if self.stack.len() <= floor {
            return Err(self.malformed("stack underflow"));
        }
        self.stack
            .pop()
            .ok_or_else(|| self.malformed("stack underflow"))
    }

    fn top(&self) -> Result<Id, PickleError> {
        let floor = self.marks.last().copied().unwrap_or(0);
        if self.stack.len() <= floor {
            return Err(self.malformed("empty stack"));
        }
        self.stack
            .last()
            .copied()
            .ok_or_else(|| self.malformed("empty stack"))
    }

    /// Pops everything above the innermost mark, and the mark.
    fn pop_mark(&mut self) -> Result<Vec<Id>, PickleError> {
        let m = self
            .marks
            .pop()
            .ok_or_else(|| self.malformed("no MARK on the stack"))?;
        Ok(self.stack.split_off(m))
    }

    fn memo_get(&mut self, key: u64) -> Result<(), PickleError> {
        let id = *self
            .memo
            .get(&key)
            .ok_or_else(|| self.malformed(format!("memo key {key} was never stored")))?;
        self.stack.push(id);
        Ok(())
    }

    fn memo_put(&mut self, key: u64) -> Result<(), PickleError> {
        let id = self.top()?;
        self.memo.insert(key, id);
        Ok(())
    }

    /// Appends `items` to the list or set at `target`.
    fn extend(&mut self, target: Id, items: Vec<Id>) -> Result<(), PickleError> {
        match &mut self.objs[target] {
            Obj::List(v) | Obj::Set(v) => {
                v.extend(items);
                Ok(())
            }
            _ => Err(self.malformed("APPEND(S)/ADDITEMS on something that is not a list or set")),
        }
    }

    /// The hashable identity of a dict key, for the key kinds checkpoints use (Python: `True ==
    /// 1`, so bools key as ints). Other keys are never considered equal to anything.
    fn key_of(&self, id: Id) -> Option<DictKey> {
        match &self.objs[id] {
            Obj::Str(s) => Some(DictKey::Str(s.clone())),
            Obj::Int(v) => Some(DictKey::Int(*v)),
            Obj::Bool(b) => Some(DictKey::Int(i64::from(*b))),
            Obj::None => Some(DictKey::None),
            _ => None,
        }
    }

    /// Sets `pairs` (flat key, value, key, value...) on the dict at `target`.
    fn set_items(&mut self, target: Id, pairs: Vec<Id>) -> Result<(), PickleError> {
        if !pairs.len().is_multiple_of(2) {
            return Err(self.malformed("SETITEMS with an odd number of items"));
        }
        if !matches!(self.objs[target], Obj::Dict { .. }) {
            return Err(self.malformed("SETITEM(S) on something that is not a dict"));
        }
        let keys: Vec<Option<DictKey>> =
            pairs.chunks_exact(2).map(|kv| self.key_of(kv[0])).collect();
        let index = self.dict_index.entry(target).or_default();
        let Obj::Dict {
            items,
            repeated_keys,
        } = &mut self.objs[target]
        else {
            return Ok(());
        };
        for (kv, key) in pairs.chunks_exact(2).zip(keys) {
            match key.as_ref().and_then(|k| index.get(k).copied()) {
                Some(i) => {
                    items[i].1 = kv[1];
                    repeated_keys.push(kv[0]);
                }
                None => {
                    if let Some(k) = key {
                        index.insert(k, items.len());
                    }
                    items.push((kv[0], kv[1]));
                }
            }
        }
        Ok(())
    }

    fn reduce(&mut self, callable: Id, args: Id) -> Result<(), PickleError> {
        let is_ordered_dict = matches!(
            &self.objs[callable],
            Obj::Global { module, name } if module == "collections" && name == "OrderedDict"
        );
        let empty_args = matches!(&self.objs[args], Obj::Tuple(v) if v.is_empty());
        if is_ordered_dict && empty_args {
            self.push(Obj::Dict {
                items: Vec::new(),
                repeated_keys: Vec::new(),
            });
        } else {
            self.push(Obj::Call {
                callable,
                args,
                state: None,
            });
        }
        Ok(())
    }

    fn long(&self, bytes: &[u8]) -> Obj {
        if bytes.is_empty() {
            return Obj::Int(0);
        }
        if bytes.len() > 8 {
            // Wider than i64 unless it is pure sign extension; checkpoints never need it.
            let sign = if bytes[bytes.len() - 1] & 0x80 != 0 {
                0xff
            } else {
                0
            };
            if bytes[8..].iter().any(|&b| b != sign) {
                return Obj::BigInt;
            }
            return self.long(&bytes[..8]);
        }
        let neg = bytes[bytes.len() - 1] & 0x80 != 0;
        let mut a = if neg { [0xffu8; 8] } else { [0u8; 8] };
        a[..bytes.len()].copy_from_slice(bytes);
        Obj::Int(i64::from_le_bytes(a))
    }

    fn run(mut self) -> Result<Pickle, PickleError> {
        let mut ops = 0usize;
        loop {
            ops += 1;
            if ops > MAX_OPS {
                return Err(PickleError::TooLarge);
            }
            self.at = self.pos;
            let op = self.u8()?;
            match op {
                0x80 => {
                    let proto = self.u8()?;
                    if proto > 5 {
                        return Err(self.malformed(format!("pickle protocol {proto} is unknown")));
                    }
                }
                0x95 => {
                    // FRAME: advisory framing length; the stream is already in memory.
                    self.take(8)?;
                }
                b'.' => {
                    let root = self.pop()?;
                    return Ok(Pickle {
                        objs: self.objs,
                        root,
                    });
                }
                b'(' => self.marks.push(self.stack.len()),
                b'0' => {
                    self.pop()?;
                }
                b'1' => {
                    self.pop_mark()?;
                }
                b'2' => {
                    let t = self.top()?;
                    self.stack.push(t);
                }
                b'N' => self.push(Obj::None),
                0x88 => self.push(Obj::Bool(true)),
                0x89 => self.push(Obj::Bool(false)),
                b'J' => {
                    let v = i32::from_le_bytes(self.le()?);
                    self.push(Obj::Int(i64::from(v)));
                }
                b'K' => {
                    let v = self.u8()?;
                    self.push(Obj::Int(i64::from(v)));
                }
                b'M' => {
                    let v = u16::from_le_bytes(self.le()?);
                    self.push(Obj::Int(i64::from(v)));
                }
                0x8a => {
                    let n = self.u8()? as usize;
                    let b = self.take(n)?;
                    let o = self.long(b);
                    self.push(o);
                }
                0x8b => {
                    let n = self.len_u32()?;
                    let b = self.take(n)?;
                    let o = self.long(b);
                    self.push(o);
                }
                b'G' => {
                    let v = f64::from_be_bytes(self.le()?);
                    self.push(Obj::Float(v));
                }
                b'X' => {
                    let n = self.len_u32()?;
                    let b = self.take(n)?;
                    let s = self.utf8(b)?;
                    self.push(Obj::Str(s));
                }
                0x8c => {
                    let n = self.u8()? as usize;
                    let b = self.take(n)?;
                    let s = self.utf8(b)?;
                    self.push(Obj::Str(s));
                }
                0x8d => {
                    let n = self.len_u64()?;
                    let b = self.take(n)?;
                    let s = self.utf8(b)?;
                    self.push(Obj::Str(s));
                }
                b'T' | b'B' => {
                    let n = self.len_u32()?;
                    let b = self.take(n)?.to_vec();
                    self.push(Obj::Bytes(b));
                }
                b'U' | b'C' => {
                    let n = self.u8()? as usize;
                    let b = self.take(n)?.to_vec();
                    self.push(Obj::Bytes(b));
                }
                0x8e => {
                    let n = self.len_u64()?;
                    let b = self.take(n)?.to_vec();
                    self.push(Obj::Bytes(b));
                }
                b')' => self.push(Obj::Tuple(Vec::new())),
                b'}' => self.push(Obj::Dict {
                    items: Vec::new(),
                    repeated_keys: Vec::new(),
                }),
                b']' => self.push(Obj::List(Vec::new())),
                0x8f => self.push(Obj::Set(Vec::new())),
                b't' => {
                    let items = self.pop_mark()?;
                    self.push(Obj::Tuple(items));
                }
                0x85..=0x87 => {
                    let n = usize::from(op - 0x84);
                    let mut items = Vec::with_capacity(n);
                    for _ in 0..n {
                        items.push(self.pop()?);
                    }
                    items.reverse();
                    self.push(Obj::Tuple(items));
                }
                b'l' => {
                    let items = self.pop_mark()?;
                    self.push(Obj::List(items));
                }
                b'd' => {
                    let items = self.pop_mark()?;
                    self.push(Obj::Dict {
                        items: Vec::new(),
                        repeated_keys: Vec::new(),
                    });
                    let d = self.top()?;
                    self.set_items(d, items)?;
                }
                0x91 => {
                    let items = self.pop_mark()?;
                    self.push(Obj::Set(items));
                }
                b'a' => {
                    let v = self.pop()?;
                    let list = self.top()?;
                    self.extend(list, vec![v])?;
                }
                b'e' | 0x90 => {
                    let items = self.pop_mark()?;
                    let list = self.top()?;
                    self.extend(list, items)?;
                }
                b's' => {
                    let v = self.pop()?;
                    let k = self.pop()?;
                    let d = self.top()?;
                    self.set_items(d, vec![k, v])?;
                }
                b'u' => {
                    let items = self.pop_mark()?;
                    let d = self.top()?;
                    self.set_items(d, items)?;
                }
                b'q' => {
                    let k = self.u8()?;
                    self.memo_put(u64::from(k))?;
                }
                b'r' => {
                    let k = u32::from_le_bytes(self.le()?);
                    self.memo_put(u64::from(k))?;
                }
                0x94 => {
                    let k = self.memo.len() as u64;
                    self.memo_put(k)?;
                }
                b'h' => {
                    let k = self.u8()?;
                    self.memo_get(u64::from(k))?;
                }
                b'j' => {
                    let k = u32::from_le_bytes(self.le()?);
                    self.memo_get(u64::from(k))?;
                }
                b'c' => {
                    let module = self.line()?.to_string();
                    let name = self.line()?.to_string();
                    self.push(Obj::Global { module, name });
                }
                0x93 => {
                    let name = self.pop()?;
                    let module = self.pop()?;
                    let (Obj::Str(m), Obj::Str(n)) = (&self.objs[module], &self.objs[name]) else {
                        return Err(self.malformed("STACK_GLOBAL needs two strings"));
                    };
                    let g = Obj::Global {
                        module: m.clone(),
                        name: n.clone(),
                    };
                    self.push(g);
                }
                b'R' | 0x81 => {
                    let args = self.pop()?;
                    let callable = self.pop()?;
                    if !matches!(self.objs[args], Obj::Tuple(_)) {
                        return Err(self.malformed("REDUCE/NEWOBJ arguments are not a tuple"));
                    }
                    self.reduce(callable, args)?;
                }
                b'b' => {
                    let st = self.pop()?;
                    let target = self.top()?;
                    match &mut self.objs[target] {
                        Obj::Call { state, .. } => *state = Some(st),
                        // An OrderedDict's `__dict__` (a state dict's `_metadata`): not needed.
                        Obj::Dict { .. } => {}
                        _ => return Err(self.malformed("BUILD on an object that was not built")),
                    }
                }
                b'Q' => {
                    let pid = self.pop()?;
                    self.push(Obj::PersId(pid));
                }
                _ => {
                    return Err(PickleError::UnsupportedOpcode {
                        opcode: op,
                        name: opcode_name(op),
                        offset: self.at,
                    });
                }
            }
        }
    }
}

/// Parses a pickle stream into an object arena (see the module docs).
pub fn parse(data: &[u8]) -> Result<Pickle, PickleError> {
    Vm {
        data,
        pos: 0,
        at: 0,
        objs: Vec::new(),
        stack: Vec::new(),
        marks: Vec::new(),
        memo: HashMap::new(),
        dict_index: HashMap::new(),
    }
    .run()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Python: `pickle.dumps({'a': [1, -2, 3.5, None, True], 'b': ('x', b'y')}, protocol=2)`
    /// with the `b'y'` written as SHORT_BINBYTES (protocol 3) to cover it.
    #[test]
    fn reads_containers_and_scalars() {
        let mut p = vec![0x80, 2, b'}', b'q', 0, b'(', b'X', 1, 0, 0, 0, b'a'];
        p.extend([b']', b'q', 1, b'(', b'K', 1, b'J']);
        p.extend((-2i32).to_le_bytes());
        p.push(b'G');
        p.extend(3.5f64.to_be_bytes());
        p.extend([
            b'N', 0x88, b'e', b'X', 1, 0, 0, 0, b'b', b'X', 1, 0, 0, 0, b'x',
        ]);
        p.extend([b'C', 1, b'y', 0x86, b'u', b'.']);
        let pk = parse(&p).unwrap();
        let Obj::Dict { items, .. } = pk.get(pk.root) else {
            panic!("{:?}", pk.get(pk.root))
        };
        assert_eq!(items.len(), 2);
        assert_eq!(pk.str(items[0].0), Some("a"));
        let list = pk.seq(items[0].1).unwrap();
        let vals: Vec<&Obj> = list.iter().map(|&i| pk.get(i)).collect();
        assert_eq!(
            vals,
            [
                &Obj::Int(1),
                &Obj::Int(-2),
                &Obj::Float(3.5),
                &Obj::None,
                &Obj::Bool(true)
            ]
        );
        let t = pk.seq(items[1].1).unwrap();
        assert_eq!(pk.str(t[0]), Some("x"));
        assert_eq!(pk.get(t[1]), &Obj::Bytes(b"y".to_vec()));
    }

    #[test]
    fn memo_shares_mutated_objects() {
        // l = []; memo[0] = l; d = {'k': l}; l.append(7) after the dict refers to it
        let p = [
            0x80, 2, b']', b'q', 0, b'}', b'X', 1, 0, 0, 0, b'k', b'h', 0, b's', b'0', b'K', 7,
            b'a', b'.',
        ];
        let pk = parse(&p).unwrap();
        // the root is the list (the dict was popped); the dict's value is the same object
        assert_eq!(pk.seq(pk.root).unwrap().len(), 1);
        let dict = pk
            .objs
            .iter()
            .find_map(|o| match o {
                Obj::Dict { items, .. } => Some(items.clone()),
                _ => None,
            })
            .unwrap();
        assert_eq!(dict[0].1, pk.root);
    }

    #[test]
    fn longs_and_globals() {
        let mut p = vec![0x80, 2, b'('];
        p.extend([0x8a, 1, 0xff]); // -1
        p.extend([0x8a, 6, 0, 0, 0, 0, 0, 1]); // 1 << 40
        p.extend([0x8a, 9, 1, 0, 0, 0, 0, 0, 0, 0, 1]); // 1 + (1 << 64): too wide
        p.extend([0x8a, 0]); // 0
        p.extend(b"ctorch\nFloatStorage\n");
        p.extend([b't', b'.']);
        let pk = parse(&p).unwrap();
        let v: Vec<&Obj> = pk
            .seq(pk.root)
            .unwrap()
            .iter()
            .map(|&i| pk.get(i))
            .collect();
        assert_eq!(v[0], &Obj::Int(-1));
        assert_eq!(v[1], &Obj::Int(1 << 40));
        assert_eq!(v[2], &Obj::BigInt);
        assert_eq!(v[3], &Obj::Int(0));
        assert_eq!(
            pk.global(pk.seq(pk.root).unwrap()[4]),
            Some(("torch", "FloatStorage"))
        );
    }

    #[test]
    fn ordered_dict_reduce_becomes_a_dict_and_build_is_kept_on_calls() {
        let mut p = vec![0x80, 2];
        p.extend(b"ccollections\nOrderedDict\n");
        p.extend([
            b')', b'R', b'X', 1, 0, 0, 0, b'k', b'K', 1, b's', b'}', b'b', b'.',
        ]);
        let pk = parse(&p).unwrap();
        assert!(matches!(pk.get(pk.root), Obj::Dict { items, .. } if items.len() == 1));
        let mut p = vec![0x80, 2];
        p.extend(b"cnumpy\nthing\n");
        p.extend([b')', b'R', b'K', 3, b'b', b'.']);
        let pk = parse(&p).unwrap();
        assert!(matches!(pk.get(pk.root), Obj::Call { state: Some(_), .. }));
        assert_eq!(pk.describe(pk.root), "an object built by numpy.thing");
    }

    #[test]
    fn duplicate_keys_are_counted() {
        let p = [
            0x80, 2, b'}', b'(', b'X', 1, 0, 0, 0, b'a', b'K', 1, b'X', 1, 0, 0, 0, b'a', b'K', 2,
            b'u', b'.',
        ];
        let pk = parse(&p).unwrap();
        let Obj::Dict {
            items,
            repeated_keys,
        } = pk.get(pk.root)
        else {
            panic!()
        };
        assert_eq!((items.len(), repeated_keys.len()), (1, 1));
        assert_eq!(pk.str(repeated_keys[0]), Some("a"));
        assert_eq!(pk.int(items[0].1), Some(2));
    }

    #[test]
    fn hostile_streams_error_cleanly() {
        let cases: Vec<(Vec<u8>, &str)> = vec![
            (vec![], "ends early"),
            (vec![0x80, 2, b'}'], "ends early"),
            // a string claiming 4 GiB
            (
                vec![0x80, 2, b'X', 0xff, 0xff, 0xff, 0xff, b'a'],
                "ends early",
            ),
            (
                vec![
                    0x80, 2, 0x8d, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff,
                ],
                "ends early",
            ),
            (vec![0x80, 2, b'.'], "stack underflow"),
            (vec![0x80, 2, b'a', b'.'], "stack underflow"),
            (vec![0x80, 2, b'K', 1, b'K', 2, b's', b'.'], "empty stack"),
            (vec![0x80, 2, b'N', b'K', 1, b'a', b'.'], "not a list"),
            (vec![0x80, 2, b'h', 9, b'.'], "never stored"),
            (vec![0x80, 2, b't', b'.'], "no MARK"),
            (vec![0x80, 2, b'(', b'.'], "stack underflow"),
            (vec![0x80, 2, b'N', b'N', b'R', b'.'], "not a tuple"),
            (
                vec![0x80, 2, b'I', b'1', b'\n', b'.'],
                "unsupported pickle opcode 0x49 (INT)",
            ),
            (vec![0x80, 2, 0xfe], "(unknown)"),
            (vec![0x80, 9], "protocol 9"),
            (vec![0x80, 2, b'c', b'x'], "ends early"),
        ];
        for (p, want) in cases {
            let err = parse(&p).unwrap_err().to_string();
            assert!(err.contains(want), "{p:?}: {err}");
        }
    }

    #[test]
    fn deep_nesting_and_op_flood_do_not_overflow() {
        // A million nested lists through the memo: no recursion anywhere, drop included.
        let mut p = vec![0x80, 2, b']', b'r', 0, 0, 0, 0];
        for i in 1..1_000_000u32 {
            p.extend([b'j']);
            p.extend((i - 1).to_le_bytes());
            p.extend([b']', b'r']);
            p.extend(i.to_le_bytes());
            p.extend([b'a', b'0']);
        }
        p.extend([b'j', 0, 0, 0, 0, b'.']);
        let pk = parse(&p).unwrap();
        assert_eq!(pk.seq(pk.root).unwrap().len(), 1);
        drop(pk);
        // more opcodes than any checkpoint runs
        let mut p = vec![0x80, 2];
        p.extend(std::iter::repeat_n([b'N', b'0'], MAX_OPS / 2 + 1).flatten());
        assert_eq!(parse(&p).unwrap_err(), PickleError::TooLarge);
    }
}
