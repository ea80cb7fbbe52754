//! `aligndrive install`: the install layout on a target (deploy/README.md).
//!
//! ```text
//! PREFIX/bin/aligndrive, aligndrive-<stage> ...      the launcher and the six stage binaries
//! SYSCONFDIR/aligndrive/*.toml                        vehicle, default, small, tiny, iceoryx2
//! UNITDIR/aligndrive.service                          the systemd unit (paths rewritten)
//! PREFIX/lib/sysusers.d/aligndrive.conf               the dedicated user and group
//! PREFIX/share/doc/aligndrive/README.md               deploy/README.md
//! ```
//!
//! Everything but the binaries is embedded in the launcher, so the installed tree never depends
//! on the source tree, the executable's location or the working directory. Binaries and units
//! are replaced atomically (written beside, then renamed: a running binary is never
//! overwritten in place); a configuration file that exists with other contents is kept and the
//! shipped one written beside it as `NAME.new` (the operator's edits survive an update).

use std::path::{Path, PathBuf};

use aligndrive_contracts::Stage;

/// Arguments of `install`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Installation prefix: binaries go to PREFIX/bin (e.g. `/usr`, or a versioned
    /// `/opt/aligndrive/0.1.0`).
    #[arg(long)]
    pub prefix: PathBuf,
    /// Where `aligndrive/*.toml` go (default: `/etc` for the prefix `/usr`, else PREFIX/etc).
    #[arg(long)]
    pub sysconfdir: Option<PathBuf>,
    /// Where the systemd unit goes (default: PREFIX/lib/systemd/system; use
    /// `/etc/systemd/system` for a prefix systemd does not search, such as /opt/...).
    #[arg(long)]
    pub unitdir: Option<PathBuf>,
}

/// The shipped configuration files, by installed name.
const CONFIGS: [(&str, &str); 6] = [
    ("vehicle.toml", aligndrive_config::VEHICLE_TOML),
    ("default.toml", aligndrive_config::DEFAULT_TOML),
    ("small.toml", aligndrive_config::SMALL_TOML),
    ("tiny.toml", aligndrive_config::TINY_TOML),
    ("iceoryx2.toml", aligndrive_config::ICEORYX2_TOML),
    (
        "iceoryx2-vehicle.toml",
        aligndrive_config::ICEORYX2_VEHICLE_TOML,
    ),
];

/// The systemd unit as shipped (`deploy/systemd/aligndrive.service`).
pub const UNIT: &str = include_str!("../../../deploy/systemd/aligndrive.service");
/// The sysusers.d entry of the dedicated user (`deploy/sysusers.d/aligndrive.conf`).
pub const SYSUSERS: &str = include_str!("../../../deploy/sysusers.d/aligndrive.conf");
/// The deployment guide (`deploy/README.md`).
pub const README: &str = include_str!("../../../deploy/README.md");

/// Where each part of the layout goes.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Layout {
    /// PREFIX/bin.
    pub bindir: PathBuf,
    /// SYSCONFDIR/aligndrive.
    pub confdir: PathBuf,
    /// The unit's directory.
    pub unitdir: PathBuf,
    /// PREFIX/lib/sysusers.d.
    pub sysusersdir: PathBuf,
    /// PREFIX/share/doc/aligndrive.
    pub docdir: PathBuf,
}

impl Layout {
    /// The layout of `args` (paths made absolute: the unit needs absolute paths).
    pub fn new(args: &Args) -> anyhow::Result<Self> {
        let prefix = std::path::absolute(&args.prefix)?;
        let sysconf = match &args.sysconfdir {
            Some(s) => std::path::absolute(s)?,
            None if prefix == Path::new("/usr") => PathBuf::from("/etc"),
            None => prefix.join("etc"),
        };
        let unitdir = match &args.unitdir {
            Some(u) => std::path::absolute(u)?,
            None => prefix.join("lib/systemd/system"),
        };
        Ok(Self {
            bindir: prefix.join("bin"),
            confdir: sysconf.join("aligndrive"),
            unitdir,
            sysusersdir: prefix.join("lib/sysusers.d"),
            docdir: prefix.join("share/doc/aligndrive"),
        })
    }

    /// The shipped unit with its paths (`/usr/bin/`, `/etc/aligndrive/`,
    /// `/usr/share/doc/aligndrive/`) rewritten to this layout.
    pub fn unit(&self) -> String {
        let dir = |p: &Path| format!("{}/", p.display());
        UNIT.replace("/usr/bin/", &dir(&self.bindir))
            .replace("/etc/aligndrive/", &dir(&self.confdir))
            .replace("/usr/share/doc/aligndrive/", &dir(&self.docdir))
    }
}

/// Writes `bytes` to `path` atomically (a temporary file beside it, then a rename) with `mode`.
fn replace(path: &Path, bytes: &[u8], mode: u32) -> anyhow::Result<()> {
    use std::os::unix::fs::PermissionsExt as _;
    let name = path
        .file_name()
        .ok_or_else(|| anyhow::anyhow!("{}: no file name", path.display()))?;
    let tmp = path.with_file_name(format!(".{}.tmp", name.to_string_lossy()));
    std::fs::write(&tmp, bytes).map_err(|e| anyhow::anyhow!("{}: {e}", tmp.display()))?;
    std::fs::set_permissions(&tmp, std::fs::Permissions::from_mode(mode))?;
    std::fs::rename(&tmp, path).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
    Ok(())
}

fn mkdir(dir: &Path) -> anyhow::Result<()> {
    std::fs::create_dir_all(dir)
        .map_err(|e| anyhow::anyhow!("cannot create {}: {e}", dir.display()))
}

/// What happened to one configuration file.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ConfigOutcome {
    /// Written (it did not exist, or had the shipped contents).
    Written,
    /// An edited file exists: kept, the shipped one written as `NAME.new`.
    KeptWithNew,
}

fn install_config(path: &Path, text: &str) -> anyhow::Result<ConfigOutcome> {
    match std::fs::read_to_string(path) {
        Ok(old) if old != text => {
            let new = path.with_file_name(format!(
                "{}.new",
                path.file_name().unwrap_or_default().to_string_lossy()
            ));
            replace(&new, text.as_bytes(), 0o644)?;
            Ok(ConfigOutcome::KeptWithNew)
        }
        _ => {
            replace(path, text.as_bytes(), 0o644)?;
            Ok(ConfigOutcome::Written)
        }
    }
}

/// Installs the layout; prints every path written and the next steps.
pub fn exec(args: Args) -> anyhow::Result<()> {
    let layout = Layout::new(&args)?;
    let src = aligndrive_runtime::launch::bin_dir();
    for d in [
        &layout.bindir,
        &layout.confdir,
        &layout.unitdir,
        &layout.sysusersdir,
        &layout.docdir,
    ] {
        mkdir(d)?;
    }
    let binaries = std::iter::once("aligndrive").chain(Stage::ALL.iter().map(|s| s.binary()));
    for b in binaries {
        let from = src.join(b);
        let bytes = std::fs::read(&from).map_err(|e| {
            anyhow::anyhow!(
                "{}: {e} (install runs from the build's bin directory, beside the stage \
                 binaries: `cargo build --release -p aligndrive-services` first)",
                from.display()
            )
        })?;
        let to = layout.bindir.join(b);
        replace(&to, &bytes, 0o755)?;
        println!("{}", to.display());
    }
    for (name, text) in CONFIGS {
        let to = layout.confdir.join(name);
        match install_config(&to, text)? {
            ConfigOutcome::Written => println!("{}", to.display()),
            ConfigOutcome::KeptWithNew => {
                println!(
                    "{} (edited: kept; the shipped one is {name}.new)",
                    to.display()
                )
            }
        }
    }
    let unit = layout.unitdir.join("aligndrive.service");
    replace(&unit, layout.unit().as_bytes(), 0o644)?;
    println!("{}", unit.display());
    let sysusers = layout.sysusersdir.join("aligndrive.conf");
    replace(&sysusers, SYSUSERS.as_bytes(), 0o644)?;
    println!("{}", sysusers.display());
    let readme = layout.docdir.join("README.md");
    replace(&readme, README.as_bytes(), 0o644)?;
    println!("{}", readme.display());
    println!(
        "next: systemd-sysusers {}; put the converted weights in /var/lib/aligndrive; \
         systemctl daemon-reload; systemctl enable --now aligndrive (see {})",
        sysusers.display(),
        readme.display()
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn unit_paths_follow_the_layout() {
        let usr = Layout::new(&Args {
            prefix: "/usr".into(),
            sysconfdir: None,
            unitdir: None,
        })
        .unwrap();
        assert_eq!(usr.confdir, Path::new("/etc/aligndrive"));
        assert_eq!(usr.unit(), UNIT, "the shipped unit is the /usr layout");
        let opt = Layout::new(&Args {
            prefix: "/opt/aligndrive/0.1.0".into(),
            sysconfdir: Some("/etc".into()),
            unitdir: Some("/etc/systemd/system".into()),
        })
        .unwrap();
        let u = opt.unit();
        assert!(
            u.contains(
                "ExecStart=/opt/aligndrive/0.1.0/bin/aligndrive run --config /etc/aligndrive/vehicle.toml"
            ),
            "{u}"
        );
        assert!(!u.contains("/usr/bin/"), "{u}");
    }

    #[test]
    fn an_edited_config_is_kept_beside_the_shipped_one() {
        let dir = std::env::temp_dir().join(format!("aligndrive-install-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("vehicle.toml");
        assert_eq!(
            install_config(&p, "a = 1\n").unwrap(),
            ConfigOutcome::Written
        );
        assert_eq!(
            install_config(&p, "a = 1\n").unwrap(),
            ConfigOutcome::Written
        );
        std::fs::write(&p, "a = 2\n").unwrap();
        assert_eq!(
            install_config(&p, "a = 1\n").unwrap(),
            ConfigOutcome::KeptWithNew
        );
        assert_eq!(std::fs::read_to_string(&p).unwrap(), "a = 2\n");
        assert_eq!(
            std::fs::read_to_string(dir.join("vehicle.toml.new")).unwrap(),
            "a = 1\n"
        );
        let _ = std::fs::remove_dir_all(&dir);
    }
}
