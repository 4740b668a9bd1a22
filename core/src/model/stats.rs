//! Normalisation statistics: per-dimension mean and standard deviation of actions and
//! proprio, per-channel of DINO features, and of depth, as the model stores them and reads
//! them from JSON. Computing them from a folder of episodes is [`crate::data`]'s job
//! (`NormStats::compute` in `data/stats.rs`), so the model does not depend on the episode
//! reader.

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::error::{ModarError, Result};

/// Version of the statistics file.
pub const STATS_VERSION: u32 = 1;

/// Mean and standard deviation per dimension.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Moments {
    pub mean: Vec<f64>,
    pub std: Vec<f64>,
    /// Samples per dimension.
    pub count: u64,
}

/// The statistics file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NormStats {
    pub version: u32,
    pub episodes: usize,
    pub frames: usize,
    pub actions: Option<Moments>,
    pub proprio: Option<Moments>,
    /// One dimension: depth in metres over all pixels.
    pub depth: Option<Moments>,
    /// Per feature channel.
    pub dino: Option<Moments>,
}

impl NormStats {
    /// Writes the file atomically (temporary file, then rename).
    pub fn save(&self, path: &Path) -> Result<()> {
        let io = |e: std::io::Error| ModarError::ConfigFile { path: path.to_path_buf(), reason: e.to_string() };
        let text = serde_json::to_string_pretty(self)
            .map_err(|e| ModarError::ConfigFile { path: path.to_path_buf(), reason: e.to_string() })?;
        let tmp = path.with_extension("json.partial");
        std::fs::write(&tmp, text).map_err(io)?;
        std::fs::rename(&tmp, path).map_err(io)
    }

    pub fn load(path: &Path) -> Result<Self> {
        let bad = |reason: String| ModarError::ConfigFile { path: path.to_path_buf(), reason };
        let text = std::fs::read_to_string(path).map_err(|e| bad(e.to_string()))?;
        let stats: Self = serde_json::from_str(&text).map_err(|e| bad(format!("not a statistics file: {e}")))?;
        if stats.version != STATS_VERSION {
            return Err(bad(format!("statistics version {} (this build reads {STATS_VERSION})", stats.version)));
        }
        Ok(stats)
    }
}
