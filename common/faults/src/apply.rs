//! The only side effects of fault injection: sleeping, aborting, and telling the caller to
//! exit. Everything else in this crate is a pure decision.

use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use crate::injector::{FaultInjector, PublishAction};

/// What the publisher wrapper does after [`apply`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Applied {
    /// Send the sample once.
    Send,
    /// Send the sample, then an identical copy.
    SendTwice,
    /// Send the retained sample instead (retain this one first if none is retained yet).
    Resend,
    /// Send nothing.
    Skip,
    /// Send nothing and exit cleanly with this code: return an error carrying it up to `main`,
    /// so the iceoryx2 ports are dropped and peers see the producer leave (a
    /// `std::process::exit` here would skip every destructor and look like a crash).
    Exit(u8),
}

/// Sleeps for `d` (`None`: for ever) in short slices, returning early once `stop` is set, so a
/// hung or delayed process still obeys SIGTERM from the launcher.
fn sleep_unless_stopped(d: Option<Duration>, stop: &AtomicBool) {
    const SLICE: Duration = Duration::from_millis(20);
    let start = Instant::now();
    loop {
        if stop.load(Ordering::Relaxed) {
            return;
        }
        let left = match d {
            Some(d) => match d.checked_sub(start.elapsed()) {
                Some(l) if !l.is_zero() => l,
                _ => return,
            },
            None => SLICE,
        };
        std::thread::sleep(left.min(SLICE));
    }
}

/// Performs the side effect of `action`: sleeps for `Delay` and `Hang` (interrupted by
/// `stop`), aborts for `Crash` (never returns), and says what to send.
pub fn apply(action: PublishAction, stop: &AtomicBool) -> Applied {
    match action {
        PublishAction::Publish => Applied::Send,
        PublishAction::Skip => Applied::Skip,
        PublishAction::Delay(d) => {
            sleep_unless_stopped(Some(d), stop);
            Applied::Send
        }
        PublishAction::Duplicate => Applied::SendTwice,
        PublishAction::Freeze => Applied::Resend,
        PublishAction::Hang(d) => {
            tracing::warn!(ms = d.map(|d| d.as_millis() as u64), "injected fault: hang");
            sleep_unless_stopped(d, stop);
            Applied::Skip
        }
        PublishAction::Crash => {
            tracing::error!("injected fault: crash (abort)");
            std::process::abort()
        }
        PublishAction::Stop => {
            tracing::error!("injected fault: stop (SIGSTOP)");
            // SAFETY: raise(3) with a valid signal number; the process stops until SIGCONT.
            unsafe { libc::raise(libc::SIGSTOP) };
            Applied::Send
        }
        PublishAction::Exit(code) => {
            tracing::warn!(code, "injected fault: exit");
            Applied::Exit(code)
        }
    }
}

/// Delays readiness by the injector's `slow_start` (interrupted by `stop`); call it just
/// before the process reports `Ready`.
pub fn apply_startup(injector: &FaultInjector, stop: &AtomicBool) {
    let d = injector.startup_delay();
    if !d.is_zero() {
        tracing::warn!(ms = d.as_millis() as u64, "injected fault: slow start");
        sleep_unless_stopped(Some(d), stop);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn actions_map_to_sends() {
        let stop = AtomicBool::new(false);
        assert_eq!(apply(PublishAction::Publish, &stop), Applied::Send);
        assert_eq!(apply(PublishAction::Skip, &stop), Applied::Skip);
        assert_eq!(apply(PublishAction::Duplicate, &stop), Applied::SendTwice);
        assert_eq!(apply(PublishAction::Freeze, &stop), Applied::Resend);
        assert_eq!(apply(PublishAction::Exit(3), &stop), Applied::Exit(3));
    }

    #[test]
    fn delay_sleeps_at_least_its_time() {
        let stop = AtomicBool::new(false);
        let t = Instant::now();
        assert_eq!(
            apply(PublishAction::Delay(Duration::from_millis(30)), &stop),
            Applied::Send
        );
        assert!(t.elapsed() >= Duration::from_millis(30));
    }

    #[test]
    fn a_hang_for_ever_ends_on_stop() {
        // The flag is already set: the hang returns at its first check.
        let stop = AtomicBool::new(true);
        assert_eq!(apply(PublishAction::Hang(None), &stop), Applied::Skip);
    }

    #[test]
    fn crash_aborts_the_process() {
        const CHILD: &str = "ALIGNDRIVE_FAULTS_TEST_CRASH_CHILD";
        if std::env::var_os(CHILD).is_some() {
            apply(PublishAction::Crash, &AtomicBool::new(false));
            return;
        }
        use std::os::unix::process::ExitStatusExt;
        let Ok(exe) = std::env::current_exe() else {
            return;
        };
        let status = std::process::Command::new(exe)
            .args([
                "--exact",
                "apply::tests::crash_aborts_the_process",
                "--test-threads=1",
            ])
            .env(CHILD, "1")
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::null())
            .status()
            .expect("re-run the test binary");
        assert_eq!(status.signal(), Some(6), "SIGABRT expected, got {status}");
    }
}
