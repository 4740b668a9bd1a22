//! LeRobot datasets in and out of the ModAR episode format (`modar data import --from
//! lerobot`, `modar data export --to lerobot`).
//!
//! A LeRobot dataset is a folder: `meta/info.json` (features with dtypes and shapes, fps,
//! path templates), Parquet tables of frames (`observation.state`, `action`, `timestamp`,
//! `frame_index`, `episode_index`, `index`, `task_index`, image features as PNG bytes),
//! one MP4 per camera per file (v3.0: many episodes in one file, each at an offset; v2.x:
//! one file per episode), the task strings and the per-episode metadata (v3.0:
//! `meta/episodes/*.parquet` and `meta/tasks.parquet`; v2.x: `meta/episodes.jsonl` and
//! `meta/tasks.jsonl`). [`dataset::Dataset`] reads that layout, [`import`] streams its
//! episodes into episode files, [`export`] writes a v3.0 dataset of episode files.

pub mod dataset;
pub mod export;
pub mod import;
mod table;

use std::path::{Path, PathBuf};

/// What can go wrong reading or writing a LeRobot dataset; every error names the file.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error("{path}: {reason}")]
    Dataset { path: PathBuf, reason: String },
    #[error(transparent)]
    Core(#[from] modar_core::ModarError),
}

pub type Result<T, E = Error> = std::result::Result<T, E>;

pub(crate) fn bad(path: &Path, reason: impl std::fmt::Display) -> Error {
    Error::Dataset { path: path.to_path_buf(), reason: reason.to_string() }
}
