//! modar-views: turns modar-core data into pictures and Rerun logs — colormaps, DINO PCA,
//! track overlays, attention heatmaps, the URDF robot posed by an action chunk, the
//! `DenoiseObserver` that streams every denoising step, and the default blueprint.

pub mod error;
pub mod pictures;
pub mod record;
pub mod rerun_log;
pub mod robot;

pub use error::{Result, ViewError};
