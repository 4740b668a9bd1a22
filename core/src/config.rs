//! Model, objective and sampling configuration: serde/TOML with `paper` and `tiny` presets.
//!
//! Every field has a default from the paper preset, so a TOML file only names what it
//! changes. Unknown keys are errors (a typo must not silently fall back to a default).

use std::collections::BTreeMap;
use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::error::{ModarError, Result};
use crate::formulation::Formulation;
use crate::stream::{Modality, Stream};

/// Size of one expert stack.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ExpertConfig {
    /// Number of transformer blocks in the stack (0 = head directly on the trunk).
    pub blocks: usize,
    /// Width of the stack; heads = width / head_dim.
    pub width: usize,
}

/// Logit-normal distribution of a flow timestep: tau = sigmoid(N(mu, sigma)).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LogitNormal {
    pub mu: f64,
    pub sigma: f64,
}

/// Expert stacks per stream.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Experts {
    pub tracks: ExpertConfig,
    pub dino: ExpertConfig,
    pub depth: ExpertConfig,
    pub rgb: ExpertConfig,
    pub actions: ExpertConfig,
}

impl Experts {
    pub fn get(&self, stream: Stream) -> ExpertConfig {
        match stream {
            Stream::Modality(Modality::Tracks) => self.tracks,
            Stream::Modality(Modality::Dino) => self.dino,
            Stream::Modality(Modality::Depth) => self.depth,
            Stream::Modality(Modality::Rgb) => self.rgb,
            Stream::Actions => self.actions,
        }
    }
}

/// Per-stream logit-normal timestep distributions.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TauDistributions {
    pub tracks: LogitNormal,
    pub dino: LogitNormal,
    pub depth: LogitNormal,
    pub rgb: LogitNormal,
    pub actions: LogitNormal,
    /// The single distribution used by formulations with one shared timestep (Unified,
    /// Disjoint, Action-only use it for every stream).
    pub shared: LogitNormal,
}

impl TauDistributions {
    pub fn get(&self, stream: Stream) -> LogitNormal {
        match stream {
            Stream::Modality(Modality::Tracks) => self.tracks,
            Stream::Modality(Modality::Dino) => self.dino,
            Stream::Modality(Modality::Depth) => self.depth,
            Stream::Modality(Modality::Rgb) => self.rgb,
            Stream::Actions => self.actions,
        }
    }
}

/// The network's shape.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ModelConfig {
    /// Observation height in pixels (multiple of `patch`).
    pub image_height: usize,
    /// Observation width in pixels (multiple of `patch`).
    pub image_width: usize,
    /// Patch side in pixels; also the DINO feature stride, so the feature grid is the patch grid.
    pub patch: usize,
    /// Future target offsets in control steps (paper: t+8, t+16).
    pub future_times: Vec<usize>,
    /// Action chunk length H in control steps.
    pub horizon: usize,
    /// Action dimensions (two 6-DoF arms + two grippers = 14).
    pub action_dim: usize,
    /// Proprioception dimensions.
    pub proprio_dim: usize,
    /// Number of task labels with a learned embedding.
    pub n_tasks: usize,
    /// Channels of a DINO feature (ViT-S/14: 384).
    pub dino_dim: usize,
    /// Width of the shared trunk.
    pub width: usize,
    /// Blocks of the shared trunk.
    pub depth: usize,
    /// Attention heads of the shared trunk (head_dim = width / heads).
    pub heads: usize,
    pub mlp_ratio: usize,
    /// Channels of one RoPE head split as (time, row, col); sums to the head dim.
    pub rope_split: [usize; 3],
    pub rope_theta: f64,
    /// Predicted future modalities in generation order.
    pub modalities: Vec<Modality>,
    /// Current-frame inputs (the tracks' query grid is added when tracks are predicted).
    pub observation: Vec<Modality>,
    pub experts: Experts,
}

/// The training objective.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ObjectiveConfig {
    pub formulation: Formulation,
    /// Loss weight clamp: 1 / max(1 - tau, delta)^2.
    pub delta: f64,
    /// Maximum context-noise level: tau_ctx ~ U(1 - beta, 1).
    pub context_noise_beta: f64,
    pub tau: TauDistributions,
}

/// The most action chunks a policy may sample per inference (`sampling.action_samples`).
pub const MAX_ACTION_SAMPLES: usize = 64;

/// Sampling defaults.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SamplingConfig {
    /// Euler steps per stream.
    pub steps_per_stream: usize,
    /// Flow time a finished stream is re-embedded at as context (1 = clean).
    pub context_tau: f64,
    /// Action chunks a closed-loop policy samples per inference (independent initial
    /// noises, one batch) and executes the consensus of; 1 = one draw. Left out of the file
    /// while 1, so such configs stay readable by builds from before the field.
    #[serde(skip_serializing_if = "is_one")]
    pub action_samples: usize,
    /// How those chunks become the one executed (with `action_samples` > 1). Left out of
    /// the file while the default.
    #[serde(skip_serializing_if = "is_medoid")]
    pub action_consensus: ActionConsensus,
    /// Control steps a closed-loop policy executes from each chunk before it replans
    /// (1 to `model.horizon`); `None`: the whole chunk. Left out of the file while `None`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub replan_every: Option<usize>,
}

/// How a policy turns several sampled action chunks into the one it executes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ActionConsensus {
    /// The sampled chunk with the least summed distance to the others: a real draw, the
    /// most typical one (outliers never win, timings are not blended).
    #[default]
    Medoid,
    /// The elementwise mean: the posterior mean, which blends draws that disagree (e.g.
    /// on when to press).
    Mean,
}

impl ActionConsensus {
    pub fn name(self) -> &'static str {
        match self {
            Self::Medoid => "medoid",
            Self::Mean => "mean",
        }
    }

    /// Parses a name (`medoid` or `mean`).
    pub fn by_name(name: &str) -> Result<Self> {
        match name {
            "medoid" => Ok(Self::Medoid),
            "mean" => Ok(Self::Mean),
            _ => Err(ModarError::config("sampling.action_consensus", format!("`{name}` is not medoid or mean"))),
        }
    }
}

/// The optimisation recipe (defaults: the paper's, "Implementation details", Optimization).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrainConfig {
    /// Samples per step, split between the labeled and actionless pools by
    /// `labeled_fraction` (all from one pool when the other is empty).
    pub batch_size: usize,
    /// Share of each batch drawn from the action-labeled pool when there is actionless
    /// data too (rounded to whole samples; default 0.5, equal halves). A run on more
    /// actionless data that keeps as many labeled samples per step as an all-labeled run
    /// raises `batch_size` with this, or this alone.
    #[serde(skip_serializing_if = "is_half")]
    pub labeled_fraction: f64,
    /// AdamW peak learning rate.
    pub lr: f64,
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    /// Decoupled weight decay, applied to matrices (rank >= 2) only.
    pub weight_decay: f64,
    /// Global gradient-norm clip (0 = off).
    pub grad_clip: f64,
    /// Linear learning-rate warmup over this many samples, then constant.
    pub warmup_samples: u64,
    /// After `decay_start_samples` samples, anneal the learning rate linearly to zero over
    /// this many (0 = never: the paper's constant rate). `modar train --lr-decay-steps N`
    /// sets both so a run ends annealed, e.g. resumed from a constant-rate checkpoint.
    /// Left out of a written config while 0, so checkpoints trained without it stay
    /// readable by builds that predate it.
    #[serde(skip_serializing_if = "is_zero")]
    pub decay_samples: u64,
    /// Samples seen when the decay starts (with `decay_samples` > 0).
    #[serde(skip_serializing_if = "is_zero")]
    pub decay_start_samples: u64,
    /// Standard deviation of Gaussian noise added to the proprio input of every training
    /// sample, in normalized units (each joint's data standard deviation; 0 = none). An
    /// augmentation, not part of the objective: targets stay clean, so a model cannot
    /// reproduce a chunk from the arm's state alone and has to read the scene (behaviour
    /// cloning's "copycat" shortcut). `modar train --proprio-noise`. Left out of a
    /// written config while 0, like the decay fields.
    #[serde(skip_serializing_if = "is_zero_f64")]
    pub proprio_noise: f64,
    /// EMA decay of the weights used for sampling.
    pub ema_decay: f64,
    /// Ramp the EMA decay as min(decay, (1 + n) / (10 + n)) so a short run's EMA is not
    /// dominated by the random initialisation.
    pub ema_warmup: bool,
    /// Seed of weights, data order and noise.
    pub seed: u64,
    /// Fraction of each task's episodes held out for validation (at least one when a task
    /// has two or more episodes; 0 = none).
    pub val_fraction: f64,
    /// Validation every this many steps (0 = only at checkpoints).
    pub val_every_steps: u64,
    /// Batches per validation.
    pub val_batches: usize,
    /// Checkpoint every this many steps (0 = by wall time only).
    pub checkpoint_every_steps: u64,
    /// Checkpoint every this many seconds of wall time (0 = by steps only).
    pub checkpoint_every_secs: f64,
    /// Periodic checkpoints kept on disk (the best one by validation loss is kept too).
    pub keep_last: usize,
    /// A checkpoint is written at every multiple of this many steps, whatever the other
    /// cadences, and never pruned (0 = none): the checkpoints of a learning curve, which
    /// wall-time checkpoints would miss and `keep_last` would otherwise delete.
    pub keep_every_steps: u64,
}

fn is_medoid(v: &ActionConsensus) -> bool {
    *v == ActionConsensus::Medoid
}

fn is_one(v: &usize) -> bool {
    *v == 1
}

fn is_zero(v: &u64) -> bool {
    *v == 0
}

fn is_zero_f64(v: &f64) -> bool {
    *v == 0.0
}

fn is_half(v: &f64) -> bool {
    *v == 0.5
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self {
            batch_size: 48,
            labeled_fraction: 0.5,
            lr: 1e-4,
            beta1: 0.9,
            beta2: 0.95,
            eps: 1e-8,
            weight_decay: 0.1,
            grad_clip: 1.0,
            warmup_samples: 48_000,
            decay_samples: 0,
            decay_start_samples: 0,
            proprio_noise: 0.0,
            ema_decay: 0.999,
            ema_warmup: true,
            seed: 0,
            val_fraction: 0.1,
            val_every_steps: 500,
            val_batches: 4,
            checkpoint_every_steps: 0,
            checkpoint_every_secs: 300.0,
            keep_last: 3,
            keep_every_steps: 0,
        }
    }
}

/// Everything that defines a model and how it is trained and sampled.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Config {
    /// Preset the file started from (informational).
    pub preset: String,
    pub model: ModelConfig,
    pub objective: ObjectiveConfig,
    pub sampling: SamplingConfig,
    pub train: TrainConfig,
}

fn expert(blocks: usize, width: usize) -> ExpertConfig {
    ExpertConfig { blocks, width }
}

fn ln(mu: f64, sigma: f64) -> LogitNormal {
    LogitNormal { mu, sigma }
}

impl Default for ModelConfig {
    /// The paper's configuration (section "Implementation details").
    fn default() -> Self {
        Self {
            image_height: 168,
            image_width: 224,
            patch: 14,
            future_times: vec![8, 16],
            horizon: 16,
            action_dim: 14,
            proprio_dim: 14,
            n_tasks: 8,
            dino_dim: 384,
            width: 384,
            depth: 6,
            heads: 6,
            mlp_ratio: 4,
            rope_split: [16, 24, 24],
            rope_theta: 1e4,
            modalities: Modality::ALL.to_vec(),
            observation: vec![Modality::Rgb, Modality::Depth, Modality::Dino],
            experts: Experts {
                tracks: expert(1, 128),
                dino: expert(2, 384),
                depth: expert(2, 384),
                rgb: expert(2, 384),
                actions: expert(2, 128),
            },
        }
    }
}

impl Default for ObjectiveConfig {
    fn default() -> Self {
        Self {
            formulation: Formulation::ModAr,
            delta: 0.05,
            context_noise_beta: 0.5,
            tau: TauDistributions {
                tracks: ln(0.0, 1.0),
                dino: ln(-2.0, 1.0),
                depth: ln(-1.0, 1.6),
                rgb: ln(-1.0, 1.0),
                actions: ln(-1.0, 1.0),
                shared: ln(-1.0, 1.0),
            },
        }
    }
}

impl Default for SamplingConfig {
    fn default() -> Self {
        Self {
            steps_per_stream: 8,
            context_tau: 1.0,
            action_samples: 1,
            action_consensus: ActionConsensus::Medoid,
            replan_every: None,
        }
    }
}

impl Default for Config {
    fn default() -> Self {
        Self::paper()
    }
}

/// Names of the built-in presets.
pub const PRESETS: [&str; 2] = ["paper", "tiny"];

impl Config {
    /// The paper's configuration: 168x224 observation, 6x384 trunk, paper experts.
    pub fn paper() -> Self {
        Self {
            preset: "paper".into(),
            model: ModelConfig::default(),
            objective: ObjectiveConfig::default(),
            sampling: SamplingConfig::default(),
            train: TrainConfig::default(),
        }
    }

    /// The paper's structure (all streams, experts, masks) at a size that trains on a
    /// 2-core CPU: 56x56 observation (4x4 patch grid), a 3x128 trunk, one-block experts
    /// (two for actions) at widths 128 (dino, depth, rgb) and 64 (tracks, actions).
    pub fn tiny() -> Self {
        let mut cfg = Self::paper();
        cfg.preset = "tiny".into();
        let m = &mut cfg.model;
        m.image_height = 56;
        m.image_width = 56;
        m.width = 128;
        m.depth = 3;
        m.heads = 2;
        m.mlp_ratio = 4;
        m.experts = Experts {
            tracks: expert(1, 64),
            dino: expert(1, 128),
            depth: expert(1, 128),
            rgb: expert(1, 128),
            actions: expert(2, 64),
        };
        // A CPU-sized recipe: smaller batches, a shorter warmup and a higher peak rate
        // (docs/architecture.md); everything else is the paper's.
        let t = &mut cfg.train;
        t.batch_size = 16;
        t.lr = 3e-4;
        t.warmup_samples = 3_200;
        t.val_every_steps = 200;
        cfg
    }

    /// A preset by name.
    pub fn preset(name: &str) -> Result<Self> {
        match name {
            "paper" => Ok(Self::paper()),
            "tiny" => Ok(Self::tiny()),
            _ => Err(ModarError::Unknown { kind: "preset", name: name.into(), expected: PRESETS.join(", ") }),
        }
    }

    /// Parses TOML text. Keys left out take the value of the file's `preset`
    /// (default `paper`).
    pub fn from_toml_str(text: &str) -> Result<Self> {
        let value: toml::Table =
            text.parse().map_err(|e: toml::de::Error| ModarError::config("toml", e.to_string()))?;
        let preset = match value.get("preset") {
            Some(toml::Value::String(s)) => s.clone(),
            Some(_) => return Err(ModarError::config("preset", "must be a string")),
            None => "paper".into(),
        };
        let mut merged =
            toml::Table::try_from(Self::preset(&preset)?).map_err(|e| ModarError::config("preset", e.to_string()))?;
        merge_tables(&mut merged, value);
        let cfg: Config = toml::Value::Table(merged)
            .try_into()
            .map_err(|e: toml::de::Error| ModarError::config("toml", e.message().to_string()))?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// Reads and validates a TOML config file; errors name the file.
    pub fn from_toml_file(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| ModarError::ConfigFile { path: path.to_path_buf(), reason: e.to_string() })?;
        Self::from_toml_str(&text)
            .map_err(|e| ModarError::ConfigFile { path: path.to_path_buf(), reason: e.to_string() })
    }

    /// The config as TOML text.
    pub fn to_toml_string(&self) -> Result<String> {
        toml::to_string_pretty(self).map_err(|e| ModarError::config("toml", e.to_string()))
    }

    /// Replaces the predicted modalities (and their order).
    pub fn with_modalities(mut self, modalities: Vec<Modality>) -> Result<Self> {
        self.model.modalities = modalities;
        self.validate()?;
        Ok(self)
    }

    /// Checks every invariant the network relies on; the error names the field.
    pub fn validate(&self) -> Result<()> {
        let m = &self.model;
        let positive = [
            ("model.image_height", m.image_height),
            ("model.image_width", m.image_width),
            ("model.patch", m.patch),
            ("model.horizon", m.horizon),
            ("model.action_dim", m.action_dim),
            ("model.proprio_dim", m.proprio_dim),
            ("model.n_tasks", m.n_tasks),
            ("model.dino_dim", m.dino_dim),
            ("model.width", m.width),
            ("model.heads", m.heads),
            ("model.mlp_ratio", m.mlp_ratio),
            ("sampling.steps_per_stream", self.sampling.steps_per_stream),
        ];
        for (field, v) in positive {
            if v == 0 {
                return Err(ModarError::config(field, "must be at least 1"));
            }
        }
        for (field, v) in [("model.image_height", m.image_height), ("model.image_width", m.image_width)] {
            if v % m.patch != 0 {
                return Err(ModarError::config(field, format!("{v} is not a multiple of the patch size {}", m.patch)));
            }
        }
        if !m.width.is_multiple_of(m.heads) {
            return Err(ModarError::config(
                "model.width",
                format!("width {} is not divisible by heads {}", m.width, m.heads),
            ));
        }
        let head_dim = m.width / m.heads;
        let rope: usize = m.rope_split.iter().sum();
        if rope != head_dim || m.rope_split.iter().any(|c| c % 2 != 0) {
            return Err(ModarError::config(
                "model.rope_split",
                format!("{:?} must be even channel counts summing to the head dim {head_dim}", m.rope_split),
            ));
        }
        if m.future_times.is_empty() || m.future_times.windows(2).any(|w| w[0] >= w[1]) || m.future_times[0] == 0 {
            return Err(ModarError::config(
                "model.future_times",
                format!("{:?} must be positive and strictly increasing", m.future_times),
            ));
        }
        check_unique("model.modalities", &m.modalities)?;
        check_unique("model.observation", &m.observation)?;
        if m.observation.contains(&Modality::Tracks) {
            return Err(ModarError::config(
                "model.observation",
                "tracks have no current-frame input (their query grid is added automatically)",
            ));
        }
        for stream in self.streams() {
            let e = m.experts.get(stream);
            if e.width == 0 || !e.width.is_multiple_of(head_dim) {
                return Err(ModarError::config(
                    format!("model.experts.{stream}.width"),
                    format!("{} must be a positive multiple of the head dim {head_dim}", e.width),
                ));
            }
        }
        let o = &self.objective;
        if !(o.delta > 0.0 && o.delta <= 1.0) {
            return Err(ModarError::config("objective.delta", format!("{} must be in (0, 1]", o.delta)));
        }
        if !(0.0..=1.0).contains(&o.context_noise_beta) {
            return Err(ModarError::config(
                "objective.context_noise_beta",
                format!("{} must be in [0, 1]", o.context_noise_beta),
            ));
        }
        let taus = [
            ("tracks", o.tau.tracks),
            ("dino", o.tau.dino),
            ("depth", o.tau.depth),
            ("rgb", o.tau.rgb),
            ("actions", o.tau.actions),
            ("shared", o.tau.shared),
        ];
        for (name, d) in taus {
            if !(d.sigma > 0.0 && d.sigma.is_finite() && d.mu.is_finite()) {
                return Err(ModarError::config(
                    format!("objective.tau.{name}"),
                    format!("needs a finite mu and sigma > 0, got mu={} sigma={}", d.mu, d.sigma),
                ));
            }
        }
        let t = &self.train;
        if t.batch_size == 0 {
            return Err(ModarError::config("train.batch_size", "must be at least 1"));
        }
        let unit = [("train.beta1", t.beta1), ("train.beta2", t.beta2), ("train.ema_decay", t.ema_decay)];
        for (field, v) in unit {
            if !(0.0..1.0).contains(&v) {
                return Err(ModarError::config(field, format!("{v} must be in [0, 1)")));
            }
        }
        let non_negative = [
            ("train.lr", t.lr),
            ("train.eps", t.eps),
            ("train.weight_decay", t.weight_decay),
            ("train.grad_clip", t.grad_clip),
            ("train.checkpoint_every_secs", t.checkpoint_every_secs),
            ("train.proprio_noise", t.proprio_noise),
        ];
        for (field, v) in non_negative {
            if !(v >= 0.0 && v.is_finite()) {
                return Err(ModarError::config(field, format!("{v} must be finite and >= 0")));
            }
        }
        if !(0.0..=1.0).contains(&t.labeled_fraction) {
            return Err(ModarError::config(
                "train.labeled_fraction",
                format!("{} must be in [0, 1] (the share of each batch with actions)", t.labeled_fraction),
            ));
        }
        if !(0.0..1.0).contains(&t.val_fraction) {
            return Err(ModarError::config("train.val_fraction", format!("{} must be in [0, 1)", t.val_fraction)));
        }
        if t.checkpoint_every_steps == 0 && t.checkpoint_every_secs == 0.0 {
            return Err(ModarError::config(
                "train.checkpoint_every_steps",
                "checkpoint_every_steps and checkpoint_every_secs cannot both be 0",
            ));
        }
        if t.keep_last == 0 {
            return Err(ModarError::config("train.keep_last", "must keep at least 1 checkpoint"));
        }
        if !(0.0..=1.0).contains(&self.sampling.context_tau) {
            return Err(ModarError::config("sampling.context_tau", "must be in [0, 1]"));
        }
        if let Some(n) = self.sampling.replan_every
            && !(1..=m.horizon).contains(&n)
        {
            return Err(ModarError::config(
                "sampling.replan_every",
                format!("must be 1 to {} (model.horizon)", m.horizon),
            ));
        }
        if !(1..=MAX_ACTION_SAMPLES).contains(&self.sampling.action_samples) {
            return Err(ModarError::config("sampling.action_samples", format!("must be 1 to {MAX_ACTION_SAMPLES}")));
        }
        if o.formulation != Formulation::ActionOnly && m.modalities.is_empty() {
            return Err(ModarError::config(
                "model.modalities",
                format!("formulation {} needs at least one predicted modality", o.formulation.name()),
            ));
        }
        Ok(())
    }

    /// Output streams in generation order: the formulation's modalities, then actions.
    pub fn streams(&self) -> Vec<Stream> {
        self.modalities().into_iter().map(Stream::Modality).chain([Stream::Actions]).collect()
    }

    /// Predicted modalities (none for Action-only).
    pub fn modalities(&self) -> Vec<Modality> {
        if self.objective.formulation == Formulation::ActionOnly { Vec::new() } else { self.model.modalities.clone() }
    }
}

fn check_unique(field: &str, list: &[Modality]) -> Result<()> {
    let mut seen = BTreeMap::new();
    for m in list {
        if seen.insert(*m, ()).is_some() {
            return Err(ModarError::config(field, format!("`{m}` is listed twice")));
        }
    }
    Ok(())
}

/// Recursively overlays `over` onto `base` (tables merge, other values replace).
fn merge_tables(base: &mut toml::Table, over: toml::Table) {
    for (key, value) in over {
        match (base.get_mut(&key), value) {
            (Some(toml::Value::Table(b)), toml::Value::Table(o)) => merge_tables(b, o),
            (_, v) => {
                base.insert(key, v);
            }
        }
    }
}

impl ModelConfig {
    /// Whether the model reads modality `m` at all: as an input or as a predicted target.
    pub fn reads(&self, m: Modality) -> bool {
        self.observation.contains(&m) || self.modalities.contains(&m)
    }
    /// Patch grid rows.
    pub fn grid_rows(&self) -> usize {
        self.image_height / self.patch
    }
    /// Patch grid columns.
    pub fn grid_cols(&self) -> usize {
        self.image_width / self.patch
    }
    /// Patches per frame (= track queries = DINO features per frame).
    pub fn patches(&self) -> usize {
        self.grid_rows() * self.grid_cols()
    }
    pub fn head_dim(&self) -> usize {
        self.width / self.heads
    }
    /// Channels of one token of `stream` before the input projection.
    pub fn token_dim(&self, stream: Stream) -> usize {
        match stream {
            Stream::Modality(Modality::Rgb) => 3 * self.patch * self.patch,
            Stream::Modality(Modality::Depth) => self.patch * self.patch,
            Stream::Modality(Modality::Dino) => self.dino_dim,
            Stream::Modality(Modality::Tracks) => 3,
            Stream::Actions => self.action_dim,
        }
    }
    /// Tokens of one copy (all future times) of `stream`.
    ///
    /// ```
    /// use modar_core::{Config, Modality, Stream};
    ///
    /// let m = Config::paper().model; // 168x224 images in 14x14 patches, futures t+8 and t+16
    /// assert_eq!(m.patches(), 12 * 16);
    /// assert_eq!(m.stream_tokens(Stream::Modality(Modality::Rgb)), 2 * 192);
    /// assert_eq!(m.token_dim(Stream::Modality(Modality::Rgb)), 3 * 14 * 14);
    /// assert_eq!(m.token_dim(Stream::Modality(Modality::Tracks)), 3); // dx, dy, visibility
    /// // The action chunk: 16 steps of the 14 joints of two arms, one token per step.
    /// assert_eq!((m.stream_tokens(Stream::Actions), m.token_dim(Stream::Actions)), (16, 14));
    /// ```
    pub fn stream_tokens(&self, stream: Stream) -> usize {
        match stream {
            Stream::Actions => self.horizon,
            Stream::Modality(_) => self.patches() * self.future_times.len(),
        }
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn presets_validate_and_round_trip_through_toml() {
        for name in PRESETS {
            let cfg = Config::preset(name).unwrap();
            cfg.validate().unwrap();
            let text = cfg.to_toml_string().unwrap();
            assert_eq!(Config::from_toml_str(&text).unwrap(), cfg);
            // No decay: the fields are left out, as in configs written before them.
            assert!(!text.contains("decay_samples") && !text.contains("proprio_noise"), "{text}");
            assert!(!text.contains("action_samples") && !text.contains("replan_every"), "{text}");
        }
        let mut cfg = Config::tiny();
        (cfg.train.decay_start_samples, cfg.train.decay_samples) = (1600, 320);
        cfg.train.proprio_noise = 0.25;
        cfg.sampling.action_samples = 8;
        cfg.sampling.action_consensus = ActionConsensus::Mean;
        cfg.sampling.replan_every = Some(8);
        let text = cfg.to_toml_string().unwrap();
        assert!(text.contains("decay_start_samples = 1600") && text.contains("decay_samples = 320"), "{text}");
        assert!(text.contains("proprio_noise = 0.25") && text.contains("action_samples = 8"), "{text}");
        assert!(text.contains("action_consensus = \"mean\"") && text.contains("replan_every = 8"), "{text}");
        assert_eq!(Config::from_toml_str(&text).unwrap(), cfg);
        for bad in [0, 17] {
            cfg.sampling.replan_every = Some(bad);
            let e = cfg.validate().unwrap_err().to_string();
            assert!(e.contains("sampling.replan_every") && e.contains("1 to 16"), "{bad}: {e}");
        }
        cfg.sampling.replan_every = None;
        for bad in [0, 65] {
            cfg.sampling.action_samples = bad;
            let e = cfg.validate().unwrap_err().to_string();
            assert!(e.contains("sampling.action_samples") && e.contains("1 to 64"), "{bad}: {e}");
        }
    }

    #[test]
    fn shipped_configs_load_and_keep_the_tiny_token_grid() {
        let dir = Path::new(env!("MODAR_ROOT")).join("configs");
        let mut n = 0;
        for entry in std::fs::read_dir(&dir).unwrap() {
            let path = entry.unwrap().path();
            if path.extension().is_some_and(|e| e == "toml") {
                let cfg = Config::from_toml_file(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
                // Every shipped recipe is the tiny trunk on a 4x4 patch grid, so the results
                // compare them at the same token count; aloha-p14 is the one finer grid,
                // ALOHA's test of the observation (8x8).
                let grid = if path.ends_with("aloha-p14.toml") { (8, 8) } else { (4, 4) };
                assert_eq!((cfg.model.grid_rows(), cfg.model.grid_cols()), grid, "{}", path.display());
                n += 1;
            }
        }
        assert!(n >= 4, "found {n} configs in {}", dir.display());
        let hi = Config::from_toml_file(&dir.join("tiny-sim-112.toml")).unwrap();
        assert_eq!((hi.model.image_height, hi.model.patch), (112, 28));
    }

    #[test]
    fn partial_toml_overlays_the_named_preset() {
        let cfg = Config::from_toml_str("preset = \"tiny\"\n[model]\ndepth = 1\nmodalities = [\"dino\"]\n").unwrap();
        assert_eq!(cfg.model.depth, 1);
        assert_eq!(cfg.model.width, Config::tiny().model.width);
        assert_eq!(cfg.model.modalities, vec![Modality::Dino]);
    }

    fn err(text: &str) -> String {
        Config::from_toml_str(text).unwrap_err().to_string()
    }

    #[test]
    fn bad_configs_say_what_is_wrong() {
        assert!(
            err("[model]\nmodalities = [\"lidar\"]").contains("lidar"),
            "{}",
            err("[model]\nmodalities = [\"lidar\"]")
        );
        assert!(err("[model]\nheads = 5").contains("not divisible by heads 5"));
        assert!(err("[sampling]\nsteps_per_stream = 0").contains("sampling.steps_per_stream"));
        assert!(err("[model]\nimage_height = 100").contains("not a multiple of the patch size"));
        assert!(err("[model]\nmodalities = [\"rgb\", \"rgb\"]").contains("listed twice"));
        assert!(err("[model]\nwidht = 3").contains("widht"));
        assert!(err("preset = \"huge\"").contains("unknown preset `huge`"));
        assert!(err("[objective.tau.dino]\nmu = 0.0\nsigma = -1.0").contains("objective.tau.dino"));
        assert!(err("[model.experts.tracks]\nblocks = 1\nwidth = 100").contains("model.experts.tracks.width"));
        assert!(err("[objective]\nformulation = \"magic\"").contains("magic"));
        assert!(err("[train]\nlabeled_fraction = 1.5").contains("train.labeled_fraction"));
        // The default share is left out of a written config, another one kept.
        let mut cfg = Config::tiny();
        assert!(!cfg.to_toml_string().unwrap().contains("labeled_fraction"));
        cfg.train.labeled_fraction = 0.75;
        let back = Config::from_toml_str(&cfg.to_toml_string().unwrap()).unwrap();
        assert_eq!(back.train.labeled_fraction, 0.75);
    }

    #[test]
    fn modality_list_parses_in_order_and_rejects_unknown_names() {
        assert_eq!(Modality::parse_list("depth,tracks").unwrap(), vec![Modality::Depth, Modality::Tracks]);
        let e = Modality::parse_list("tracks,sound").unwrap_err().to_string();
        assert!(e.contains("unknown modality `sound`"), "{e}");
    }
}
