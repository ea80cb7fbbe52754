//! A tiny pipeline configuration of its own for a multi-process test: `config/tiny.toml` with
//! unique service and iceoryx2 prefixes (so tests run in parallel) and the test's overrides
//! (set with [`crate::pipeline::set_key`]), loaded back as a [`Config`].

use std::path::{Path, PathBuf};

use aligndrive_config::Config;

/// A test's configuration file and its directory.
#[derive(Debug)]
pub struct TinyRig {
    /// A fresh directory of the test (removed by [`TinyRig::cleanup`]).
    pub dir: PathBuf,
    /// The configuration file in `dir`.
    pub cfg_path: PathBuf,
    /// The configuration.
    pub cfg: Config,
}

/// Writes `config/tiny.toml` with this test's prefixes and `overrides` (dotted key, TOML
/// value) to a fresh directory. `name` keeps prefixes unique per test (short: it is part of
/// every shared-memory file name).
pub fn tiny_rig(name: &str, overrides: &[(&str, &str)]) -> Result<TinyRig, String> {
    let tag = format!("{name}{}", std::process::id());
    let dir = std::env::temp_dir().join(format!("aligndrive-test-{tag}"));
    std::fs::create_dir_all(&dir).map_err(|e| format!("{}: {e}", dir.display()))?;
    let iox = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config/iceoryx2.toml");
    let mut doc: toml::Table = aligndrive_config::TINY_TOML
        .parse()
        .map_err(|e| format!("tiny.toml: {e}"))?;
    let prefixes = [
        ("runtime.service_prefix", format!("\"t-{tag}\"")),
        ("runtime.iceoryx2_prefix", format!("\"iox2_t{name}_\"")),
        (
            "runtime.iceoryx2_config",
            format!("{:?}", iox.display().to_string()),
        ),
    ];
    let all = prefixes
        .iter()
        .map(|(k, v)| (*k, v.as_str()))
        .chain(overrides.iter().copied());
    for (key, value) in all {
        crate::pipeline::set_key(&mut doc, key, value);
    }
    let cfg_path = dir.join("test.toml");
    std::fs::write(&cfg_path, doc.to_string())
        .map_err(|e| format!("{}: {e}", cfg_path.display()))?;
    let cfg = Config::from_file(&cfg_path).map_err(|e| e.to_string())?;
    Ok(TinyRig { dir, cfg_path, cfg })
}

impl TinyRig {
    /// Removes the test's directory.
    pub fn cleanup(&self) {
        let _ = std::fs::remove_dir_all(&self.dir);
    }
}
