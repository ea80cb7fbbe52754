//! Configurations for multi-process tests: `config/tiny.toml` with a test's own service and
//! iceoryx2 prefixes (so that tests run in parallel without seeing each other) and its
//! overrides, written to a file the launcher and its children read.

use std::path::{Path, PathBuf};

/// A test configuration on disk.
#[derive(Debug)]
pub struct TestConfig {
    /// The test's directory (removed by [`TestConfig::cleanup`]).
    pub dir: PathBuf,
    /// The configuration file.
    pub path: PathBuf,
    /// The iceoryx2 prefix: the file-name prefix of every segment of the run in /dev/shm.
    pub iceoryx2_prefix: String,
}

/// Sets `key` (dotted, `runtime.processes.control.priority`) to `value` (TOML) in `doc`.
///
/// # Panics
/// If `value` is not a TOML value or a part of `key` names a non-table.
pub fn set_key(doc: &mut toml::Table, key: &str, value: &str) {
    let v = format!("v = {value}")
        .parse::<toml::Table>()
        .expect("a TOML value")["v"]
        .clone();
    let parts: Vec<&str> = key.split('.').collect();
    let mut t = doc;
    for part in &parts[..parts.len() - 1] {
        t = t
            .entry(part.to_string())
            .or_insert_with(|| toml::Value::Table(toml::Table::new()))
            .as_table_mut()
            .expect("a table");
    }
    t.insert(parts[parts.len() - 1].to_string(), v);
}

/// Writes `base` (TOML text, e.g. `aligndrive_config::TINY_TOML`) with the prefixes of test
/// `name` and `overrides` (dotted key, TOML value) to `dir/test.toml`.
///
/// # Panics
/// On I/O errors or invalid overrides (a test's own mistake).
pub fn write_config(dir: &Path, name: &str, base: &str, overrides: &[(&str, &str)]) -> TestConfig {
    std::fs::create_dir_all(dir).expect("test directory");
    let mut doc: toml::Table = base.parse().expect("base config");
    let iceoryx2_prefix = format!("iox2_t{name}_");
    set_key(
        &mut doc,
        "runtime.service_prefix",
        &format!("\"t-{name}{}\"", std::process::id()),
    );
    set_key(
        &mut doc,
        "runtime.iceoryx2_prefix",
        &format!("\"{iceoryx2_prefix}\""),
    );
    // Generated weights see confident agents on the ego's own box: keep the collision rules
    // out of the loop so that the vehicle drives (as services/tests/pipeline.rs does).
    set_key(&mut doc, "selection.agent_min_confidence", "1.0");
    for (k, v) in overrides {
        set_key(&mut doc, k, v);
    }
    let path = dir.join("test.toml");
    std::fs::write(&path, doc.to_string()).expect("config file");
    TestConfig {
        dir: dir.to_path_buf(),
        path,
        iceoryx2_prefix,
    }
}

/// `config/tiny.toml` for test `name` in a fresh directory under the temporary directory.
pub fn tiny(name: &str, overrides: &[(&str, &str)]) -> TestConfig {
    let dir = std::env::temp_dir().join(format!("aligndrive-test-{name}{}", std::process::id()));
    write_config(&dir, name, aligndrive_config::TINY_TOML, overrides)
}

impl TestConfig {
    /// Removes the test's directory.
    pub fn cleanup(&self) {
        let _ = std::fs::remove_dir_all(&self.dir);
    }
}
