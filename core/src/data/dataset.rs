//! A folder of episodes as training data: two pools (action-labeled and actionless) of
//! windows, sampled in equal halves per batch, shuffled deterministically by seed, with
//! episodes decoded lazily (kept in a cache of bounded size) and batches prepared on a
//! worker thread.

use std::collections::VecDeque;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex, mpsc};

use candle_core::Device;
use rand::SeedableRng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;

use crate::config::ModelConfig;
use crate::data::episode::{Episode, EpisodeMeta, Location, METADATA_NAME, read_episode};
use crate::data::{Window, collate, window};
use crate::error::{ModarError, Result};
use crate::model::Batch;

/// What the index knows of one episode without decoding it.
#[derive(Debug, Clone)]
pub struct EpisodeEntry {
    pub path: PathBuf,
    pub task: String,
    pub labeled: bool,
    pub frames: usize,
    /// The camera the episode was recorded with (its metadata's).
    pub camera: Option<crate::data::episode::CameraInfo>,
    /// The names of its proprio and action dimensions (its metadata's).
    pub joint_names: Vec<String>,
}

/// Bytes of decoded episodes kept in memory (least recently used go first), unless
/// `MODAR_EPISODE_CACHE_MB` says otherwise. A few hundred simulator episodes fit, so
/// after the first epoch windows come from memory instead of decompressing an episode per
/// window (26 windows/s from 300 episodes with an 8-episode cache).
const CACHE_BYTES: usize = 4 << 30;

fn cache_budget() -> usize {
    std::env::var("MODAR_EPISODE_CACHE_MB")
        .ok()
        .and_then(|v| v.trim().parse::<usize>().ok())
        .map_or(CACHE_BYTES, |mb| mb << 20)
}

/// Decoded episodes, most recently used first, within a byte budget.
#[derive(Debug, Default)]
struct EpisodeCache {
    entries: VecDeque<(usize, Arc<Episode>, usize)>,
    bytes: usize,
}

impl EpisodeCache {
    fn get(&mut self, i: usize) -> Option<Arc<Episode>> {
        let pos = self.entries.iter().position(|e| e.0 == i)?;
        let hit = self.entries.remove(pos)?;
        let ep = hit.1.clone();
        self.entries.push_front(hit);
        Some(ep)
    }

    /// Keeps `ep`, dropping the least recently used beyond `budget` (the newest stays).
    fn put(&mut self, i: usize, ep: Arc<Episode>, budget: usize) {
        if self.entries.iter().any(|e| e.0 == i) {
            return;
        }
        let size = episode_bytes(&ep);
        self.entries.push_front((i, ep, size));
        self.bytes += size;
        while self.bytes > budget && self.entries.len() > 1 {
            if let Some((_, _, gone)) = self.entries.pop_back() {
                self.bytes -= gone;
            }
        }
    }
}

/// Memory held by a decoded episode's frames.
fn episode_bytes(ep: &Episode) -> usize {
    let f32s = |v: &Option<Vec<f32>>| v.as_ref().map_or(0, |v| v.len() * 4);
    ep.frames
        .iter()
        .map(|f| {
            f.rgb.as_ref().map_or(0, Vec::len)
                + f32s(&f.depth)
                + f32s(&f.proprio)
                + f32s(&f.action)
                + f32s(&f.dino)
                + f.tracks.iter().map(|t| t.len() * 4).sum::<usize>()
        })
        .sum()
}

/// The training data of one folder.
#[derive(Debug)]
pub struct Dataset {
    cfg: ModelConfig,
    episodes: Vec<EpisodeEntry>,
    tasks: Vec<String>,
    /// (episode, frame) of every window, per pool.
    labeled: Vec<(usize, usize)>,
    actionless: Vec<(usize, usize)>,
    cache: Mutex<EpisodeCache>,
    cache_budget: usize,
    /// Whether the cache keeps episodes fitted to the model ([`fits_fitted`]).
    fitted: bool,
    /// Share of a batch from the labeled pool when both pools have windows.
    labeled_fraction: f64,
}

/// Bytes one frame of an episode fitted to `cfg` holds (`window::fit_episode`).
fn fitted_frame_bytes(cfg: &ModelConfig) -> usize {
    use crate::Modality;
    let pixels = cfg.image_height * cfg.image_width;
    let q = cfg.grid_rows() * cfg.grid_cols();
    [
        (Modality::Rgb, 3 * pixels),
        (Modality::Depth, 4 * pixels),
        (Modality::Dino, 4 * cfg.dino_dim * q),
        (Modality::Tracks, 4 * 3 * q * cfg.future_times.len()),
    ]
    .into_iter()
    .filter(|(x, _)| cfg.reads(*x))
    .map(|(_, b)| b)
    .sum::<usize>()
        + 4 * (cfg.proprio_dim + cfg.action_dim)
}

/// Whether every episode of `entries`, fitted to `cfg`, fits in `budget` bytes. Then the
/// cache keeps fitted episodes: each is decoded and resized once for the whole run, and no
/// window resizes a frame again. When they do not fit, fitting a whole episode at every
/// miss would cost more than the few frames a window resizes, so the cache keeps the raw
/// episodes as before (measured on the D = 1,250 set of 3,750 episodes, cold: 63.5 windows/s
/// raw against 42.6 fitted; on ALOHA's 100, warm: 71.8 raw against 188.7 fitted).
fn fits_fitted(entries: &[EpisodeEntry], cfg: &ModelConfig, budget: usize) -> bool {
    let frames: usize = entries.iter().map(|e| e.frames).sum();
    frames.saturating_mul(fitted_frame_bytes(cfg)) <= budget
}

fn bad(path: &Path, reason: impl std::fmt::Display) -> ModarError {
    ModarError::Episode { path: path.to_path_buf(), location: Location::default(), reason: reason.to_string() }
}

/// Reads an episode's metadata and frame count from the MCAP summary (no decompression).
fn index_episode(path: &Path) -> Result<EpisodeEntry> {
    let bytes = std::fs::read(path).map_err(|e| bad(path, e))?;
    let summary = mcap::Summary::read(&bytes)
        .map_err(|e| bad(path, format!("corrupt MCAP summary: {e}")))?
        .ok_or_else(|| bad(path, "no MCAP summary (an unfinished recording?)"))?;
    let index = summary
        .metadata_indexes
        .iter()
        .find(|m| m.name == METADATA_NAME)
        .ok_or_else(|| bad(path, format!("no `{METADATA_NAME}` metadata")))?;
    let record = mcap::read::metadata(&bytes, index).map_err(|e| bad(path, format!("metadata: {e}")))?;
    let json = record.metadata.get("episode").ok_or_else(|| bad(path, "metadata has no `episode` key"))?;
    let meta: EpisodeMeta = serde_json::from_str(json).map_err(|e| bad(path, format!("episode metadata: {e}")))?;
    let stats = summary.stats.ok_or_else(|| bad(path, "no MCAP statistics"))?;
    // Every per-frame channel has one message per frame; a rollout's sparse
    // `/policy/chunk` has fewer, so the longest channel counts the frames.
    let frames = stats.channel_message_counts.values().copied().max().unwrap_or(0) as usize;
    Ok(EpisodeEntry {
        path: path.to_path_buf(),
        task: meta.task,
        labeled: meta.labeled,
        frames,
        camera: meta.camera,
        joint_names: meta.joint_names,
    })
}

/// Indexes every `.mcap` file in `dir` (sorted by name) from the MCAP summaries.
pub fn index_dir(dir: &Path) -> Result<Vec<EpisodeEntry>> {
    let entries = std::fs::read_dir(dir).map_err(|e| bad(dir, e))?;
    let mut files: Vec<PathBuf> = Vec::new();
    for entry in entries {
        let p = entry.map_err(|e| bad(dir, e))?.path();
        if p.extension().is_some_and(|e| e == "mcap") {
            files.push(p);
        }
    }
    files.sort();
    if files.is_empty() {
        return Err(bad(dir, "no .mcap episode files"));
    }
    files.iter().map(|f| index_episode(f)).collect()
}

/// Sorted, distinct task names of `entries`.
pub fn task_names(entries: &[EpisodeEntry]) -> Vec<String> {
    let mut tasks: Vec<String> = entries.iter().map(|e| e.task.clone()).collect();
    tasks.sort();
    tasks.dedup();
    tasks
}

impl Dataset {
    /// Indexes every `.mcap` file in `dir` for a model of shape `cfg`; task ids follow the
    /// sorted task names.
    pub fn open(dir: &Path, cfg: &ModelConfig) -> Result<Self> {
        let entries = index_dir(dir)?;
        let tasks = task_names(&entries);
        Self::from_entries(entries, tasks, cfg)
    }

    /// A dataset of the given episodes with the task list `tasks` (a task's id is its
    /// index), e.g. a training/validation split sharing one list.
    pub fn from_entries(episodes: Vec<EpisodeEntry>, tasks: Vec<String>, cfg: &ModelConfig) -> Result<Self> {
        if tasks.len() > cfg.n_tasks {
            let dir = episodes.first().map(|e| e.path.clone()).unwrap_or_default();
            return Err(bad(&dir, format!("{} tasks but the model has {} task embeddings", tasks.len(), cfg.n_tasks)));
        }
        for e in &episodes {
            if !tasks.contains(&e.task) {
                return Err(bad(&e.path, format!("task `{}` is not one of the model's tasks {tasks:?}", e.task)));
            }
        }
        let (mut labeled, mut actionless) = (Vec::new(), Vec::new());
        for (i, e) in episodes.iter().enumerate() {
            let pool = if e.labeled { &mut labeled } else { &mut actionless };
            pool.extend((0..e.frames).map(|t| (i, t)));
        }
        let budget = cache_budget();
        Ok(Self {
            cache: Mutex::default(),
            cache_budget: budget,
            fitted: fits_fitted(&episodes, cfg, budget),
            cfg: cfg.clone(),
            episodes,
            tasks,
            labeled,
            actionless,
            labeled_fraction: 0.5,
        })
    }

    pub fn episodes(&self) -> &[EpisodeEntry] {
        &self.episodes
    }
    /// Task names; a task's id is its index here.
    pub fn tasks(&self) -> &[String] {
        &self.tasks
    }
    /// Whether the episode cache keeps episodes fitted to the model (they all fit in it).
    pub fn caches_fitted(&self) -> bool {
        self.fitted
    }
    /// Windows in the (labeled, actionless) pools.
    pub fn pool_sizes(&self) -> (usize, usize) {
        (self.labeled.len(), self.actionless.len())
    }

    fn episode(&self, i: usize) -> Result<Arc<Episode>> {
        if let Some(ep) = self.cache.lock().unwrap_or_else(|e| e.into_inner()).get(i) {
            return Ok(ep);
        }
        // Decoded outside the lock, so the prefetch thread and a validation pass overlap;
        // kept at the model's size when the whole set fits so (the 120x160 ALOHA
        // recordings a 112x112 model reads: 35 MB per episode instead of 54 MB).
        let path = &self.episodes[i].path;
        let raw = read_episode(path)?;
        let ep = Arc::new(if self.fitted { crate::data::window::fit_episode(raw, path, &self.cfg)? } else { raw });
        self.cache.lock().unwrap_or_else(|e| e.into_inner()).put(i, ep.clone(), self.cache_budget);
        Ok(ep)
    }

    /// The window of episode `i` at frame `t`.
    pub fn window(&self, i: usize, t: usize) -> Result<Window> {
        let ep = self.episode(i)?;
        let task = self.tasks.iter().position(|name| *name == ep.meta.task).unwrap_or(0) as u32;
        window(&ep, &self.episodes[i].path, t, &self.cfg, task)
    }

    /// Draws `fraction` (in [0, 1], `train.labeled_fraction`) of each training batch from
    /// the labeled pool when both pools have windows; 0.5 until set.
    pub fn with_labeled_fraction(mut self, fraction: f64) -> Self {
        self.labeled_fraction = fraction.clamp(0.0, 1.0);
        self
    }

    /// The (episode, frame) pairs of training step `step`: the labeled fraction of the
    /// batch from the labeled pool, rounded half up, the rest from the actionless pool
    /// (all from the labeled pool when there is no actionless data, and vice versa). Each
    /// pool is walked in a permutation fixed by (seed, epoch), so runs are reproducible and
    /// every window is seen once per epoch.
    pub fn step_indices(&self, batch: usize, seed: u64, step: u64) -> Vec<(usize, usize)> {
        let (n_lab, n_act) = match (self.labeled.is_empty(), self.actionless.is_empty()) {
            (false, false) => {
                let n = ((batch as f64 * self.labeled_fraction).round() as usize).min(batch);
                (n, batch - n)
            }
            (false, true) => (batch, 0),
            (true, _) => (0, batch),
        };
        let mut out = pick(&self.labeled, n_lab, seed, step);
        out.extend(pick(&self.actionless, n_act, seed ^ 0x5eed_ac71_0000_0001, step));
        out
    }

    /// The collated batch of training step `step`.
    pub fn batch(&self, batch: usize, seed: u64, step: u64, device: &Device) -> Result<Batch> {
        let windows = self
            .step_indices(batch, seed, step)
            .into_iter()
            .map(|(i, t)| self.window(i, t))
            .collect::<Result<Vec<_>>>()?;
        collate(&windows, &self.cfg, device)
    }
}

/// `n` items for `step` from `pool`, walking per-epoch permutations.
fn pick(pool: &[(usize, usize)], n: usize, seed: u64, step: u64) -> Vec<(usize, usize)> {
    if pool.is_empty() || n == 0 {
        return Vec::new();
    }
    let len = pool.len() as u64;
    let mut out = Vec::with_capacity(n);
    let mut perm: Option<(u64, Vec<usize>)> = None;
    for k in 0..n as u64 {
        let global = step * n as u64 + k;
        let (epoch, pos) = (global / len, (global % len) as usize);
        if perm.as_ref().is_none_or(|(e, _)| *e != epoch) {
            let mut p: Vec<usize> = (0..pool.len()).collect();
            p.shuffle(&mut ChaCha8Rng::seed_from_u64(seed.wrapping_add(epoch.wrapping_mul(0x9e37_79b9_7f4a_7c15))));
            perm = Some((epoch, p));
        }
        if let Some((_, p)) = &perm {
            out.push(pool[p[pos]]);
        }
    }
    out
}

/// Batches prepared on a worker thread, `depth` ahead of the trainer.
#[derive(Debug)]
pub struct Prefetcher {
    rx: mpsc::Receiver<Result<Batch>>,
    _worker: std::thread::JoinHandle<()>,
}

impl Prefetcher {
    /// Steps `first_step`, `first_step + 1`, ... of `dataset`.
    pub fn spawn(dataset: Arc<Dataset>, batch: usize, seed: u64, first_step: u64, depth: usize) -> Self {
        let (tx, rx) = mpsc::sync_channel(depth.max(1));
        let worker = std::thread::spawn(move || {
            let mut step = first_step;
            loop {
                let b = dataset.batch(batch, seed, step, &Device::Cpu);
                let failed = b.is_err();
                if tx.send(b).is_err() || failed {
                    return;
                }
                step += 1;
            }
        });
        Self { rx, _worker: worker }
    }

    /// The next batch (an error if the worker failed or stopped).
    pub fn next_batch(&self) -> Result<Batch> {
        self.rx.recv().map_err(|_| ModarError::Batch("the data worker stopped".into()))?
    }
}

/// The one-window batch of frame `t` of the episode at `path`, its task looked up in
/// `tasks` (a checkpoint's list; an empty list means task 0).
pub fn episode_batch(path: &Path, t: usize, cfg: &ModelConfig, tasks: &[String], device: &Device) -> Result<Batch> {
    frame_batch(&read_episode(path)?, path, t, cfg, tasks, device)
}

/// [`episode_batch`] of an episode already in memory (`path` names it in errors).
pub fn frame_batch(
    ep: &Episode,
    path: &Path,
    t: usize,
    cfg: &ModelConfig,
    tasks: &[String],
    device: &Device,
) -> Result<Batch> {
    let task = if tasks.is_empty() {
        0
    } else {
        tasks.iter().position(|n| *n == ep.meta.task).ok_or_else(|| {
            bad(path, format!("task `{}` is not one the model was trained on ({})", ep.meta.task, tasks.join(", ")))
        })? as u32
    };
    if t >= ep.frames.len() {
        return Err(bad(path, format!("frame {t} is past the episode's end ({} frames)", ep.frames.len())));
    }
    collate(&[window(ep, path, t, cfg, task)?], cfg, device)
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use crate::data::episode::{FORMAT_VERSION, Frame};

    /// The cache keeps fitted episodes only when all of them fit: the tiny preset's
    /// 56x56 rgb + depth + DINO + tracks frame, counted from the config.
    #[test]
    fn episodes_are_cached_fitted_only_when_the_whole_set_fits() {
        let cfg = crate::Config::tiny().model;
        let per_frame = fitted_frame_bytes(&cfg);
        let pixels = cfg.image_height * cfg.image_width;
        assert!(per_frame > 7 * pixels && per_frame < 7 * pixels + 4 * (cfg.dino_dim + 12) * cfg.patches() + 200);
        let entry = |frames| EpisodeEntry {
            path: "e.mcap".into(),
            task: "t".into(),
            labeled: true,
            frames,
            camera: None,
            joint_names: vec![],
        };
        let set = vec![entry(40), entry(60)];
        assert!(fits_fitted(&set, &cfg, 100 * per_frame));
        assert!(!fits_fitted(&set, &cfg, 100 * per_frame - 1));
        let mut rgb_only = cfg.clone();
        (rgb_only.observation, rgb_only.modalities) = (vec![crate::Modality::Rgb], vec![crate::Modality::Rgb]);
        assert_eq!(fitted_frame_bytes(&rgb_only), 3 * pixels + 4 * (cfg.proprio_dim + cfg.action_dim));
    }

    fn episode(bytes: usize) -> Arc<Episode> {
        let meta = EpisodeMeta {
            format_version: FORMAT_VERSION,
            task: "t".into(),
            labeled: true,
            joint_names: vec![],
            control_rate_hz: 10.0,
            camera: None,
            has_rgb: true,
            has_depth: false,
            has_proprio: false,
            dino_shape: None,
            track_grids: vec![],
            track_offsets: vec![],
            units: Default::default(),
            rollout: None,
            takeover: None,
            source: None,
        };
        Arc::new(Episode { meta, frames: vec![Frame { rgb: Some(vec![0; bytes]), ..Default::default() }] })
    }

    #[test]
    fn the_cache_keeps_the_most_recently_used_episodes_within_its_budget() {
        let mut c = EpisodeCache::default();
        c.put(0, episode(100), 250);
        c.put(1, episode(100), 250);
        assert!(c.get(0).is_some()); // 0 is now the most recent
        c.put(2, episode(100), 250);
        assert_eq!(c.bytes, 200);
        assert!(c.get(1).is_none(), "the least recently used goes first");
        assert!(c.get(0).is_some() && c.get(2).is_some());
        // One episode larger than the budget is still kept (the one being used).
        c.put(3, episode(1000), 250);
        assert_eq!(c.entries.len(), 1);
        assert!(c.get(3).is_some());
    }
}
