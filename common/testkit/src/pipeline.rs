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

/// A finished command's status, stdout and stderr, for an assertion message.
pub fn describe_output(o: &std::process::Output) -> String {
    format!(
        "status {}\n--- stdout\n{}\n--- stderr\n{}",
        o.status,
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    )
}

/// A launcher (or any pipeline process) a test started: stopped when dropped, so a test that
/// fails half-way leaves no pipeline running behind it (SIGTERM, the launcher stops its
/// children; SIGKILL after 10 s). Derefs to the [`std::process::Child`].
#[derive(Debug)]
pub struct Launched(pub std::process::Child);

impl std::ops::Deref for Launched {
    type Target = std::process::Child;
    fn deref(&self) -> &Self::Target {
        &self.0
    }
}

impl std::ops::DerefMut for Launched {
    fn deref_mut(&mut self) -> &mut Self::Target {
        &mut self.0
    }
}

impl Launched {
    /// Stops it as an operator would (SIGTERM) and waits for its exit status.
    pub fn stop(mut self) -> std::io::Result<std::process::ExitStatus> {
        // SAFETY: kill(2) on the pid of a child this test started and has not reaped.
        unsafe { libc::kill(self.0.id() as i32, libc::SIGTERM) };
        self.0.wait()
    }

    /// [`std::process::Child::wait_with_output`]: reads its piped stdout and stderr to the end
    /// (stderr on a second thread, so neither pipe can fill and block the child) and waits.
    pub fn wait_with_output(mut self) -> std::io::Result<std::process::Output> {
        use std::io::Read;
        let err = self.0.stderr.take().map(|mut e| {
            std::thread::spawn(move || {
                let mut v = Vec::new();
                e.read_to_end(&mut v).map(|_| v)
            })
        });
        let mut stdout = Vec::new();
        if let Some(mut o) = self.0.stdout.take() {
            o.read_to_end(&mut stdout)?;
        }
        let stderr = match err {
            Some(h) => h
                .join()
                .map_err(|_| std::io::Error::other("the stderr reader panicked"))??,
            None => Vec::new(),
        };
        let status = self.0.wait()?;
        Ok(std::process::Output {
            status,
            stdout,
            stderr,
        })
    }
}

impl Drop for Launched {
    fn drop(&mut self) {
        if !matches!(self.0.try_wait(), Ok(None)) {
            return; // already reaped, or not ours to wait for
        }
        // SAFETY: kill(2) on the pid of a child this test started and has not reaped.
        unsafe { libc::kill(self.0.id() as i32, libc::SIGTERM) };
        let t0 = std::time::Instant::now();
        while t0.elapsed() < std::time::Duration::from_secs(10) {
            if !matches!(self.0.try_wait(), Ok(None)) {
                return;
            }
            std::thread::sleep(std::time::Duration::from_millis(50));
        }
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}
