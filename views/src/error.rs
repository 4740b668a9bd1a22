//! Errors of modar-views.

/// Everything that can go wrong turning model data into pictures or Rerun logs.
#[derive(Debug, thiserror::Error)]
pub enum ViewError {
    #[error("unexpected tensor shape: {0}")]
    Shape(String),
    #[error("robot description {path}: {reason}")]
    Urdf { path: std::path::PathBuf, reason: String },
    #[error("rerun: {0}")]
    Rerun(String),
    /// The viser subprocess failed to start, answered with an error or went away.
    #[error("viser: {0}")]
    Viser(String),
    /// A video could not be written (FFmpeg missing or failing, a bad frame).
    #[error("video {path}: {reason}")]
    Video { path: std::path::PathBuf, reason: String },
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
    #[error(transparent)]
    Model(#[from] modar_core::ModarError),
}

pub type Result<T, E = ViewError> = std::result::Result<T, E>;
