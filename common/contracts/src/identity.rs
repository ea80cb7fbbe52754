//! The identity of a pipeline: a hash of its effective configuration and a hash of its
//! weights. Every process stamps both into every header it sends and every consumer rejects
//! a sample whose identity differs from its own (a stray process of another pipeline, or a
//! stage started by hand with another configuration or checkpoint).

use std::io::Read as _;
use std::path::PathBuf;

use aligndrive_config::Config;
use xxhash_rust::xxh3::{Xxh3Default, xxh3_64};

/// Why the identity of a configuration could not be computed.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum IdentityError {
    /// The checkpoint named by `[weights].path` could not be read.
    #[error(
        "cannot hash the checkpoint {path} ([weights].path): {source} (fix the path, or remove \
         it to use the seeded generator)"
    )]
    Weights {
        /// The resolved file.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
}

/// Configuration hash and weights hash of one pipeline, as carried in every header.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub struct PipelineId {
    /// [`config_hash`] of the process's configuration.
    pub config: u64,
    /// [`weights_hash`] of the process's weights.
    pub weights: u64,
}

impl PipelineId {
    /// The identity of `cfg`: its configuration hash and the hash of its weights (the
    /// checkpoint file is read once, start to end).
    pub fn of(cfg: &Config) -> Result<Self, IdentityError> {
        Ok(Self {
            config: config_hash(cfg),
            weights: weights_hash(cfg)?,
        })
    }
}

impl std::fmt::Display for PipelineId {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "config hash {:016x}, weights hash {:016x}",
            self.config, self.weights
        )
    }
}

/// XXH3-64 of the effective configuration: every value of `[model]`, `[input]`,
/// `[drive_path]`, `[longitudinal]`, `[selection]`, `[control]` and `[runtime]` after defaults
/// and overrides (the environment's prefixes included), in their `Debug` form, so comments,
/// key order and formatting of the file do not count. Left out: `[weights]` (the weights hash
/// covers what it names, wherever the file lies), `[telemetry]` and `[[faults]]`, which may
/// differ per process of one pipeline (tracing, a fault plan for one stage). The value is
/// stable for one build of the runtime (every process of a pipeline runs the same build).
pub fn config_hash(cfg: &Config) -> u64 {
    let text = format!(
        "{:?}\n{:?}\n{:?}\n{:?}\n{:?}\n{:?}\n{:?}",
        cfg.model,
        cfg.input,
        cfg.drive_path,
        cfg.longitudinal,
        cfg.selection,
        cfg.control,
        cfg.runtime
    );
    xxh3_64(text.as_bytes())
}

/// XXH3-64 of the weights: the checkpoint file's bytes (`[weights].path`, resolved against the
/// configuration's directory), or, for the seeded generator, of its seed (the generated
/// tensors follow from the seed and the configuration, which the configuration hash covers).
pub fn weights_hash(cfg: &Config) -> Result<u64, IdentityError> {
    let Some(p) = &cfg.weights.path else {
        return Ok(xxh3_64(
            format!("aligndrive generator seed {}", cfg.weights.seed).as_bytes(),
        ));
    };
    let path = cfg.resolve(p);
    let err = |source| IdentityError::Weights {
        path: path.clone(),
        source,
    };
    let mut file = std::fs::File::open(&path).map_err(err)?;
    let mut hasher = Xxh3Default::new();
    let mut buf = vec![0u8; 1 << 20];
    loop {
        let n = file.read(&mut buf).map_err(err)?;
        if n == 0 {
            break;
        }
        hasher.update(&buf[..n]);
    }
    Ok(hasher.digest())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tiny() -> Config {
        Config::from_toml_str(aligndrive_config::TINY_TOML, "tiny").unwrap()
    }

    #[test]
    fn the_config_hash_follows_values_not_text_nor_per_process_sections() {
        let a = tiny();
        let commented = format!("# a comment\n{}", aligndrive_config::TINY_TOML);
        let b = Config::from_toml_str(&commented, "tiny, commented").unwrap();
        assert_eq!(config_hash(&a), config_hash(&b));
        let mut c = tiny();
        c.runtime.frame_hz = 4.0;
        assert_ne!(config_hash(&a), config_hash(&c));
        let mut d = tiny();
        d.runtime.service_prefix = "other".into();
        assert_ne!(config_hash(&a), config_hash(&d));
        // Tracing and fault plans are per process.
        let mut e = tiny();
        e.telemetry.record_spans = !e.telemetry.record_spans;
        assert_eq!(config_hash(&a), config_hash(&e));
    }

    #[test]
    fn the_weights_hash_is_the_file_content_or_the_seed() {
        let mut a = tiny();
        let g = weights_hash(&a).unwrap();
        a.weights.seed += 1;
        assert_ne!(weights_hash(&a).unwrap(), g);
        let dir = std::env::temp_dir().join(format!("aligndrive-id-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let f = dir.join("w.safetensors");
        std::fs::write(&f, b"0123456789").unwrap();
        a.weights.path = Some(f.clone());
        let h1 = weights_hash(&a).unwrap();
        assert_eq!(h1, xxh3_64(b"0123456789"));
        std::fs::write(&f, b"0123456788").unwrap();
        assert_ne!(weights_hash(&a).unwrap(), h1);
        a.weights.path = Some(dir.join("missing.safetensors"));
        let e = weights_hash(&a).unwrap_err().to_string();
        assert!(
            e.contains("missing.safetensors") && e.contains("[weights].path"),
            "{e}"
        );
        let _ = std::fs::remove_dir_all(&dir);
    }
}
