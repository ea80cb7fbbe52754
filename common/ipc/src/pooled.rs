//! [`Pooled`]: the single-threaded shared-ownership cell iceoryx2 wraps its port and per-loan
//! state in ([`iceoryx2_cal::arc_sync_policy::ArcSyncPolicy`]), with its memory recycled through a
//! per-thread free list instead of a heap allocation per loan.
//!
//! iceoryx2 0.10's `ipc::Service` uses `SingleThreaded`, an `Rc`: `Publisher::loan_uninit`
//! creates one per loaned sample (`ChunkMutSharedState::new`), so every publish made one heap
//! allocation and one free. [`Pooled`] keeps the same semantics (a count of owners on one
//! thread, the value dropped with the last owner, neither `Send` nor `Sync`) but returns a freed
//! block to the thread's list for its layout, and the next `new` of that layout takes it back.
//! After a process's first loans, publishing allocates nothing. The lists hold at most as many
//! blocks per layout as were ever alive at once (bounded by the ports' loan limits); a thread's
//! blocks go back to the allocator when the thread ends.

use std::alloc::{self, Layout};
use std::cell::{Cell, RefCell};
use std::fmt::{self, Debug};
use std::marker::PhantomData;
use std::ops::Deref;
use std::ptr::{self, NonNull};

use iceoryx2_bb_elementary_traits::testing::abandonable::Abandonable;
use iceoryx2_cal::arc_sync_policy::{ArcSyncPolicy, ArcSyncPolicyCreationError, LockGuard};

/// The heap block behind a [`Pooled`]: the owner count and the value.
struct Shared<T> {
    owners: Cell<usize>,
    value: T,
}

/// A free block's first word links it to the next free block of its layout. Every block is a
/// `Shared<T>`, which starts with a `usize` count, so it has room for the link and its alignment.
struct FreeBlock {
    next: *mut FreeBlock,
}

/// How many distinct block layouts a thread recycles; a layout beyond them is freed as usual
/// (correct, just not recycled). iceoryx2 wraps a handful of state types.
const LAYOUTS: usize = 32;

/// One thread's free lists, one per layout seen.
struct FreeLists {
    lists: [(Option<Layout>, *mut FreeBlock); LAYOUTS],
}

impl FreeLists {
    /// Takes a free block of `layout`, if the thread has one.
    fn pop(&mut self, layout: Layout) -> Option<NonNull<u8>> {
        let (_, head) = self.lists.iter_mut().find(|(l, _)| *l == Some(layout))?;
        let block = NonNull::new(*head)?;
        // SAFETY: a block on a list is a live, unused allocation whose first word holds the
        // link written by `push`.
        *head = unsafe { (*block.as_ptr()).next };
        Some(block.cast())
    }

    /// Puts `block` (an allocation of `layout`) on its list; gives it back when every list
    /// slot holds another layout.
    fn push(&mut self, layout: Layout, block: NonNull<u8>) -> Result<(), NonNull<u8>> {
        let slot = match self.lists.iter().position(|(l, _)| *l == Some(layout)) {
            Some(i) => i,
            None => match self.lists.iter().position(|(l, _)| l.is_none()) {
                Some(i) => {
                    self.lists[i].0 = Some(layout);
                    i
                }
                None => return Err(block),
            },
        };
        let link = block.cast::<FreeBlock>().as_ptr();
        // SAFETY: the block is unused, at least one pointer long and pointer-aligned (see
        // `FreeBlock`).
        unsafe {
            link.write(FreeBlock {
                next: self.lists[slot].1,
            })
        };
        self.lists[slot].1 = link;
        Ok(())
    }
}

impl Drop for FreeLists {
    fn drop(&mut self) {
        for (layout, head) in &mut self.lists {
            let Some(layout) = *layout else { continue };
            while let Some(block) = NonNull::new(*head) {
                // SAFETY: as in `pop`; the block came from `alloc::alloc(layout)`.
                unsafe {
                    *head = (*block.as_ptr()).next;
                    alloc::dealloc(block.as_ptr().cast(), layout);
                }
            }
        }
    }
}

thread_local! {
    static FREE: RefCell<FreeLists> = const {
        RefCell::new(FreeLists { lists: [(None, ptr::null_mut()); LAYOUTS] })
    };
}

/// A block of `layout`: a recycled one, else a fresh allocation.
fn take_block(layout: Layout) -> Option<NonNull<u8>> {
    let recycled = FREE
        .try_with(|f| f.try_borrow_mut().ok().and_then(|mut f| f.pop(layout)))
        .ok()
        .flatten();
    // SAFETY: `layout` is a `Shared<T>`'s, never zero-sized (it holds a `usize`).
    recycled.or_else(|| NonNull::new(unsafe { alloc::alloc(layout) }))
}

/// Returns a block of `layout` to the thread's list (or to the allocator when the thread's lists
/// are gone or full).
fn give_block(layout: Layout, block: NonNull<u8>) {
    let kept = FREE
        .try_with(|f| match f.try_borrow_mut() {
            Ok(mut f) => f.push(layout, block),
            Err(_) => Err(block),
        })
        .unwrap_or(Err(block));
    if let Err(block) = kept {
        // SAFETY: the block came from `alloc::alloc(layout)` and is no longer used.
        unsafe { alloc::dealloc(block.as_ptr(), layout) };
    }
}

/// Shared ownership of a `T` on one thread, its memory recycled per thread; iceoryx2's
/// thread-safety policy of this crate's [`crate::service::Service`].
pub struct Pooled<T> {
    shared: NonNull<Shared<T>>,
    /// Owns a `Shared<T>`; neither `Send` nor `Sync` (the count is a `Cell`).
    _owns: PhantomData<Shared<T>>,
}

impl<T> Pooled<T> {
    fn shared(&self) -> &Shared<T> {
        // SAFETY: the block lives while any owner does, and `self` is one.
        unsafe { self.shared.as_ref() }
    }

    /// Gives up this owner; the last one drops the value with `finish` and recycles the block.
    ///
    /// # Safety
    /// `self.shared` must not be used by this owner afterwards.
    unsafe fn release(&mut self, finish: impl FnOnce(NonNull<T>)) {
        let owners = self.shared().owners.get() - 1;
        self.shared().owners.set(owners);
        if owners == 0 {
            // SAFETY: the last owner: nothing else reads the value; `value` is a field of the
            // live block.
            let value = unsafe { NonNull::new_unchecked(&raw mut (*self.shared.as_ptr()).value) };
            finish(value);
            give_block(Layout::new::<Shared<T>>(), self.shared.cast());
        }
    }
}

impl<T> Clone for Pooled<T> {
    fn clone(&self) -> Self {
        let Some(owners) = self.shared().owners.get().checked_add(1) else {
            // As `Rc` does: a count that wraps would free a value still in use.
            std::process::abort();
        };
        self.shared().owners.set(owners);
        Self {
            shared: self.shared,
            _owns: PhantomData,
        }
    }
}

impl<T> Drop for Pooled<T> {
    fn drop(&mut self) {
        // SAFETY: `self` is not used after its drop; the value is dropped exactly once, by the
        // last owner.
        unsafe { self.release(|v| ptr::drop_in_place(v.as_ptr())) };
    }
}

impl<T: Debug> Debug for Pooled<T> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Pooled")
            .field("owners", &self.shared().owners.get())
            .field("value", &self.shared().value)
            .finish()
    }
}

impl<T: Abandonable> Abandonable for Pooled<T> {
    unsafe fn abandon_in_place(mut this: NonNull<Self>) {
        // SAFETY: the caller hands over a live owner and forgets it afterwards; the last owner
        // abandons the value (no clean-up of its resources) instead of dropping it.
        unsafe { this.as_mut().release(|v| T::abandon_in_place(v)) };
    }
}

/// Access to a [`Pooled`] value: a plain borrow (one thread, no lock to take).
pub struct Guard<'parent, T> {
    value: &'parent T,
}

impl<T> Deref for Guard<'_, T> {
    type Target = T;

    fn deref(&self) -> &T {
        self.value
    }
}

impl<'parent, T: Send + Abandonable> LockGuard<'parent, T> for Guard<'parent, T> {}

impl<T: Send + Debug + Abandonable> ArcSyncPolicy<T> for Pooled<T> {
    type LockGuard<'parent>
        = Guard<'parent, T>
    where
        Self: 'parent,
        T: 'parent;

    fn new(value: T) -> Result<Self, ArcSyncPolicyCreationError> {
        let block = take_block(Layout::new::<Shared<T>>())
            .ok_or(ArcSyncPolicyCreationError::InsufficientResources)?
            .cast::<Shared<T>>();
        // SAFETY: an unused block of `Shared<T>`'s layout.
        unsafe {
            block.write(Shared {
                owners: Cell::new(1),
                value,
            })
        };
        Ok(Self {
            shared: block,
            _owns: PhantomData,
        })
    }

    fn lock(&self) -> Guard<'_, T> {
        Guard {
            value: &self.shared().value,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::rc::Rc;

    /// Counts its drops and abandons in shared cells.
    #[derive(Debug)]
    struct Probe {
        drops: Rc<Cell<u32>>,
        abandons: Rc<Cell<u32>>,
        tag: u64,
    }

    // SAFETY (test only): the probes never leave their thread; `Send` is what the policy's
    // bound asks of iceoryx2's state types.
    unsafe impl Send for Probe {}

    impl Drop for Probe {
        fn drop(&mut self) {
            self.drops.set(self.drops.get() + 1);
        }
    }

    impl Abandonable for Probe {
        unsafe fn abandon_in_place(this: NonNull<Self>) {
            // SAFETY: the test's probe is live; its counters are cloned out before it is
            // forgotten, the rest of it (two `Rc`s) leaks as an abandoned resource would.
            let p = unsafe { this.as_ref() };
            p.abandons.set(p.abandons.get() + 1);
        }
    }

    /// Any value as a policy payload (the policy asks `Send + Abandonable` of iceoryx2's state).
    #[derive(Debug, PartialEq)]
    struct Val<T>(T);

    // SAFETY (test only): the values never leave their thread.
    unsafe impl<T> Send for Val<T> {}

    impl<T> Abandonable for Val<T> {
        unsafe fn abandon_in_place(_: NonNull<Self>) {}
    }

    fn probe(tag: u64) -> (Probe, Rc<Cell<u32>>, Rc<Cell<u32>>) {
        let (d, a) = (Rc::new(Cell::new(0)), Rc::new(Cell::new(0)));
        let p = Probe {
            drops: d.clone(),
            abandons: a.clone(),
            tag,
        };
        (p, d, a)
    }

    #[test]
    fn the_value_drops_once_with_its_last_owner() {
        let (p, drops, _) = probe(7);
        let a = Pooled::new(p).unwrap();
        let b = a.clone();
        let c = b.clone();
        assert_eq!(a.lock().tag, 7);
        drop(a);
        drop(c);
        assert_eq!(drops.get(), 0, "dropped while an owner is left");
        assert_eq!(b.lock().tag, 7);
        drop(b);
        assert_eq!(drops.get(), 1);
    }

    #[test]
    fn a_freed_block_is_reused_by_the_next_value_of_its_layout() {
        let (p, _, _) = probe(1);
        let a = Pooled::new(p).unwrap();
        let first = a.shared.as_ptr() as usize;
        drop(a);
        let (p, _, _) = probe(2);
        let b = Pooled::new(p).unwrap();
        assert_eq!(
            b.shared.as_ptr() as usize,
            first,
            "the block was not recycled"
        );
        // Another layout does not take it.
        let other = Pooled::new(Val([9u64; 5])).unwrap();
        assert_ne!(other.shared.as_ptr() as usize, first);
        assert_eq!(b.lock().tag, 2);
        assert_eq!(other.lock().0, [9u64; 5]);
    }

    #[test]
    fn blocks_recycle_in_any_order_without_mixing_values() {
        let values: Vec<_> = (0..16u64)
            .map(|i| Pooled::new(Val([i; 3])).unwrap())
            .collect();
        let mut seen: Vec<usize> = values.iter().map(|v| v.shared.as_ptr() as usize).collect();
        // Free the odd ones, then make new values: they land in the freed blocks only.
        let (odd, even): (Vec<_>, Vec<_>) =
            values.into_iter().partition(|v| v.lock().0[0] % 2 == 1);
        drop(odd);
        let again: Vec<_> = (100..108u64)
            .map(|i| Pooled::new(Val([i; 3])).unwrap())
            .collect();
        for v in &even {
            assert_eq!(v.lock().0[0] % 2, 0);
        }
        for (k, v) in again.iter().enumerate() {
            assert_eq!(v.lock().0, [100 + k as u64; 3]);
        }
        let mut now: Vec<usize> = even
            .iter()
            .chain(&again)
            .map(|v| v.shared.as_ptr() as usize)
            .collect();
        seen.sort_unstable();
        now.sort_unstable();
        assert_eq!(
            now, seen,
            "new values took blocks other than the freed ones"
        );
    }

    #[test]
    fn a_value_holding_another_pooled_value_drops_both() {
        let (p, drops, _) = probe(3);
        let inner = Pooled::new(p).unwrap();
        let outer = Pooled::new(Val((inner.clone(), 5u32))).unwrap();
        drop(inner);
        assert_eq!(drops.get(), 0);
        assert_eq!(outer.lock().0.0.lock().tag, 3);
        // The outer value's drop releases the inner block while the pool is in use.
        drop(outer);
        assert_eq!(drops.get(), 1);
    }

    #[test]
    fn abandoning_the_last_owner_abandons_the_value_instead_of_dropping_it() {
        let (p, drops, abandons) = probe(4);
        let a = Pooled::new(p).unwrap();
        let b = a.clone();
        b.abandon();
        assert_eq!(
            (drops.get(), abandons.get()),
            (0, 0),
            "another owner is left"
        );
        a.abandon();
        assert_eq!((drops.get(), abandons.get()), (0, 1));
    }

    #[test]
    fn more_layouts_than_the_lists_hold_are_freed_normally() {
        // Forty distinct sizes: eight beyond the lists; each still drops correctly.
        macro_rules! sizes {
            ($($n:literal)*) => {$({
                let v = Pooled::new(Val([1u8; $n])).unwrap();
                let w = v.clone();
                assert_eq!(w.lock().0.iter().map(|x| *x as usize).sum::<usize>(), $n);
                drop((v, w));
            })*};
        }
        sizes!(1 9 17 25 33 41 49 57 65 73 81 89 97 105 113 121 129 137 145 153 161 169 177 185
               193 201 209 217 225 233 241 249 257 265 273 281 289 297 305 313);
    }
}
