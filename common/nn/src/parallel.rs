//! A persistent, allocation-free fork-join pool for the GEMM and convolution kernels, whose idle
//! workers sleep.
//!
//! rayon's `join`/`scope`/`broadcast` and faer's `Par::Rayon` allocate job boxes, queue blocks
//! and temporary buffers on every call; a frame of the model makes thousands of such calls. This
//! pool is created once (on first use, one worker per extra hardware thread) and then dispatches
//! work through a mutex/condvar pair and atomic counters: no heap allocation per call.
//!
//! Built for a machine shared by several model processes (the runtime runs six on one CPU):
//! - an idle worker spins for at most [`SPIN_TIME`] (pause instructions, with a `sched_yield`
//!   every few hundred nanoseconds so that any runnable thread on its core goes first) and then
//!   parks on a condvar (a futex): a process with nothing to do costs no CPU, and the next
//!   product of a forward pass (usually microseconds later) starts without a futex wake-up;
//! - the caller never waits for a worker that has not started: a worker *joins* a call with one
//!   compare-and-swap on a word holding the call's generation and a "closed" bit, and the caller
//!   closes the call as soon as it has run out of tasks itself. It then waits only for the
//!   workers that joined and are still running a task. A worker the OS has not scheduled yet
//!   (its core busy with another process) simply misses the call; the caller has done its
//!   share by then.
//!
//! The degree of parallelism of a call is `min(rayon::current_num_threads(), 1 + workers)`, so
//! the existing knob (the size of the rayon pool the caller runs in, e.g. `--threads` of the
//! benchmarks or a 1-thread `ThreadPool::install` in tests) keeps governing every kernel.
//!
//! Nested or concurrent calls (a kernel called from inside another parallel region, or from two
//! threads at once) never wait for the pool: whoever does not get it runs its tasks inline.

use std::cell::Cell;
use std::panic::{AssertUnwindSafe, catch_unwind, resume_unwind};
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::{Condvar, Mutex, MutexGuard, OnceLock, TryLockError};
use std::time::{Duration, Instant};

/// How long an idle worker (or a caller waiting for a joined worker) spins before it parks on
/// a condvar. Longer than the gaps between the products of one forward pass (the LayerNorms,
/// residual adds and small ops between them: 1-100 µs), so a worker is still awake for the next
/// one; short enough that an idle process stops costing CPU within a fraction of a millisecond.
/// The spin yields its core to any runnable thread every [`PAUSES_PER_YIELD`] pauses.
pub const SPIN_TIME: Duration = Duration::from_micros(150);

/// Pause instructions between two yields (and clock reads) of a spin: ~0.1 µs each here.
const PAUSES_PER_YIELD: u32 = 64;

/// Spins until `ready()` holds or [`SPIN_TIME`] has passed; returns `ready()`.
fn spin_until(ready: impl Fn() -> bool) -> bool {
    let start = Instant::now();
    loop {
        for _ in 0..PAUSES_PER_YIELD {
            if ready() {
                return true;
            }
            std::hint::spin_loop();
        }
        if start.elapsed() >= SPIN_TIME {
            return ready();
        }
        std::thread::yield_now();
    }
}

/// The "closed" bit of [`Pool::join`]: set by the caller once it has no tasks left to claim.
const CLOSED: u64 = 1 << 31;
/// The count of joined, still-running workers in [`Pool::join`].
const COUNT: u64 = CLOSED - 1;
/// The generation tag of [`Pool::join`] (its upper 32 bits).
const GEN: u64 = !(CLOSED | COUNT);

fn gen_tag(generation: u64) -> u64 {
    (generation << 32) & GEN
}

/// The work of one call: a type-erased `&dyn Fn(task, thread)` valid until the call returns.
#[derive(Clone, Copy)]
struct Job {
    f: *const (dyn Fn(usize, usize) + Sync),
    n_tasks: usize,
    /// Workers `0..helpers` may take part (worker `w` runs as thread `w + 1`).
    helpers: usize,
}

// SAFETY: the pointee is `Sync` and outlives every use: a worker dereferences it only after
// joining the call's generation (see `Pool::try_join`), and the caller waits for every joined
// worker before returning (see `parallel_for`).
unsafe impl Send for Job {}

struct State {
    generation: u64,
    job: Option<Job>,
}

struct Pool {
    /// Worker threads running (`0..workers`).
    workers: AtomicUsize,
    /// Held by the one caller that currently owns the pool.
    busy: Mutex<()>,
    state: Mutex<State>,
    start: Condvar,
    /// `gen_tag(generation) | CLOSED? | joined workers still running`.
    join: AtomicU64,
    /// Paired with `done`: a caller waiting for joined workers to finish sleeps here.
    done_lock: Mutex<()>,
    done: Condvar,
    /// Mirror of `State::generation` so idle workers can spin briefly without the lock.
    hint: AtomicU64,
    next_task: AtomicUsize,
    panicked: AtomicBool,
}

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    // A panic inside a task is caught before it can poison these locks; recover regardless.
    m.lock().unwrap_or_else(|e| e.into_inner())
}

impl Pool {
    fn global() -> &'static Pool {
        static POOL: OnceLock<&'static Pool> = OnceLock::new();
        POOL.get_or_init(|| {
            let pool: &'static Pool = Box::leak(Box::new(Pool {
                workers: AtomicUsize::new(0),
                busy: Mutex::new(()),
                state: Mutex::new(State {
                    generation: 0,
                    job: None,
                }),
                start: Condvar::new(),
                join: AtomicU64::new(CLOSED),
                done_lock: Mutex::new(()),
                done: Condvar::new(),
                hint: AtomicU64::new(0),
                next_task: AtomicUsize::new(0),
                panicked: AtomicBool::new(false),
            }));
            let hw = std::thread::available_parallelism().map_or(1, |n| n.get());
            let mut started = 0;
            for w in 0..hw.saturating_sub(1) {
                let spawned = std::thread::Builder::new()
                    .name(format!("aligndrive-nn-{w}"))
                    .spawn(move || pool.worker(w));
                if spawned.is_err() {
                    tracing::warn!(
                        "aligndrive-nn: could not start worker thread {w}; using {started}"
                    );
                    break;
                }
                started += 1;
            }
            // Only the workers that really started are ever asked to help.
            pool.workers.store(started, Ordering::Release);
            pool
        })
    }

    fn worker(&'static self, w: usize) {
        crate::matmul::warm_up_thread();
        let mut seen = 0u64;
        loop {
            // A bounded spin: back-to-back kernels then start without a futex round trip, and
            // an idle process parks within a fraction of a millisecond.
            spin_until(|| self.hint.load(Ordering::Acquire) != seen);
            let job = {
                let mut st = lock(&self.state);
                while st.generation == seen {
                    st = self.start.wait(st).unwrap_or_else(|e| e.into_inner());
                }
                seen = st.generation;
                match st.job {
                    Some(job) if w < job.helpers => job,
                    _ => continue,
                }
            };
            if !self.try_join(seen) {
                // The caller finished this call without us (or a newer call began).
                continue;
            }
            self.run_tasks(job, w + 1);
            let prev = self.join.fetch_sub(1, Ordering::AcqRel);
            if prev & CLOSED != 0 && prev & COUNT == 1 {
                // The last joined worker of a closed call: wake the caller.
                let _g = lock(&self.done_lock);
                self.done.notify_one();
            }
        }
    }

    /// Registers the calling worker in call `generation` unless that call is closed or over.
    fn try_join(&self, generation: u64) -> bool {
        let tag = gen_tag(generation);
        let mut s = self.join.load(Ordering::Acquire);
        loop {
            if s & GEN != tag || s & CLOSED != 0 {
                return false;
            }
            match self
                .join
                .compare_exchange_weak(s, s + 1, Ordering::AcqRel, Ordering::Acquire)
            {
                Ok(_) => return true,
                Err(now) => s = now,
            }
        }
    }

    /// Closes the current call (no worker may join it any more) and waits until every worker
    /// that joined it has finished: a bounded spin ([`SPIN_TIME`]), then the `done` condvar.
    fn close_and_wait(&self) {
        let prev = self.join.fetch_or(CLOSED, Ordering::AcqRel);
        if prev & COUNT == 0 {
            return;
        }
        if spin_until(|| self.join.load(Ordering::Acquire) & COUNT == 0) {
            return;
        }
        let mut g = lock(&self.done_lock);
        while self.join.load(Ordering::Acquire) & COUNT != 0 {
            g = self.done.wait(g).unwrap_or_else(|e| e.into_inner());
        }
    }

    /// Claims and runs tasks of `job` as thread `thread` until none are left.
    fn run_tasks(&self, job: Job, thread: usize) {
        // SAFETY: `job.f` stays valid until the caller has closed the call and every joined
        // worker has left it (`close_and_wait`); only the caller and joined workers get here.
        let f = unsafe { &*job.f };
        let outer = IN_TASK.replace(true);
        let r = catch_unwind(AssertUnwindSafe(|| {
            loop {
                let t = self.next_task.fetch_add(1, Ordering::Relaxed);
                if t >= job.n_tasks {
                    break;
                }
                f(t, thread);
            }
        }));
        IN_TASK.set(outer);
        if r.is_err() {
            self.panicked.store(true, Ordering::Relaxed);
            // Let the other threads stop early.
            self.next_task.store(job.n_tasks, Ordering::Relaxed);
        }
    }
}

thread_local! {
    /// Set while this thread runs a task of a [`parallel_for`] call on the pool.
    static IN_TASK: Cell<bool> = const { Cell::new(false) };
}

/// Threads a parallel call made now would use (1 = inline): `min(rayon::current_num_threads(),
/// 1 + pool workers)`, and 1 inside a task of the pool (a nested call runs inline: the pool is
/// taken, so a kernel called from a task, such as one row block's products, is not split).
/// Size per-thread scratch with this before calling [`parallel_for`].
pub fn num_threads() -> usize {
    if IN_TASK.get() {
        return 1;
    }
    let want = rayon::current_num_threads().max(1);
    if want == 1 {
        return 1;
    }
    want.min(1 + Pool::global().workers.load(Ordering::Acquire))
}

/// Threads for a call of `work` units: [`num_threads`] from `min_work` on, 1 below it (a
/// small call costs less inline than the hand-off to a worker).
pub fn threads_for(work: usize, min_work: usize) -> usize {
    if work >= min_work { num_threads() } else { 1 }
}

/// Runs `f(task, thread)` for every `task in 0..n_tasks`, spread over up to `threads` threads
/// (the caller is thread 0; `thread < threads` always), and returns when all tasks are done.
///
/// Tasks are claimed dynamically (a shared counter), so a thread slowed by other load does
/// less, and a worker that has not woken by the time the caller runs out of tasks is not
/// waited for. Allocates nothing (after the pool's one-time start). If the pool is in use (a
/// nested or concurrent call), or `threads <= 1`, every task runs inline on the caller as
/// thread 0. A panic in a task is re-raised on the caller after all threads have stopped.
pub fn parallel_for(n_tasks: usize, threads: usize, f: &(dyn Fn(usize, usize) + Sync)) {
    if n_tasks == 0 {
        return;
    }
    let inline = || (0..n_tasks).for_each(|t| f(t, 0));
    if threads <= 1 || n_tasks == 1 {
        return inline();
    }
    let pool = Pool::global();
    let helpers = (threads - 1)
        .min(pool.workers.load(Ordering::Acquire))
        .min(n_tasks - 1);
    if helpers == 0 {
        return inline();
    }
    let _busy = match pool.busy.try_lock() {
        Ok(g) => g,
        Err(TryLockError::Poisoned(e)) => e.into_inner(),
        Err(TryLockError::WouldBlock) => return inline(),
    };
    // SAFETY (lifetime erasure): `Finish` below closes the call and waits for every joined
    // worker before this frame ends, also when `f` panics on this thread.
    let f_static: *const (dyn Fn(usize, usize) + Sync) = unsafe {
        std::mem::transmute::<&(dyn Fn(usize, usize) + Sync), &'static (dyn Fn(usize, usize) + Sync)>(
            f,
        )
    };
    let job = Job {
        f: f_static,
        n_tasks,
        helpers,
    };
    pool.next_task.store(0, Ordering::Relaxed);
    pool.panicked.store(false, Ordering::Relaxed);
    {
        let mut st = lock(&pool.state);
        st.generation += 1;
        st.job = Some(job);
        // Open the call for joining before any worker can see it.
        pool.join.store(gen_tag(st.generation), Ordering::Release);
        pool.hint.store(st.generation, Ordering::Release);
        pool.start.notify_all();
    }

    struct Finish(&'static Pool);
    impl Drop for Finish {
        fn drop(&mut self) {
            self.0.close_and_wait();
            lock(&self.0.state).job = None;
        }
    }
    let finish = Finish(pool);
    pool.run_tasks(job, 0);
    drop(finish);
    if pool.panicked.load(Ordering::Relaxed) {
        resume_unwind(Box::new("aligndrive-nn: a parallel task panicked"));
    }
}

/// The task of [`for_each_chunk_pair_mut`]: `(index, chunk of a, chunk of b)`.
pub type ChunkPairTask<'a, T, U> = dyn Fn(usize, &mut [T], &mut [U]) + Sync + 'a;

/// Calls `f(i, chunk)` for every `chunk`-sized piece `i` of `data` (the last may be shorter),
/// in parallel on up to `threads` threads: the allocation-free replacement of rayon's
/// `data.par_chunks_mut(chunk).enumerate().for_each(..)`.
///
/// # Panics
/// If `chunk == 0` while `data` is non-empty, or if `f` panics.
pub fn for_each_chunk_mut<T: Send>(
    data: &mut [T],
    chunk: usize,
    threads: usize,
    f: &(dyn Fn(usize, &mut [T]) + Sync),
) {
    for_each_chunk_pair_mut(data, chunk, &mut [] as &mut [T], 0, threads, &|i, a, _| {
        f(i, a)
    });
}

/// As [`for_each_chunk_mut`] over two slices in lockstep: `f(i, a_chunk_i, b_chunk_i)` with
/// chunks of `ca` and `cb` elements (`b` may be empty or `cb == 0`: then `b`'s chunks are
/// empty); the number of tasks is that of `a`. The allocation-free replacement of
/// `a.par_chunks_mut(ca).zip(b.par_chunks_mut(cb)).enumerate().for_each(..)`.
///
/// # Panics
/// If `ca == 0` while `a` is non-empty, if `b` is shorter than its chunks need, or if `f`
/// panics.
pub fn for_each_chunk_pair_mut<T: Send, U: Send>(
    a: &mut [T],
    ca: usize,
    b: &mut [U],
    cb: usize,
    threads: usize,
    f: &ChunkPairTask<'_, T, U>,
) {
    if a.is_empty() {
        return;
    }
    assert!(ca > 0, "for_each_chunk_mut: chunk size 0");
    let n = a.len().div_ceil(ca);
    assert!(
        cb == 0 || b.len() >= (n - 1) * cb,
        "for_each_chunk_pair_mut: second slice has {} elements, {n} chunks of {cb} need more",
        b.len()
    );
    struct Ptrs<T, U>(*mut T, *mut U);
    // SAFETY: the pointers are only used to hand out disjoint chunks, one per task.
    unsafe impl<T: Send, U: Send> Sync for Ptrs<T, U> {}
    let (alen, blen) = (a.len(), b.len());
    let p = Ptrs(a.as_mut_ptr(), b.as_mut_ptr());
    let p = &p;
    parallel_for(n, threads, &|i, _| {
        let (a0, a1) = (i * ca, ((i + 1) * ca).min(alen));
        let (b0, b1) = ((i * cb).min(blen), ((i + 1) * cb).min(blen));
        // SAFETY: task `i` alone gets elements `a0..a1` of `a` and `b0..b1` of `b` (chunks
        // of distinct tasks do not overlap); both ranges lie inside their slices.
        let (ca_, cb_) = unsafe {
            (
                std::slice::from_raw_parts_mut(p.0.add(a0), a1 - a0),
                std::slice::from_raw_parts_mut(p.1.add(b0), b1 - b0),
            )
        };
        f(i, ca_, cb_);
    });
}

/// Rows per block from which the row-independent layers ([`crate::AsymmetricFfn`],
/// [`crate::Seq`], the planning heads' MLP blocks) run as one block of rows per pool thread
/// ([`for_each_row_block`]); below it each product splits on its own.
pub const MIN_BLOCK_ROWS: usize = 128;

/// Runs `f(r0, r1)` for contiguous blocks of the rows `0..n`, one block per pool thread (the
/// caller's share of the pool: inside a task, one block), when there are at least
/// `min_rows` rows per block; otherwise `f(0, n)` on this thread. For layers whose rows are
/// independent (an MLP, a LayerNorm + MLP block): one fork-join for the whole chain instead of
/// one per product, and each block's intermediate rows stay in its core's cache. Allocates
/// nothing.
pub fn for_each_row_block(n: usize, min_rows: usize, f: &(dyn Fn(usize, usize) + Sync)) {
    let threads = threads_for(n / min_rows.max(1), 2);
    if threads <= 1 || n == 0 {
        return f(0, n);
    }
    let per = n.div_ceil(threads);
    parallel_for(threads, threads, &|b, _| {
        let (r0, r1) = (b * per, ((b + 1) * per).min(n));
        if r0 < r1 {
            f(r0, r1);
        }
    });
}

/// The task of [`for_each_row_block_mut`]: `(r0, r1, rows r0..r1 of each buffer)`.
pub type RowBlockTask<'a, const N: usize> = dyn Fn(usize, usize, [&mut [f32]; N]) + Sync + 'a;

/// [`for_each_row_block`] over `N` row-major buffers `(buffer, row width)` of at least `n`
/// rows each: `f(r0, r1, rows)` gets rows `r0..r1` of every buffer, each block its own rows
/// (so the blocks never alias).
///
/// # Panics
/// If a buffer is shorter than `n` rows of its width, or if `f` panics.
pub fn for_each_row_block_mut<const N: usize>(
    n: usize,
    min_rows: usize,
    bufs: [(&mut [f32], usize); N],
    f: &RowBlockTask<'_, N>,
) {
    let blocks = bufs.map(|(buf, width)| RowBlocks::new(buf, n, width));
    for_each_row_block(n, min_rows, &|r0, r1| {
        // SAFETY: the blocks of `for_each_row_block` are disjoint row ranges, so each call
        // takes rows no other call holds; the buffers outlive the call (borrowed above).
        f(r0, r1, blocks.map(|b| unsafe { b.rows(r0, r1) }));
    });
}

/// One buffer of [`for_each_row_block_mut`], handed out by row range.
#[derive(Clone, Copy)]
struct RowBlocks {
    ptr: *mut f32,
    rows: usize,
    width: usize,
}

// SAFETY: only used by `for_each_row_block_mut` to hand disjoint row ranges of one buffer to
// the pool's threads.
unsafe impl Send for RowBlocks {}
// SAFETY: as above.
unsafe impl Sync for RowBlocks {}

impl RowBlocks {
    fn new(buf: &mut [f32], rows: usize, width: usize) -> Self {
        assert!(
            buf.len() >= rows * width,
            "row blocks: buffer of {} values, {rows} rows of {width} need more",
            buf.len()
        );
        Self {
            ptr: buf.as_mut_ptr(),
            rows,
            width,
        }
    }

    /// Rows `r0..r1`, for a lifetime the caller picks.
    ///
    /// # Safety
    /// No two live slices from one `RowBlocks` overlap, and the buffer outlives `'a`.
    unsafe fn rows<'a>(self, r0: usize, r1: usize) -> &'a mut [f32] {
        assert!(
            r0 <= r1 && r1 <= self.rows,
            "row blocks: rows {r0}..{r1} of {}",
            self.rows
        );
        // SAFETY: inside the buffer (checked at construction and above); disjointness is the
        // caller's contract.
        unsafe {
            std::slice::from_raw_parts_mut(self.ptr.add(r0 * self.width), (r1 - r0) * self.width)
        }
    }
}

/// A raw pointer that may cross threads; users guarantee disjoint access (documented per use).
#[derive(Clone, Copy)]
pub(crate) struct SyncPtr(pub *mut f32);
// SAFETY: only used to hand disjoint regions of one buffer to the pool's threads.
unsafe impl Send for SyncPtr {}
// SAFETY: as above.
unsafe impl Sync for SyncPtr {}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_task_runs_once_on_a_valid_thread() {
        for threads in [1, 2, 3, 8] {
            let hits: Vec<AtomicUsize> = (0..1000).map(|_| AtomicUsize::new(0)).collect();
            let bad = AtomicBool::new(false);
            parallel_for(hits.len(), threads, &|t, th| {
                if th >= threads.max(1) {
                    bad.store(true, Ordering::Relaxed);
                }
                hits[t].fetch_add(1, Ordering::Relaxed);
            });
            assert!(!bad.load(Ordering::Relaxed));
            assert!(hits.iter().all(|h| h.load(Ordering::Relaxed) == 1));
        }
    }

    #[test]
    fn chunked_helpers_cover_every_element_once() {
        let mut a: Vec<u32> = vec![0; 1001];
        let mut b: Vec<u32> = vec![0; 2 * 101];
        for_each_chunk_pair_mut(&mut a, 10, &mut b, 2, 2, &|i, ca, cb| {
            ca.iter_mut().for_each(|v| *v += 1 + i as u32);
            cb.iter_mut().for_each(|v| *v += 1);
        });
        assert!(a.iter().enumerate().all(|(j, &v)| v == 1 + (j / 10) as u32));
        assert!(b.iter().all(|&v| v == 1));
        let mut c = vec![1.0f32; 37];
        for_each_chunk_mut(&mut c, 8, 2, &|_, ch| ch.iter_mut().for_each(|v| *v *= 2.0));
        assert!(c.iter().all(|&v| v == 2.0));
    }

    #[test]
    fn nested_calls_run_inline() {
        let total = AtomicUsize::new(0);
        let wrong = AtomicBool::new(false);
        parallel_for(4, 2, &|_, _| {
            // inside a task run by the pool a kernel sees one thread (when another test holds
            // the pool, this call runs inline and that does not apply)
            if IN_TASK.get() && num_threads() != 1 {
                wrong.store(true, Ordering::Relaxed);
            }
            parallel_for(5, 2, &|_, _| {
                total.fetch_add(1, Ordering::Relaxed);
            });
        });
        assert_eq!(total.load(Ordering::Relaxed), 20);
        assert!(!wrong.load(Ordering::Relaxed));
        assert!(
            !IN_TASK.get(),
            "the flag is the caller's again after the call"
        );
    }

    #[test]
    fn a_panicking_task_reaches_the_caller() {
        let r = std::panic::catch_unwind(|| {
            parallel_for(64, 2, &|t, _| assert!(t != 17, "task 17"));
        });
        assert!(r.is_err());
        // The pool still works afterwards.
        let n = AtomicUsize::new(0);
        parallel_for(64, 2, &|_, _| {
            n.fetch_add(1, Ordering::Relaxed);
        });
        assert_eq!(n.load(Ordering::Relaxed), 64);
    }
}
