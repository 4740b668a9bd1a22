//! The app's service layer: what the command line and the workbench both do, with plain
//! types and no clap. The CLI's argument structs convert into these ([`ModelSpec`],
//! [`RunSpec`], [`Sink`]); the workbench builds them directly.
//!
//! - [`load_model`]: a checkpoint's EMA weights, or a preset/config at random init.
//! - [`rerun`]: Rerun recordings (file, spawned viewer, running viewer), one inspection
//!   logged into one, and the workbench's hand-over of a run.
//! - [`rollout`]: closed-loop rollouts logged to Rerun (`modar sim eval --save`).
//! - [`synthetic`]: generated episode files for pipelines and tests.

pub mod dino;
pub mod rerun;
pub mod rollout;
pub mod serve;
pub mod synthetic;
pub mod video;
pub mod viser;

use std::path::PathBuf;

use anyhow::{Context, Result};
use modar_core::checkpoint::{Checkpoint, WeightSet};
use modar_core::device::{DeviceChoice, Precision};
use modar_core::{Config, Formulation, Modality, Wam};

pub use self::rerun::{ObservationSpec, RunSpec, SamplingSpec, Sink};

/// Which model: a checkpoint, a preset or a TOML config, optionally with another
/// formulation or another list of predicted modalities.
#[derive(Debug, Clone, PartialEq)]
pub struct ModelSpec {
    /// A checkpoint from `modar train` (its config, EMA weights and statistics).
    pub checkpoint: Option<PathBuf>,
    /// Built-in preset when there is neither checkpoint nor config: paper or tiny.
    pub preset: String,
    /// A TOML config file (keys not given take the file's `preset`).
    pub config: Option<PathBuf>,
    /// Predicted modalities in generation order (`None`: the model's own).
    pub modalities: Option<Vec<Modality>>,
    /// `None`: the model's own.
    pub formulation: Option<Formulation>,
    /// Where the model runs (`auto`: the first CUDA GPU of a CUDA build, else the CPU).
    pub device: DeviceChoice,
    /// Activations in f32 or bf16 (mixed precision).
    pub precision: Precision,
}

impl ModelSpec {
    /// A checkpoint (or, without one, random init of `preset`).
    pub fn new(checkpoint: Option<PathBuf>, preset: &str) -> Self {
        Self {
            checkpoint,
            preset: preset.to_string(),
            config: None,
            modalities: None,
            formulation: None,
            device: DeviceChoice::Auto,
            precision: Precision::F32,
        }
    }

    pub fn with_formulation(mut self, formulation: Option<Formulation>) -> Self {
        self.formulation = formulation;
        self
    }

    pub fn with_device(mut self, device: DeviceChoice) -> Self {
        self.device = device;
        self
    }

    pub fn with_precision(mut self, precision: Precision) -> Self {
        self.precision = precision;
        self
    }

    pub fn with_modalities(mut self, modalities: Option<Vec<Modality>>) -> Self {
        self.modalities = modalities;
        self
    }

    /// The config without weights: the config file's or the preset's, with the overrides.
    pub fn config(&self) -> Result<Config> {
        let cfg = match &self.config {
            Some(path) => Config::from_toml_file(path)?,
            None => Config::preset(&self.preset)?,
        };
        self.overrides(cfg)
    }

    fn overrides(&self, mut cfg: Config) -> Result<Config> {
        if let Some(list) = &self.modalities {
            cfg = cfg.with_modalities(list.clone()).context("the modalities asked for")?;
        }
        if let Some(f) = self.formulation {
            cfg.objective.formulation = f;
            cfg.validate().context("the formulation asked for")?;
        }
        Ok(cfg)
    }
}

/// A model and its task names: the checkpoint's EMA weights, else random init (seed 0).
pub fn load_model(spec: &ModelSpec) -> Result<(Wam, Vec<String>)> {
    load_model_on(spec, &spec.device.open()?)
}

/// As [`load_model`] on `dev`, a device the caller has opened already (`spec.device` is
/// not opened a second time).
pub fn load_model_on(spec: &ModelSpec, dev: &candle_core::Device) -> Result<(Wam, Vec<String>)> {
    match &spec.checkpoint {
        Some(path) => model_from_checkpoint_on(&Checkpoint::load(path)?, path, spec, dev),
        None => {
            let model = Wam::new(&spec.config()?, 0, dev)?;
            Ok((model.with_compute_dtype(spec.precision.dtype()), Vec::new()))
        }
    }
}

/// Where a checkpoint's weights came from, one line per earlier run it was fine-tuned
/// from (newest first), as `modar info` prints it; empty for a run trained from scratch.
pub fn lineage(ckpt: &Checkpoint) -> Vec<String> {
    ckpt.state
        .init_from
        .iter()
        .enumerate()
        .map(|(i, src)| {
            let observation = src
                .observation
                .map_or(String::new(), |[h, w, p]| format!("; its observation was {h}x{w} px in {p} px patches"));
            format!(
                "{} {} at step {} ({} samples, {:.0} s of training){observation}",
                if i == 0 { "fine-tuned from" } else { "  which started from" },
                src.path,
                src.step,
                src.samples_seen,
                src.train_secs
            )
        })
        .collect()
}

/// As [`load_model`] for a checkpoint already read from `path` (for callers that also
/// need its header: the training step, the camera).
pub fn model_from_checkpoint(
    ckpt: &Checkpoint,
    path: &std::path::Path,
    spec: &ModelSpec,
) -> Result<(Wam, Vec<String>)> {
    model_from_checkpoint_on(ckpt, path, spec, &spec.device.open()?)
}

/// As [`model_from_checkpoint`] on `dev`, already opened.
pub fn model_from_checkpoint_on(
    ckpt: &Checkpoint,
    path: &std::path::Path,
    spec: &ModelSpec,
    dev: &candle_core::Device,
) -> Result<(Wam, Vec<String>)> {
    let cfg = spec.overrides(ckpt.config.clone())?;
    let model = ckpt.model_as(&cfg, WeightSet::Ema, path, dev)?;
    Ok((model.with_compute_dtype(spec.precision.dtype()), ckpt.tasks.clone()))
}
