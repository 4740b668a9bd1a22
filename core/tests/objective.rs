//! The training objective against the paper's numbers (section 3, "Training" and
//! "Flow and sampling"): how each formulation draws flow timesteps, the context-noise
//! range, and the x-prediction loss on tensors whose loss is known in closed form.
#![allow(clippy::unwrap_used)]

mod common;

use std::collections::BTreeMap;

use candle_core::{DType, Device, Tensor};
use common::{fast_alloc, max_abs_diff, randomize};
use modar_core::config::LogitNormal;
use modar_core::data::synthetic;
use modar_core::sampling::{DenoiseObserver, DenoiseStep, SampleOptions, sample, untokenize};
use modar_core::train::objective::{
    TrainingNoise, TrainingOutput, interpolate, loss_from_output, loss_weight, training_forward,
};
use modar_core::{Config, Formulation, Modality, Stream, Wam};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

/// The paper's logit-normal (mu, sigma) per stream ("Flow and sampling").
fn paper_tau(s: Stream) -> (f64, f64) {
    match s {
        Stream::Modality(Modality::Tracks) => (0.0, 1.0),
        Stream::Modality(Modality::Dino) => (-2.0, 1.0),
        Stream::Modality(Modality::Depth) => (-1.0, 1.6),
        Stream::Modality(Modality::Rgb) => (-1.0, 1.0),
        Stream::Actions => (-1.0, 1.0),
    }
}
/// Unified's one shared timestep.
const PAPER_SHARED_TAU: (f64, f64) = (-1.0, 1.0);

fn values(t: &Tensor) -> Vec<f64> {
    t.to_vec1::<f32>().unwrap().into_iter().map(f64::from).collect()
}

fn mean_std(v: &[f64]) -> (f64, f64) {
    let n = v.len() as f64;
    let mean = v.iter().sum::<f64>() / n;
    let var = v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0);
    (mean, var.sqrt())
}

/// Logits of flow times drawn in (0, 1).
fn logits(tau: &Tensor) -> Vec<f64> {
    values(tau)
        .into_iter()
        .map(|p| {
            assert!(p > 0.0 && p < 1.0, "tau {p} outside (0, 1)");
            (p / (1.0 - p)).ln()
        })
        .collect()
}

const DRAWS: usize = 2_000;

fn draw(formulation: Formulation, beta: f64, seed: u64) -> (Config, TrainingNoise) {
    let mut cfg = Config::tiny();
    cfg.objective.formulation = formulation;
    cfg.objective.context_noise_beta = beta;
    let noise = TrainingNoise::sample(&cfg, DRAWS, &mut ChaCha8Rng::seed_from_u64(seed), &Device::Cpu).unwrap();
    (cfg, noise)
}

/// With 2,000 draws the mean of the logits is within 0.022 sigma-units (1 s.e.) and the
/// std within ~1.6 %: these bounds are 4-5 standard errors, and every swap of two
/// different (mu, sigma) pairs of the paper moves one of them by 0.6 or more.
fn assert_logit_normal(what: &str, tau: &Tensor, (mu, sigma): (f64, f64)) {
    let (m, s) = mean_std(&logits(tau));
    assert!((m - mu).abs() < 0.1 * sigma.max(1.0), "{what}: logit mean {m:.3}, expected {mu}");
    assert!((s - sigma).abs() < 0.08 * sigma, "{what}: logit std {s:.3}, expected {sigma}");
}

#[test]
fn the_configured_timestep_distributions_are_the_papers() {
    let o = Config::paper().objective;
    for s in Config::paper().streams() {
        let LogitNormal { mu, sigma } = o.tau.get(s);
        assert_eq!((mu, sigma), paper_tau(s), "{s}");
    }
    assert_eq!((o.tau.shared.mu, o.tau.shared.sigma), PAPER_SHARED_TAU);
    assert_eq!(o.delta, 0.05);
    assert_eq!(o.context_noise_beta, 0.5);
    assert_eq!(o.formulation, Formulation::ModAr);
    // The tiny preset changes the network and the recipe, never the objective.
    assert_eq!(Config::tiny().objective, o);
}

#[test]
fn modar_and_independent_noise_draw_each_stream_from_its_own_distribution() {
    fast_alloc();
    for f in [Formulation::ModAr, Formulation::IndependentNoise] {
        let (cfg, noise) = draw(f, 0.5, 1);
        let streams = cfg.streams();
        assert_eq!(streams.len(), 5);
        for &s in &streams {
            assert_logit_normal(&format!("{f:?} {s}"), &noise.tau[&s], paper_tau(s));
        }
        // Independent: two streams' taus of the same sample are uncorrelated.
        let (a, b) = (values(&noise.tau[&streams[0]]), values(&noise.tau[&streams[2]]));
        let same = a.iter().zip(&b).filter(|(x, y)| x == y).count();
        assert_eq!(same, 0, "{f:?}: streams share timesteps");
        let (ma, sa) = mean_std(&a);
        let (mb, sb) = mean_std(&b);
        let corr = a.iter().zip(&b).map(|(x, y)| (x - ma) * (y - mb)).sum::<f64>() / ((DRAWS - 1) as f64 * sa * sb);
        assert!(corr.abs() < 0.1, "{f:?}: timesteps of two streams correlate ({corr:.3})");
    }
}

#[test]
fn unified_disjoint_and_action_only_share_one_timestep_from_the_shared_distribution() {
    fast_alloc();
    for f in [Formulation::Unified, Formulation::Disjoint, Formulation::ActionOnly] {
        let (cfg, noise) = draw(f, 0.5, 2);
        let streams = cfg.streams();
        let first = &noise.tau[&streams[0]];
        for s in &streams[1..] {
            assert_eq!(max_abs_diff(first, &noise.tau[s]), 0.0, "{f:?}: {s} has its own timestep");
        }
        assert_logit_normal(&format!("{f:?} shared"), first, PAPER_SHARED_TAU);
        assert!(noise.context_tau.is_empty() && noise.context_eps.is_empty(), "{f:?} has no context copies");
    }
}

#[test]
fn context_noise_levels_are_uniform_on_one_minus_beta_to_one() {
    fast_alloc();
    for beta in [0.5, 0.2] {
        let (cfg, noise) = draw(Formulation::ModAr, beta, 3);
        assert_eq!(noise.context_tau.keys().copied().collect::<Vec<_>>(), cfg.modalities(), "one per context copy");
        for (m, tau) in &noise.context_tau {
            let v = values(tau);
            assert!(v.iter().all(|&t| t >= 1.0 - beta - 1e-6 && t <= 1.0), "{m}: outside [1 - {beta}, 1]");
            // Uniform: each tenth of the interval holds ~10 % of the draws (s.e. 0.67 %),
            // and the extremes reach both ends.
            let mut bins = [0usize; 10];
            for &t in &v {
                bins[(((1.0 - t) / beta * 10.0) as usize).min(9)] += 1;
            }
            for (i, &n) in bins.iter().enumerate() {
                let share = n as f64 / DRAWS as f64;
                assert!((share - 0.1).abs() < 0.035, "{m} beta {beta}: tenth {i} holds {share:.3}");
            }
            let (lo, hi) = v.iter().fold((1f64, 0f64), |(lo, hi), &t| (lo.min(t), hi.max(t)));
            assert!(lo < 1.0 - 0.98 * beta && hi > 1.0 - 0.02 * beta, "{m}: range [{lo}, {hi}]");
        }
        // Independent per context block (the paper draws tau_j^ctx for every block j).
        let blocks: Vec<Vec<f64>> = noise.context_tau.values().map(values).collect();
        assert!(blocks[0].iter().zip(&blocks[1]).all(|(a, b)| a != b));
    }
}

#[test]
fn beta_zero_gives_exactly_clean_context_copies() {
    fast_alloc();
    let (cfg, noise) = draw(Formulation::ModAr, 0.0, 4);
    let batch = synthetic::batch(&cfg, DRAWS, 5, &Device::Cpu).unwrap();
    let targets = batch.target_tokens(&cfg).unwrap();
    for (m, tau) in &noise.context_tau {
        assert!(values(tau).iter().all(|&t| t == 1.0), "{m}");
        let x = &targets[&Stream::Modality(*m)];
        let ctx = interpolate(x, &noise.context_eps[m], tau).unwrap();
        assert_eq!(max_abs_diff(&ctx, x), 0.0, "{m}: a beta = 0 context copy is not the clean target");
    }
}

#[test]
fn the_interpolant_is_tau_x_plus_one_minus_tau_eps() {
    let dev = Device::Cpu;
    let x = Tensor::from_vec(vec![1f32, 2.0, 3.0, 4.0], (2, 1, 2), &dev).unwrap();
    let eps = Tensor::from_vec(vec![-1f32, 0.0, 10.0, 20.0], (2, 1, 2), &dev).unwrap();
    let tau = Tensor::from_vec(vec![0.25f32, 1.0], 2, &dev).unwrap();
    let got = interpolate(&x, &eps, &tau).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
    assert_eq!(got, vec![0.25 - 0.75, 0.5, 3.0, 4.0]);
}

/// Records the first Euler step of every stream.
#[derive(Default)]
struct FirstSteps(BTreeMap<Stream, (Tensor, Tensor)>);

impl DenoiseObserver for FirstSteps {
    fn on_step(&mut self, s: &DenoiseStep) {
        if s.step == 0 {
            self.0.insert(s.stream, (s.x_tau.clone(), s.x_hat.clone()));
        }
    }
}

/// The observation is clean in training exactly as at inference: the training forward
/// pass at tau = 0 with the sampler's initial noise predicts what the sampler's first
/// Euler step predicts, for the first stream of every plan (the one that sees only the
/// observation). A noised, dropped or differently conditioned observation would differ.
#[test]
fn training_sees_the_clean_observation_the_sampler_sees() {
    fast_alloc();
    let dev = Device::Cpu;
    for f in Formulation::ALL {
        let mut cfg = Config::tiny();
        cfg.objective.formulation = f;
        let model = Wam::new(&cfg, 1, &dev).unwrap();
        randomize(&model, 0.05, 2);
        let batch = synthetic::batch(&cfg, 1, 3, &dev).unwrap();
        let first = cfg.objective.formulation.sampling_phases(&cfg.modalities())[0].clone();
        let seed = 17;
        let mut seen = FirstSteps::default();
        sample(&model, &batch.obs, SampleOptions::from_config(&model, seed), &mut seen).unwrap();
        // The sampler's initial noise: standard normals from ChaCha8(seed), phase by phase,
        // stream by stream in plan order.
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut noise = TrainingNoise::sample(&cfg, 1, &mut ChaCha8Rng::seed_from_u64(9), &dev).unwrap();
        for &s in &first {
            let shape = (1, cfg.model.stream_tokens(s), cfg.model.token_dim(s));
            let v: Vec<f32> = (0..shape.1 * shape.2).map(|_| StandardNormal.sample(&mut rng)).collect();
            noise.eps.insert(s, Tensor::from_vec(v, shape, &dev).unwrap());
        }
        for s in cfg.streams() {
            noise.tau.insert(s, Tensor::zeros(1, DType::F32, &dev).unwrap());
        }
        let out = training_forward(&model, &batch, &noise).unwrap();
        // Only plans whose first phase is one stream see nothing else at tau = 0 in both;
        // Unified-style plans denoise every stream jointly, all at tau = 0 here too.
        for &s in &first {
            let (x_tau, x_hat) = &seen.0[&s];
            let ours = untokenize(&model, s, &noise.eps[&s]).unwrap();
            assert!(max_abs_diff(&ours, x_tau) < 1e-5, "{f:?} {s}: the sampler's start is not this noise");
            let pred = untokenize(&model, s, &out.x_hat[&s]).unwrap();
            let d = max_abs_diff(&pred, x_hat);
            assert!(d < 1e-4, "{f:?} {s}: training and sampling predict differently ({d})");
        }
    }
}

// ---- The loss on hand-built tensors ----------------------------------------------

#[test]
fn the_loss_weight_is_one_over_max_one_minus_tau_delta_squared() {
    let tau = Tensor::from_vec(vec![0.0f32, 0.2, 0.5, 0.95, 0.99, 1.0], 6, &Device::Cpu).unwrap();
    let w = loss_weight(&tau, 0.05).unwrap().to_vec1::<f32>().unwrap();
    let expect = [1.0, 1.5625, 4.0, 400.0, 400.0, 400.0];
    for (i, (&got, want)) in w.iter().zip(expect).enumerate() {
        assert!(
            (got - want).abs() <= 1e-4 * want,
            "tau {}: weight {got}, expected {want}",
            [0.0, 0.2, 0.5, 0.95, 0.99, 1.0][i]
        );
    }
}

/// A batch of `b` samples and a forward output whose every difference x_hat - x is a
/// chosen constant per (stream, sample), so each term is known in closed form.
fn hand_built(
    cfg: &Config,
    taus: &[f32],
    diff: impl Fn(Stream, usize) -> f32,
) -> (modar_core::Batch, TrainingNoise, TrainingOutput) {
    let dev = Device::Cpu;
    let b = taus.len();
    let batch = synthetic::batch(cfg, b, 1, &dev).unwrap();
    let mut noise = TrainingNoise::sample(cfg, b, &mut ChaCha8Rng::seed_from_u64(2), &dev).unwrap();
    let (mut x_hat, mut target) = (BTreeMap::new(), BTreeMap::new());
    for s in cfg.streams() {
        noise.tau.insert(s, Tensor::from_vec(taus.to_vec(), b, &dev).unwrap());
        let shape = (b, cfg.model.stream_tokens(s), cfg.model.token_dim(s));
        let x = Tensor::randn(0f32, 1.0, shape, &dev).unwrap();
        let d: Vec<f32> = (0..b).map(|i| diff(s, i)).collect();
        let d = Tensor::from_vec(d, (b, 1, 1), &dev).unwrap();
        x_hat.insert(s, x.broadcast_add(&d).unwrap());
        target.insert(s, x);
    }
    (batch, noise, TrainingOutput { x_hat, target })
}

#[test]
fn each_stream_term_is_the_weighted_mean_squared_error_and_the_total_their_sum() {
    let mut cfg = Config::tiny();
    cfg.objective.formulation = Formulation::ModAr;
    let taus = [0.2f32, 0.99, 0.5];
    let weights = [1.5625f64, 400.0, 4.0];
    // Stream k, sample i: x_hat - x = (k + 1) * (i + 1) / 10 in every token and channel.
    let streams = cfg.streams();
    let k = |s: Stream| streams.iter().position(|&t| t == s).unwrap() as f32;
    let diff = |s: Stream, i: usize| (k(s) + 1.0) * (i as f32 + 1.0) / 10.0;
    let (mut batch, noise, out) = hand_built(&cfg, &taus, diff);
    // All three samples labeled, every action step valid: the action term is a mean too.
    batch.labeled = Tensor::ones(3, DType::F32, &Device::Cpu).unwrap();
    let loss = loss_from_output(&cfg, &batch, &noise, &out).unwrap();
    let mut total = 0.0;
    for &s in &streams {
        let want: f64 = (0..3).map(|i| weights[i] * f64::from(diff(s, i)).powi(2)).sum::<f64>() / 3.0;
        let got = f64::from(loss.per_stream[&s]);
        assert!((got - want).abs() < 1e-4 * want, "{s}: {got}, expected {want}");
        total += want;
    }
    let got = f64::from(loss.total.to_scalar::<f32>().unwrap());
    assert!((got - total).abs() < 1e-4 * total, "total {got}, expected the sum {total}");
}

#[test]
fn actionless_samples_and_padded_action_steps_contribute_nothing() {
    let dev = Device::Cpu;
    let cfg = Config::tiny();
    let taus = [0.5f32, 0.5, 0.2, 0.99];
    let (mut batch, noise, mut out) = hand_built(&cfg, &taus, |_, _| 1.0);
    let h = cfg.model.horizon;
    // Sample 0: labeled, all 16 steps valid, error 1.
    // Sample 1: labeled, the last 10 steps are end-of-episode padding with a huge error.
    // Samples 2 and 3: actionless, huge errors everywhere (and a heavy weight on 3).
    batch.labeled = Tensor::from_vec(vec![1f32, 1.0, 0.0, 0.0], 4, &dev).unwrap();
    let valid: Vec<f32> = (0..4 * h).map(|j| if j / h == 1 && j % h >= 6 { 0.0 } else { 1.0 }).collect();
    batch.action_valid = Tensor::from_vec(valid, (4, h), &dev).unwrap();
    let a = Stream::Actions;
    let target = out.target[&a].clone();
    let mut d = vec![1f32; 4 * h * cfg.model.action_dim];
    for (j, v) in d.iter_mut().enumerate() {
        let (sample, step) = (j / (h * cfg.model.action_dim), (j / cfg.model.action_dim) % h);
        if sample >= 2 || (sample == 1 && step >= 6) {
            *v = 1000.0;
        }
    }
    let d = Tensor::from_vec(d, target.shape(), &dev).unwrap();
    out.x_hat.insert(a, (&target + d).unwrap());
    let loss = loss_from_output(&cfg, &batch, &noise, &out).unwrap();
    // Both labeled samples have error 1 on their valid steps and weight 4 (tau 0.5):
    // the term averages over labeled samples, each over its own valid steps.
    let got = loss.per_stream[&a];
    assert!((got - 4.0).abs() < 1e-4, "actions term {got}, expected 4");
    // Without a single labeled sample the action term is zero, not NaN.
    batch.labeled = Tensor::zeros(4, DType::F32, &dev).unwrap();
    let none = loss_from_output(&cfg, &batch, &noise, &out).unwrap();
    assert_eq!(none.per_stream[&a], 0.0);
    // The future-observation terms still count every sample (actionless ones too).
    let s = Stream::Modality(Modality::Depth);
    let want = (4.0 + 4.0 + 1.5625 + 400.0) / 4.0;
    assert!((none.per_stream[&s] - want).abs() < 1e-3, "{}: {} vs {want}", s, none.per_stream[&s]);
}

// ---- The proprio augmentation ----------------------------------------------------

/// `train.proprio_noise` is an input augmentation: standard normals times sigma added to
/// the normalized proprio of the training forward, drawn after every other draw (a run
/// without it draws what it drew before the option existed), never in the targets and
/// never in validation.
#[test]
fn proprio_noise_perturbs_the_proprio_input_only_and_not_validation() {
    fast_alloc();
    let dev = Device::Cpu;
    let clean_cfg = Config::tiny();
    let mut cfg = clean_cfg.clone();
    cfg.train.proprio_noise = 0.5;
    let clean = TrainingNoise::sample(&clean_cfg, DRAWS, &mut ChaCha8Rng::seed_from_u64(4), &dev).unwrap();
    let noisy = TrainingNoise::sample(&cfg, DRAWS, &mut ChaCha8Rng::seed_from_u64(4), &dev).unwrap();
    assert!(clean.proprio.is_none());
    let same = |a: &BTreeMap<Stream, Tensor>, b: &BTreeMap<Stream, Tensor>| {
        a.keys().eq(b.keys()) && a.iter().all(|(k, t)| max_abs_diff(t, &b[k]) == 0.0)
    };
    assert!(same(&clean.tau, &noisy.tau) && same(&clean.eps, &noisy.eps), "the other draws changed");
    for (m, t) in &clean.context_eps {
        assert_eq!(max_abs_diff(t, &noisy.context_eps[m]), 0.0, "context noise of {m} changed");
        assert_eq!(max_abs_diff(&clean.context_tau[m], &noisy.context_tau[m]), 0.0);
    }
    let p = noisy.proprio.as_ref().expect("proprio noise drawn");
    assert_eq!(p.dims(), [DRAWS, cfg.model.proprio_dim]);
    let (m, s) = mean_std(&values(&p.flatten_all().unwrap()));
    // 28,000 draws: the mean's standard error is 0.003, the std's 0.4 %.
    assert!(m.abs() < 0.02 && (s - 0.5).abs() < 0.02, "proprio noise mean {m:.4}, std {s:.4}, expected 0 and 0.5");

    // In the forward pass it is exactly a shift of the proprio input (a model without
    // statistics normalizes proprio as the identity), and the targets stay clean.
    let b = 4;
    let model = Wam::new(&cfg, 1, &dev).unwrap();
    randomize(&model, 0.05, 3);
    let mut batch = synthetic::batch(&cfg, b, 5, &dev).unwrap();
    batch.obs.has_proprio = Tensor::ones(b, DType::F32, &dev).unwrap();
    let noisy = TrainingNoise::sample(&cfg, b, &mut ChaCha8Rng::seed_from_u64(6), &dev).unwrap();
    let mut without = noisy.clone();
    without.proprio = None;
    let out = training_forward(&model, &batch, &noisy).unwrap();
    let plain = training_forward(&model, &batch, &without).unwrap();
    let mut shifted = batch.clone();
    shifted.obs.proprio = (&batch.obs.proprio + noisy.proprio.as_ref().unwrap()).unwrap();
    let moved = training_forward(&model, &shifted, &without).unwrap();
    for s in cfg.streams() {
        assert!(max_abs_diff(&out.x_hat[&s], &moved.x_hat[&s]) < 1e-5, "{s}: not a shift of the proprio input");
        assert!(max_abs_diff(&out.x_hat[&s], &plain.x_hat[&s]) > 1e-4, "{s}: the noise did not reach the prediction");
        assert_eq!(max_abs_diff(&out.target[&s], &plain.target[&s]), 0.0, "{s}: the noise reached the target");
    }

    // Validation measures the clean model: the same loss with and without the option.
    let clean_model = Wam::new(&clean_cfg, 1, &dev).unwrap();
    randomize(&clean_model, 0.05, 3);
    let batches = [batch];
    let (a, _) = modar_core::train::evaluate(&model, &batches, 8).unwrap();
    let (c, _) = modar_core::train::evaluate(&clean_model, &batches, 8).unwrap();
    assert_eq!(a, c, "validation loss {a} with proprio noise configured, {c} without");
}
