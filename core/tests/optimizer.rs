//! Two optimizer steps of the trainer against AdamW written out in closed form with the
//! paper's numbers (section "Optimization": betas (0.9, 0.95), weight decay 0.1,
//! gradient clipping at 1.0, EMA 0.999, linear warmup): bias correction, decoupled decay
//! on matrices only, global-norm clipping, the warmup learning rate and the EMA update.
#![allow(clippy::unwrap_used)]

mod common;

use std::collections::BTreeMap;

use candle_core::{Device, Tensor};
use common::{fast_alloc, micro, randomize};
use modar_core::Batch;
use modar_core::Config;
use modar_core::data::synthetic;
use modar_core::train::objective::{TrainingNoise, training_loss};
use modar_core::train::{Trainer, step_rng};

const BETA1: f64 = 0.9;
const BETA2: f64 = 0.95;
const WEIGHT_DECAY: f64 = 0.1;
const EPS: f64 = 1e-8;

type Values = BTreeMap<String, Vec<f64>>;

fn flat(t: &Tensor) -> Vec<f64> {
    t.flatten_all().unwrap().to_vec1::<f32>().unwrap().into_iter().map(f64::from).collect()
}

fn weights(trainer: &Trainer) -> (Values, Values) {
    let c = trainer.checkpoint().unwrap();
    let raw = c.weights.iter().map(|(n, t)| (n.clone(), flat(t))).collect();
    let ema = c.ema.unwrap().iter().map(|(n, t)| (n.clone(), flat(t))).collect();
    (raw, ema)
}

/// The gradient the trainer's next step will see: same noise stream, same weights.
fn gradients(trainer: &Trainer, batch: &Batch) -> Values {
    let cfg = trainer.config();
    let mut rng = step_rng(trainer.state().seed, trainer.state().step);
    let noise = TrainingNoise::sample(cfg, batch.batch_size().unwrap(), &mut rng, &Device::Cpu).unwrap();
    let loss = training_loss(trainer.model(), batch, &noise).unwrap();
    let grads = loss.total.backward().unwrap();
    trainer
        .model()
        .params()
        .vars()
        .into_iter()
        .map(|(n, v)| {
            let g = grads.get(v.as_tensor()).unwrap_or_else(|| panic!("{n} has no gradient"));
            (n, flat(g))
        })
        .collect()
}

fn norm(g: &Values) -> f64 {
    g.values().flatten().map(|x| x * x).sum::<f64>().sqrt()
}

/// AdamW in closed form over several steps, from zero moments.
struct Reference {
    m: Values,
    v: Values,
    n: i32,
}

impl Reference {
    fn new() -> Self {
        Self { m: Values::new(), v: Values::new(), n: 0 }
    }

    /// theta after one step with gradient `g` (already clipped by the caller's rule).
    fn step(&mut self, theta: &Values, g: &Values, clip: f64, lr: f64, shapes: &BTreeMap<String, usize>) -> Values {
        self.n += 1;
        let c = if norm(g) > clip { clip / norm(g) } else { 1.0 };
        let mut out = Values::new();
        for (name, th) in theta {
            let gi: Vec<f64> = g[name].iter().map(|x| x * c).collect();
            let m = self.m.entry(name.clone()).or_insert_with(|| vec![0.0; th.len()]);
            let v = self.v.entry(name.clone()).or_insert_with(|| vec![0.0; th.len()]);
            // Decoupled decay for matrices only (rank >= 2); biases, gains and
            // one-row embeddings are not decayed.
            let wd = if shapes[name] >= 2 { WEIGHT_DECAY } else { 0.0 };
            let next = th
                .iter()
                .enumerate()
                .map(|(i, &t)| {
                    m[i] = BETA1 * m[i] + (1.0 - BETA1) * gi[i];
                    v[i] = BETA2 * v[i] + (1.0 - BETA2) * gi[i] * gi[i];
                    let m_hat = m[i] / (1.0 - BETA1.powi(self.n));
                    let v_hat = v[i] / (1.0 - BETA2.powi(self.n));
                    t * (1.0 - lr * wd) - lr * m_hat / (v_hat.sqrt() + EPS)
                })
                .collect();
            out.insert(name.clone(), next);
        }
        out
    }
}

fn ema(prev: &Values, theta: &Values, d: f64) -> Values {
    prev.iter()
        .map(|(n, e)| (n.clone(), e.iter().zip(&theta[n]).map(|(e, t)| d * e + (1.0 - d) * t).collect()))
        .collect()
}

/// Largest |a - b| over every value, and the tensor it is in.
fn worst(a: &Values, b: &Values) -> (f64, String) {
    let mut out = (0.0, String::new());
    for (n, x) in a {
        for (p, q) in x.iter().zip(&b[n]) {
            if (p - q).abs() > out.0 {
                out = ((p - q).abs(), n.clone());
            }
        }
    }
    out
}

fn batches(cfg: &Config) -> [Batch; 2] {
    let dev = Device::Cpu;
    let first = synthetic::batch(cfg, 4, 21, &dev).unwrap();
    // A second batch with targets three times larger: its gradient norm differs from the
    // first one's, so clipping (which scales each step by clip / norm) changes the second
    // step. Adam is invariant to one common scale of every gradient, not to two.
    let mut second = synthetic::batch(cfg, 4, 22, &dev).unwrap();
    for t in second.targets.values_mut() {
        *t = (&*t * 3.0).unwrap();
    }
    second.actions = (&second.actions * 3.0).unwrap();
    [first, second]
}

/// Runs two trainer steps with gradient clip `clip` and checks them against the
/// closed form. Returns the closed-form weights after two steps (for comparisons).
fn two_steps_match_closed_form(clip_of: impl Fn(f64) -> f64) -> (f64, Values) {
    fast_alloc();
    let mut cfg = micro();
    // micro(): batch 4, warmup over 8 samples, peak 1e-3; the rest is the paper's recipe.
    let t = &cfg.train;
    assert_eq!((t.beta1, t.beta2, t.weight_decay, t.eps), (BETA1, BETA2, WEIGHT_DECAY, EPS));
    let dev = Device::Cpu;
    let probe = Trainer::new(&cfg, None, vec!["lift".into()], &dev).unwrap();
    randomize(probe.model(), 0.05, 3);
    let [b1, b2] = batches(&cfg);
    let n1 = norm(&gradients(&probe, &b1));
    cfg.train.grad_clip = clip_of(n1);
    let clip = cfg.train.grad_clip;

    let mut trainer = Trainer::new(&cfg, None, vec!["lift".into()], &dev).unwrap();
    randomize(trainer.model(), 0.05, 3);
    let shapes: BTreeMap<String, usize> =
        trainer.model().params().vars().into_iter().map(|(n, v)| (n, v.rank())).collect();
    let (theta0, ema0) = weights(&trainer);
    let mut reference = Reference::new();

    // Step 1: lr = 1e-3 * 4 / 8 (the first warmup rate), EMA decay (1 + 0) / (10 + 0).
    let g1 = gradients(&trainer, &b1);
    let r1 = trainer.step(&b1).unwrap();
    assert!((r1.grad_norm - norm(&g1)).abs() < 1e-6 * norm(&g1), "reported norm is the pre-clip norm");
    assert!((r1.lr - 5e-4).abs() < 1e-15, "first warmup rate {}", r1.lr);
    let want1 = reference.step(&theta0, &g1, clip, 5e-4, &shapes);
    let ema1 = ema(&ema0, &want1, 0.1);
    let (theta1, got_ema1) = weights(&trainer);
    let (d, name) = worst(&theta1, &want1);
    assert!(d < 1e-7, "step 1: {name} differs from closed-form AdamW by {d}");
    let (d, name) = worst(&got_ema1, &ema1);
    assert!(d < 1e-7, "step 1: EMA of {name} differs by {d}");

    // Step 2: the warmup is over (8 samples seen), EMA decay 2 / 11.
    let g2 = gradients(&trainer, &b2);
    let r2 = trainer.step(&b2).unwrap();
    assert!((r2.lr - 1e-3).abs() < 1e-15);
    let want2 = reference.step(&want1, &g2, clip, 1e-3, &shapes);
    let ema2 = ema(&ema1, &want2, 2.0 / 11.0);
    let (theta2, got_ema2) = weights(&trainer);
    let (d, name) = worst(&theta2, &want2);
    assert!(d < 2e-7, "step 2: {name} differs from closed-form AdamW by {d}");
    let (d, name) = worst(&got_ema2, &ema2);
    assert!(d < 2e-7, "step 2: EMA of {name} differs by {d}");
    (n1 / norm(&g2), want2)
}

#[test]
fn adamw_steps_match_the_closed_form_with_clipping_active() {
    // Clip at a quarter of the first gradient's norm: both steps are clipped.
    let (ratio, clipped) = two_steps_match_closed_form(|n1| n1 / 4.0);
    assert!((ratio - 1.0).abs() > 0.2, "the two steps' norms must differ for this test to see clipping ({ratio})");
    // Not vacuous: clipping changed the second step (compare with a run that never clips).
    let (_, unclipped) = two_steps_match_closed_form(|_| 1e12);
    let (d, _) = worst(&clipped, &unclipped);
    assert!(d > 1e-6, "clipped and unclipped runs agree ({d}): the clip had no effect");
}

#[test]
fn adamw_steps_match_the_closed_form_when_the_norm_is_under_the_clip() {
    two_steps_match_closed_form(|n1| n1 * 100.0);
}

#[test]
fn the_recipe_is_the_papers() {
    let t = Config::paper().train;
    assert_eq!((t.lr, t.beta1, t.beta2, t.weight_decay, t.grad_clip), (1e-4, BETA1, BETA2, WEIGHT_DECAY, 1.0));
    assert_eq!((t.batch_size, t.warmup_samples, t.ema_decay), (48, 48_000, 0.999));
    // The tiny preset keeps the optimizer and EMA, with a CPU-sized batch and warmup.
    let tiny = Config::tiny().train;
    assert_eq!(
        (tiny.beta1, tiny.beta2, tiny.weight_decay, tiny.grad_clip, tiny.ema_decay),
        (BETA1, BETA2, WEIGHT_DECAY, 1.0, 0.999)
    );
}
