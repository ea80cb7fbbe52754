//! Bytes a piece of code changes in this process's writable memory: a snapshot of every
//! private writable mapping (`rw-p` in `/proc/self/maps`: the heap, anonymous mappings, thread
//! stacks, the data segments), read through `/proc/self/mem`, compared after the code ran.
//!
//! It counts bytes whose value changed, a lower bound of the bytes written (a store of the
//! value already there is invisible). That is enough to catch a private copy or transpose of a
//! tensor that differs from one frame to the next: nearly every byte of the copy changes. The
//! kernel's soft-dirty page bits would count writes exactly, but the kernels these tests run on
//! are built without them (`CONFIG_MEM_SOFT_DIRTY`).
//!
//! [`Snapshot::changed`] also counts the changed 4-byte words that now hold one of a set of
//! marked values (the bit patterns of a tensor's floats): a copy or a transpose of that tensor
//! puts nearly all of them somewhere, a kernel that only samples it (bilinear interpolation,
//! weighted sums) almost none, whatever the sizes.
//!
//! Run it in a test binary of one test: other test threads would write meanwhile.

use std::collections::HashSet;
use std::fs::File;
use std::io;
use std::os::unix::fs::FileExt;

/// One address range `[start, end)`.
type Range = (usize, usize);

/// Why a snapshot could not be taken or compared.
#[derive(Debug, thiserror::Error)]
pub enum WritesError {
    /// `/proc/self/maps` or `/proc/self/mem` could not be read.
    #[error("reading {what}: {source}")]
    Proc {
        /// The file and range.
        what: String,
        /// The OS error.
        source: io::Error,
    },
    /// The writable memory grew between sizing the snapshot buffer and filling it.
    #[error("the writable mappings grew from {sized} to {now} bytes while the snapshot was taken")]
    Grew {
        /// Bytes the buffer was sized for.
        sized: usize,
        /// Bytes mapped when it was filled.
        now: usize,
    },
}

/// A copy of the process's private writable memory, minus excluded ranges.
#[derive(Debug)]
pub struct Snapshot {
    regions: Vec<Range>,
    data: Vec<u8>,
    /// Comparison buffer, allocated (and excluded) before the copy.
    chunk: Vec<u8>,
    mem: File,
}

/// What [`Snapshot::changed`] found.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Changes {
    /// Bytes whose value differs from the snapshot.
    pub bytes: usize,
    /// Changed 4-byte words (at 4-byte aligned addresses) that now hold a marked value.
    pub marked_words: usize,
    /// Bytes compared (the snapshot's size).
    pub compared: usize,
    /// Snapshot ranges no longer mapped (their bytes are not compared).
    pub unmapped_ranges: usize,
}

const CHUNK: usize = 1 << 20;

fn proc_err(what: impl Into<String>) -> impl FnOnce(io::Error) -> WritesError {
    let what = what.into();
    move |source| WritesError::Proc { what, source }
}

/// The private writable mappings of this process.
fn writable_mappings() -> Result<Vec<Range>, WritesError> {
    let maps = std::fs::read_to_string("/proc/self/maps").map_err(proc_err("/proc/self/maps"))?;
    let mut out = Vec::new();
    for line in maps.lines() {
        let mut f = line.split_whitespace();
        let (Some(range), Some(perms)) = (f.next(), f.next()) else {
            continue;
        };
        if !perms.starts_with("rw") || !perms.ends_with('p') || line.ends_with("[vvar]") {
            continue;
        }
        let Some((a, b)) = range.split_once('-') else {
            continue;
        };
        if let (Ok(a), Ok(b)) = (usize::from_str_radix(a, 16), usize::from_str_radix(b, 16)) {
            out.push((a, b));
        }
    }
    Ok(out)
}

/// `ranges` minus every range of `exclude`.
fn subtract(ranges: &[Range], exclude: &[Range]) -> Vec<Range> {
    let mut out = Vec::new();
    for &(mut a, b) in ranges {
        let mut cuts: Vec<Range> = exclude
            .iter()
            .filter(|(x, y)| *x < b && *y > a)
            .copied()
            .collect();
        cuts.sort_unstable();
        for (x, y) in cuts {
            if x > a {
                out.push((a, x.min(b)));
            }
            a = a.max(y);
            if a >= b {
                break;
            }
        }
        if a < b {
            out.push((a, b));
        }
    }
    out
}

/// The address range a slice occupies (for [`Snapshot::take`]'s `exclude`).
pub fn range_of<T>(v: &[T]) -> Range {
    let a = v.as_ptr() as usize;
    (a, a + std::mem::size_of_val(v))
}

fn total(ranges: &[Range]) -> usize {
    ranges.iter().map(|(a, b)| b - a).sum()
}

impl Snapshot {
    /// Copies every private writable mapping except `exclude` (and the snapshot's own buffers).
    pub fn take(exclude: &[Range]) -> Result<Self, WritesError> {
        let mem = File::open("/proc/self/mem").map_err(proc_err("/proc/self/mem"))?;
        let sized = total(&writable_mappings()?) + 4 * CHUNK;
        let data = vec![0u8; sized];
        let chunk = vec![0u8; CHUNK];
        let mut skip = exclude.to_vec();
        skip.push(range_of(&data));
        skip.push(range_of(&chunk));
        let regions = subtract(&writable_mappings()?, &skip);
        let now = total(&regions);
        if now > sized {
            return Err(WritesError::Grew { sized, now });
        }
        let mut s = Self {
            regions,
            data,
            chunk,
            mem,
        };
        let mut at = 0;
        for &(a, b) in &s.regions {
            s.mem
                .read_exact_at(&mut s.data[at..at + (b - a)], a as u64)
                .map_err(proc_err(format!("/proc/self/mem at {a:#x}..{b:#x}")))?;
            at += b - a;
        }
        Ok(s)
    }

    /// Compares the memory now with the snapshot; `marks` are the 4-byte values to look for
    /// in the changed words.
    pub fn changed(&mut self, marks: &HashSet<u32>) -> Changes {
        let mut c = Changes {
            marked_words: 0,
            bytes: 0,
            compared: 0,
            unmapped_ranges: 0,
        };
        let mut at = 0;
        for &(a, b) in &self.regions {
            let mut p = a;
            while p < b {
                let n = (b - p).min(CHUNK);
                let old = &self.data[at + (p - a)..at + (p - a) + n];
                if self
                    .mem
                    .read_exact_at(&mut self.chunk[..n], p as u64)
                    .is_err()
                {
                    c.unmapped_ranges += 1;
                    break;
                }
                let new = &self.chunk[..n];
                c.bytes += old.iter().zip(new).filter(|(x, y)| x != y).count();
                // Regions are page-aligned and chunks a multiple of 4: words are aligned.
                for (o, w) in old.chunks_exact(4).zip(new.chunks_exact(4)) {
                    if o != w && marks.contains(&u32::from_ne_bytes([w[0], w[1], w[2], w[3]])) {
                        c.marked_words += 1;
                    }
                }
                c.compared += n;
                p += n;
            }
            at += b - a;
        }
        c
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn subtracting_cuts_holes_and_ends() {
        let r = subtract(&[(0, 100), (200, 300)], &[(10, 20), (90, 210), (250, 260)]);
        assert_eq!(r, vec![(0, 10), (20, 90), (210, 250), (260, 300)]);
        assert_eq!(subtract(&[(0, 10)], &[(0, 10)]), Vec::<Range>::new());
    }
}
