//! One pipeline per machine per prefix: the launcher holds an exclusive `flock` on a file
//! named for the service and iceoryx2 prefixes for its whole life (the kernel drops it when
//! the launcher dies, however it dies). The file says who holds it: the launcher's pid, its
//! pipeline identity (configuration hash and weights hash, [`PipelineId`]) and its
//! configuration path. A second launcher is refused; a stage started by hand into a running
//! pipeline reads the file and is refused when its identity differs.

use std::fs::File;
use std::io::{Read as _, Seek as _, Write as _};
use std::os::fd::AsRawFd as _;
use std::path::{Path, PathBuf};

use aligndrive_config::Config;
use aligndrive_contracts::PipelineId;
use iceoryx2::config::Config as IoxConfig;

/// Why the lock could not be taken or a stage may not join.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum PipelineLockError {
    /// The lock file could not be opened, locked or written.
    #[error("cannot use the pipeline lock {path}: {source}")]
    Io {
        /// The lock file.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
    /// Another launcher holds the lock.
    #[error("a pipeline already runs with service prefix {prefix:?} on this machine ({holder})")]
    Held {
        /// The service prefix.
        prefix: String,
        /// What the running launcher wrote.
        holder: String,
    },
    /// A stage started by hand has another identity than the running pipeline.
    #[error(
        "{who}: refusing to join the pipeline running with service prefix {prefix:?} ({holder}): \
         this process has {own}; start it with that pipeline's configuration \
         and weights, stop that pipeline first, or give this process its own \
         runtime.service_prefix and runtime.iceoryx2_prefix"
    )]
    Foreign {
        /// The refused process.
        who: String,
        /// The service prefix.
        prefix: String,
        /// What the running launcher wrote.
        holder: String,
        /// The refused process's identity.
        own: PipelineId,
    },
}

/// The lock file of `cfg`'s prefixes, in iceoryx2's root directory (`[global] root-path` of
/// `iox`, where iceoryx2 keeps the pipeline's service and node files): whoever can see the
/// pipeline's services sees its lock. Under the systemd unit that is `/run/aligndrive/iceoryx2`,
/// so a launcher started by hand beside the unit finds the unit's lock (a lock in the temp
/// directory would sit in the unit's private /tmp, invisible to it).
pub fn lock_path(cfg: &Config, iox: &IoxConfig) -> PathBuf {
    let rt = &cfg.runtime;
    let tag: String = format!(
        "{}-{}",
        rt.iceoryx2_prefix.as_deref().unwrap_or("iox2"),
        rt.service_prefix
    )
    .chars()
    .map(|c| if c.is_ascii_alphanumeric() { c } else { '_' })
    .collect();
    PathBuf::from(iox.global.root_path().to_string()).join(format!("aligndrive-{tag}.lock"))
}

/// The lock of one running pipeline, held by its launcher.
#[derive(Debug)]
pub struct PipelineLock {
    _file: File,
}

/// What the launcher holding a lock wrote.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Holder {
    /// The launcher's pid.
    pub pid: u32,
    /// Its pipeline identity.
    pub identity: PipelineId,
    /// The whole line (pid, hashes, configuration path), for messages.
    pub line: String,
}

impl Holder {
    fn line(pid: u32, id: PipelineId, config: &str) -> String {
        format!("launcher pid {pid}, {id}, config {config}")
    }

    /// Parses what [`PipelineLock::acquire`] wrote (`None`: not such a line).
    pub fn parse(text: &str) -> Option<Self> {
        let line = text.trim();
        let mut parts = line.split(", ");
        let pid = parts.next()?.strip_prefix("launcher pid ")?.parse().ok()?;
        let hex = |p: Option<&str>, key: &str| {
            p.and_then(|p| p.strip_prefix(key))
                .and_then(|h| u64::from_str_radix(h, 16).ok())
        };
        let config = hex(parts.next(), "config hash ")?;
        let weights = hex(parts.next(), "weights hash ")?;
        Some(Self {
            pid,
            identity: PipelineId { config, weights },
            line: line.to_string(),
        })
    }
}

fn describe(config_path: Option<&Path>) -> String {
    config_path.map_or("embedded default".into(), |p| p.display().to_string())
}

impl PipelineLock {
    /// Takes the lock of `cfg`'s prefixes for a launcher of pipeline `identity`, or says which
    /// launcher holds it ([`PipelineLockError::Held`]).
    pub fn acquire(
        cfg: &Config,
        iox: &IoxConfig,
        identity: PipelineId,
        config_path: Option<&Path>,
    ) -> Result<Self, PipelineLockError> {
        let path = lock_path(cfg, iox);
        let io = |source| PipelineLockError::Io {
            path: path.clone(),
            source,
        };
        // The launcher is the first of its pipeline here: iceoryx2 has not made its root yet.
        if let Some(dir) = path.parent() {
            std::fs::create_dir_all(dir).map_err(io)?;
        }
        let mut file = std::fs::OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(false)
            .open(&path)
            .map_err(io)?;
        // SAFETY: flock(2) on a descriptor this function owns.
        let r = unsafe { libc::flock(file.as_raw_fd(), libc::LOCK_EX | libc::LOCK_NB) };
        if r != 0 {
            let mut holder = String::new();
            let _ = file.read_to_string(&mut holder);
            return Err(PipelineLockError::Held {
                prefix: cfg.runtime.service_prefix.clone(),
                holder: holder.trim().to_string(),
            });
        }
        file.set_len(0).map_err(io)?;
        file.rewind().map_err(io)?;
        let line = Holder::line(std::process::id(), identity, &describe(config_path));
        file.write_all(line.as_bytes()).map_err(io)?;
        Ok(Self { _file: file })
    }
}

/// Whether process `who` of pipeline `own` may join what runs on `cfg`'s prefixes: no launcher
/// holds the lock (`Ok(None)`: a process started alone), or it does with the same identity
/// (`Ok(Some(holder))`: a launcher's child, or a stage restarted by hand with the same
/// configuration and weights). A launcher of another identity refuses the process
/// ([`PipelineLockError::Foreign`], naming the launcher's pid, hashes and configuration).
pub fn check_join(
    cfg: &Config,
    iox: &IoxConfig,
    who: &str,
    own: PipelineId,
) -> Result<Option<Holder>, PipelineLockError> {
    let path = lock_path(cfg, iox);
    let io = |source| PipelineLockError::Io {
        path: path.clone(),
        source,
    };
    let mut file = match File::open(&path) {
        Ok(f) => f,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(e) => return Err(io(e)),
    };
    // SAFETY: flock(2) on a descriptor this function owns; a shared lock that is granted is
    // released when `file` drops at the end of this function.
    let free = unsafe { libc::flock(file.as_raw_fd(), libc::LOCK_SH | libc::LOCK_NB) } == 0;
    if free {
        return Ok(None);
    }
    let mut text = String::new();
    file.read_to_string(&mut text).map_err(io)?;
    let Some(holder) = Holder::parse(&text) else {
        tracing::warn!(
            lock = %path.display(),
            content = text.trim(),
            "the pipeline lock is held but does not name its launcher: joining unchecked (every \
             header is still checked)"
        );
        return Ok(None);
    };
    if holder.identity != own {
        return Err(PipelineLockError::Foreign {
            who: who.into(),
            prefix: cfg.runtime.service_prefix.clone(),
            holder: holder.line,
            own,
        });
    }
    Ok(Some(holder))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cfg(tag: &str) -> Config {
        let mut c = Config::from_toml_str(aligndrive_config::TINY_TOML, "tiny").unwrap();
        c.runtime.service_prefix = format!("lock-test-{tag}-{}", std::process::id());
        c
    }

    #[test]
    fn the_holder_line_round_trips() {
        let id = PipelineId {
            config: 0xabc,
            weights: 0x1234_5678_9abc_def0,
        };
        let line = Holder::line(42, id, "/x/tiny.toml");
        assert_eq!(
            line,
            "launcher pid 42, config hash 0000000000000abc, weights hash 123456789abcdef0, \
             config /x/tiny.toml"
        );
        let h = Holder::parse(&line).unwrap();
        assert_eq!((h.pid, h.identity), (42, id));
        assert!(Holder::parse("something else").is_none());
    }

    #[test]
    fn a_second_holder_is_refused_and_a_foreign_joiner_named() {
        let c = cfg("a");
        let iox = aligndrive_ipc::startup::iceoryx2_config(&c).unwrap();
        let id = PipelineId {
            config: 1,
            weights: 2,
        };
        assert_eq!(check_join(&c, &iox, "sensor", id).unwrap(), None);
        let lock = PipelineLock::acquire(&c, &iox, id, Some(Path::new("/cfg/a.toml"))).unwrap();
        // flock is per open file description: a second acquire in this process is refused
        // like a second launcher.
        let e = PipelineLock::acquire(&c, &iox, id, None)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("already runs")
                && e.contains(&format!("launcher pid {}", std::process::id())),
            "{e}"
        );
        let same = check_join(&c, &iox, "sensor", id).unwrap().unwrap();
        assert_eq!(same.identity, id);
        let other = PipelineId {
            config: 1,
            weights: 3,
        };
        let e = check_join(&c, &iox, "perception", other)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("perception: refusing to join")
                && e.contains("config hash 0000000000000001, weights hash 0000000000000002")
                && e.contains("weights hash 0000000000000003")
                && e.contains("/cfg/a.toml"),
            "{e}"
        );
        drop(lock);
        // The launcher gone: a stage may start alone.
        assert_eq!(check_join(&c, &iox, "perception", other).unwrap(), None);
        let _ = std::fs::remove_file(lock_path(&c, &iox));
    }

    #[test]
    fn the_lock_sits_in_iceoryx2_s_root_directory() {
        let c = cfg("root");
        let dir = std::env::temp_dir().join(format!("lock-root-{}", std::process::id()));
        let toml = std::env::temp_dir().join(format!("lock-root-{}.toml", std::process::id()));
        let text = aligndrive_config::ICEORYX2_TOML
            .replace("\"/tmp/iceoryx2/\"", &format!("\"{}/\"", dir.display()));
        assert_ne!(
            text,
            aligndrive_config::ICEORYX2_TOML,
            "the shipped root-path moved"
        );
        std::fs::write(&toml, text).unwrap();
        let iox = aligndrive_ipc::startup::load_iceoryx2_config(&toml, &c).unwrap();
        let path = lock_path(&c, &iox);
        assert_eq!(path.parent(), Some(dir.as_path()), "{}", path.display());
        // The launcher creates the directory when iceoryx2 has not yet.
        let id = PipelineId {
            config: 7,
            weights: 8,
        };
        let lock = PipelineLock::acquire(&c, &iox, id, None).unwrap();
        assert!(path.is_file());
        drop(lock);
        let _ = std::fs::remove_dir_all(&dir);
        let _ = std::fs::remove_file(&toml);
    }
}
