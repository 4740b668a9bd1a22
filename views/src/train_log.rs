//! Training as Rerun time series: on the `train_step` timeline, the training loss per
//! stream, the learning rate, the gradient norm, samples/s and the time the step waited
//! for data; the validation loss per stream at every validation.
//!
//! Entities: `train/loss/{total,<stream>}`, `val/loss/{total,<stream>}`, `train/lr`,
//! `train/grad_norm`, `train/samples_per_sec`, `train/data_wait_secs`; with periodic
//! inspections (`modar train --inspect-every N`), every denoising step of a few held-out
//! frames under `inspect/{episode}_f{frame}/` in `modar inspect`'s layout (also on
//! `train_step`, so scrubbing it shows each frame's final prediction at that step), their
//! errors against ground truth as `inspect_error/{frame}/{stream}` and the seconds the
//! inspections took as `train/inspect_secs`.

use std::collections::BTreeMap;

use modar_core::Stream;

use crate::error::{Result, ViewError};

/// The timeline of optimizer steps.
pub const TRAIN_STEP: &str = "train_step";

/// What one training step reports.
#[derive(Debug, Clone)]
pub struct StepScalars<'a> {
    pub step: u64,
    pub loss: f32,
    pub per_stream: &'a BTreeMap<Stream, f32>,
    pub lr: f64,
    pub grad_norm: f64,
    pub samples_per_sec: f64,
    /// Seconds the step waited for its batch from the prefetch thread.
    pub data_wait_secs: f64,
}

fn rr_err(e: impl std::fmt::Display) -> ViewError {
    ViewError::Rerun(e.to_string())
}

/// Logs training into a recording.
#[derive(Debug)]
pub struct TrainLog<'a> {
    rec: &'a rerun::RecordingStream,
}

impl<'a> TrainLog<'a> {
    pub fn new(rec: &'a rerun::RecordingStream) -> Self {
        Self { rec }
    }

    /// The recording it logs into (inspections log there too).
    pub fn recording(&self) -> &'a rerun::RecordingStream {
        self.rec
    }

    fn scalar(&self, path: &str, v: f64) -> Result<()> {
        self.rec.log(path, &rerun::Scalars::single(v)).map_err(rr_err)
    }

    fn losses(&self, root: &str, loss: f32, per_stream: &BTreeMap<Stream, f32>) -> Result<()> {
        self.scalar(&format!("{root}/loss/total"), loss as f64)?;
        for (s, v) in per_stream {
            self.scalar(&format!("{root}/loss/{}", s.name()), *v as f64)?;
        }
        Ok(())
    }

    pub fn step(&self, s: &StepScalars) -> Result<()> {
        self.rec.set_time_sequence(TRAIN_STEP, s.step as i64);
        self.losses("train", s.loss, s.per_stream)?;
        self.scalar("train/lr", s.lr)?;
        self.scalar("train/grad_norm", s.grad_norm)?;
        self.scalar("train/samples_per_sec", s.samples_per_sec)?;
        self.scalar("train/data_wait_secs", s.data_wait_secs)
    }

    pub fn validation(&self, step: u64, loss: f32, per_stream: &BTreeMap<Stream, f32>) -> Result<()> {
        self.rec.set_time_sequence(TRAIN_STEP, step as i64);
        self.losses("val", loss, per_stream)
    }

    /// Puts what follows (an inspection logged by the caller) at `step`.
    pub fn at_step(&self, step: u64) {
        self.rec.set_time_sequence(TRAIN_STEP, step as i64);
    }

    /// After the inspection of `name` at `step`: its final errors per stream. Leaves the
    /// denoising timelines the inspection used unset again.
    pub fn inspection(&self, step: u64, name: &str, errors: &BTreeMap<Stream, f64>) -> Result<()> {
        for tl in [crate::rerun_log::DENOISE_STEP, crate::rerun_log::FRAME] {
            self.rec.disable_timeline(tl);
        }
        self.rec.set_time_sequence(TRAIN_STEP, step as i64);
        for (s, e) in errors {
            self.scalar(&format!("inspect_error/{name}/{}", s.name()), *e)?;
        }
        Ok(())
    }

    /// Seconds all inspections at `step` took together (sampling and logging).
    pub fn inspect_secs(&self, step: u64, secs: f64) -> Result<()> {
        self.rec.set_time_sequence(TRAIN_STEP, step as i64);
        self.scalar("train/inspect_secs", secs)
    }
}

/// The entity root of a periodic inspection of `frame` of the episode file named `stem`.
pub fn inspect_root(stem: &str, frame: usize) -> String {
    format!("inspect/{stem}_f{frame}")
}

/// The training layout: every stream's training and validation loss in one plot (the
/// validation curve beside the noisy per-step one), then the learning rate and gradient
/// norm, then throughput and data wait; on the `train_step` timeline.
///
/// With periodic inspections (`inspect`: roots, modalities, future times), a tab per
/// inspected frame in `modar inspect`'s layout follows the training tab, and the training
/// tab gains the inspected frames' errors.
pub fn train_blueprint(
    inspect: Option<(&[String], &[modar_core::Modality], &[usize], crate::rerun_log::Shown)>,
) -> rerun::blueprint::Blueprint {
    use rerun::blueprint::{ContainerLike, Horizontal, Tabs, TimeSeriesView, Vertical};
    let losses = TimeSeriesView::new("loss per stream (train, val)")
        .with_origin("/")
        .with_contents(["train/loss/**", "val/loss/**"]);
    let optim = Horizontal::new([
        ContainerLike::from(TimeSeriesView::new("learning rate").with_origin("train/lr")),
        TimeSeriesView::new("gradient norm (before clipping)").with_origin("train/grad_norm").into(),
    ]);
    let speed = Horizontal::new([
        ContainerLike::from(TimeSeriesView::new("samples / s").with_origin("train/samples_per_sec")),
        TimeSeriesView::new("data wait (s per step)").with_origin("train/data_wait_secs").into(),
    ]);
    let mut rows = vec![ContainerLike::from(losses), optim.into(), speed.into()];
    let mut shares = vec![2.0, 1.0, 1.0];
    if inspect.is_some() {
        rows.push(
            TimeSeriesView::new("held-out frames: error of the final prediction").with_origin("inspect_error").into(),
        );
        shares.push(1.5);
    }
    let training = Vertical::new(rows).with_row_shares(shares).with_name("training");
    let root: ContainerLike = match inspect {
        None => training.into(),
        Some((roots, modalities, future_times, shown)) => {
            let mut tabs = vec![ContainerLike::from(training)];
            let runs: Vec<(String, String)> =
                roots.iter().map(|r| (r.clone(), if r.is_empty() { "run".to_string() } else { r.clone() })).collect();
            tabs.extend(crate::rerun_log::inspection_tabs(&runs, modalities, future_times, shown));
            Tabs::new(tabs).into()
        }
    };
    // Following: a live run shows its newest step, a saved one opens at its last.
    let time = rerun::blueprint::TimePanel::new()
        .with_timeline(TRAIN_STEP)
        .with_play_state(rerun::blueprint::components::PlayState::Following);
    rerun::blueprint::Blueprint::new(root).with_time_panel(time)
}
