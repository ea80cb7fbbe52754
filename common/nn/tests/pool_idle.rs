//! The regression that got the first version of the crate's thread pool reverted: workers that
//! keep spinning burn a core per process, and the runtime runs six model processes on one CPU.
//! After a burst of parallel calls, the pool's workers must park: no CPU time while the
//! process is idle. (Its own test binary: no other test may use the pool meanwhile.)

use std::sync::atomic::{AtomicUsize, Ordering};

use aligndrive_nn::parallel;

/// CPU time (user + system, clock ticks) of this process's pool workers, from procfs, and how
/// many there are.
fn worker_cpu_ticks() -> (usize, u64) {
    let (mut n, mut ticks) = (0, 0);
    for task in std::fs::read_dir("/proc/self/task").expect("procfs") {
        let dir = task.expect("procfs task").path();
        let Ok(comm) = std::fs::read_to_string(dir.join("comm")) else {
            continue;
        };
        if !comm.starts_with("aligndrive-nn-") {
            continue;
        }
        let stat = std::fs::read_to_string(dir.join("stat")).expect("task stat");
        // After the parenthesised name: field 3 (state) first; utime is field 14, stime 15.
        let rest = &stat[stat.rfind(')').expect("stat format") + 2..];
        let f: Vec<&str> = rest.split(' ').collect();
        ticks += f[11].parse::<u64>().expect("utime") + f[12].parse::<u64>().expect("stime");
        n += 1;
    }
    (n, ticks)
}

#[test]
fn idle_workers_park_and_use_no_cpu() {
    let done = AtomicUsize::new(0);
    for _ in 0..500 {
        parallel::parallel_for(8, 2, &|_, _| {
            done.fetch_add(1, Ordering::Relaxed);
        });
    }
    assert_eq!(done.load(Ordering::Relaxed), 4000);
    let (workers, before) = worker_cpu_ticks();
    if workers == 0 {
        eprintln!(
            "idle_workers_park_and_use_no_cpu: NOT CHECKED: one hardware thread, the pool has \
             no workers"
        );
        return;
    }
    std::thread::sleep(std::time::Duration::from_millis(1000));
    let (_, after) = worker_cpu_ticks();
    // A spinning worker accrues about 100 ticks (at USER_HZ 100) per idle second even on a
    // loaded machine; a parked one none. One tick of accounting granularity is allowed.
    assert!(
        after - before <= 1,
        "{workers} pool worker(s) used {} clock ticks while the process idled for 1 s: they \
         spin instead of parking",
        after - before
    );
}
