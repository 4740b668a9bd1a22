//! Step-by-step sampling: each formulation's plan of phases, Euler integration of the
//! flow from tau = 0 to 1 with v = (x_hat - x_tau) / (1 - tau), and the observer seam.
//!
//! This sampler recomputes the prefix (observation and finished context blocks) at every
//! step; the KV-cached sampler is the next step of the sampling issue.

use std::collections::BTreeMap;

use candle_core::Tensor;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

use crate::error::{ModarError, Result};
use crate::formulation::Role;
use crate::model::{Observation, Wam};
use crate::sequence::{Segment, Sequence};
use crate::stream::Stream;
use crate::tokens;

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
    fn on_step(&mut self, _step: &DenoiseStep) {}
    /// A stream finished; `clean` is its final sample in modality space.
    fn on_stream_done(&mut self, _stream: Stream, _clean: &Tensor) {}
}

/// An observer that ignores everything.
#[derive(Debug, Default, Clone, Copy)]
pub struct NoObserver;
impl DenoiseObserver for NoObserver {}

/// Sampling settings.
#[derive(Debug, Clone, Copy)]
pub struct SampleOptions {
    pub steps_per_stream: usize,
    /// Seed of the initial noise.
    pub seed: u64,
    /// Flow time a finished stream is re-embedded at as context (1 = clean).
    pub context_tau: f64,
}

impl SampleOptions {
    /// The model config's sampling defaults with `seed`.
    pub fn from_config(model: &Wam, seed: u64) -> Self {
        let s = &model.config().sampling;
        Self { steps_per_stream: s.steps_per_stream, seed, context_tau: s.context_tau }
    }
}

/// The result of one inference.
#[derive(Debug, Clone)]
pub struct Sample {
    /// Final sample of every stream, modality space.
    pub streams: BTreeMap<Stream, Tensor>,
    /// Network evaluations (trunk passes over a phase's tokens).
    pub evaluations: usize,
}

/// Converts a stream's tokens to modality space.
pub fn untokenize(model: &Wam, stream: Stream, x: &Tensor) -> Result<Tensor> {
    match stream {
        Stream::Modality(m) => tokens::from_tokens(&model.config().model, m, x),
        Stream::Actions => Ok(x.clone()),
    }
}

/// Draws one inference for `obs` following the model's formulation.
pub fn sample(
    model: &Wam,
    obs: &Observation,
    opts: SampleOptions,
    observer: &mut dyn DenoiseObserver,
) -> Result<Sample> {
    if opts.steps_per_stream == 0 {
        return Err(ModarError::config("sampling.steps_per_stream", "must be at least 1"));
    }
    let cfg = model.config();
    let m = &cfg.model;
    let formulation = cfg.objective.formulation;
    let order = cfg.modalities();
    let b = obs.batch_size()?;
    let device = model.device();
    let base = model.base_condition(obs)?;
    let n = opts.steps_per_stream;
    let mut rng = ChaCha8Rng::seed_from_u64(opts.seed);
    let full = |v: f64| Tensor::full(v as f32, b, device);
    let mut prefix: Vec<(Role, Tensor, Tensor, Stream)> = Vec::new();
    let obs_tokens = model.embed_observation(obs)?;
    let mut streams = BTreeMap::new();
    let mut evaluations = 0;
    let mut global_step = 0;
    for (phase, members) in formulation.sampling_phases(&order).into_iter().enumerate() {
        let mut x: BTreeMap<Stream, Tensor> = BTreeMap::new();
        for &s in &members {
            let shape = (b, m.stream_tokens(s), m.token_dim(s));
            let v: Vec<f32> = (0..shape.0 * shape.1 * shape.2).map(|_| StandardNormal.sample(&mut rng)).collect();
            x.insert(s, Tensor::from_vec(v, shape, device)?);
        }
        for i in 0..n {
            let tau = i as f64 / n as f64;
            let mut segments = vec![Segment {
                role: Role::Observation,
                tokens: obs_tokens.clone(),
                tau: full(1.0)?,
                rope: model.rope_observation(),
            }];
            for (role, tokens, tau_c, s) in &prefix {
                segments.push(Segment {
                    role: *role,
                    tokens: tokens.clone(),
                    tau: tau_c.clone(),
                    rope: model.rope_stream(*s)?,
                });
            }
            for &s in &members {
                segments.push(Segment {
                    role: Role::Prediction(s),
                    tokens: model.embed(s, &x[&s])?,
                    tau: full(tau)?,
                    rope: model.rope_stream(s)?,
                });
            }
            let seq = Sequence::assemble(model, &base, &segments, formulation, &order)?;
            let h = model.run_trunk(&seq.x, &seq.cond, &seq.rope, seq.mask.as_ref())?;
            evaluations += 1;
            for &s in &members {
                let idx =
                    seq.segment(Role::Prediction(s)).ok_or_else(|| ModarError::Batch(format!("no {s} segment")))?;
                let (_, start, len) = seq.spans[idx];
                let x_hat = model.run_expert(s, &h.narrow(1, start, len)?, &seq.cond.silu_c.narrow(1, idx, 1)?)?;
                let x_tau = &x[&s];
                observer.on_step(&DenoiseStep {
                    stream: s,
                    phase,
                    step: i,
                    steps: n,
                    global_step,
                    tau,
                    x_tau: &untokenize(model, s, x_tau)?,
                    x_hat: &untokenize(model, s, &x_hat)?,
                });
                let v = ((&x_hat - x_tau)? / (1.0 - tau))?;
                let next = (x_tau + (v / n as f64)?)?;
                x.insert(s, next);
            }
            global_step += 1;
        }
        for &s in &members {
            let clean = untokenize(model, s, &x[&s])?;
            observer.on_stream_done(s, &clean);
            streams.insert(s, clean);
            if let Stream::Modality(modality) = s {
                prefix.push((Role::Context(modality), model.embed(s, &x[&s])?, full(opts.context_tau)?, s));
            }
        }
    }
    Ok(Sample { streams, evaluations })
}
