//! The training objective of the paper's §3.2 ("Training", "Injecting context noise"):
//! the sequence with a clean context copy and a noisy prediction copy of each modality
//! (§3.2 "Block-causal modality generation"), flow interpolants (2), and the x-prediction
//! loss weighted by 1 / max(1 - tau, delta)^2 (3), summed over streams (4).

use std::collections::BTreeMap;

use candle_core::{DType, Device, Tensor};
use rand::Rng;
use rand_distr::{Distribution, Normal, StandardNormal};

use crate::config::{Config, LogitNormal};
use crate::error::{ModarError, Result};
use crate::formulation::{Role, TauSharing};
use crate::model::sequence::{Segment, Sequence};
use crate::model::{Batch, Wam};
use crate::stream::{Modality, Stream};

/// All randomness of one training step, drawn up front so a forward pass is a pure
/// function of (weights, batch, noise) — tests swap targets under fixed noise.
#[derive(Debug, Clone)]
pub struct TrainingNoise {
    /// Flow time of each prediction stream `[B]`.
    pub tau: BTreeMap<Stream, Tensor>,
    /// Context-noise level of each context copy `[B]` (ModAR only).
    pub context_tau: BTreeMap<Modality, Tensor>,
    /// Gaussian noise of each prediction copy, token space.
    pub eps: BTreeMap<Stream, Tensor>,
    /// Gaussian noise of each context copy, token space.
    pub context_eps: BTreeMap<Modality, Tensor>,
    /// Noise added to the normalized proprio `[B, proprio_dim]` (`train.proprio_noise`
    /// times a standard normal; None when it is 0). Drawn after everything else, so a run
    /// without it draws exactly what it drew before the option existed.
    pub proprio: Option<Tensor>,
}

fn logit_normal<R: Rng>(rng: &mut R, d: LogitNormal, n: usize) -> Result<Vec<f32>> {
    let normal = Normal::new(d.mu, d.sigma)
        .map_err(|e| ModarError::config("objective.tau", format!("mu={} sigma={}: {e}", d.mu, d.sigma)))?;
    Ok((0..n).map(|_| (1.0 / (1.0 + (-normal.sample(rng)).exp())) as f32).collect())
}

fn gaussian<R: Rng>(rng: &mut R, shape: (usize, usize, usize), device: &Device) -> Result<Tensor> {
    let n = shape.0 * shape.1 * shape.2;
    let v: Vec<f32> = (0..n).map(|_| StandardNormal.sample(rng)).collect();
    Ok(Tensor::from_vec(v, shape, device)?)
}

impl TrainingNoise {
    /// Samples `start..start + len` of every draw, on `device` (a data-parallel rank's slice).
    pub fn shard(&self, start: usize, len: usize, device: &Device) -> Result<Self> {
        fn cut<K: Ord + Copy>(
            m: &BTreeMap<K, Tensor>,
            start: usize,
            len: usize,
            d: &Device,
        ) -> Result<BTreeMap<K, Tensor>> {
            m.iter().map(|(k, t)| Ok((*k, t.narrow(0, start, len)?.to_device(d)?))).collect()
        }
        Ok(Self {
            tau: cut(&self.tau, start, len, device)?,
            context_tau: cut(&self.context_tau, start, len, device)?,
            eps: cut(&self.eps, start, len, device)?,
            context_eps: cut(&self.context_eps, start, len, device)?,
            proprio: match &self.proprio {
                Some(t) => Some(t.narrow(0, start, len)?.to_device(device)?),
                None => None,
            },
        })
    }

    /// Draws timesteps and noise for a batch of `batch` samples as the formulation says.
    pub fn sample<R: Rng>(cfg: &Config, batch: usize, rng: &mut R, device: &Device) -> Result<Self> {
        let m = &cfg.model;
        let o = &cfg.objective;
        let streams = cfg.streams();
        let mut tau = BTreeMap::new();
        match o.formulation.tau_sharing() {
            TauSharing::PerStream => {
                for &s in &streams {
                    tau.insert(s, Tensor::from_vec(logit_normal(rng, o.tau.get(s), batch)?, batch, device)?);
                }
            }
            TauSharing::Shared => {
                let t = Tensor::from_vec(logit_normal(rng, o.tau.shared, batch)?, batch, device)?;
                for &s in &streams {
                    tau.insert(s, t.clone());
                }
            }
        }
        let mut eps = BTreeMap::new();
        for &s in &streams {
            eps.insert(s, gaussian(rng, (batch, m.stream_tokens(s), m.token_dim(s)), device)?);
        }
        let mut context_tau = BTreeMap::new();
        let mut context_eps = BTreeMap::new();
        let roles = o.formulation.training_segments(&cfg.modalities());
        for role in roles {
            if let Role::Context(modality) = role {
                let s = Stream::Modality(modality);
                // §3.2 "Injecting context noise": tau_ctx ~ U(1 - beta, 1) per block and example.
                let t: Vec<f32> =
                    (0..batch).map(|_| (1.0 - o.context_noise_beta * rng.random::<f64>()) as f32).collect();
                context_tau.insert(modality, Tensor::from_vec(t, batch, device)?);
                context_eps.insert(modality, gaussian(rng, (batch, m.stream_tokens(s), m.token_dim(s)), device)?);
            }
        }
        let sigma = cfg.train.proprio_noise;
        let proprio = if sigma > 0.0 {
            Some((gaussian(rng, (batch, 1, m.proprio_dim), device)?.reshape((batch, m.proprio_dim))? * sigma)?)
        } else {
            None
        };
        Ok(Self { tau, context_tau, eps, context_eps, proprio })
    }
}

/// x_tau = tau * x + (1 - tau) * eps, with tau `[B]` broadcast over tokens and channels:
/// the paper's interpolant (2), and the noised context copy of §3.2 with tau_ctx.
///
/// ```
/// use candle_core::{Device, Tensor};
/// use modar_core::train::objective::interpolate;
///
/// let dev = Device::Cpu;
/// let x = Tensor::ones((2, 1, 1), candle_core::DType::F32, &dev).unwrap();
/// let eps = Tensor::zeros((2, 1, 1), candle_core::DType::F32, &dev).unwrap();
/// let tau = Tensor::new(&[0.25f32, 1.0], &dev).unwrap();
/// let y = interpolate(&x, &eps, &tau).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
/// assert_eq!(y, [0.25, 1.0]); // tau = 1 is the clean sample, tau = 0 pure noise
/// ```
pub fn interpolate(x: &Tensor, eps: &Tensor, tau: &Tensor) -> Result<Tensor> {
    let t = tau.reshape((tau.dim(0)?, 1, 1))?;
    Ok((x.broadcast_mul(&t)? + eps.broadcast_mul(&(1.0 - &t)?)?)?)
}

/// Clean predictions and targets of every stream, token space.
#[derive(Debug, Clone)]
pub struct TrainingOutput {
    pub x_hat: BTreeMap<Stream, Tensor>,
    pub target: BTreeMap<Stream, Tensor>,
}

/// One forward pass over the formulation's training sequence.
pub fn training_forward(model: &Wam, batch: &Batch, noise: &TrainingNoise) -> Result<TrainingOutput> {
    let cfg = model.config();
    let formulation = cfg.objective.formulation;
    let order = cfg.modalities();
    let norm = model.normalizer();
    let target = batch
        .target_tokens(cfg)?
        .into_iter()
        .map(|(s, t)| Ok((s, norm.normalize(s, &t)?)))
        .collect::<Result<BTreeMap<_, _>>>()?;
    let b = batch.batch_size()?;
    let device = model.device();
    let base = model.base_condition_noised(&batch.obs, noise.proprio.as_ref())?;
    let missing = |what: &str| ModarError::Batch(format!("training noise has no {what}"));
    let mut segments = vec![Segment {
        role: Role::Observation,
        tokens: model.embed_observation(&batch.obs)?,
        tau: Tensor::ones(b, DType::F32, device)?,
        rope: model.rope_observation(),
    }];
    for role in formulation.training_segments(&order) {
        let (stream, x, tau) = match role {
            Role::Observation => continue,
            Role::Context(modality) => {
                let s = Stream::Modality(modality);
                let tau = noise.context_tau.get(&modality).ok_or_else(|| missing("context tau"))?;
                let eps = noise.context_eps.get(&modality).ok_or_else(|| missing("context noise"))?;
                (s, interpolate(&target[&s], eps, tau)?, tau.clone())
            }
            Role::Prediction(s) => {
                let tau = noise.tau.get(&s).ok_or_else(|| missing("tau"))?;
                let eps = noise.eps.get(&s).ok_or_else(|| missing("noise"))?;
                (s, interpolate(&target[&s], eps, tau)?, tau.clone())
            }
        };
        segments.push(Segment { role, tokens: model.embed(stream, &x)?, tau, rope: model.rope_stream(stream)? });
    }
    let seq = Sequence::assemble(model, &base, &segments, formulation, &order)?;
    let h = model.run_trunk(&seq.x, &seq.cond, &seq.rope, seq.mask.as_ref())?;
    let mut x_hat = BTreeMap::new();
    for (i, &(role, start, len)) in seq.spans.iter().enumerate() {
        if let Role::Prediction(s) = role {
            let c = seq.cond.silu_c.narrow(1, i, 1)?;
            x_hat.insert(s, model.run_expert(s, &h.narrow(1, start, len)?, &c)?);
        }
    }
    Ok(TrainingOutput { x_hat, target })
}

/// The loss of one step: the differentiable total and each stream's value.
#[derive(Debug, Clone)]
pub struct Loss {
    pub total: Tensor,
    pub per_stream: BTreeMap<Stream, f32>,
}

/// 1 / max(1 - tau, delta)^2, per sample: the denominator of the paper's loss (3).
///
/// ```
/// use candle_core::{Device, Tensor};
/// use modar_core::train::objective::loss_weight;
///
/// let tau = Tensor::new(&[0.0f32, 0.5, 0.99], &Device::Cpu).unwrap();
/// let w = loss_weight(&tau, 0.05).unwrap().to_vec1::<f32>().unwrap();
/// // 1 at pure noise, 4 halfway, capped at 1 / delta^2 = 400 near the clean end.
/// assert!((w[0] - 1.0).abs() < 1e-4 && (w[1] - 4.0).abs() < 1e-4 && (w[2] - 400.0).abs() < 1e-2);
/// ```
pub fn loss_weight(tau: &Tensor, delta: f64) -> Result<Tensor> {
    Ok((1.0 - tau)?.maximum(delta)?.sqr()?.recip()?)
}

/// Sum over streams of E[ w(tau) ||x_hat - x||^2 ] (mean over tokens and channels), the
/// paper's (3) per stream and (4) in total; the action term averages over labeled samples
/// and valid steps only (§3.2: "We include the action term only for examples with action
/// labels").
pub fn training_loss(model: &Wam, batch: &Batch, noise: &TrainingNoise) -> Result<Loss> {
    training_loss_of_shard(model, batch, noise, None)
}

/// [`training_loss`] of one data-parallel shard: with `action_norm`, the action term
/// divides its sum over labeled samples by that count (the whole batch's labeled samples
/// over the ranks) instead of the shard's own, so the mean over ranks is the whole
/// batch's loss however the labeled samples fall into shards.
pub fn training_loss_of_shard(
    model: &Wam,
    batch: &Batch,
    noise: &TrainingNoise,
    action_norm: Option<f32>,
) -> Result<Loss> {
    let out = training_forward(model, batch, noise)?;
    loss_of(model.config(), batch, noise, &out, action_norm)
}

/// The loss of a finished forward pass (see [`training_loss`]).
pub fn loss_from_output(cfg: &Config, batch: &Batch, noise: &TrainingNoise, out: &TrainingOutput) -> Result<Loss> {
    loss_of(cfg, batch, noise, out, None)
}

fn loss_of(
    cfg: &Config,
    batch: &Batch,
    noise: &TrainingNoise,
    out: &TrainingOutput,
    action_norm: Option<f32>,
) -> Result<Loss> {
    let delta = cfg.objective.delta;
    let mut total: Option<Tensor> = None;
    let mut per_stream = BTreeMap::new();
    for (&s, x_hat) in &out.x_hat {
        let w = loss_weight(&noise.tau[&s], delta)?;
        let sq = (x_hat - &out.target[&s])?.sqr()?;
        let term = match s {
            Stream::Modality(_) => (sq.mean(2)?.mean(1)? * w)?.mean(0)?,
            Stream::Actions => {
                let valid = batch.action_valid.to_dtype(DType::F32)?;
                let per_step = sq.mean(2)?; // [B, H]
                let steps = valid.sum(1)?.maximum(1.0)?;
                let per_sample = ((per_step * &valid)?.sum(1)? / steps)?;
                let labeled = batch.labeled.to_dtype(DType::F32)?;
                let sum = ((per_sample * w)? * &labeled)?.sum_all()?;
                match action_norm {
                    Some(n) => sum.affine(1.0 / n as f64, 0.0)?,
                    None => sum.broadcast_div(&labeled.sum_all()?.maximum(1.0)?)?,
                }
            }
        };
        per_stream.insert(s, term.to_scalar::<f32>()?);
        // (4): the total is the sum of the stream terms.
        total = Some(match total {
            Some(t) => (t + term)?,
            None => term,
        });
    }
    let total = total.ok_or_else(|| ModarError::Batch("no stream to supervise".into()))?;
    Ok(Loss { total, per_stream })
}
