//! The counting allocator's two counts: process-wide, and the calling thread's own (what a
//! check of single-threaded code reads when other threads of its process allocate meanwhile).

use aligndrive_telemetry::heap::{Counting, allocations, thread_allocations};

#[global_allocator]
static GLOBAL: Counting = Counting;

#[test]
fn another_threads_allocations_count_for_the_process_not_for_this_thread() {
    let (mine, all) = (thread_allocations(), allocations());
    std::thread::spawn(|| {
        let before = thread_allocations();
        let v: Vec<Box<u64>> = std::hint::black_box((0..100).map(Box::new).collect());
        assert!(thread_allocations() - before >= 100);
        drop(v);
    })
    .join()
    .expect("allocating thread");
    assert!(
        allocations() - all >= 100,
        "the process count includes the other thread"
    );
    let here = thread_allocations() - mine;
    // (spawning and joining may allocate a few times on this thread, never 100)
    assert!(
        here < 100,
        "this thread's count took the other thread's 100: {here}"
    );
    let b = std::hint::black_box(Box::new(7u8));
    assert!(
        thread_allocations() > mine + here,
        "this thread's own allocation counted"
    );
    drop(b);
}
