//! Configuration errors that name the file, the key and the line.

use std::fmt::Write as _;
use std::path::PathBuf;

use crate::locate::{key_at_line, line_of_key};

/// Why a configuration could not be used.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ConfigError {
    /// The file could not be read.
    #[error("cannot read config file {path}: {source} (pass an existing file with --config)")]
    Io {
        /// The path that was tried.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
    /// The TOML is malformed, has an unknown key or a value of the wrong type.
    #[error("{origin}: {message}")]
    Parse {
        /// Which file.
        origin: String,
        /// toml's message, with line and column, and a hint.
        message: String,
    },
    /// The TOML parsed but breaks one or more rules; every problem is listed.
    #[error("{origin}: invalid configuration:\n{listing}")]
    Invalid {
        /// Which file.
        origin: String,
        /// One line per problem: `key (line N): message`.
        listing: String,
        /// The problems as `(section.key, message)`.
        problems: Vec<(String, String)>,
    },
}

impl ConfigError {
    pub(crate) fn parse(origin: &str, text: &str, e: &toml::de::Error) -> Self {
        let mut message = e.message().to_string();
        if let Some(span) = e.span() {
            let line = text[..span.start.min(text.len())].matches('\n').count() + 1;
            match key_at_line(text, line) {
                Some(key) => message = format!("key `{key}` (line {line}): {message}"),
                None => {
                    let _ = write!(message, " (at line {line})");
                }
            }
        }
        message.push_str("; see config/default.toml for every key and its meaning");
        ConfigError::Parse {
            origin: origin.to_string(),
            message,
        }
    }

    pub(crate) fn invalid(origin: &str, text: &str, problems: Vec<(String, String)>) -> Self {
        let mut listing = String::new();
        for (key, msg) in &problems {
            match line_of_key(text, key) {
                Some(line) => {
                    let _ = writeln!(listing, "  {key} (line {line}): {msg}");
                }
                None => {
                    let _ = writeln!(listing, "  {key} (default value): {msg}");
                }
            }
        }
        ConfigError::Invalid {
            origin: origin.to_string(),
            listing,
            problems,
        }
    }
}
