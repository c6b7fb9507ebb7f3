//! [`PathIoError`]: an I/O error that names the file or directory it happened on (and, where the
//! caller says so, what it was doing), the `Io` variant shared by the library's error enums.
use std::io;
use std::path::{Path, PathBuf};

/// An I/O error on one path: `PATH: cannot WHAT: ERROR`, or `PATH: ERROR` without a `what`.
#[derive(Debug, thiserror::Error)]
#[error("{}: {}{source}", .path.display(), .what.map_or(String::new(), |w| format!("cannot {w}: ")))]
pub struct PathIoError {
    pub path: PathBuf,
    /// What was being done (`"create the output directory"`), if the message says it.
    pub what: Option<&'static str>,
    #[source]
    pub source: io::Error,
}

impl PathIoError {
    /// For `map_err`: `PATH: ERROR`.
    pub fn at(path: &Path) -> impl FnOnce(io::Error) -> Self {
        let path = path.to_path_buf();
        move |source| Self {
            path,
            what: None,
            source,
        }
    }

    /// For `map_err`: `PATH: cannot WHAT: ERROR`.
    pub fn doing(path: &Path, what: &'static str) -> impl FnOnce(io::Error) -> Self {
        let path = path.to_path_buf();
        move |source| Self {
            path,
            what: Some(what),
            source,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_message_names_the_path_and_what_was_done() {
        let e = || io::Error::new(io::ErrorKind::NotFound, "gone");
        let at = PathIoError::at(Path::new("a/b.json"))(e());
        assert_eq!(at.to_string(), "a/b.json: gone");
        let doing = PathIoError::doing(Path::new("out"), "create the directory")(e());
        assert_eq!(doing.to_string(), "out: cannot create the directory: gone");
        let source = std::error::Error::source(&doing).map(|s| s.to_string());
        assert_eq!(source.as_deref(), Some("gone"));
    }
}
