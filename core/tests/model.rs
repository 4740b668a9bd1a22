//! Properties that would catch a wrong model: the exact parameter count, no target
//! leakage through the mask, context noise only where the mask allows, gradients reaching
//! every parameter, and overfitting a fixed batch.
#![allow(clippy::unwrap_used)]

mod common;

use candle_core::{Device, Tensor};
use candle_nn::{AdamW, Optimizer, ParamsAdamW};
use common::{fast_alloc, max_abs_diff, randomize};
use modar_core::Batch;
use modar_core::data::synthetic;
use modar_core::train::objective::{TrainingNoise, training_forward, training_loss};
use modar_core::{Config, Formulation, Modality, Stream, Wam};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

fn tiny(formulation: Formulation) -> Config {
    let mut cfg = Config::tiny();
    cfg.objective.formulation = formulation;
    cfg
}

/// The paper's architecture ("Architecture" and "Modality tokenization") counted by hand:
/// a linear layer has in * out + out parameters; a DiT block at width w conditioned on the
/// trunk width D has qkv, proj, a 4x MLP and a 6w adaLN-Zero modulation; the final layer a
/// 2w modulation and the head; every embedded stream a projection to D and a modality
/// embedding; tracks a query-position projection; the condition a 256-frequency timestep
/// MLP, proprio (14) with a null embedding, and a task table.
fn paper_parameter_count(predicted: &[Modality]) -> Vec<(String, usize)> {
    let d = 384;
    let lin = |i: usize, o: usize| i * o + o;
    let block = |w: usize| lin(w, 3 * w) + lin(w, w) + lin(w, 4 * w) + lin(4 * w, w) + lin(d, 6 * w);
    let token_dim = |s: Stream| match s {
        Stream::Modality(Modality::Rgb) => 14 * 14 * 3,
        Stream::Modality(Modality::Depth) => 14 * 14,
        Stream::Modality(Modality::Dino) => 384,
        Stream::Modality(Modality::Tracks) => 3,
        Stream::Actions => 14,
    };
    // (blocks, width): two 384 blocks for dino, depth, rgb; one 128 block for tracks;
    // two 128 blocks for actions.
    let expert = |s: Stream| match s {
        Stream::Modality(Modality::Tracks) => (1, 128),
        Stream::Actions => (2, 128),
        _ => (2, 384),
    };
    let streams: Vec<Stream> = predicted.iter().map(|&m| Stream::Modality(m)).chain([Stream::Actions]).collect();
    let mut parts = vec![("trunk".to_string(), 6 * block(d))];
    for &s in &streams {
        let (blocks, w) = expert(s);
        let in_proj = if w == d { 0 } else { lin(d, w) };
        parts.push((format!("expert {s}"), in_proj + blocks * block(w)));
        parts.push((format!("head {s}"), lin(d, 2 * w) + lin(w, token_dim(s))));
    }
    let mut embedded =
        vec![Stream::Modality(Modality::Rgb), Stream::Modality(Modality::Depth), Stream::Modality(Modality::Dino)];
    let more: Vec<Stream> = streams.iter().copied().filter(|s| !embedded.contains(s)).collect();
    embedded.extend(more);
    let inputs: usize = embedded.iter().map(|&s| lin(token_dim(s), d)).sum::<usize>() + lin(2, d);
    parts.push(("input projections".into(), inputs));
    let n_tasks = 8;
    let cond = embedded.len() * d + lin(256, d) + lin(d, d) + lin(14, d) + d + n_tasks * d;
    parts.push(("modality/timestep/proprio/task embeddings".into(), cond));
    parts
}

#[test]
fn the_paper_preset_has_exactly_the_papers_parameters_part_by_part() {
    fast_alloc();
    use Modality::{Depth, Dino, Rgb, Tracks};
    for (predicted, total) in [(vec![Tracks, Dino, Depth], 29_908_309), (vec![Tracks, Dino, Depth, Rgb], 35_750_305)] {
        let cfg = Config::paper().with_modalities(predicted.clone()).unwrap();
        let model = Wam::new(&cfg, 0, &Device::Cpu).unwrap();
        assert_eq!(model.parameter_breakdown(), paper_parameter_count(&predicted), "{predicted:?}");
        assert_eq!(model.params().count(), total, "{predicted:?}");
        // The breakdown covers every parameter exactly once.
        let parts: usize = model.parameter_breakdown().iter().map(|(_, c)| c).sum();
        assert_eq!(parts, total);
    }
    // The paper reports 30.1M for tracks, DINO and depth; the 0.6 % gap is in the parts
    // the paper leaves open (docs/architecture.md, "Choices the paper leaves open").
    let rel = (29_908_309f64 - 30.1e6).abs() / 30.1e6;
    assert!(rel < 0.01, "{rel}");
}

fn perturb_targets_from(batch: &modar_core::Batch, order: &[Modality], k: usize) -> modar_core::Batch {
    let mut b = batch.clone();
    for m in &order[k..] {
        let t = &b.targets[m];
        let changed = (t + Tensor::randn(0f32, 1.0, t.shape(), &Device::Cpu).unwrap()).unwrap();
        b.targets.insert(*m, changed);
    }
    b
}

#[test]
fn modar_predictions_never_see_later_targets_but_unified_ones_do() {
    fast_alloc();
    let dev = Device::Cpu;
    let order = Modality::ALL.to_vec();
    for formulation in [Formulation::ModAr, Formulation::Unified] {
        let cfg = tiny(formulation);
        let model = Wam::new(&cfg, 1, &dev).unwrap();
        randomize(&model, 0.05, 7);
        let batch = synthetic::batch(&cfg, 2, 3, &dev).unwrap();
        let noise = TrainingNoise::sample(&cfg, 2, &mut ChaCha8Rng::seed_from_u64(5), &dev).unwrap();
        let base = training_forward(&model, &batch, &noise).unwrap();
        for k in 1..order.len() {
            let changed = training_forward(&model, &perturb_targets_from(&batch, &order, k), &noise).unwrap();
            for (i, m) in order.iter().enumerate() {
                let s = Stream::Modality(*m);
                let d = max_abs_diff(&base.x_hat[&s], &changed.x_hat[&s]);
                if i < k && formulation == Formulation::ModAr {
                    assert!(d < 1e-6, "ModAR: {m} changed by {d} when targets from {} on changed", order[k]);
                } else {
                    assert!(d > 1e-4, "{formulation:?}: {m} did not react ({d}) to targets from {}", order[k]);
                }
            }
            // Actions always condition on every (context copy of a) target.
            let d = max_abs_diff(&base.x_hat[&Stream::Actions], &changed.x_hat[&Stream::Actions]);
            assert!(d > 1e-4, "{formulation:?}: actions ignored targets ({d})");
        }
    }
}

/// A randomised tiny model of `formulation` (every zero-initialised layer active), a
/// two-sample batch and fixed training noise.
fn randomized(formulation: Formulation, seed: u64) -> (Config, Wam, Batch, TrainingNoise) {
    fast_alloc();
    let dev = Device::Cpu;
    let cfg = tiny(formulation);
    let model = Wam::new(&cfg, 1, &dev).unwrap();
    randomize(&model, 0.05, seed);
    let batch = synthetic::batch(&cfg, 2, 3, &dev).unwrap();
    let noise = TrainingNoise::sample(&cfg, 2, &mut ChaCha8Rng::seed_from_u64(5), &dev).unwrap();
    (cfg, model, batch, noise)
}

#[test]
fn disjoint_actions_ignore_every_target_and_targets_ignore_each_other() {
    let (_, model, batch, noise) = randomized(Formulation::Disjoint, 8);
    let a = training_forward(&model, &batch, &noise).unwrap();
    let b = training_forward(&model, &perturb_targets_from(&batch, &Modality::ALL, 0), &noise).unwrap();
    let d = max_abs_diff(&a.x_hat[&Stream::Actions], &b.x_hat[&Stream::Actions]);
    assert!(d < 1e-6, "Disjoint: actions saw targets ({d})");
    // ... and each target ignores the others: change only rgb, tracks stay, rgb moves.
    let c = training_forward(&model, &perturb_targets_from(&batch, &Modality::ALL, 3), &noise).unwrap();
    let s = Stream::Modality(Modality::Tracks);
    assert!(max_abs_diff(&a.x_hat[&s], &c.x_hat[&s]) < 1e-6);
    let s = Stream::Modality(Modality::Rgb);
    assert!(max_abs_diff(&a.x_hat[&s], &c.x_hat[&s]) > 1e-4, "rgb must react to its own noisy copy");
}

#[test]
fn action_only_trains_on_the_observation_and_its_actions_alone() {
    let (_, model, batch, noise) = randomized(Formulation::ActionOnly, 8);
    let a = training_forward(&model, &batch, &noise).unwrap();
    // Nothing but the action chunk is predicted or supervised ...
    assert_eq!(a.x_hat.keys().copied().collect::<Vec<_>>(), vec![Stream::Actions]);
    assert_eq!(a.target.keys().copied().collect::<Vec<_>>(), vec![Stream::Actions]);
    // ... and the actions depend on the observation (a policy that ignored it would pass
    // every "ignores the targets" check).
    let mut other = batch.clone();
    let rgb = &other.obs.frames[&Modality::Rgb];
    other.obs.frames.insert(Modality::Rgb, (rgb + 0.5).unwrap());
    let b = training_forward(&model, &other, &noise).unwrap();
    let d = max_abs_diff(&a.x_hat[&Stream::Actions], &b.x_hat[&Stream::Actions]);
    assert!(d > 1e-4, "Action-only actions ignore the observation ({d})");
}

/// ModAR's context noise enters only where the block-causal rule lets a context copy be
/// seen: perturbing context copy k (its noise, or its noise level) must leave the
/// predictions of modalities 1..=k unchanged (k itself included: a prediction copy that
/// saw its own context copy would be reading the clean target) and change every later
/// modality and the actions.
#[test]
fn context_noise_of_a_modality_reaches_only_later_modalities_and_the_actions() {
    let dev = Device::Cpu;
    let (cfg, model, batch, noise) = randomized(Formulation::ModAr, 12);
    let order = cfg.modalities();
    assert_eq!(order, Modality::ALL.to_vec());
    let base = training_forward(&model, &batch, &noise).unwrap();
    for (k, m) in order.iter().enumerate() {
        for what in ["noise", "level"] {
            let mut changed = noise.clone();
            if what == "noise" {
                let e = &noise.context_eps[m];
                changed.context_eps.insert(*m, Tensor::randn(0f32, 1.0, e.shape(), &dev).unwrap());
            } else {
                changed.context_tau.insert(*m, Tensor::from_vec(vec![0.55f32, 0.6], 2, &dev).unwrap());
            }
            let out = training_forward(&model, &batch, &changed).unwrap();
            for (j, other) in order.iter().enumerate() {
                let s = Stream::Modality(*other);
                let d = max_abs_diff(&base.x_hat[&s], &out.x_hat[&s]);
                if j <= k {
                    assert!(d < 1e-6, "context {what} of {m} reached the prediction of {other} ({d})");
                } else {
                    assert!(d > 1e-4, "{other} ignores the context copy of {m} ({what}: {d})");
                }
            }
            let d = max_abs_diff(&base.x_hat[&Stream::Actions], &out.x_hat[&Stream::Actions]);
            assert!(d > 1e-4, "actions ignore the context copy of {m} ({what}: {d})");
        }
    }
}

#[test]
fn every_parameter_gets_a_nonzero_gradient_in_every_formulation() {
    fast_alloc();
    let dev = Device::Cpu;
    for formulation in Formulation::ALL {
        let cfg = tiny(formulation);
        let model = Wam::new(&cfg, 2, &dev).unwrap();
        randomize(&model, 0.05, 9);
        let mut batch = synthetic::batch(&cfg, 4, 4, &dev).unwrap();
        if formulation == Formulation::ActionOnly {
            // Action-only trains on labeled samples only; one of them lacks proprio so the
            // null embedding is exercised too.
            batch.labeled = Tensor::ones(4, candle_core::DType::F32, &dev).unwrap();
        }
        let noise = TrainingNoise::sample(&cfg, 4, &mut ChaCha8Rng::seed_from_u64(6), &dev).unwrap();
        let loss = training_loss(&model, &batch, &noise).unwrap();
        let grads = loss.total.backward().unwrap();
        let mut dead = Vec::new();
        for (name, var) in model.params().vars() {
            let g = grads.get(var.as_tensor()).map(|g| g.sqr().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap());
            match g {
                Some(v) if v > 0.0 && v.is_finite() => {}
                _ => dead.push(format!("{name} ({g:?})")),
            }
        }
        assert!(dead.is_empty(), "{formulation:?}: no gradient for {dead:?}");
    }
}

#[test]
fn action_loss_counts_only_labeled_samples() {
    fast_alloc();
    let dev = Device::Cpu;
    let cfg = tiny(Formulation::ModAr);
    let model = Wam::new(&cfg, 3, &dev).unwrap();
    randomize(&model, 0.05, 10);
    let batch = synthetic::batch(&cfg, 4, 4, &dev).unwrap(); // samples 2, 3 are actionless
    let noise = TrainingNoise::sample(&cfg, 4, &mut ChaCha8Rng::seed_from_u64(6), &dev).unwrap();
    let base = training_loss(&model, &batch, &noise).unwrap();
    let mut other = batch.clone();
    let scale = Tensor::from_vec(vec![1f32, 1.0, 50.0, 50.0], (4, 1, 1), &dev).unwrap();
    other.actions = batch.actions.broadcast_mul(&scale).unwrap();
    let changed = training_loss(&model, &other, &noise).unwrap();
    let (a, b) = (base.per_stream[&Stream::Actions], changed.per_stream[&Stream::Actions]);
    assert!((a - b).abs() <= 1e-5 * a.abs().max(1.0), "actionless actions leaked into the loss: {a} vs {b}");
    other.labeled = Tensor::ones(4, candle_core::DType::F32, &dev).unwrap();
    let all = training_loss(&model, &other, &noise).unwrap();
    assert!(all.per_stream[&Stream::Actions] > 10.0 * a, "labeling them must count them");
}

#[test]
fn overfitting_one_fixed_batch_drops_the_loss_tenfold() {
    fast_alloc();
    let dev = Device::Cpu;
    let cfg = tiny(Formulation::ModAr);
    let model = Wam::new(&cfg, 4, &dev).unwrap();
    let batch = synthetic::batch(&cfg, 2, 11, &dev).unwrap();
    // Fixed noise and timesteps too: the network can then memorise the batch exactly.
    let noise = TrainingNoise::sample(&cfg, 2, &mut ChaCha8Rng::seed_from_u64(12), &dev).unwrap();
    let vars = model.params().vars().into_iter().map(|(_, v)| v).collect();
    let mut opt =
        AdamW::new(vars, ParamsAdamW { lr: 2e-3, beta1: 0.9, beta2: 0.95, eps: 1e-8, weight_decay: 0.0 }).unwrap();
    let first = training_loss(&model, &batch, &noise).unwrap().total.to_scalar::<f32>().unwrap();
    let mut last = first;
    for _ in 0..100 {
        let loss = training_loss(&model, &batch, &noise).unwrap();
        last = loss.total.to_scalar::<f32>().unwrap();
        opt.backward_step(&loss.total).unwrap();
    }
    assert!(last.is_finite() && last * 10.0 < first, "loss {first} -> {last}");
}

#[test]
fn the_inference_model_computes_the_same_function_with_fused_kernels() {
    fast_alloc();
    let dev = Device::Cpu;
    let cfg = tiny(Formulation::ModAr);
    let model = Wam::new(&cfg, 5, &dev).unwrap();
    randomize(&model, 0.05, 11);
    let frozen = model.inference().unwrap();
    let batch = synthetic::batch(&cfg, 2, 3, &dev).unwrap();
    let noise = TrainingNoise::sample(&cfg, 2, &mut ChaCha8Rng::seed_from_u64(5), &dev).unwrap();
    let a = training_forward(&model, &batch, &noise).unwrap();
    let b = training_forward(&frozen, &batch, &noise).unwrap();
    for (s, x) in &a.x_hat {
        assert!(x.track_op() && !b.x_hat[s].track_op(), "{s}: only the trainable model records a graph");
        let d = max_abs_diff(x, &b.x_hat[s]);
        assert!(d < 1e-4, "{s}: fused and differentiable paths differ by {d}");
    }
    // Weight updates show through the frozen view (sample 1 has no proprio, so its
    // actions depend on the null embedding).
    let vars = model.params().vars();
    let (_, null) = vars.iter().find(|(n, _)| n == "cond.null_proprio").unwrap();
    null.set(&null.as_tensor().zeros_like().unwrap()).unwrap();
    let c = training_forward(&frozen, &batch, &noise).unwrap();
    let s = Stream::Actions;
    assert!(max_abs_diff(&b.x_hat[&s], &c.x_hat[&s]) > 1e-6);
}
