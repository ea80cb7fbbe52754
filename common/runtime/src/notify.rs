//! The launcher under systemd (`Type=notify`, `WatchdogSec=`): `READY=1` once every process of
//! the table reported ready, `WATCHDOG=1` from the supervision loop at half the watchdog
//! interval (a wedged launcher is restarted by systemd, and with it the whole pipeline),
//! `STATUS=` lines for `systemctl status`, `STOPPING=1` on the way out. Outside systemd
//! (`NOTIFY_SOCKET` unset) every call does nothing.

use std::time::{Duration, Instant};

use sd_notify::NotifyState;

/// The environment variables of the protocol, removed from every child's environment: only
/// the launcher talks to the service manager.
pub const SYSTEMD_ENV: [&str; 3] = ["NOTIFY_SOCKET", "WATCHDOG_USEC", "WATCHDOG_PID"];

/// The launcher's link to the service manager.
#[derive(Debug)]
pub struct Notifier {
    watchdog: Option<Duration>,
    last_pet: Option<Instant>,
}

impl Notifier {
    /// Reads the watchdog interval systemd set for this process (`WATCHDOG_USEC`).
    pub fn from_env() -> Self {
        let watchdog = sd_notify::watchdog_enabled();
        if let Some(w) = watchdog {
            tracing::info!(ms = w.as_millis() as u64, "systemd watchdog enabled");
        }
        Self {
            watchdog,
            last_pet: None,
        }
    }

    fn send(&self, states: &[NotifyState]) {
        if let Err(e) = sd_notify::notify(states) {
            tracing::warn!(error = %e, "cannot notify the service manager");
        }
    }

    /// Every process is ready: `READY=1` with a status line.
    pub fn ready(&self, status: &str) {
        self.send(&[NotifyState::Ready, NotifyState::Status(status)]);
    }

    /// A status line for `systemctl status`.
    pub fn status(&self, status: &str) {
        self.send(&[NotifyState::Status(status)]);
    }

    /// Pets the watchdog if half its interval passed since the last pet; call from every
    /// iteration of the supervision loop (so a loop that stops iterating stops petting).
    pub fn pet(&mut self) {
        let Some(w) = self.watchdog else { return };
        if self.last_pet.is_some_and(|t| t.elapsed() < w / 2) {
            return;
        }
        self.last_pet = Some(Instant::now());
        self.send(&[NotifyState::Watchdog]);
    }

    /// The launcher is stopping the pipeline.
    pub fn stopping(&self, reason: &str) {
        self.send(&[NotifyState::Stopping, NotifyState::Status(reason)]);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn readiness_and_watchdog_reach_the_notify_socket() {
        let dir = std::env::temp_dir().join(format!("aligndrive-notify-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("notify.sock");
        let _ = std::fs::remove_file(&path);
        let sock = std::os::unix::net::UnixDatagram::bind(&path).unwrap();
        sock.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
        // SAFETY: this unit test is the only one in this binary that touches these variables.
        unsafe {
            std::env::set_var("NOTIFY_SOCKET", &path);
            std::env::set_var("WATCHDOG_USEC", "2000000");
            std::env::set_var("WATCHDOG_PID", std::process::id().to_string());
        }
        let mut n = Notifier::from_env();
        assert_eq!(n.watchdog, Some(Duration::from_secs(2)));
        let mut buf = [0u8; 256];
        let mut recv = || {
            let k = sock.recv(&mut buf).unwrap();
            String::from_utf8_lossy(&buf[..k]).into_owned()
        };
        n.ready("6/6 ready");
        assert_eq!(recv(), "READY=1\nSTATUS=6/6 ready\n");
        n.pet();
        assert_eq!(recv(), "WATCHDOG=1\n");
        // Within half the interval: no second datagram.
        n.pet();
        n.stopping("signal");
        assert_eq!(recv(), "STOPPING=1\nSTATUS=signal\n");
        unsafe {
            for v in SYSTEMD_ENV {
                std::env::remove_var(v);
            }
        }
        let _ = std::fs::remove_dir_all(&dir);
    }
}
