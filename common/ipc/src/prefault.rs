//! Shared memory prepared before the first frame: every page of every iceoryx2 segment this
//! process maps is populated (`madvise(MADV_POPULATE_WRITE)` for the writable ones, the
//! publishers' data segments with every chunk; `MADV_POPULATE_READ` for the read-only maps of
//! other processes' segments), so that no chunk page-faults mid-run and a `/dev/shm` that
//! fills after start-up cannot SIGBUS a publisher: its pages are allocated now, and a full
//! `/dev/shm` is a clear error at start-up.
//!
//! The segments are found in `/proc/self/maps` (files under `/dev/shm` with this process's
//! iceoryx2 prefix). A subscriber maps a publisher's segment only when it connects to it
//! (which may be after start-up, or after a restart of the producer), so
//! [`SharedMemory::refresh`] is cheap to call again: it reads the map into a buffer kept
//! between calls and populates only mappings not seen before. Independent of memory locking
//! (`mlockall` makes populated pages stay resident; populating makes them exist).

use std::io::Read as _;

use iceoryx2::config::Config as IoxConfig;
use iceoryx2::prelude::SemanticString as _;

/// Why shared memory could not be prepared.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum PrefaultError {
    /// `/proc/self/maps` could not be read.
    #[error("cannot read /proc/self/maps to find the shared-memory segments: {0}")]
    Maps(std::io::Error),
    /// The kernel could not populate a segment (for a writable one: `/dev/shm` is full).
    #[error(
        "cannot populate shared-memory segment {path} ({mib} MiB): {source}; /dev/shm is \
         probably full: free it or enlarge it (docker: --shm-size), or shrink runtime.qos / \
         the model"
    )]
    Populate {
        /// The segment file.
        path: String,
        /// Its size.
        mib: u64,
        /// The OS error.
        source: std::io::Error,
    },
}

/// What a [`SharedMemory::refresh`] did.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct PrefaultStats {
    /// Segments populated by this call.
    pub segments: usize,
    /// Bytes populated by this call.
    pub bytes: u64,
    /// Segments of this process mapped now (populated now or before).
    pub mapped: usize,
}

/// Most segments tracked without growing (a stage maps a few dozen).
const TRACKED: usize = 512;

/// The populated iceoryx2 mappings of this process.
#[derive(Debug)]
pub struct SharedMemory {
    /// `/dev/shm/<iceoryx2 prefix>`.
    path_prefix: Vec<u8>,
    /// `/proc/self/maps`, read into the same buffer every time.
    maps: Vec<u8>,
    /// Address ranges populated and still mapped.
    done: Vec<(usize, usize)>,
    /// The ranges mapped at the last refresh (swapped with `done`).
    seen: Vec<(usize, usize)>,
}

impl SharedMemory {
    /// A tracker for the segments of `iox`'s prefix (nothing is populated yet).
    pub fn new(iox: &IoxConfig) -> Self {
        let mut path_prefix = b"/dev/shm/".to_vec();
        path_prefix.extend_from_slice(iox.global.prefix.as_bytes());
        Self {
            path_prefix,
            maps: Vec::with_capacity(256 << 10),
            done: Vec::with_capacity(TRACKED),
            seen: Vec::with_capacity(TRACKED),
        }
    }

    /// Populates every mapping of this process's iceoryx2 segments not populated before.
    pub fn refresh(&mut self) -> Result<PrefaultStats, PrefaultError> {
        self.maps.clear();
        std::fs::File::open("/proc/self/maps")
            .and_then(|mut f| f.read_to_end(&mut self.maps))
            .map_err(PrefaultError::Maps)?;
        let mut stats = PrefaultStats::default();
        self.seen.clear();
        for line in self.maps.split(|&b| b == b'\n') {
            let Some(m) = parse_line(line) else { continue };
            if !m.shared || !m.path.starts_with(&self.path_prefix) {
                continue;
            }
            stats.mapped += 1;
            let range = (m.start, m.end);
            if !self.done.contains(&range) {
                populate(&m)?;
                stats.segments += 1;
                stats.bytes += (m.end - m.start) as u64;
            }
            self.seen.push(range);
        }
        // Ranges no longer mapped are forgotten (an address may be reused by a new segment).
        std::mem::swap(&mut self.done, &mut self.seen);
        Ok(stats)
    }
}

/// One line of `/proc/self/maps`.
#[derive(Debug, PartialEq, Eq)]
struct Mapping<'a> {
    start: usize,
    end: usize,
    writable: bool,
    shared: bool,
    path: &'a [u8],
}

/// `start-end perms offset dev inode   path` (`None` for lines without a path).
fn parse_line(line: &[u8]) -> Option<Mapping<'_>> {
    let mut fields = line.splitn(6, |&b| b == b' ');
    let range = fields.next()?;
    let perms = fields.next()?;
    let _offset = fields.next()?;
    let _dev = fields.next()?;
    let _inode = fields.next()?;
    let path = fields.next()?.trim_ascii_start();
    let dash = range.iter().position(|&b| b == b'-')?;
    let hex = |b: &[u8]| {
        std::str::from_utf8(b)
            .ok()
            .and_then(|s| usize::from_str_radix(s, 16).ok())
    };
    let (start, end) = (hex(&range[..dash])?, hex(&range[dash + 1..])?);
    (perms.len() == 4 && end > start && !path.is_empty()).then_some(Mapping {
        start,
        end,
        writable: perms[1] == b'w',
        shared: perms[3] == b's',
        path,
    })
}

fn populate(m: &Mapping<'_>) -> Result<(), PrefaultError> {
    let len = m.end - m.start;
    let advice = if m.writable {
        libc::MADV_POPULATE_WRITE
    } else {
        libc::MADV_POPULATE_READ
    };
    // SAFETY: the range is a mapping of this process as the kernel lists it; populating
    // faults its pages in without changing their contents (a write-populate of a shared file
    // mapping allocates the file's pages, never writes data).
    let rc = unsafe { libc::madvise(m.start as *mut libc::c_void, len, advice) };
    if rc == 0 {
        return Ok(());
    }
    let e = std::io::Error::last_os_error();
    if e.raw_os_error() == Some(libc::EINVAL) {
        // A kernel before 5.14 (no MADV_POPULATE_*): touch every page by reading it (a read
        // fault on tmpfs allocates the page; the mapping is shared, so no copy-on-write).
        let page = page_size();
        for a in (m.start..m.end).step_by(page) {
            // SAFETY: `a` lies inside the mapping; a volatile read leaves the data as it is.
            unsafe { std::ptr::read_volatile(a as *const u8) };
        }
        return Ok(());
    }
    Err(PrefaultError::Populate {
        path: String::from_utf8_lossy(m.path).into_owned(),
        mib: (len as u64).div_ceil(1 << 20),
        source: e,
    })
}

fn page_size() -> usize {
    // SAFETY: sysconf has no preconditions.
    let p = unsafe { libc::sysconf(libc::_SC_PAGESIZE) };
    usize::try_from(p).unwrap_or(4096).max(1)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn maps_lines_are_parsed() {
        let l = b"7f00aa000000-7f00aa100000 rw-s 00000000 00:1a 1234                       /dev/shm/iox2_x_data";
        let m = parse_line(l).unwrap();
        assert_eq!((m.start, m.end), (0x7f00aa000000, 0x7f00aa100000));
        assert!(m.writable && m.shared);
        assert_eq!(m.path, b"/dev/shm/iox2_x_data");
        let r =
            parse_line(b"55d0c0000000-55d0c0021000 r--s 00000000 00:1a 99 /dev/shm/a b").unwrap();
        assert!(!r.writable && r.shared);
        assert_eq!(r.path, b"/dev/shm/a b");
        assert!(parse_line(b"7ffc0000-7ffc1000 rw-p 00000000 00:00 0 ").is_none());
        assert!(parse_line(b"garbage").is_none());
    }

    #[test]
    fn a_shared_file_mapping_is_populated_once() {
        // A writable shared mapping of a fresh tmpfs file under the prefix: populated on the
        // first refresh (its pages then exist: the resident size covers it), not again.
        let prefix = format!("iox2_pftest{}_", std::process::id());
        let path = format!("/dev/shm/{prefix}seg");
        let len = 64 << 10;
        let f = std::fs::OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(true)
            .open(&path)
            .unwrap();
        f.set_len(len as u64).unwrap();
        use std::os::fd::AsRawFd as _;
        // SAFETY: a fresh shared mapping of the file just sized; unmapped below.
        let p = unsafe {
            libc::mmap(
                std::ptr::null_mut(),
                len,
                libc::PROT_READ | libc::PROT_WRITE,
                libc::MAP_SHARED,
                f.as_raw_fd(),
                0,
            )
        };
        assert_ne!(p, libc::MAP_FAILED);
        let mut iox = IoxConfig::default();
        iox.global.prefix = iceoryx2::prelude::FileName::new(prefix.as_bytes()).unwrap();
        let mut shm = SharedMemory::new(&iox);
        let first = shm.refresh().unwrap();
        assert_eq!(
            (first.segments, first.bytes, first.mapped),
            (1, len as u64, 1)
        );
        let mut vec = vec![0u8; len / page_size()];
        // SAFETY: mincore on the mapping above with a vector of one byte per page.
        assert_eq!(unsafe { libc::mincore(p, len, vec.as_mut_ptr()) }, 0);
        assert!(vec.iter().all(|v| v & 1 == 1), "every page resident");
        let again = shm.refresh().unwrap();
        assert_eq!((again.segments, again.mapped), (0, 1));
        // SAFETY: unmapping the mapping created above.
        unsafe { libc::munmap(p, len) };
        assert_eq!(shm.refresh().unwrap().mapped, 0);
        let _ = std::fs::remove_file(&path);
    }
}
