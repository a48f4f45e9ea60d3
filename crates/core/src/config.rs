//! TOML config files: unknown keys are errors, and every error names the file, the line and
//! the key.

use crate::augment::AugmentConfig;
use crate::disparity::NormaliseConfig;
use crate::target::TargetConfig;
use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// A config file that cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("{}: cannot read: {source}", path.display())]
    Read {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{}:{line}:{column}: {}{message}", path.display(), key.as_ref().map(|k| format!("key `{k}`: ")).unwrap_or_default())]
    Parse {
        path: PathBuf,
        line: usize,
        column: usize,
        /// Dotted key the error is at, when it can be told.
        key: Option<String>,
        message: String,
    },
    #[error("{}: {message}", path.display())]
    Invalid { path: PathBuf, message: String },
}

/// 1-based line and column of byte `offset` in `text`.
fn line_column(text: &str, offset: usize) -> (usize, usize) {
    let mut end = offset.min(text.len());
    while !text.is_char_boundary(end) {
        end -= 1;
    }
    let before = &text[..end];
    let line = before.matches('\n').count() + 1;
    let column = before.rsplit('\n').next().map_or(0, |l| l.chars().count()) + 1;
    (line, column)
}

/// The dotted key at `line` (1-based): the nearest `[table]` header above it plus the key
/// written on the line, if any.
fn key_at(text: &str, line: usize) -> Option<String> {
    let lines: Vec<&str> = text.lines().collect();
    let here = lines.get(line.checked_sub(1)?)?.trim();
    let table = lines[..line - 1]
        .iter()
        .rev()
        .map(|l| l.trim())
        .find(|l| l.starts_with('[') && l.ends_with(']'))
        .map(|l| l.trim_matches(|c| c == '[' || c == ']').trim().to_string());
    let own = here
        .split_once('=')
        .map(|(k, _)| k.trim().trim_matches('"').to_string())
        .filter(|k| !k.is_empty() && !k.starts_with('['));
    match (table, own) {
        (Some(t), Some(k)) => Some(format!("{t}.{k}")),
        (None, Some(k)) => Some(k),
        (Some(t), None) if here.starts_with('[') => Some(t),
        _ => None,
    }
}

/// Parses TOML `text` (read from `path`, for messages) into `T`.
pub fn parse_toml<T: DeserializeOwned>(path: &Path, text: &str) -> Result<T, ConfigError> {
    toml::from_str(text).map_err(|e| {
        let offset = e.span().map_or(0, |s| s.start);
        let (line, column) = line_column(text, offset);
        ConfigError::Parse {
            path: path.to_path_buf(),
            line,
            column,
            key: e.span().and_then(|_| key_at(text, line)),
            message: e.message().trim().to_string(),
        }
    })
}

/// Reads and parses the TOML file at `path` into `T`.
pub fn load_toml<T: DeserializeOwned>(path: &Path) -> Result<T, ConfigError> {
    let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read {
        path: path.to_path_buf(),
        source,
    })?;
    parse_toml(path, &text)
}

/// The data settings shared by everything that reads or writes maps and targets:
/// `[target]`, `[normalise]` and `[augment]` tables. Training configs embed the same tables.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DataConfig {
    /// Target encoding and decoding (§4.2).
    pub target: TargetConfig,
    /// Disparity to 0–255 (§4.3).
    pub normalise: NormaliseConfig,
    /// Mirroring and smoothing (§4.3).
    pub augment: AugmentConfig,
}

impl DataConfig {
    /// Range checks on every table; the first bad value is reported with its key.
    pub fn validate(&self, path: &Path) -> Result<(), ConfigError> {
        self.target
            .validate()
            .and(self.normalise.validate())
            .and(self.augment.validate())
            .map_err(|message| ConfigError::Invalid {
                path: path.to_path_buf(),
                message,
            })
    }

    /// Loads and validates a data config file.
    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        let c: DataConfig = load_toml(path)?;
        c.validate(path)?;
        Ok(c)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn unknown_key_names_file_line_and_key() {
        let text =
            "[target]\nunits = \"pixels\"\n\n[augment]\nmirror_probability = 0.5\nsigma_mx = 2.0\n";
        let e = parse_toml::<DataConfig>(Path::new("configs/data.toml"), text).unwrap_err();
        let ConfigError::Parse {
            line, key, message, ..
        } = &e
        else {
            panic!("{e}")
        };
        assert_eq!(*line, 6);
        assert_eq!(key.as_deref(), Some("augment.sigma_mx"));
        assert!(message.contains("unknown field `sigma_mx`"), "{message}");
        let shown = e.to_string();
        assert!(
            shown.starts_with("configs/data.toml:6:1: key `augment.sigma_mx`: "),
            "{shown}"
        );
    }

    #[test]
    fn wrong_type_and_bad_value() {
        let text = "[target]\nunits = \"metres\"\n";
        let e = parse_toml::<DataConfig>(Path::new("c.toml"), text).unwrap_err();
        let ConfigError::Parse { line, key, .. } = &e else {
            panic!("{e}")
        };
        assert_eq!((*line, key.as_deref()), (2, Some("target.units")));

        let c: DataConfig =
            parse_toml(Path::new("c.toml"), "[augment]\nsigma_min = 3.0\n").unwrap();
        // sigma_max keeps its default 2.0 < 3.0.
        let e = c.validate(Path::new("c.toml")).unwrap_err().to_string();
        assert!(e.contains("augment.sigma_max"), "{e}");
    }

    #[test]
    fn defaults_and_the_shipped_file_agree() {
        let shipped = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs/data.toml");
        let c = DataConfig::load(&shipped).unwrap();
        assert_eq!(c, DataConfig::default());
    }
}
