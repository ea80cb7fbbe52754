//! Deployment (issue 14): the process table's OS settings read back from every child of a tiny
//! run, the segments closed to another uid, a required setting that fails refusing the start,
//! and `aligndrive install` into a temporary prefix whose unit `systemd-analyze verify` accepts
//! and whose binaries run the tiny pipeline from another working directory.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use aligndrive_config::Config;
use aligndrive_contracts::messages::ProcessTable;
use aligndrive_contracts::{Stage, Topic};
use aligndrive_ipc::{FixedSubscriber, Ipc};
use aligndrive_runtime::os::Limits;
use aligndrive_runtime::process::startup_checks;
use aligndrive_testkit::pipeline::{self, Launched, TestConfig};

/// Fields of /proc/PID/sched (`policy`, `prio`, ...).
fn sched_field(path: &Path, field: &str) -> i64 {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    text.lines()
        .find_map(|l| {
            let (k, v) = l.split_once(':')?;
            (k.trim() == field).then(|| v.trim().parse().ok())?
        })
        .unwrap_or_else(|| panic!("no {field} in {}:\n{text}", path.display()))
}

/// The CPUs `tid` may run on.
fn affinity(tid: i32) -> Vec<usize> {
    // SAFETY: a zeroed cpu_set_t is the empty set; sched_getaffinity fills it.
    let mut set: libc::cpu_set_t = unsafe { std::mem::zeroed() };
    let rc =
        unsafe { libc::sched_getaffinity(tid, std::mem::size_of::<libc::cpu_set_t>(), &mut set) };
    assert_eq!(
        rc,
        0,
        "sched_getaffinity({tid}): {}",
        std::io::Error::last_os_error()
    );
    (0..libc::CPU_SETSIZE as usize)
        .filter(|c| unsafe { libc::CPU_ISSET(*c, &set) })
        .collect()
}

/// The threads of `pid` with their names.
fn tasks(pid: u32) -> Vec<(i32, String)> {
    std::fs::read_dir(format!("/proc/{pid}/task"))
        .unwrap()
        .filter_map(|e| e.ok())
        .filter_map(|e| {
            let tid: i32 = e.file_name().to_str()?.parse().ok()?;
            let comm = std::fs::read_to_string(e.path().join("comm")).ok()?;
            Some((tid, comm.trim().to_string()))
        })
        .collect()
}

fn vm_locked_kib(pid: u32) -> u64 {
    let s = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap();
    s.lines()
        .find_map(|l| l.strip_prefix("VmLck:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
        .unwrap_or(0)
}

/// Waits for a process table with every process ready; returns the pids by stage index.
fn ready_pids(t: &TestConfig, launcher: &mut std::process::Child) -> [u32; 6] {
    let cfg = Config::from_file(&t.path).unwrap();
    let iox = startup_checks(&cfg).unwrap();
    let ipc = Ipc::open("deploy_observer", &cfg, &iox).unwrap();
    let table: FixedSubscriber<ProcessTable> =
        FixedSubscriber::new(&ipc, Topic::Processes).unwrap();
    let t0 = Instant::now();
    while t0.elapsed() < Duration::from_secs(90) {
        if let Ok(Some(status)) = launcher.try_wait() {
            panic!("the launcher exited before every process was ready: {status}");
        }
        if let Ok(Some((_, tab))) = table.latest()
            && tab.all_ready == 1
            && tab.rows.iter().take(6).all(|r| r.pid != 0)
        {
            let mut pids = [0u32; 6];
            for (p, r) in pids.iter_mut().zip(tab.rows.iter()) {
                *p = r.pid;
            }
            return pids;
        }
        std::thread::sleep(Duration::from_millis(100)); // polling the process table, not data
    }
    panic!("watchdog: not every process ready within 90 s");
}

#[test]
fn every_child_applies_its_process_table_entry_and_closes_its_segments_to_other_uids() {
    let cpus = affinity(0);
    let (a, b) = (cpus[0], *cpus.last().unwrap());
    let (a_s, b_s, ab_s) = (format!("[{a}]"), format!("[{b}]"), format!("[{a}, {b}]"));
    let t = pipeline::tiny(
        "osset",
        &[
            // An entry names its restart policy (the field has no default).
            ("runtime.processes.vehicle.restart", "\"never\""),
            ("runtime.processes.control.restart", "\"never\""),
            ("runtime.processes.sensor.restart", "\"never\""),
            ("runtime.processes.perception.restart", "\"on_failure\""),
            ("runtime.processes.drive_path.restart", "\"on_failure\""),
            ("runtime.processes.longitudinal.restart", "\"on_failure\""),
            ("runtime.processes.vehicle.scheduling", "\"rr\""),
            ("runtime.processes.vehicle.priority", "12"),
            ("runtime.processes.vehicle.cpus", &a_s),
            ("runtime.processes.vehicle.lock_memory", "true"),
            ("runtime.processes.control.scheduling", "\"fifo\""),
            ("runtime.processes.control.priority", "11"),
            ("runtime.processes.control.cpus", &b_s),
            ("runtime.processes.control.lock_memory", "true"),
            ("runtime.processes.sensor.nice", "3"),
            ("runtime.processes.perception.nice", "9"),
            ("runtime.processes.perception.threads", "1"),
            ("runtime.processes.perception.cpus", &ab_s),
            ("runtime.processes.drive_path.nice", "7"),
            ("runtime.processes.drive_path.threads", "2"),
            ("runtime.processes.longitudinal.threads", "1"),
            ("runtime.processes.longitudinal.cpus", &b_s),
        ],
    );
    let limits = Limits::current();
    let rt_ok = limits
        .rt_problem("t", aligndrive_config::runtime::SchedPolicy::Fifo, 12)
        .is_none();
    let lock_ok = limits.memlock_problem("t").is_none();
    if !rt_ok {
        eprintln!(
            "SKIPPED CHECK: real-time policies need CAP_SYS_NICE or RLIMIT_RTPRIO >= 12 (this \
             process has neither); control and the vehicle are checked to run SCHED_OTHER"
        );
    }
    if !lock_ok {
        eprintln!("SKIPPED CHECK: mlockall needs RLIMIT_MEMLOCK = unlimited or CAP_IPC_LOCK");
    }
    let mut l = Launched(
        Command::new(env!("CARGO_BIN_EXE_aligndrive"))
            .args(["run", "--config"])
            .arg(&t.path)
            .stdout(Stdio::null())
            .spawn()
            .unwrap(),
    );
    let pids = ready_pids(&t, &mut l);
    // (stage, policy, kernel prio, cpus, pool threads, locked)
    type Expected = (Stage, i64, i64, Vec<usize>, Option<usize>, bool);
    let expect: [Expected; 6] = [
        (Stage::Sensor, 0, 123, cpus.clone(), None, false),
        (Stage::Perception, 0, 129, vec![a, b], Some(1), false),
        // No `nice`: the planners' default 5.
        (Stage::DrivePath, 0, 127, cpus.clone(), Some(2), false),
        (Stage::Longitudinal, 0, 125, vec![b], Some(1), false),
        (Stage::Control, 1, 99 - 11, vec![b], None, true),
        (Stage::Vehicle, 2, 99 - 12, vec![a], None, true),
    ];
    for (stage, policy, prio, want_cpus, pool, locked) in expect {
        let pid = pids[stage.index()];
        let sched = PathBuf::from(format!("/proc/{pid}/sched"));
        let (policy, prio) = if stage.is_safety_path() && !rt_ok {
            (0, 120)
        } else {
            (policy, prio)
        };
        let want_cpus: Vec<usize> = {
            let mut v = want_cpus;
            v.dedup();
            v
        };
        // Every thread of the process (the pool's included) inherited the settings.
        let threads = tasks(pid);
        for (tid, comm) in &threads {
            let path = PathBuf::from(format!("/proc/{pid}/task/{tid}/sched"));
            assert_eq!(
                sched_field(&path, "policy"),
                policy,
                "{stage} thread {comm}"
            );
            assert_eq!(sched_field(&path, "prio"), prio, "{stage} thread {comm}");
            assert_eq!(affinity(*tid), want_cpus, "{stage} thread {comm}");
        }
        assert_eq!(sched_field(&sched, "policy"), policy, "{stage}");
        let pool_threads = threads
            .iter()
            .filter(|(_, c)| c.starts_with("rayon-"))
            .count();
        assert_eq!(pool_threads, pool.unwrap_or(0), "{stage}: {threads:?}");
        if locked && lock_ok {
            assert!(vm_locked_kib(pid) > 0, "{stage}: VmLck is 0 after mlockall");
        } else if !locked {
            assert_eq!(
                vm_locked_kib(pid),
                0,
                "{stage}: memory locked without lock_memory"
            );
        }
        eprintln!(
            "{stage}: policy {policy} prio {prio} cpus {want_cpus:?} threads {}",
            threads.len()
        );
    }

    // The segments: owner-only (iceoryx2 creates data segments 0600), so another uid is refused.
    let segments: Vec<PathBuf> = std::fs::read_dir("/dev/shm")
        .unwrap()
        .filter_map(|e| e.ok())
        .map(|e| e.path())
        .filter(|p| {
            let n = p.file_name().unwrap().to_string_lossy();
            // iceoryx2's per-prefix node counter (16 bytes, no payload) is world-writable by
            // design; every segment that carries data is owner-only.
            n.starts_with(&t.iceoryx2_prefix) && !n.ends_with(".global_mgmt")
        })
        .collect();
    assert!(segments.len() > 6, "segments of the run: {segments:?}");
    for s in &segments {
        use std::os::unix::fs::MetadataExt as _;
        let mode = std::fs::metadata(s).unwrap().mode();
        assert_eq!(
            mode & 0o077,
            0,
            "{}: mode {:o} opens it to others",
            s.display(),
            mode & 0o777
        );
    }
    // SAFETY: geteuid has no preconditions.
    if unsafe { libc::geteuid() } == 0 {
        let mut refused = 0;
        for s in &segments {
            let out = Command::new("setpriv")
                .args([
                    "--reuid=65534",
                    "--regid=65534",
                    "--clear-groups",
                    "--",
                    "cat",
                ])
                .arg(s)
                .stdout(Stdio::null())
                .output()
                .expect("setpriv (util-linux)");
            let err = String::from_utf8_lossy(&out.stderr);
            // A connection of a stage restarted meanwhile may be gone: not an open either.
            if !s.exists() {
                continue;
            }
            assert!(
                !out.status.success() && err.contains("Permission denied"),
                "uid 65534 opened {}: {err}",
                s.display()
            );
            refused += 1;
        }
        assert!(
            refused > 6,
            "only {refused} segments left to try: {segments:?}"
        );
        eprintln!(
            "uid 65534 refused on {refused} of {} segments",
            segments.len()
        );
    } else {
        eprintln!(
            "SKIPPED CHECK: opening the segments as another uid needs root to become one; the \
             modes were checked"
        );
    }
    let st = l.stop().unwrap();
    assert!(st.success(), "launcher: {st}");
    t.cleanup();
}

#[test]
fn a_required_setting_that_cannot_be_applied_refuses_the_start() {
    let t = pipeline::tiny(
        "osreq",
        &[
            // No test machine has CPU 127.
            ("runtime.processes.perception.restart", "\"on_failure\""),
            ("runtime.processes.perception.cpus", "[127]"),
            ("runtime.processes.perception.required", "true"),
        ],
    );
    let out = Command::new(env!("CARGO_BIN_EXE_aligndrive"))
        .args(["run", "--frames", "1", "--config"])
        .arg(&t.path)
        .stdout(Stdio::null())
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "started although required: {err}");
    assert!(err.contains("runtime.processes.perception.cpus"), "{err}");
    assert!(err.contains("sched_setaffinity"), "{err}");
    assert!(err.contains("perception (it exited"), "{err}");
    t.cleanup();
}

#[test]
fn install_into_a_prefix_gives_a_verified_unit_and_runs_the_tiny_pipeline_from_another_cwd() {
    let root = std::env::temp_dir().join(format!("aligndrive-test-install{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&root);
    let prefix = root.join("opt/aligndrive");
    let out = Command::new(env!("CARGO_BIN_EXE_aligndrive"))
        .args(["install", "--prefix"])
        .arg(&prefix)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let conf = prefix.join("etc/aligndrive");
    for f in [
        "bin/aligndrive",
        "bin/aligndrive-sensor",
        "bin/aligndrive-perception",
        "bin/aligndrive-drive-path",
        "bin/aligndrive-longitudinal",
        "bin/aligndrive-control",
        "bin/aligndrive-vehicle",
        "etc/aligndrive/vehicle.toml",
        "etc/aligndrive/tiny.toml",
        "etc/aligndrive/iceoryx2.toml",
        "etc/aligndrive/iceoryx2-vehicle.toml",
        "lib/systemd/system/aligndrive.service",
        "lib/sysusers.d/aligndrive.conf",
        "share/doc/aligndrive/README.md",
    ] {
        assert!(prefix.join(f).is_file(), "{f} not installed");
    }
    // Every installed configuration is valid as installed (relative paths beside it).
    Config::from_file(&conf.join("vehicle.toml")).unwrap();
    let unit = prefix.join("lib/systemd/system/aligndrive.service");
    let text = std::fs::read_to_string(&unit).unwrap();
    let exec = format!(
        "ExecStart={}/bin/aligndrive run --config {}/vehicle.toml",
        prefix.display(),
        conf.display()
    );
    assert!(text.contains(&exec), "{text}");
    match Command::new("systemd-analyze")
        .arg("verify")
        .arg(&unit)
        .output()
    {
        Ok(v) => assert!(
            v.status.success() && v.stderr.is_empty(),
            "systemd-analyze verify {}: {}",
            unit.display(),
            String::from_utf8_lossy(&v.stderr)
        ),
        Err(e) => eprintln!(
            "SKIPPED CHECK: systemd-analyze not found ({e}); .ci/run installs Debian's systemd"
        ),
    }

    // The tiny pipeline from the installed tree, from an unrelated working directory, with
    // the iceoryx2 configuration named relative to the configuration file.
    let tiny = std::fs::read_to_string(conf.join("tiny.toml")).unwrap();
    let t = pipeline::write_config(
        &conf,
        "inst",
        &tiny,
        &[("runtime.iceoryx2_config", "\"iceoryx2.toml\"")],
    );
    let elsewhere = root.join("elsewhere");
    std::fs::create_dir_all(&elsewhere).unwrap();
    let out = Command::new(prefix.join("bin/aligndrive"))
        .current_dir(&elsewhere)
        .args(["run", "--frames", "3", "--config"])
        .arg(&t.path)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "installed run failed: {stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(
        stdout.contains("the sensor finished its frames"),
        "{stdout}"
    );
    for stage in Stage::ALL {
        assert!(stdout.contains(stage.name()), "{stdout}");
    }
    let _ = std::fs::remove_dir_all(&root);
}
