//! modar-views: turns modar-core data into pictures and Rerun logs — colormaps, DINO PCA,
//! track overlays, attention heatmaps, action chunks as per-joint small multiples, the URDF robot posed by an action chunk, the
//! `DenoiseObserver` that streams every denoising step, the default blueprint,
//! training's time series, closed-loop rollouts and MP4 videos.

pub mod chunk_plot;
pub mod error;
pub mod pictures;
pub mod record;
pub mod rerun_log;
pub mod robot;
pub mod rollout_log;
pub mod train_log;
pub mod video;
pub mod viser;

pub use error::{Result, ViewError};
