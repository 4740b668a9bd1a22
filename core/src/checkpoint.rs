//! Checkpoints as safetensors files.
//!
//! Tensors: `weights/<name>` (the trained weights), and for training checkpoints also
//! `ema/<name>`, `adam_m/<name>` and `adam_v/<name>` (AdamW's moments). The header's
//! metadata holds `modar.format`, the config as TOML (`config`), the normalisation
//! statistics as JSON (`stats`), the task names in id order (`tasks`) and the training
//! state as JSON (`state`: step, AdamW step, seed, ...). Training draws all randomness
//! of a step from (seed, step), so the state *is* the RNG state.
//!
//! Files are written atomically: the bytes go to `<file>.tmp`, are synced, and the temp
//! file is renamed over the target, so a reader (or a crash) never sees a partial file.

use std::borrow::Cow;
use std::collections::{BTreeMap, HashMap};
use std::io::Write;
use std::path::{Path, PathBuf};

use candle_core::{Device, Tensor};
use safetensors::{Dtype, SafeTensors, View};
use serde::{Deserialize, Serialize};

use crate::config::Config;
use crate::data::episode::CameraInfo;
use crate::error::{ModarError, Result};
use crate::model::NormStats;
use crate::model::Wam;
use crate::nn::params::Params;

/// Version of the checkpoint layout.
pub const CHECKPOINT_FORMAT: u32 = 1;

/// Where training stood when the checkpoint was written.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainState {
    /// Optimizer steps taken.
    pub step: u64,
    /// AdamW's bias-correction step count.
    pub adam_step: u64,
    /// The run's seed (weights, data order and per-step noise derive from it).
    pub seed: u64,
    /// Training samples seen.
    pub samples_seen: u64,
    /// Best validation loss so far (EMA weights).
    pub best_val_loss: Option<f64>,
    /// Wall time spent training, summed over resumed runs.
    pub train_secs: f64,
    /// The checkpoints a fine-tuned run started from (`modar train --init`), the one it
    /// was initialised from last, its own source before it, and so on; empty for a run
    /// trained from scratch (and then left out of the file, so builds before the field
    /// read it).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub init_from: Vec<InitSource>,
}

impl TrainState {
    /// A run at step 0 seeded `seed`, started from `init_from` (empty: from scratch).
    pub fn start(seed: u64, init_from: Vec<InitSource>) -> Self {
        Self { step: 0, adam_step: 0, seed, samples_seen: 0, best_val_loss: None, train_secs: 0.0, init_from }
    }
}

/// A checkpoint a run was initialised from, as it stood then.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct InitSource {
    /// The file as given to `--init`.
    pub path: String,
    /// Its optimizer steps, samples seen and training seconds.
    pub step: u64,
    pub samples_seen: u64,
    pub train_secs: f64,
    /// Its observation `[height, width, patch side]`, where it differs from the run's
    /// (patch weights resampled, or loaded into another patch grid); absent otherwise.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub observation: Option<[usize; 3]>,
}

/// Named tensors of one kind, sorted by name.
pub type TensorSet = BTreeMap<String, Tensor>;

/// A checkpoint in memory.
#[derive(Debug, Clone)]
pub struct Checkpoint {
    pub config: Config,
    pub stats: Option<NormStats>,
    /// Task names; a task's id is its index.
    pub tasks: Vec<String>,
    /// The camera every training episode was seen through, when they agree (a closed-loop
    /// evaluation renders through the same one); `None` for mixed or camera-less data and
    /// for checkpoints written before it was recorded.
    pub camera: Option<CameraInfo>,
    /// Names of the action (and proprio) dimensions, from the training episodes when they
    /// agree; `None` for mixed data and older checkpoints.
    pub joint_names: Option<Vec<String>>,
    pub state: TrainState,
    pub weights: TensorSet,
    /// EMA weights (training checkpoints).
    pub ema: Option<TensorSet>,
    /// AdamW first and second moments (training checkpoints).
    pub adam: Option<(TensorSet, TensorSet)>,
}

/// Which weights to build a model from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum WeightSet {
    /// The EMA weights where the checkpoint has them (the default for sampling).
    Ema,
    /// The raw trained weights.
    Raw,
}

struct F32Bytes {
    shape: Vec<usize>,
    bytes: Vec<u8>,
}

impl View for &F32Bytes {
    fn dtype(&self) -> Dtype {
        Dtype::F32
    }
    fn shape(&self) -> &[usize] {
        &self.shape
    }
    fn data(&self) -> Cow<'_, [u8]> {
        Cow::Borrowed(&self.bytes)
    }
    fn data_len(&self) -> usize {
        self.bytes.len()
    }
}

fn to_bytes(t: &Tensor) -> Result<F32Bytes> {
    let values = t.flatten_all()?.to_vec1::<f32>()?;
    let mut bytes = Vec::with_capacity(values.len() * 4);
    for v in values {
        bytes.extend_from_slice(&v.to_le_bytes());
    }
    Ok(F32Bytes { shape: t.dims().to_vec(), bytes })
}

const PREFIXES: [&str; 4] = ["weights/", "ema/", "adam_m/", "adam_v/"];

impl Checkpoint {
    fn err(path: &Path, reason: impl std::fmt::Display) -> ModarError {
        ModarError::Checkpoint { path: path.to_path_buf(), reason: reason.to_string() }
    }

    /// The file's bytes.
    pub fn to_bytes(&self) -> Result<Vec<u8>> {
        let mut sets: Vec<(&str, &TensorSet)> = vec![("weights/", &self.weights)];
        if let Some(e) = &self.ema {
            sets.push(("ema/", e));
        }
        if let Some((m, v)) = &self.adam {
            sets.push(("adam_m/", m));
            sets.push(("adam_v/", v));
        }
        let mut data = Vec::new();
        for (prefix, set) in sets {
            for (name, t) in set {
                data.push((format!("{prefix}{name}"), to_bytes(t)?));
            }
        }
        let mut meta = HashMap::new();
        meta.insert("modar.format".to_string(), CHECKPOINT_FORMAT.to_string());
        meta.insert("config".to_string(), self.config.to_toml_string()?);
        meta.insert("tasks".to_string(), json(&self.tasks)?);
        meta.insert("state".to_string(), json(&self.state)?);
        if let Some(s) = &self.stats {
            meta.insert("stats".to_string(), json(s)?);
        }
        if let Some(c) = &self.camera {
            meta.insert("camera".to_string(), json(c)?);
        }
        if let Some(j) = &self.joint_names {
            meta.insert("joint_names".to_string(), json(j)?);
        }
        safetensors::serialize(data.iter().map(|(n, b)| (n.as_str(), b)), Some(meta))
            .map_err(|e| ModarError::Batch(format!("serialising a checkpoint: {e}")))
    }

    /// Writes the checkpoint atomically (temp file, fsync, rename).
    pub fn save(&self, path: &Path) -> Result<()> {
        write_atomic(path, &self.to_bytes()?)
    }

    /// Reads and validates a checkpoint; errors name the file.
    pub fn load(path: &Path) -> Result<Self> {
        let bytes = std::fs::read(path).map_err(|e| Self::err(path, e))?;
        Self::from_bytes(&bytes, path)
    }

    /// Parses checkpoint bytes; `path` names the source in errors.
    pub fn from_bytes(bytes: &[u8], path: &Path) -> Result<Self> {
        let bad = |reason: String| Self::err(path, reason);
        let st = SafeTensors::deserialize(bytes).map_err(|e| bad(format!("not a safetensors file: {e}")))?;
        let (_, header) = SafeTensors::read_metadata(bytes).map_err(|e| bad(format!("not a safetensors file: {e}")))?;
        let meta = header.metadata().clone().unwrap_or_default();
        let get = |key: &str| meta.get(key).ok_or_else(|| bad(format!("no `{key}` in the header metadata")));
        let format = get("modar.format")?;
        if format != &CHECKPOINT_FORMAT.to_string() {
            return Err(bad(format!("checkpoint format {format} (this build reads {CHECKPOINT_FORMAT})")));
        }
        let config = Config::from_toml_str(get("config")?).map_err(|e| bad(format!("embedded config: {e}")))?;
        let tasks: Vec<String> =
            serde_json::from_str(get("tasks")?).map_err(|e| bad(format!("embedded task list: {e}")))?;
        let state: TrainState =
            serde_json::from_str(get("state")?).map_err(|e| bad(format!("embedded training state: {e}")))?;
        let stats = match meta.get("stats") {
            Some(s) => Some(serde_json::from_str(s).map_err(|e| bad(format!("embedded statistics: {e}")))?),
            None => None,
        };
        let camera = match meta.get("camera") {
            Some(s) => Some(serde_json::from_str(s).map_err(|e| bad(format!("embedded camera: {e}")))?),
            None => None,
        };
        let joint_names: Option<Vec<String>> = match meta.get("joint_names") {
            Some(s) => Some(serde_json::from_str(s).map_err(|e| bad(format!("embedded joint names: {e}")))?),
            None => None,
        };
        if let Some(j) = &joint_names
            && j.len() != config.model.action_dim
        {
            return Err(bad(format!("{} joint names for model.action_dim = {}", j.len(), config.model.action_dim)));
        }
        let mut sets: [TensorSet; 4] = Default::default();
        for (name, view) in st.iter() {
            let Some(k) = PREFIXES.iter().position(|p| name.starts_with(p)) else {
                return Err(bad(format!("unexpected tensor `{name}`")));
            };
            if view.dtype() != Dtype::F32 {
                return Err(bad(format!("tensor `{name}` is {:?}, expected F32", view.dtype())));
            }
            let values: Vec<f32> =
                view.data().chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect();
            let t = Tensor::from_vec(values, view.shape(), &Device::Cpu)?;
            sets[k].insert(name[PREFIXES[k].len()..].to_string(), t);
        }
        let [weights, ema, m, v] = sets;
        if weights.is_empty() {
            return Err(bad("no `weights/` tensors".into()));
        }
        let ema = (!ema.is_empty()).then_some(ema);
        let adam = match (m.is_empty(), v.is_empty()) {
            (true, true) => None,
            (false, false) => Some((m, v)),
            _ => return Err(bad("has only one of the AdamW moments".into())),
        };
        Ok(Self { config, stats, tasks, camera, joint_names, state, weights, ema, adam })
    }

    /// The model with the chosen weights, on `device`, with the checkpoint's
    /// normalisation; `path` names the file in errors.
    pub fn model(&self, which: WeightSet, path: &Path, device: &Device) -> Result<Wam> {
        self.model_as(&self.config, which, path, device)
    }

    /// [`Checkpoint::model`] under another config of the same shapes (e.g. sampling with
    /// another formulation or number of steps, or the modalities in another order); a
    /// shape mismatch names the tensor. A config predicting a subset of the checkpoint's
    /// modalities gets a model without the dropped modalities' parameters (an ablation:
    /// later streams then see no context from them).
    pub fn model_as(&self, config: &Config, which: WeightSet, path: &Path, device: &Device) -> Result<Wam> {
        let set = match (which, &self.ema) {
            (WeightSet::Ema, Some(e)) => e,
            _ => &self.weights,
        };
        let mut model = Wam::new(config, self.state.seed, device)?;
        let (ours, theirs) = (&config.model.modalities, &self.config.model.modalities);
        let subset = ours.len() < theirs.len() && ours.iter().all(|m| theirs.contains(m));
        let filtered: TensorSet;
        let set = if subset {
            let names: std::collections::BTreeSet<String> = model.params().vars().into_iter().map(|v| v.0).collect();
            filtered = set.iter().filter(|(k, _)| names.contains(*k)).map(|(k, v)| (k.clone(), v.clone())).collect();
            &filtered
        } else {
            set
        };
        load_params(model.params(), set, path, "weights")?;
        model.set_stats(self.stats.as_ref())?;
        Ok(model)
    }

    /// The same checkpoint without training state (EMA weights as `weights`, no moments):
    /// what sampling needs, a quarter of the size.
    pub fn for_inference(&self) -> Self {
        Self {
            weights: self.ema.clone().unwrap_or_else(|| self.weights.clone()),
            ema: None,
            adam: None,
            ..self.clone()
        }
    }
}

/// Copies `set` into the variables of `params`: every variable must be present with its
/// shape, and the set may hold nothing else.
pub fn load_params(params: &Params, set: &TensorSet, path: &Path, what: &str) -> Result<()> {
    let bad = |reason: String| ModarError::Checkpoint { path: path.to_path_buf(), reason };
    let vars = params.vars();
    for (name, var) in &vars {
        let t = set.get(name).ok_or_else(|| bad(format!("has no tensor `{what}/{name}` that the model needs")))?;
        if t.dims() != var.dims() {
            return Err(bad(format!(
                "tensor `{what}/{name}` has shape {:?} in the file but {:?} in the model (a checkpoint of a different config?)",
                t.dims(),
                var.dims()
            )));
        }
        var.set(&t.to_device(var.device())?)?;
    }
    if set.len() != vars.len() {
        let extra: Vec<&String> = set.keys().filter(|k| !vars.iter().any(|(n, _)| n == *k)).take(3).collect();
        return Err(bad(format!("has tensors the model does not: {extra:?} (a checkpoint of a different config?)")));
    }
    Ok(())
}

/// The temporary name `path` is written under before the rename.
pub fn temp_path(path: &Path) -> PathBuf {
    let mut name = path.file_name().unwrap_or_default().to_os_string();
    name.push(".tmp");
    path.with_file_name(name)
}

/// Writes `bytes` to `path` so that `path` is always either the old or the new file.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let io = |e: std::io::Error| ModarError::Checkpoint { path: path.to_path_buf(), reason: e.to_string() };
    let tmp = temp_path(path);
    let written = std::fs::File::create(&tmp).and_then(|mut f| {
        f.write_all(bytes)?;
        f.sync_all()
    });
    if let Err(e) = written {
        // A full disk: give back what the partial file took (the old file is untouched).
        let _ = std::fs::remove_file(&tmp);
        return Err(io(e));
    }
    std::fs::rename(&tmp, path).map_err(io)?;
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        // Persist the rename itself; not every filesystem lets a directory be synced.
        if let Ok(d) = std::fs::File::open(dir) {
            let _ = d.sync_all();
        }
    }
    Ok(())
}

fn json<T: Serialize>(v: &T) -> Result<String> {
    serde_json::to_string(v).map_err(|e| ModarError::Batch(format!("serialising checkpoint metadata: {e}")))
}
