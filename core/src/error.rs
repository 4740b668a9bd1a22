//! Typed errors of modar-core.

use std::path::PathBuf;

/// Everything that can go wrong in modar-core.
#[derive(Debug, thiserror::Error)]
pub enum ModarError {
    /// A configuration value is invalid; `field` names the offending key.
    #[error("invalid config: {field}: {reason}")]
    Config { field: String, reason: String },
    /// A config file could not be read or parsed.
    #[error("config file {path}: {reason}")]
    ConfigFile { path: PathBuf, reason: String },
    /// A tensor handed to the model has the wrong shape.
    #[error("tensor `{name}` has shape {got:?}, expected {expected}")]
    Shape { name: String, got: Vec<usize>, expected: String },
    /// An unknown name (modality, preset, formulation, ...).
    #[error("unknown {kind} `{name}` (expected one of: {expected})")]
    Unknown { kind: &'static str, name: String, expected: String },
    /// A batch is inconsistent with the model or formulation.
    #[error("invalid batch: {0}")]
    Batch(String),
    /// Modalities given to the sampler in place of generated ones do not fit the model.
    #[error("cannot condition on the given modalities: {0}")]
    Given(String),
    /// An episode file is unreadable or inconsistent.
    #[error("{path}: {location}{reason}")]
    Episode { path: PathBuf, location: Location, reason: String },
    /// A checkpoint file is unreadable, incomplete or does not fit the model.
    #[error("checkpoint {path}: {reason}")]
    Checkpoint { path: PathBuf, reason: String },
    /// A folder another writer holds (`core::lock`), or its lock file is unusable.
    #[error("{path}: {reason}")]
    Lock { path: PathBuf, reason: String },
    /// A DINOv2 weights file is missing, unreadable or not a DINOv2 checkpoint.
    #[error("DINOv2 weights {path}: {reason}")]
    Weights { path: PathBuf, reason: String },
    /// Training produced a non-finite loss or gradient; nothing was updated or saved.
    #[error("training stopped at step {step}: {what} is not finite ({value}); the weights were not updated")]
    NonFinite { step: u64, what: String, value: f64 },
    /// The observer asked the sampler to stop before step `global_step`.
    #[error("sampling cancelled before denoising step {global_step}")]
    Cancelled { global_step: usize },
    /// A video could not be read or written (FFmpeg missing or failing, a bad frame).
    #[error("video {path}: {reason}")]
    Video { path: PathBuf, reason: String },
    /// A multi-node run could not form, or a node left it (`train::cluster`).
    #[error("rendezvous {endpoint}: {reason}")]
    Cluster { endpoint: String, reason: String },
    /// The requested compute device is not available (not built in, or not present).
    #[error("device {device}: {reason}")]
    Device { device: String, reason: String },
    /// An error from candle.
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
}

/// Result alias for modar-core.
pub type Result<T, E = ModarError> = std::result::Result<T, E>;

impl ModarError {
    pub(crate) fn config(field: impl Into<String>, reason: impl Into<String>) -> Self {
        Self::Config { field: field.into(), reason: reason.into() }
    }
}

/// Where in an episode file something went wrong.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Location {
    pub channel: Option<String>,
    pub frame: Option<usize>,
}

impl std::fmt::Display for Location {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match (&self.channel, self.frame) {
            (Some(c), Some(i)) => write!(f, "channel {c}, frame {i}: "),
            (Some(c), None) => write!(f, "channel {c}: "),
            (None, Some(i)) => write!(f, "frame {i}: "),
            (None, None) => Ok(()),
        }
    }
}
