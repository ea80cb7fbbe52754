//! The OS settings a pipeline process applies to itself at start-up, from its entry in the
//! process table (`[runtime.processes.<name>]`): CPU set, scheduling policy and priority or
//! niceness, memory locking, and the model stages' thread pool.
//!
//! Applied on the main thread before any other thread starts, so every thread the process
//! creates later (the rayon pool, faer's products) inherits the CPU set and the policy. A
//! setting that cannot be applied is a [`Problem`] naming the setting, the limit that stopped it
//! and the fix; with `required = true` the process refuses to start, else it logs a warning and
//! runs without it (openpilot's `common/realtime.py` sets the same things, silently).

use aligndrive_config::runtime::{CpuSet, ProcessPolicy, SchedPolicy};
use aligndrive_contracts::Stage;

/// `CAP_IPC_LOCK` (mlock beyond RLIMIT_MEMLOCK), `linux/capability.h`.
const CAP_IPC_LOCK: u32 = 14;
/// `CAP_SYS_NICE` (real-time policies and negative nice beyond the rlimits).
const CAP_SYS_NICE: u32 = 23;

/// One setting that could not be applied.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Problem {
    /// The key of the process entry (`runtime.processes.control.scheduling`).
    pub key: String,
    /// What failed and why (the limit, the error).
    pub detail: String,
    /// How to fix it.
    pub fix: String,
}

impl std::fmt::Display for Problem {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}: {}; fix: {}", self.key, self.detail, self.fix)
    }
}

/// Why a process refuses to start.
#[derive(Debug, thiserror::Error)]
#[error(
    "{stage}: OS settings required by runtime.processes.{name}.required = true could not be \
     applied: {}", .problems.iter().map(ToString::to_string).collect::<Vec<_>>().join(" | ")
)]
pub struct OsError {
    /// The process.
    pub stage: Stage,
    /// Its entry's name in the table.
    pub name: &'static str,
    /// Every setting that failed.
    pub problems: Vec<Problem>,
}

/// What was applied (logged at start-up).
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Applied {
    /// Settings applied, as text (`SCHED_FIFO 60`, `cpus [1]`, `mlockall`, `threads 4`).
    pub applied: Vec<String>,
    /// Settings that failed (not required: the process runs without them).
    pub problems: Vec<Problem>,
}

/// The limits and capabilities that decide whether a setting can be applied.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Limits {
    /// RLIMIT_RTPRIO (soft), `None` = unlimited.
    pub rtprio: Option<u64>,
    /// RLIMIT_MEMLOCK (soft, bytes), `None` = unlimited.
    pub memlock: Option<u64>,
    /// RLIMIT_NICE (soft, as `20 - nice` floor), `None` = unlimited.
    pub nice: Option<u64>,
    /// The effective set holds CAP_SYS_NICE.
    pub cap_sys_nice: bool,
    /// The effective set holds CAP_IPC_LOCK.
    pub cap_ipc_lock: bool,
}

impl Limits {
    /// This process's limits and capabilities.
    pub fn current() -> Self {
        let caps = effective_caps();
        Self {
            rtprio: rlimit(libc::RLIMIT_RTPRIO),
            memlock: rlimit(libc::RLIMIT_MEMLOCK),
            nice: rlimit(libc::RLIMIT_NICE),
            cap_sys_nice: caps & (1 << CAP_SYS_NICE) != 0,
            cap_ipc_lock: caps & (1 << CAP_IPC_LOCK) != 0,
        }
    }

    /// Whether `mlockall(MCL_FUTURE)` is safe: with a finite RLIMIT_MEMLOCK and no
    /// CAP_IPC_LOCK every later allocation beyond the limit would fail (Rust aborts on it), so
    /// memory is locked only when the limit is unlimited or the capability is held.
    pub fn memlock_problem(&self, name: &str) -> Option<Problem> {
        match self.memlock {
            Some(bytes) if !self.cap_ipc_lock => Some(Problem {
                key: format!("runtime.processes.{name}.lock_memory"),
                detail: format!(
                    "RLIMIT_MEMLOCK is {} KiB and the process lacks CAP_IPC_LOCK: with \
                     MCL_FUTURE every allocation past the limit would fail, so memory is not \
                     locked",
                    bytes / 1024
                ),
                fix: "LimitMEMLOCK=infinity in the unit (deploy/systemd/aligndrive.service), \
                      or `ulimit -l unlimited` / `memlock unlimited` in \
                      /etc/security/limits.d, or grant CAP_IPC_LOCK"
                    .into(),
            }),
            _ => None,
        }
    }

    /// Whether a real-time `priority` is within reach; `None` when it is.
    pub fn rt_problem(&self, name: &str, policy: SchedPolicy, priority: u8) -> Option<Problem> {
        let allowed = self.cap_sys_nice || self.rtprio.is_none_or(|r| r >= u64::from(priority));
        (!allowed).then(|| Problem {
            key: format!("runtime.processes.{name}.scheduling"),
            detail: format!(
                "{} priority {priority} needs CAP_SYS_NICE or RLIMIT_RTPRIO >= {priority}, and \
                 RLIMIT_RTPRIO is {} without CAP_SYS_NICE",
                policy.kernel_name(),
                self.rtprio.map_or("unlimited".into(), |r| r.to_string())
            ),
            fix: format!(
                "LimitRTPRIO={priority} in the unit (deploy/systemd/aligndrive.service), or \
                 `ulimit -r {priority}` / `rtprio {priority}` in /etc/security/limits.d, or grant \
                 CAP_SYS_NICE"
            ),
        })
    }
}

fn rlimit(resource: libc::__rlimit_resource_t) -> Option<u64> {
    let mut r = libc::rlimit {
        rlim_cur: 0,
        rlim_max: 0,
    };
    // SAFETY: getrlimit(2) writes one `rlimit` into the valid out-parameter.
    if unsafe { libc::getrlimit(resource, &mut r) } != 0 || r.rlim_cur == libc::RLIM_INFINITY {
        return None;
    }
    Some(r.rlim_cur)
}

/// The effective capability set (`CapEff` of /proc/self/status); 0 when unreadable.
fn effective_caps() -> u64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find_map(|l| l.strip_prefix("CapEff:"))
                .and_then(|v| u64::from_str_radix(v.trim(), 16).ok())
        })
        .unwrap_or(0)
}

fn os_error(what: &str) -> String {
    let e = std::io::Error::last_os_error();
    format!("{what} failed: {e}")
}

fn set_affinity(name: &str, cpus: CpuSet) -> Result<String, Problem> {
    // SAFETY: a zeroed cpu_set_t is the empty set; CPU_SET writes within it (cpus < 128 <
    // CPU_SETSIZE).
    let mut set: libc::cpu_set_t = unsafe { std::mem::zeroed() };
    for c in cpus.cpus() {
        unsafe { libc::CPU_SET(c as usize, &mut set) };
    }
    // SAFETY: sched_setaffinity(2) on this thread with a valid set of the stated size.
    let rc = unsafe { libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set) };
    if rc == 0 {
        return Ok(format!("cpus {cpus}"));
    }
    let online = std::fs::read_to_string("/sys/devices/system/cpu/online")
        .map(|s| s.trim().to_string())
        .unwrap_or_else(|_| "unknown".into());
    Err(Problem {
        key: format!("runtime.processes.{name}.cpus"),
        detail: format!(
            "{} for cpus {cpus} (CPUs online: {online}; a cpuset cgroup or the unit's \
             AllowedCPUs may allow fewer)",
            os_error("sched_setaffinity")
        ),
        fix: "name CPUs this machine has and the unit allows (`lscpu`, AllowedCPUs= in the unit)"
            .into(),
    })
}

fn set_realtime(
    name: &str,
    policy: SchedPolicy,
    priority: u8,
    limits: &Limits,
) -> Result<String, Problem> {
    let kernel = match policy {
        SchedPolicy::Fifo => libc::SCHED_FIFO,
        _ => libc::SCHED_RR,
    };
    let param = libc::sched_param {
        sched_priority: i32::from(priority),
    };
    // SAFETY: sched_setscheduler(2) on this thread with a valid parameter.
    if unsafe { libc::sched_setscheduler(0, kernel, &param) } == 0 {
        return Ok(format!("{} {priority}", policy.kernel_name()));
    }
    let err = os_error("sched_setscheduler");
    Err(limits.rt_problem(name, policy, priority).map_or_else(
        || Problem {
            key: format!("runtime.processes.{name}.scheduling"),
            detail: format!(
                "{err} for {} {priority} although the limits allow it (a cgroup without a \
                 real-time budget: cpu.rt_runtime_us = 0)",
                policy.kernel_name()
            ),
            fix: "give the service's cgroup a real-time budget (cgroup v1 cpu.rt_runtime_us), or \
                  run it outside such a container"
                .into(),
        },
        |mut p| {
            p.detail = format!("{err}: {}", p.detail);
            p
        },
    ))
}

fn set_nice(name: &str, nice: i32, limits: &Limits) -> Result<String, Problem> {
    // SAFETY: setpriority(2) on this thread (Linux: niceness is per thread; the threads
    // started later inherit it).
    if unsafe { libc::setpriority(libc::PRIO_PROCESS, 0, nice) } == 0 {
        return Ok(format!("nice {nice}"));
    }
    Err(Problem {
        key: format!("runtime.processes.{name}.nice"),
        detail: format!(
            "{} for nice {nice}: RLIMIT_NICE is {} (allows down to 20 - limit) without \
             CAP_SYS_NICE",
            os_error("setpriority"),
            limits.nice.map_or("unlimited".into(), |r| r.to_string())
        ),
        fix: format!(
            "LimitNICE={nice} in the unit, or `nice {nice}` in /etc/security/limits.d, or grant \
             CAP_SYS_NICE"
        ),
    })
}

fn lock_memory(name: &str, limits: &Limits) -> Result<String, Problem> {
    if let Some(p) = limits.memlock_problem(name) {
        return Err(p);
    }
    // SAFETY: mlockall(2) has no memory-safety preconditions.
    if unsafe { libc::mlockall(libc::MCL_CURRENT | libc::MCL_FUTURE) } == 0 {
        return Ok("mlockall".into());
    }
    Err(Problem {
        key: format!("runtime.processes.{name}.lock_memory"),
        detail: os_error("mlockall(MCL_CURRENT | MCL_FUTURE)"),
        fix: "free memory for the process's mappings, LimitMEMLOCK=infinity".into(),
    })
}

fn thread_pool(name: &str, threads: Option<usize>) -> Result<String, Problem> {
    let mut b = rayon::ThreadPoolBuilder::new().thread_name(|i| format!("rayon-{i}"));
    if let Some(n) = threads {
        b = b.num_threads(n);
    }
    match b.build_global() {
        Ok(()) => Ok(format!("threads {}", rayon::current_num_threads())),
        Err(e) => Err(Problem {
            key: format!("runtime.processes.{name}.threads"),
            detail: format!("the thread pool could not be built: {e}"),
            fix: "apply the OS settings before anything uses the pool".into(),
        }),
    }
}

/// Applies `policy` (the stage's entry, nice filled in by `process_policies`) to this process:
/// CPU set first (so the policy takes effect where the process runs), then the scheduling
/// policy or the niceness, memory locking, and for a model stage the thread pool (whose
/// threads inherit all of it). Call on the main thread before starting any other thread.
pub fn apply(stage: Stage, policy: &ProcessPolicy) -> Result<Applied, OsError> {
    let name = stage.name();
    let limits = Limits::current();
    let mut out = Applied::default();
    let mut record = |r: Result<String, Problem>| match r {
        Ok(a) => out.applied.push(a),
        Err(p) => out.problems.push(p),
    };
    if !policy.cpus.is_empty() {
        record(set_affinity(name, policy.cpus));
    }
    if policy.scheduling.is_realtime() {
        record(set_realtime(
            name,
            policy.scheduling,
            policy.priority,
            &limits,
        ));
    } else if let Some(n) = policy.nice.filter(|n| *n != 0) {
        record(set_nice(name, n, &limits));
    }
    if policy.lock_memory {
        record(lock_memory(name, &limits));
    }
    if matches!(
        stage,
        Stage::Perception | Stage::DrivePath | Stage::Longitudinal
    ) {
        record(thread_pool(name, policy.threads));
    }
    if policy.required && !out.problems.is_empty() {
        return Err(OsError {
            stage,
            name,
            problems: out.problems,
        });
    }
    for p in &out.problems {
        tracing::warn!(key = %p.key, fix = %p.fix, "OS setting not applied: {}", p.detail);
    }
    tracing::info!(applied = ?out.applied, "OS settings");
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn limits() -> Limits {
        Limits {
            rtprio: Some(0),
            memlock: Some(8 << 20),
            nice: Some(0),
            cap_sys_nice: false,
            cap_ipc_lock: false,
        }
    }

    #[test]
    fn memory_is_locked_only_without_a_finite_limit_or_with_the_capability() {
        let p = limits().memlock_problem("control").unwrap();
        assert_eq!(p.key, "runtime.processes.control.lock_memory");
        assert!(p.detail.contains("RLIMIT_MEMLOCK is 8192 KiB"), "{p}");
        assert!(p.fix.contains("LimitMEMLOCK=infinity"), "{p}");
        let unlimited = Limits {
            memlock: None,
            ..limits()
        };
        assert!(unlimited.memlock_problem("control").is_none());
        let cap = Limits {
            cap_ipc_lock: true,
            ..limits()
        };
        assert!(cap.memlock_problem("control").is_none());
    }

    #[test]
    fn realtime_needs_the_capability_or_a_high_enough_rtprio() {
        let p = limits()
            .rt_problem("vehicle", SchedPolicy::Fifo, 70)
            .unwrap();
        assert!(p.detail.contains("SCHED_FIFO priority 70"), "{p}");
        assert!(p.detail.contains("RLIMIT_RTPRIO is 0"), "{p}");
        assert!(p.fix.contains("LimitRTPRIO=70"), "{p}");
        let some = Limits {
            rtprio: Some(70),
            ..limits()
        };
        assert!(some.rt_problem("vehicle", SchedPolicy::Fifo, 70).is_none());
        assert!(some.rt_problem("vehicle", SchedPolicy::Rr, 71).is_some());
        let cap = Limits {
            cap_sys_nice: true,
            ..limits()
        };
        assert!(cap.rt_problem("vehicle", SchedPolicy::Rr, 99).is_none());
    }

    #[test]
    fn a_required_setting_that_fails_refuses_the_start_and_names_it() {
        // CPU 127 exists on no test machine: sched_setaffinity fails with EINVAL.
        let policy = ProcessPolicy {
            cpus: CpuSet::from_cpus(&[127]).unwrap(),
            required: true,
            ..aligndrive_config::runtime::ProcessesConfig::default().control
        };
        let e = apply(Stage::Control, &policy).unwrap_err();
        let text = e.to_string();
        assert!(text.contains("runtime.processes.control.cpus"), "{text}");
        assert!(text.contains("sched_setaffinity"), "{text}");
        // Not required: a warning, the process runs on.
        let lax = ProcessPolicy {
            required: false,
            ..policy
        };
        let a = apply(Stage::Control, &lax).unwrap();
        assert_eq!(a.problems.len(), 1);
        assert!(a.applied.is_empty());
    }
}
