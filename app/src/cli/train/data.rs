//! The episodes a run trains and validates on: --data (split by file name, or all of it
//! beside --val-data), the fixed validation batches, and the held-out frames inspected.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::Result;
use candle_core::Device;
use modar_core::data::{Dataset, EpisodeEntry, index_dir};
use modar_core::train::split_validation;
use modar_core::{Batch, Config};
use modar_views::rerun_log::AttentionSteps;
use modar_views::train_log::inspect_root;

use crate::session::rerun::ObservationSpec;

pub(super) struct Data {
    pub train: Arc<Dataset>,
    pub val_batches: Vec<Batch>,
    pub val_entries: Vec<EpisodeEntry>,
}

/// The training and validation episodes: --data and --val-data, or --data split.
pub(super) fn episodes(
    data: &Path,
    val_data: Option<&Path>,
    cfg: &Config,
) -> Result<(Vec<EpisodeEntry>, Vec<EpisodeEntry>)> {
    let entries = index_dir(data)?;
    let Some(v) = val_data else { return Ok(split_validation(entries, cfg.train.val_fraction)) };
    let val = index_dir(v)?;
    anyhow::ensure!(!val.is_empty(), "--val-data {}: no episodes", v.display());
    let canonical = |e: &EpisodeEntry| std::fs::canonicalize(&e.path).unwrap_or_else(|_| e.path.clone());
    let held: std::collections::BTreeSet<PathBuf> = val.iter().map(canonical).collect();
    if let Some(both) = entries.iter().find(|e| held.contains(&canonical(e))) {
        anyhow::bail!(
            "--val-data {}: {} is also a training episode in --data {}",
            v.display(),
            both.path.display(),
            data.display()
        );
    }
    Ok((entries, val))
}

/// The episodes opened, and `val_batches` validation batches drawn (none on a node that
/// never validates).
pub(super) fn open_data(
    data: &Path,
    val_data: Option<&Path>,
    cfg: &Config,
    tasks: &[String],
    val_batches: usize,
) -> Result<Data> {
    let (train, val) = episodes(data, val_data, cfg)?;
    anyhow::ensure!(!train.is_empty(), "{}: no training episodes left after the validation split", data.display());
    let train = Arc::new(
        Dataset::from_entries(train, tasks.to_vec(), &cfg.model)?.with_labeled_fraction(cfg.train.labeled_fraction),
    );
    let mut batches = Vec::new();
    if !val.is_empty() && val_batches > 0 {
        let ds = Dataset::from_entries(val.clone(), tasks.to_vec(), &cfg.model)?;
        for k in 0..val_batches as u64 {
            batches.push(ds.batch(cfg.train.batch_size, cfg.train.seed ^ 0x7661_6c69_6400, k, &Device::Cpu)?);
        }
    }
    Ok(Data { train, val_batches: batches, val_entries: val })
}

/// Frame inspected in each held-out episode (or its last frame).
const INSPECT_FRAME: usize = 10;

/// The first validation episode of each task (up to `max`, labeled ones first), at
/// [`INSPECT_FRAME`].
pub(super) fn inspected_frames(val: &[EpisodeEntry], tasks: &[String], max: usize) -> Vec<(String, ObservationSpec)> {
    let mut picked: Vec<&EpisodeEntry> = Vec::new();
    for task in tasks {
        let mut of_task: Vec<&EpisodeEntry> = val.iter().filter(|e| &e.task == task && e.frames > 0).collect();
        of_task.sort_by_key(|e| !e.labeled);
        picked.extend(of_task.first());
    }
    picked
        .into_iter()
        .take(max)
        .map(|e| {
            let frame = INSPECT_FRAME.min(e.frames - 1);
            let stem = e.path.file_stem().map(|s| s.to_string_lossy().to_string()).unwrap_or_default();
            let obs = ObservationSpec {
                episode: e.path.clone(),
                frame,
                x_tau: false,
                attention: AttentionSteps::Last,
                urdf: None,
                given_futures: false,
            };
            (inspect_root(&stem, frame), obs)
        })
        .collect()
}
