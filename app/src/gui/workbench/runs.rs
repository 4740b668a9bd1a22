//! What a run is: the settings it was asked for, the work that produces it off the UI
//! thread (through the service layer), and the finished record the panels show.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use modar_core::checkpoint::Checkpoint;
use modar_core::data::episode::{Episode, read_episode};
use modar_core::data::frame_batch;
use modar_core::sampling::sample;
use modar_core::{Formulation, Modality, ModarError};
use modar_views::record::{RunControl, RunRecord, StepRecorder};
use modar_views::rerun_log::AttentionSteps;

use super::super::task::Task;
use super::widgets::names;
use crate::session::rerun::hand_over;
use crate::session::{ModelSpec, ObservationSpec, RunSpec, SamplingSpec, Sink, load_model};

/// What a checkpoint says about itself.
#[derive(Debug, Clone)]
pub(super) struct CheckpointInfo {
    pub path: PathBuf,
    pub preset: String,
    pub formulation: Formulation,
    pub modalities: Vec<Modality>,
    pub observation: Vec<Modality>,
    pub tasks: Vec<String>,
    pub step: u64,
    pub steps_per_stream: usize,
    /// The checkpoint's sampling default (`sampling.context_tau`).
    pub context_tau: f64,
    pub context_noise_beta: f64,
}

pub(super) fn read_checkpoint(path: &Path) -> Result<CheckpointInfo, String> {
    let c = Checkpoint::load(path).map_err(|e| e.to_string())?;
    Ok(CheckpointInfo {
        path: path.to_path_buf(),
        preset: c.config.preset.clone(),
        formulation: c.config.objective.formulation,
        modalities: c.config.modalities(),
        observation: c.config.model.observation.clone(),
        tasks: c.tasks.clone(),
        step: c.state.step,
        steps_per_stream: c.config.sampling.steps_per_stream,
        context_tau: c.config.sampling.context_tau,
        context_noise_beta: c.config.objective.context_noise_beta,
    })
}

/// The selected episode, decoded once: the scrubber's frames and every run's batch.
#[derive(Debug, Clone)]
pub(super) struct LoadedEpisode {
    pub path: PathBuf,
    pub episode: Arc<Episode>,
}

impl LoadedEpisode {
    pub fn read(path: &Path) -> Result<Self, String> {
        let episode = Arc::new(read_episode(path).map_err(|e| e.to_string())?);
        Ok(Self { path: path.to_path_buf(), episode })
    }

    pub fn last_frame(&self) -> usize {
        self.episode.frames.len().saturating_sub(1)
    }
}

/// Everything one run was asked for.
#[derive(Debug, Clone)]
pub(super) struct RunSettings {
    pub checkpoint: Option<PathBuf>,
    pub episode: LoadedEpisode,
    pub frame: usize,
    pub formulation: Formulation,
    /// `None`: the checkpoint's (or preset's) own list.
    pub modalities: Option<Vec<Modality>>,
    pub steps: usize,
    pub seed: u64,
    pub context_tau: f64,
    pub x_tau: bool,
    pub attention: AttentionSteps,
    pub device: modar_core::device::DeviceChoice,
}

impl RunSettings {
    /// The model: the checkpoint (or random init of the tiny preset) with the chosen
    /// formulation and modalities.
    fn model(&self) -> ModelSpec {
        ModelSpec::new(self.checkpoint.clone(), "tiny")
            .with_formulation(Some(self.formulation))
            .with_modalities(self.modalities.clone())
            .with_device(self.device)
    }

    /// The same inference as the service layer runs it (the Rerun hand-over).
    pub(super) fn run_spec(&self) -> RunSpec {
        RunSpec {
            model: self.model(),
            observation: ObservationSpec {
                episode: self.episode.path.clone(),
                frame: self.frame,
                x_tau: self.x_tau,
                attention: self.attention,
                urdf: None,
                given_futures: false,
            },
            sampling: self.sampling(),
        }
    }

    /// How the run samples: every setting explicit.
    pub fn sampling(&self) -> SamplingSpec {
        SamplingSpec { steps: Some(self.steps), seed: self.seed, context_tau: Some(self.context_tau) }
    }

    pub fn label(&self) -> String {
        let name = |p: &Path| p.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
        let mut label = format!(
            "{} · {} f{} · {} · {} · {} steps · seed {}",
            self.checkpoint.as_deref().map_or("random init".to_string(), name),
            name(&self.episode.path),
            self.frame,
            self.formulation.name(),
            self.modalities.as_deref().map_or("its modalities".into(), |l| names(l, ">")),
            self.steps,
            self.seed
        );
        if self.context_tau < 1.0 {
            label.push_str(&format!(" · context tau {}", self.context_tau));
        }
        label
    }
}

/// A run's pictures with what produced them.
#[derive(Debug)]
pub(super) struct FinishedRun {
    pub id: usize,
    pub settings: RunSettings,
    pub record: RunRecord,
    pub secs: f64,
}

#[derive(Debug)]
pub(super) enum RunOutcome {
    Done(Box<RunRecord>, f64),
    Cancelled(usize),
    Failed(String),
}

/// Samples one run, recording every step's pictures; runs on a [`Task`] thread.
pub(super) fn sample_run(s: &RunSettings, control: Arc<RunControl>) -> RunOutcome {
    let go = || -> anyhow::Result<RunOutcome> {
        let (model, tasks) = load_model(&s.model())?;
        let ep = &s.episode;
        let batch = frame_batch(&ep.episode, &ep.path, s.frame, &model.config().model, &tasks, model.device())?;
        let opts = s.sampling().options(&model);
        let mut rec = StepRecorder::new(&model, &batch, s.steps, control)?;
        rec.keep_x_tau = s.x_tau;
        rec.attention = s.attention;
        rec.set_action_names(ep.episode.meta.joint_names.clone());
        let t = Instant::now();
        match sample(&model, &batch.obs, opts, &mut rec) {
            Ok(_) => {}
            Err(ModarError::Cancelled { global_step }) => return Ok(RunOutcome::Cancelled(global_step)),
            Err(e) => return Err(e.into()),
        }
        let secs = t.elapsed().as_secs_f64();
        anyhow::ensure!(rec.failures() == 0, "{} denoising events could not be drawn", rec.failures());
        Ok(RunOutcome::Done(Box::new(rec.finish()), secs))
    };
    go().unwrap_or_else(|e| RunOutcome::Failed(format!("{e:#}")))
}

/// Logs the same inference (same settings and seed, so the same numbers) to Rerun.
pub(super) fn log_to_rerun(s: &RunSettings, sink: Sink) -> Result<String, String> {
    hand_over(&sink, &s.run_spec()).map_err(|e| format!("{e:#}"))?;
    Ok(match sink.save {
        Some(p) => format!("saved {} (open it with `rerun {}`)", p.display(), p.display()),
        None => "streamed the run to the Rerun viewer".into(),
    })
}

/// The run being sampled.
#[derive(Debug)]
pub(super) struct ActiveRun {
    pub task: Task<RunOutcome>,
    pub settings: RunSettings,
    pub control: Arc<RunControl>,
}
