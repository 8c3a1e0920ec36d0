//! The one loader of the binaries' TOML files (daemon configs, tag maps, move schedules,
//! field problems) and the one error a bad file gets: which file, which field, what is wrong.
//!
//! Every loader used to read, parse and check in its own words ("reading X", "parsing X",
//! "checking X", "tag map X"); a user now gets the same shape from each: `twin config
//! config/twin.toml: `cognitive.doe.n_experiments`: must be >= 1, is 0`. A parse error keeps
//! toml's own text, which names the key and the line.

use std::path::{Path, PathBuf};

use serde::de::DeserializeOwned;

/// A value that cannot be used: its dotted path in the file and what is wrong with it, with
/// the value.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("`{field}`: {problem}")]
pub struct FieldError {
    /// Dotted path, e.g. `cognitive.doe.n_experiments`.
    pub field: String,
    /// What is wrong, with the value.
    pub problem: String,
}

impl FieldError {
    pub fn new(field: impl Into<String>, problem: impl Into<String>) -> Self {
        Self {
            field: field.into(),
            problem: problem.into(),
        }
    }

    /// The same error with `prefix.` in front of its field.
    pub fn within(mut self, prefix: &str) -> Self {
        self.field = format!("{prefix}.{}", self.field);
        self
    }
}

/// The cognitive crate's config errors are field errors already.
impl From<cognitive::ConfigError> for FieldError {
    fn from(e: cognitive::ConfigError) -> Self {
        Self::new(e.field, e.problem)
    }
}

/// `Err(FieldError)` from the enclosing function unless `cond` holds:
/// `ensure_field!(n >= 1, "doe.n_experiments", "must be >= 1, is {n}")`.
#[macro_export]
macro_rules! ensure_field {
    ($cond:expr, $field:expr, $($fmt:tt)+) => {
        let holds: bool = $cond;
        if !holds {
            return Err($crate::shared::toml_file::FieldError::new($field, format!($($fmt)+)));
        }
    };
}

/// A file that cannot be used. `what` says what the file is for (`twin config`, `tag map`).
#[derive(Debug, thiserror::Error)]
pub enum FileError {
    #[error("{what} {}: cannot read it: {message}", file.display())]
    Io {
        what: &'static str,
        file: PathBuf,
        message: String,
    },
    #[error("{what} {}: {message}", file.display())]
    Parse {
        what: &'static str,
        file: PathBuf,
        message: String,
    },
    #[error("{what} {}: {error}", file.display())]
    Invalid {
        what: &'static str,
        file: PathBuf,
        error: FieldError,
    },
}

impl FileError {
    /// The field at fault, when it is known (a parse error's is in its message).
    pub fn field(&self) -> Option<&str> {
        match self {
            FileError::Invalid { error, .. } => Some(&error.field),
            _ => None,
        }
    }
}

/// Read `path` as `what` and parse it into `T`; errors name the file.
pub fn load<T: DeserializeOwned>(path: &Path, what: &'static str) -> Result<T, FileError> {
    load_checked(path, what, |_: &T| Ok(()))
}

/// [`load`], then `check` the value; errors name the file and the field.
pub fn load_checked<T: DeserializeOwned>(
    path: &Path,
    what: &'static str,
    check: impl FnOnce(&T) -> Result<(), FieldError>,
) -> Result<T, FileError> {
    let text = std::fs::read_to_string(path).map_err(|e| FileError::Io {
        what,
        file: path.to_path_buf(),
        message: e.to_string(),
    })?;
    parse_checked(&text, path, what, check)
}

/// Parse `text`, read from `path` (which only names it in errors), and `check` the value.
pub fn parse_checked<T: DeserializeOwned>(
    text: &str,
    path: &Path,
    what: &'static str,
    check: impl FnOnce(&T) -> Result<(), FieldError>,
) -> Result<T, FileError> {
    let value: T = toml::from_str(text).map_err(|e| FileError::Parse {
        what,
        file: path.to_path_buf(),
        message: e.message().to_string() + &span_of(text, e.span()),
    })?;
    check(&value).map_err(|error| FileError::Invalid {
        what,
        file: path.to_path_buf(),
        error,
    })?;
    Ok(value)
}

/// ` (line L, column C: the line)` of a byte span's start, as an editor counts them, so that
/// an error about a value (toml says only "invalid socket address syntax") shows its key;
/// empty without a span.
fn span_of(text: &str, span: Option<std::ops::Range<usize>>) -> String {
    let Some(start) = span.map(|s| s.start.min(text.len())) else {
        return String::new();
    };
    let start = (0..=start)
        .rev()
        .find(|&i| text.is_char_boundary(i))
        .unwrap_or(0);
    let before = &text[..start];
    let line = before.matches('\n').count() + 1;
    let line_start = before.rfind('\n').map_or(0, |i| i + 1);
    let column = before[line_start..].chars().count() + 1;
    let shown = text[line_start..].lines().next().unwrap_or("").trim();
    format!(" (line {line}, column {column}: {shown})")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Debug, serde::Deserialize)]
    #[serde(deny_unknown_fields)]
    struct Cfg {
        n: u32,
        #[serde(default)]
        name: String,
    }

    fn check(c: &Cfg) -> Result<(), FieldError> {
        crate::ensure_field!(c.n >= 1, "n", "must be >= 1, is {}", c.n);
        Ok(())
    }

    #[test]
    fn each_failure_names_the_file_and_what_is_wrong() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("c.toml");

        let e = load::<Cfg>(&dir.path().join("none.toml"), "test config").unwrap_err();
        assert!(matches!(e, FileError::Io { .. }), "{e}");
        assert!(e.to_string().starts_with("test config "), "{e}");
        assert!(e.to_string().contains("none.toml: cannot read it"), "{e}");

        std::fs::write(&p, "n = 2\nnmae = \"x\"\n").unwrap();
        let e = load::<Cfg>(&p, "test config").unwrap_err().to_string();
        assert!(e.contains("c.toml: unknown field `nmae`"), "{e}");
        assert!(e.contains("(line 2, column 1: nmae = \"x\")"), "{e}");

        std::fs::write(&p, "n = 0\n").unwrap();
        let e = load_checked(&p, "test config", check).unwrap_err();
        assert_eq!(e.field(), Some("n"));
        assert!(
            e.to_string().ends_with("c.toml: `n`: must be >= 1, is 0"),
            "{e}"
        );

        std::fs::write(&p, "n = 3\nname = \"w\"\n").unwrap();
        let c = load_checked(&p, "test config", check).unwrap();
        assert_eq!((c.n, c.name.as_str()), (3, "w"));
        assert_eq!(
            FieldError::new("horizon", "must be > 0")
                .within("tracker")
                .to_string(),
            "`tracker.horizon`: must be > 0"
        );
    }
}
