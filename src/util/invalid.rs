//! [`Invalid`]: the typed error of a validator — which setting or field cannot work, with the
//! whole message that names it (what callers print).

/// A value that cannot work.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{message}")]
pub struct Invalid {
    /// The setting, field or key at fault (`train.lr`, `max_speed`, `action`), for callers
    /// that act on it.
    pub setting: String,
    /// The whole message, naming the setting and what it must be.
    pub message: String,
}

impl Invalid {
    pub fn new(setting: impl Into<String>, message: impl Into<String>) -> Self {
        Self {
            setting: setting.into(),
            message: message.into(),
        }
    }
}
