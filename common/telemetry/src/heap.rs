//! A counting global allocator: every pipeline process installs it (`#[global_allocator]` in
//! its binary) and reports the count in its health ([`StageHealth::heap_allocations`]), so the
//! "no allocation per frame after warm-up" rule is measured in the running processes; the
//! steady-state allocation tests install it in their test binaries (through
//! `aligndrive_testkit::alloc_count`).
//!
//! The cost is two relaxed atomic additions per allocation and one per deallocation: nothing
//! in a process that allocates nothing.
//!
//! [`StageHealth::heap_allocations`]: aligndrive_contracts::messages::StageHealth::heap_allocations

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::sync::atomic::{AtomicIsize, AtomicUsize, Ordering};

static CALLS: AtomicUsize = AtomicUsize::new(0);
static LIVE: AtomicIsize = AtomicIsize::new(0);

thread_local! {
    /// This thread's allocation calls (const-initialized, no destructor: the allocator can
    /// touch it without allocating).
    static THREAD_CALLS: Cell<usize> = const { Cell::new(0) };
}

/// Counts one allocation call, process-wide and for the calling thread.
fn count() {
    CALLS.fetch_add(1, Ordering::Relaxed);
    // (`try_with`: a thread's last allocations may come after its locals are gone.)
    let _ = THREAD_CALLS.try_with(|c| c.set(c.get() + 1));
}

/// Forwards to the system allocator; counts `alloc`, `alloc_zeroed` and `realloc` calls (all
/// threads) and the bytes still held.
#[derive(Debug, Clone, Copy, Default)]
pub struct Counting;

// SAFETY: forwards every call to the system allocator unchanged; only counts.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, l: Layout) -> *mut u8 {
        count();
        LIVE.fetch_add(l.size() as isize, Ordering::Relaxed);
        // SAFETY: same contract as the caller's.
        unsafe { System.alloc(l) }
    }
    unsafe fn alloc_zeroed(&self, l: Layout) -> *mut u8 {
        count();
        LIVE.fetch_add(l.size() as isize, Ordering::Relaxed);
        // SAFETY: same contract as the caller's.
        unsafe { System.alloc_zeroed(l) }
    }
    unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
        LIVE.fetch_sub(l.size() as isize, Ordering::Relaxed);
        // SAFETY: same contract as the caller's.
        unsafe { System.dealloc(p, l) }
    }
    unsafe fn realloc(&self, p: *mut u8, l: Layout, n: usize) -> *mut u8 {
        count();
        LIVE.fetch_add(n as isize - l.size() as isize, Ordering::Relaxed);
        // SAFETY: same contract as the caller's.
        unsafe { System.realloc(p, l, n) }
    }
}

/// Allocation calls (`alloc`, `alloc_zeroed`, `realloc`) so far, over all threads; 0 when the
/// binary did not install [`Counting`].
pub fn allocations() -> usize {
    CALLS.load(Ordering::SeqCst)
}

/// Allocation calls so far made by the calling thread; 0 when the binary did not install
/// [`Counting`]. For checks of single-threaded code in a process with other threads (a test
/// harness's own threads allocate on their own schedule).
pub fn thread_allocations() -> usize {
    THREAD_CALLS.with(Cell::get)
}

/// Bytes allocated and not yet freed (since the counter was installed: at program start).
pub fn live_bytes() -> isize {
    LIVE.load(Ordering::SeqCst)
}
