//! The observer seam of the sampler: every Euler step, every finished stream and (when
//! asked) every trunk layer's attention is handed to a [`DenoiseObserver`], so views log
//! intermediate predictions without the model knowing which view listens.

use candle_core::Tensor;

use crate::config::ModelConfig;
use crate::error::{ModarError, Result};
use crate::formulation::Role;
use crate::stream::{Modality, Stream};

/// One Euler step of one stream, in modality space: rgb `[B,J,3,H,W]`, depth `[B,J,1,H,W]`,
/// dino `[B,J,C,rows,cols]`, tracks `[B,J,Q,3]`, actions `[B,H,A]`.
#[derive(Debug)]
pub struct DenoiseStep<'a> {
    pub stream: Stream,
    /// Index of the phase in the formulation's plan.
    pub phase: usize,
    /// Step within the stream, 0..steps.
    pub step: usize,
    pub steps: usize,
    /// Step on the inference's `denoise_step` timeline (phases run one after another).
    pub global_step: usize,
    /// Flow time of `x_tau` (0 = noise, 1 = clean).
    pub tau: f64,
    /// The noisy state the network saw.
    pub x_tau: &'a Tensor,
    /// The network's clean prediction from it.
    pub x_hat: &'a Tensor,
}

/// Receives sampling events; views implement it, the model never knows which view listens.
pub trait DenoiseObserver {
    /// False for an observer that ignores every event: the sampler then builds none
    /// (no un-tokenising, no copies), so observing costs nothing when nobody listens.
    fn enabled(&self) -> bool {
        true
    }
    /// True to receive attention weights at Euler step `step` (of `steps`) of phase
    /// `phase` (an extra pass over the probabilities per layer, so views ask sparingly).
    fn wants_attention(&self, _phase: usize, _step: usize, _steps: usize) -> bool {
        false
    }
    fn on_step(&mut self, _step: &DenoiseStep) {}
    /// A stream finished; `clean` is its final sample in modality space.
    fn on_stream_done(&mut self, _stream: Stream, _clean: &Tensor) {}
    /// Trunk layer `layer`'s head-averaged attention probabilities while denoising phase
    /// `phase` at `global_step`: `[B, phase tokens, keys]`, keys = the prefix (observation
    /// and finished context blocks, see `keys`) followed by the phase's own tokens.
    fn on_attention(&mut self, _attention: &AttentionEvent) {}
    /// True to stop the inference: the sampler asks before every Euler step and returns
    /// [`crate::ModarError::Cancelled`] (a workbench's Cancel button, a closing window).
    fn cancelled(&self) -> bool {
        false
    }
}

/// Attention weights of one trunk layer at one denoising step.
#[derive(Debug)]
pub struct AttentionEvent<'a> {
    pub phase: usize,
    pub global_step: usize,
    pub layer: usize,
    /// The key segments (role, tokens) in order; the query segments are the phase's.
    pub keys: &'a [(Role, usize)],
    /// `[B, phase tokens, key tokens]`
    pub weights: &'a Tensor,
}

/// A part of the keys one stream's tokens attend to: an observed modality's patches, the
/// tracks' query tokens (part of the observation segment), or a context or prediction
/// segment.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum KeyGroup {
    Patches(Modality),
    TrackQueries,
    Context(Modality),
    Prediction(Stream),
}

impl KeyGroup {
    pub fn name(self) -> String {
        match self {
            KeyGroup::Patches(m) => format!("observed {m}"),
            KeyGroup::TrackQueries => "track queries".to_string(),
            KeyGroup::Context(m) => format!("context {m}"),
            KeyGroup::Prediction(s) => format!("predicted {s}"),
        }
    }
}

/// Where one predicted stream's tokens put their attention at one layer and step, averaged
/// over the stream's tokens (one sample): per observed modality the mass on each patch
/// (row-major on the patch grid), and the mass on each key group. Every query row sums
/// to 1, so the groups' masses sum to 1 and each modality's patches sum to its group's.
#[derive(Debug, Clone, PartialEq)]
pub struct StreamAttention {
    pub stream: Stream,
    pub patches: Vec<(Modality, Vec<f32>)>,
    pub groups: Vec<(KeyGroup, f32)>,
}

impl StreamAttention {
    /// The mass on `group` (0 where the keys hold none).
    pub fn mass(&self, group: KeyGroup) -> f32 {
        self.groups.iter().find(|g| g.0 == group).map_or(0.0, |g| g.1)
    }

    /// The largest mass on one patch of any observed modality (0 with none).
    pub fn top_patch(&self) -> f32 {
        self.patches.iter().flat_map(|p| p.1.iter().copied()).fold(0.0, f32::max)
    }

    /// Element-wise mean of several layers' summaries of the same stream and keys.
    pub fn mean(layers: &[StreamAttention]) -> Option<StreamAttention> {
        let first = layers.first()?;
        let n = layers.len() as f32;
        let mut out = first.clone();
        for l in &layers[1..] {
            for (o, p) in out.patches.iter_mut().zip(&l.patches) {
                o.1.iter_mut().zip(&p.1).for_each(|(a, b)| *a += b);
            }
            for (o, g) in out.groups.iter_mut().zip(&l.groups) {
                o.1 += g.1;
            }
        }
        out.patches.iter_mut().for_each(|p| p.1.iter_mut().for_each(|v| *v /= n));
        out.groups.iter_mut().for_each(|g| g.1 /= n);
        Some(out)
    }
}

impl AttentionEvent<'_> {
    /// Per predicted stream of the phase (the query segments, in order), sample
    /// `sample`'s attention summed over each key group and over each observed patch.
    /// The observation segment holds each of `cfg.observation`'s frames as one patch grid,
    /// then the tracks' query tokens.
    pub fn per_stream(&self, cfg: &ModelConfig, sample: usize) -> Result<Vec<StreamAttention>> {
        let w = self.weights.get(sample)?.to_dtype(candle_core::DType::F32)?.to_vec2::<f32>()?;
        let total: usize = self.keys.iter().map(|k| k.1).sum();
        let cols = w.first().map_or(total, Vec::len);
        if cols != total {
            return Err(ModarError::Shape {
                name: "attention weights".into(),
                got: vec![w.len(), cols],
                expected: format!("[queries, {total}] (the key segments' tokens)"),
            });
        }
        // (group, first key, keys) spans
        let mut spans: Vec<(KeyGroup, usize, usize)> = Vec::new();
        let mut start = 0;
        for &(role, n) in self.keys {
            match role {
                Role::Observation => {
                    let p = cfg.patches();
                    if cfg.observation.len() * p > n {
                        return Err(ModarError::Shape {
                            name: "observation keys".into(),
                            got: vec![n],
                            expected: format!(
                                "at least {} ({} patch grids)",
                                cfg.observation.len() * p,
                                cfg.observation.len()
                            ),
                        });
                    }
                    for (i, &m) in cfg.observation.iter().enumerate() {
                        spans.push((KeyGroup::Patches(m), start + i * p, p));
                    }
                    let rest = n - cfg.observation.len() * p;
                    if rest > 0 {
                        spans.push((KeyGroup::TrackQueries, start + cfg.observation.len() * p, rest));
                    }
                }
                Role::Context(m) => spans.push((KeyGroup::Context(m), start, n)),
                Role::Prediction(s) => spans.push((KeyGroup::Prediction(s), start, n)),
            }
            start += n;
        }
        // the queries are the phase's own (prediction) segments, the keys' last ones
        let mut out = Vec::new();
        let mut row = 0;
        for &(role, n) in self.keys.iter().filter(|k| matches!(k.0, Role::Prediction(_))) {
            let Role::Prediction(stream) = role else { continue };
            let rows = w.get(row..row + n).ok_or_else(|| ModarError::Shape {
                name: "attention weights".into(),
                got: vec![w.len(), cols],
                expected: format!("a row per query token of the phase (at least {})", row + n),
            })?;
            row += n;
            let mean_over = |a: usize, len: usize| -> Vec<f32> {
                (a..a + len).map(|k| rows.iter().map(|r| r[k]).sum::<f32>() / n.max(1) as f32).collect()
            };
            let mut patches = Vec::new();
            let mut groups = Vec::new();
            for &(g, a, len) in &spans {
                let per_key = mean_over(a, len);
                groups.push((g, per_key.iter().sum()));
                if let KeyGroup::Patches(m) = g {
                    patches.push((m, per_key));
                }
            }
            out.push(StreamAttention { stream, patches, groups });
        }
        Ok(out)
    }
}

/// An observer that ignores everything.
#[derive(Debug, Default, Clone, Copy)]
pub struct NoObserver;
impl DenoiseObserver for NoObserver {
    fn enabled(&self) -> bool {
        false
    }
}
