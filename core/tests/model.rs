//! Properties that would catch a wrong model: parameter count, no target leakage through
#![allow(clippy::unwrap_used)]
//! the mask, gradients reaching every parameter, and overfitting a fixed batch.

mod common;

use candle_core::{Device, Tensor};
use candle_nn::{AdamW, Optimizer, ParamsAdamW};
use common::{fast_alloc, max_abs_diff, randomize};
use modar_core::objective::{TrainingNoise, training_forward, training_loss};
use modar_core::{Config, Formulation, Modality, Stream, Wam, synthetic};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

fn tiny(formulation: Formulation) -> Config {
    let mut cfg = Config::tiny();
    cfg.objective.formulation = formulation;
    cfg
}

#[test]
fn paper_preset_with_three_modalities_is_within_5_percent_of_30_1m() {
    fast_alloc();
    let cfg = Config::paper().with_modalities(vec![Modality::Tracks, Modality::Dino, Modality::Depth]).unwrap();
    let model = Wam::new(&cfg, 0, &Device::Cpu).unwrap();
    let n = model.params().count() as f64;
    let rel = (n - 30.1e6).abs() / 30.1e6;
    assert!(rel < 0.05, "{n} parameters is {:.1}% from 30.1M", rel * 100.0);
    // The breakdown covers every parameter exactly once.
    let parts: usize = model.parameter_breakdown().iter().map(|(_, c)| c).sum();
    assert_eq!(parts, model.params().count());
}

fn perturb_targets_from(
    batch: &modar_core::objective::Batch,
    order: &[Modality],
    k: usize,
) -> modar_core::objective::Batch {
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

#[test]
fn disjoint_and_action_only_actions_ignore_every_target() {
    fast_alloc();
    let dev = Device::Cpu;
    for formulation in [Formulation::Disjoint, Formulation::ActionOnly] {
        let cfg = tiny(formulation);
        let model = Wam::new(&cfg, 1, &dev).unwrap();
        randomize(&model, 0.05, 8);
        let batch = synthetic::batch(&cfg, 2, 3, &dev).unwrap();
        let noise = TrainingNoise::sample(&cfg, 2, &mut ChaCha8Rng::seed_from_u64(5), &dev).unwrap();
        let a = training_forward(&model, &batch, &noise).unwrap();
        let b = training_forward(&model, &perturb_targets_from(&batch, &Modality::ALL, 0), &noise).unwrap();
        let d = max_abs_diff(&a.x_hat[&Stream::Actions], &b.x_hat[&Stream::Actions]);
        assert!(d < 1e-6, "{formulation:?}: actions saw targets ({d})");
        if formulation == Formulation::Disjoint {
            // ... and each target ignores the others: change only rgb, tracks stay.
            let c = training_forward(&model, &perturb_targets_from(&batch, &Modality::ALL, 3), &noise).unwrap();
            let s = Stream::Modality(Modality::Tracks);
            assert!(max_abs_diff(&a.x_hat[&s], &c.x_hat[&s]) < 1e-6);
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
