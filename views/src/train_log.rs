//! Training as Rerun time series: on the `train_step` timeline, the training loss per
//! stream, the learning rate, the gradient norm, samples/s and the time the step waited
//! for data; the validation loss per stream at every validation.
//!
//! Entities: `train/loss/{total,<stream>}`, `val/loss/{total,<stream>}`, `train/lr`,
//! `train/grad_norm`, `train/samples_per_sec`, `train/data_wait_secs`.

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
}

/// The training layout: every stream's training and validation loss in one plot (the
/// validation curve beside the noisy per-step one), then the learning rate and gradient
/// norm, then throughput and data wait; on the `train_step` timeline.
pub fn train_blueprint() -> rerun::blueprint::Blueprint {
    use rerun::blueprint::{ContainerLike, Horizontal, TimeSeriesView, Vertical};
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
    let root =
        Vertical::new([ContainerLike::from(losses), optim.into(), speed.into()]).with_row_shares([2.0, 1.0, 1.0]);
    let time = rerun::blueprint::TimePanel::new().with_timeline(TRAIN_STEP);
    rerun::blueprint::Blueprint::new(root).with_time_panel(time)
}
