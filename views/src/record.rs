//! One inference kept in memory as pictures, step by step: what the workbench shows.
//! [`StepRecorder`] is a `DenoiseObserver` that turns every event into the pictures of
//! [`crate::pictures`] (the same colours as the Rerun views) on the sampling thread, so
//! the UI thread only uploads finished pictures. It also reports progress and carries
//! the cancel flag the sampler polls.

use std::collections::BTreeMap;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};

use candle_core::Tensor;
use modar_core::Batch;
use modar_core::Wam;
use modar_core::config::ModelConfig;
use modar_core::sampling::{AttentionEvent, DenoiseObserver, DenoiseStep, StreamAttention};
use modar_core::stream::{Modality, Stream};

use crate::chunk_plot::ChunkPlot;
use crate::error::Result;
use crate::pictures::{
    Painter, Picture, TrackSegment, attention_picture, depth_picture, mask_picture, role_name, stream_error,
};
use crate::rerun_log::AttentionSteps;

/// One future copy of a stream, drawable.
#[derive(Debug, Clone, PartialEq)]
pub enum Visual {
    Image(Picture),
    /// Tracks from their patch-centre queries (drawn over the observation).
    Tracks(Vec<TrackSegment>),
    /// An action chunk `[horizon][action_dim]`.
    Chunk(Vec<Vec<f32>>),
    /// Nothing to draw (DINO without a PCA basis: no DINO in the observation or truth).
    Missing,
}

/// One Euler step of one stream.
#[derive(Debug, Clone)]
pub struct StepRecord {
    pub phase: usize,
    pub global_step: usize,
    pub tau: f64,
    /// One per future time (one for actions).
    pub x_hat: Vec<Visual>,
    /// Empty unless x_tau was asked for.
    pub x_tau: Vec<Visual>,
    /// Error of x_hat against the ground truth (the stream's metric).
    pub error: Option<f64>,
}

/// Every step of one stream, its ground truth and its final error.
#[derive(Debug, Clone, Default)]
pub struct StreamRecord {
    pub steps: Vec<StepRecord>,
    pub ground_truth: Vec<Visual>,
    pub final_error: Option<f64>,
}

/// Head-averaged attention weights of one layer at one step.
#[derive(Debug, Clone)]
pub struct AttentionRecord {
    pub phase: usize,
    pub global_step: usize,
    pub layer: usize,
    pub picture: Picture,
    /// Key segments (name, tokens) along the picture's columns.
    pub keys: Vec<(String, usize)>,
    /// Per stream of the phase: its mass on each observed patch and each key group.
    pub streams: Vec<StreamAttention>,
}

/// Shared between the sampling thread and the UI: progress and the cancel flag.
#[derive(Debug, Default)]
pub struct RunControl {
    /// Denoising steps begun (streams of one phase share a step).
    pub done: AtomicUsize,
    /// Steps on the whole timeline, set when the recorder is made.
    pub total: AtomicUsize,
    /// Set to stop the inference before its next step.
    pub cancel: AtomicBool,
}

/// One inference, as pictures.
#[derive(Debug, Clone)]
pub struct RunRecord {
    /// The observation's RGB (the tracks are drawn over it).
    pub observation: Option<Picture>,
    /// The observation's depth as drawn (under the depth attention overlay).
    pub observation_depth: Option<Picture>,
    /// (rows, cols) of the patch grid.
    pub grid: (usize, usize),
    pub future_times: Vec<usize>,
    /// Streams in sampling order.
    pub order: Vec<Stream>,
    pub streams: BTreeMap<Stream, StreamRecord>,
    pub attention: Vec<AttentionRecord>,
    /// The formulation's training mask and its segment names.
    pub mask: Picture,
    pub mask_segments: Vec<String>,
    /// Euler steps per stream.
    pub steps: usize,
    /// Steps on the whole timeline (phases x steps).
    pub total_steps: usize,
    /// Depth colour range (m).
    pub depth_range: (f32, f32),
    pub action_names: Vec<String>,
    /// Per joint, the value range the training data typically spans (its mean +- 2 std,
    /// as [`crate::chunk_plot::ChunkPlot::span`]), so a plot of a joint that barely moves
    /// does not blow its wiggles up to full height; empty without statistics.
    pub action_spans: Vec<(f32, f32)>,
}

/// Records an inference of `model` on the one-observation `batch` into a [`RunRecord`].
#[derive(Debug)]
pub struct StepRecorder {
    painter: Painter,
    batch: Batch,
    record: RunRecord,
    /// Keep x_tau pictures too.
    pub keep_x_tau: bool,
    /// Steps whose attention weights are kept.
    pub attention: AttentionSteps,
    control: Arc<RunControl>,
    failures: usize,
    model: ModelConfig,
}

impl StepRecorder {
    /// `steps` Euler steps per stream, reporting to (and stopped through) `control`.
    pub fn new(model: &Wam, batch: &Batch, steps: usize, control: Arc<RunControl>) -> Result<Self> {
        let cfg = model.config();
        let painter = Painter::new(model, batch)?;
        let observation =
            batch.obs.frames.get(&Modality::Rgb).map(|f| crate::pictures::rgb_picture(&f.get(0)?)).transpose()?;
        let order = cfg.streams();
        let phases = cfg.objective.formulation.sampling_phases(&cfg.modalities()).len();
        let mut streams = BTreeMap::new();
        for &s in &order {
            let mut rec = StreamRecord::default();
            match s {
                Stream::Modality(m) => {
                    if let Some(t) = batch.targets.get(&m) {
                        let x = t.get(0)?;
                        for j in 0..x.dim(0)? {
                            rec.ground_truth.push(visual(&painter, s, &x.get(j)?)?);
                        }
                    }
                }
                Stream::Actions => {
                    if batch.is_labeled(0)? {
                        rec.ground_truth.push(visual(&painter, s, &batch.actions.get(0)?)?);
                    }
                }
            }
            streams.insert(s, rec);
        }
        let (mask, mask_segments) = mask_picture(model);
        control.total.store(phases * steps, Ordering::Relaxed);
        let (near, far) = painter.depth_range;
        let observation_depth =
            batch.obs.frames.get(&Modality::Depth).map(|f| depth_picture(&f.get(0)?, near, far)).transpose()?;
        let record = RunRecord {
            observation,
            observation_depth,
            grid: (cfg.model.grid_rows(), cfg.model.grid_cols()),
            future_times: cfg.model.future_times.clone(),
            order,
            streams,
            attention: Vec::new(),
            mask,
            mask_segments,
            steps,
            total_steps: phases * steps,
            depth_range: painter.depth_range,
            action_names: (0..cfg.model.action_dim).map(|j| format!("joint {j}")).collect(),
            action_spans: match ChunkPlot::action_moments(model) {
                Some(_) => {
                    let plot = ChunkPlot::of_model(model);
                    (0..plot.joints()).map(|j| plot.span(j)).collect()
                }
                None => Vec::new(),
            },
        };
        Ok(Self {
            painter,
            batch: batch.clone(),
            record,
            keep_x_tau: true,
            attention: AttentionSteps::Last,
            control,
            failures: 0,
            model: cfg.model.clone(),
        })
    }

    /// Names the action dimensions (e.g. the robot's actuated joints).
    pub fn set_action_names(&mut self, names: Vec<String>) {
        if names.len() == self.record.action_names.len() {
            self.record.action_names = names;
        }
    }

    /// Events whose pictures could not be made.
    pub fn failures(&self) -> usize {
        self.failures
    }

    pub fn finish(self) -> RunRecord {
        self.record
    }

    fn step(&mut self, s: &DenoiseStep) -> Result<()> {
        let frames = |x: &Tensor| -> Result<Vec<Visual>> {
            let x = x.get(0)?;
            match s.stream {
                Stream::Actions => Ok(vec![visual(&self.painter, s.stream, &x)?]),
                Stream::Modality(_) => (0..x.dim(0)?).map(|j| visual(&self.painter, s.stream, &x.get(j)?)).collect(),
            }
        };
        let x_hat = frames(s.x_hat)?;
        let x_tau = if self.keep_x_tau { frames(s.x_tau)? } else { Vec::new() };
        let error = stream_error(s.stream, s.x_hat, &self.batch)?;
        let rec = StepRecord { phase: s.phase, global_step: s.global_step, tau: s.tau, x_hat, x_tau, error };
        self.record.streams.entry(s.stream).or_default().steps.push(rec);
        Ok(())
    }
}

/// One frame of `stream` (`[C, H, W]`, `[Q, 3]` or `[H, A]`) as a visual.
fn visual(painter: &Painter, stream: Stream, x: &Tensor) -> Result<Visual> {
    Ok(match stream {
        Stream::Modality(Modality::Tracks) => Visual::Tracks(painter.tracks(x)?),
        Stream::Modality(m) => painter.picture(m, x)?.map_or(Visual::Missing, Visual::Image),
        Stream::Actions => Visual::Chunk(x.to_vec2::<f32>()?),
    })
}

impl DenoiseObserver for StepRecorder {
    fn wants_attention(&self, phase: usize, step: usize, steps: usize) -> bool {
        self.attention.wants(phase, step, steps)
    }
    fn on_step(&mut self, step: &DenoiseStep) {
        if self.step(step).is_err() {
            self.failures += 1;
        }
        // Streams of one phase share a global step; the count is the steps begun.
        self.control.done.store(step.global_step + 1, Ordering::Relaxed);
    }
    fn on_stream_done(&mut self, stream: Stream, clean: &Tensor) {
        match stream_error(stream, clean, &self.batch) {
            Ok(e) => self.record.streams.entry(stream).or_default().final_error = e,
            Err(_) => self.failures += 1,
        }
    }
    fn on_attention(&mut self, a: &AttentionEvent) {
        let picture = a.weights.get(0).map_err(Into::into).and_then(|w| attention_picture(&w, a.keys));
        match picture.and_then(|p| Ok((p, a.per_stream(&self.model, 0)?))) {
            Ok((picture, streams)) => self.record.attention.push(AttentionRecord {
                phase: a.phase,
                global_step: a.global_step,
                layer: a.layer,
                picture,
                keys: a.keys.iter().map(|(r, n)| (role_name(r), *n)).collect(),
                streams,
            }),
            Err(_) => self.failures += 1,
        }
    }
    fn cancelled(&self) -> bool {
        self.control.cancel.load(Ordering::Relaxed)
    }
}

impl RunRecord {
    /// Streams of phase `phase`, in order.
    pub fn phase_streams(&self, phase: usize) -> Vec<Stream> {
        self.order
            .iter()
            .copied()
            .filter(|s| self.streams.get(s).and_then(|r| r.steps.first()).map(|r| r.phase) == Some(phase))
            .collect()
    }

    /// The attention records of `layer` at the latest recorded step of `phase` at or
    /// before `global_step` (or the phase's first recorded one).
    pub fn attention_at(&self, phase: usize, global_step: usize, layer: usize) -> Option<&AttentionRecord> {
        let of_phase = || self.attention.iter().filter(move |a| a.phase == phase && a.layer == layer);
        of_phase().filter(|a| a.global_step <= global_step).max_by_key(|a| a.global_step).or_else(|| of_phase().next())
    }

    /// `stream`'s attention summary at the recorded step of its phase that
    /// [`Self::attention_at`] picks for `global_step`: at `layer`, or (None) the mean over
    /// the layers recorded at that step.
    pub fn stream_attention(
        &self,
        phase: usize,
        global_step: usize,
        layer: Option<usize>,
        stream: Stream,
    ) -> Option<StreamAttention> {
        let at = self.attention_at(phase, global_step, layer.unwrap_or(0))?.global_step;
        let of: Vec<StreamAttention> = self
            .attention
            .iter()
            .filter(|a| a.phase == phase && a.global_step == at && layer.is_none_or(|l| a.layer == l))
            .filter_map(|a| a.streams.iter().find(|s| s.stream == stream).cloned())
            .collect();
        StreamAttention::mean(&of)
    }

    /// Trunk layers with attention recorded.
    pub fn attention_layers(&self) -> usize {
        self.attention.iter().map(|a| a.layer + 1).max().unwrap_or(0)
    }
}
