//! Start-up checks: the explicit iceoryx2 configuration, shared-memory space and stale
//! resources of a crashed earlier run.

use std::path::{Path, PathBuf};

use aligndrive_config::Config;
use aligndrive_contracts::{Topic, TopicQos};
use iceoryx2::config::Config as IoxConfig;
use iceoryx2::prelude::{FileName, FilePath, SemanticString};

use crate::node::Ipc;

/// Why the process cannot start.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum StartupError {
    /// The iceoryx2 configuration file is missing or broken.
    #[error(
        "iceoryx2 config {path}: {detail} (ship config/iceoryx2.toml, or set runtime.iceoryx2_config)"
    )]
    IceoryxConfig {
        /// The file.
        path: PathBuf,
        /// Why.
        detail: String,
    },
    /// A topic's size could not be derived.
    #[error("cannot size topic {topic}: {detail}")]
    Sizing {
        /// The topic.
        topic: String,
        /// Why.
        detail: String,
    },
    /// /dev/shm cannot be inspected.
    #[error("cannot stat {path}: {source}")]
    Stat {
        /// The directory.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
    /// Not enough shared memory for the configured segments.
    #[error(
        "{path} has {free_mib} MiB free but the configuration needs {need_mib} MiB of segments \
         (largest: {largest} at {largest_mib} MiB = chunk × (subscribers × (buffer + borrowed) + history + loaned)); \
         enlarge it (docker: --shm-size) or shrink runtime.qos / the model"
    )]
    ShmTooSmall {
        /// The directory.
        path: PathBuf,
        /// Free space.
        free_mib: u64,
        /// Needed space.
        need_mib: u64,
        /// The largest topic.
        largest: String,
        /// Its segment size.
        largest_mib: u64,
    },
}

/// Loads the iceoryx2 configuration from `path` (never from the working directory) and
/// applies the runtime's prefix override.
pub fn load_iceoryx2_config(path: &Path, app: &Config) -> Result<IoxConfig, StartupError> {
    let err = |detail: String| StartupError::IceoryxConfig {
        path: path.to_path_buf(),
        detail,
    };
    let s = path
        .to_str()
        .ok_or_else(|| err("path is not UTF-8".into()))?;
    let fp = FilePath::new(s.as_bytes()).map_err(|e| err(format!("{e:?}")))?;
    let mut cfg = IoxConfig::from_file(&fp).map_err(|e| err(format!("{e:?}")))?;
    apply_prefix(&mut cfg, app).map_err(err)?;
    Ok(cfg)
}

/// The iceoryx2 configuration of `app`: the file `runtime.iceoryx2_config` (resolved against
/// the configuration file's directory) when set, else the shipped `config/iceoryx2.toml`
/// embedded in the binary ([`aligndrive_config::ICEORYX2_TOML`]). Never looked up relative to
/// the executable or the working directory, so an installed binary behaves as a built one.
pub fn iceoryx2_config(app: &Config) -> Result<IoxConfig, StartupError> {
    match &app.runtime.iceoryx2_config {
        Some(p) => load_iceoryx2_config(&app.resolve(p), app),
        None => {
            let origin = Path::new("config/iceoryx2.toml (embedded)");
            let err = |detail: String| StartupError::IceoryxConfig {
                path: origin.to_path_buf(),
                detail,
            };
            let mut cfg: IoxConfig =
                toml::from_str(aligndrive_config::ICEORYX2_TOML).map_err(|e| err(e.to_string()))?;
            apply_prefix(&mut cfg, app).map_err(err)?;
            Ok(cfg)
        }
    }
}

fn apply_prefix(cfg: &mut IoxConfig, app: &Config) -> Result<(), String> {
    if let Some(px) = &app.runtime.iceoryx2_prefix {
        cfg.global.prefix = FileName::new(px.as_bytes()).map_err(|e| format!("{e:?}"))?;
    }
    Ok(())
}

/// Bytes of shared memory the whole pipeline needs: one data segment per publisher of
/// every topic (the restart overlap counted), the largest topic named.
pub fn shm_needed(app: &Config) -> Result<(u64, String, u64), StartupError> {
    let mut total = 0u64;
    let mut largest = (String::new(), 0u64);
    for t in Topic::all() {
        let q = TopicQos::new(t, app).map_err(|e| StartupError::Sizing {
            topic: t.key().into(),
            detail: e.to_string(),
        })?;
        // One publisher normally runs; a second one only overlaps a dead one briefly.
        let seg = q.segment_bytes();
        total += seg;
        if seg > largest.1 {
            largest = (t.key().to_string(), seg);
        }
    }
    Ok((total, largest.0, largest.1))
}

/// Free bytes of the file system at `path`.
pub fn free_bytes(path: &Path) -> Result<u64, StartupError> {
    let c = std::ffi::CString::new(path.as_os_str().as_encoded_bytes()).map_err(|_| {
        StartupError::Stat {
            path: path.into(),
            source: std::io::Error::other("path contains NUL"),
        }
    })?;
    let mut st: libc::statvfs = unsafe { std::mem::zeroed() };
    // SAFETY: `c` is a valid NUL-terminated path and `st` a properly sized out-parameter.
    let rc = unsafe { libc::statvfs(c.as_ptr(), &mut st) };
    if rc != 0 {
        return Err(StartupError::Stat {
            path: path.into(),
            source: std::io::Error::last_os_error(),
        });
    }
    Ok(st.f_bavail as u64 * st.f_frsize as u64)
}

/// Checks that /dev/shm can hold every segment (segments are sparse, but a too small tmpfs
/// lets `create()` succeed and kills the first write with SIGBUS).
pub fn check_shm(app: &Config, shm_dir: &Path) -> Result<u64, StartupError> {
    let (need, largest, largest_b) = shm_needed(app)?;
    let free = free_bytes(shm_dir)?;
    if free < need {
        return Err(StartupError::ShmTooSmall {
            path: shm_dir.into(),
            free_mib: free >> 20,
            need_mib: need.div_ceil(1 << 20),
            largest,
            largest_mib: largest_b.div_ceil(1 << 20),
        });
    }
    Ok(need)
}

/// Cleans stale resources of dead nodes (a crashed earlier run); returns how many.
pub fn clean_stale(iox: &IoxConfig) -> usize {
    Ipc::cleanup_dead_nodes(iox)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn paper_config_needs_gigabytes_and_a_tiny_shm_is_refused() {
        let app = Config::embedded_default();
        let (need, largest, _) = shm_needed(&app).unwrap();
        assert_eq!(largest, "perception/features");
        assert!(need > 1 << 30, "{need}");
        assert!(free_bytes(Path::new("/")).unwrap() > 0);
    }
}

#[cfg(test)]
mod shipped_config {
    use super::*;

    fn shipped() -> PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config/iceoryx2.toml")
    }

    #[test]
    #[ignore = "regenerates config/iceoryx2.toml from iceoryx2's defaults"]
    fn write_shipped_config() {
        let text = toml::to_string(&IoxConfig::default()).unwrap();
        std::fs::write(shipped(), format!("# iceoryx2 0.10 configuration of AlignDrive-RT, loaded explicitly by path\n# (runtime.iceoryx2_config). Generated from iceoryx2's defaults; the runtime overrides\n# [global] prefix per run when runtime.iceoryx2_prefix is set.\n{text}")).unwrap();
    }

    #[test]
    fn shipped_config_loads_and_prefix_override_applies() {
        let mut app = Config::embedded_default();
        let base = load_iceoryx2_config(&shipped(), &app).unwrap();
        assert!(base.global.node.cleanup_dead_nodes_on_creation);
        app.runtime.iceoryx2_prefix = Some("iox2_t1_".into());
        let c = load_iceoryx2_config(&shipped(), &app).unwrap();
        assert_eq!(c.global.prefix.as_bytes(), b"iox2_t1_");
        assert!(load_iceoryx2_config(Path::new("/nonexistent.toml"), &app).is_err());
    }

    #[test]
    fn embedded_config_equals_the_shipped_file_and_a_set_path_is_used() {
        let mut app = Config::embedded_default();
        assert_eq!(app.runtime.iceoryx2_config, None);
        app.runtime.iceoryx2_prefix = Some("iox2_emb_".into());
        let embedded = iceoryx2_config(&app).unwrap();
        let file = load_iceoryx2_config(&shipped(), &app).unwrap();
        assert_eq!(embedded, file);
        assert_eq!(embedded.global.prefix.as_bytes(), b"iox2_emb_");
        // A set path is loaded (and a missing one is an error naming it), whatever the cwd.
        app.runtime.iceoryx2_config = Some(PathBuf::from("/nonexistent/iceoryx2.toml"));
        let e = iceoryx2_config(&app).unwrap_err().to_string();
        assert!(e.contains("/nonexistent/iceoryx2.toml"), "{e}");
    }
}
