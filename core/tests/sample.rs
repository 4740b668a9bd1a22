//! Sampling plans, determinism and the observer's events.
#![allow(clippy::unwrap_used)]

mod common;

use std::collections::BTreeMap;

use candle_core::Device;
use common::{fast_alloc, max_abs_diff, randomize};
use modar_core::sample::{DenoiseObserver, DenoiseStep, NoObserver, SampleOptions, sample};
use modar_core::{Config, Formulation, Stream, Wam, synthetic};

/// (step, global step, tau, x_hat dims) of one event.
type Event = (usize, usize, f64, Vec<usize>);

#[derive(Default)]
struct Recorder {
    steps: BTreeMap<Stream, Vec<Event>>,
    done: Vec<Stream>,
}

impl DenoiseObserver for Recorder {
    fn on_step(&mut self, s: &DenoiseStep) {
        assert_eq!(s.x_tau.dims(), s.x_hat.dims());
        self.steps.entry(s.stream).or_default().push((s.step, s.global_step, s.tau, s.x_hat.dims().to_vec()));
    }
    fn on_stream_done(&mut self, stream: Stream, _clean: &candle_core::Tensor) {
        self.done.push(stream);
    }
}

fn model(f: Formulation) -> Wam {
    let mut cfg = Config::tiny();
    cfg.objective.formulation = f;
    let m = Wam::new(&cfg, 0, &Device::Cpu).unwrap();
    randomize(&m, 0.05, 1);
    m
}

#[test]
fn network_evaluations_follow_each_formulations_plan() {
    fast_alloc();
    for (f, expected) in [
        (Formulation::ModAr, 40),
        (Formulation::Unified, 8),
        (Formulation::IndependentNoise, 8),
        (Formulation::Disjoint, 8),
        (Formulation::ActionOnly, 8),
    ] {
        let m = model(f);
        let obs = synthetic::batch(m.config(), 1, 2, &Device::Cpu).unwrap().obs;
        let s = sample(&m, &obs, SampleOptions::from_config(&m, 3), &mut NoObserver).unwrap();
        assert_eq!(s.evaluations, expected, "{f:?}");
        assert_eq!(s.streams.len(), m.config().streams().len());
    }
}

#[test]
fn modar_events_are_in_order_and_in_modality_space() {
    fast_alloc();
    let m = model(Formulation::ModAr);
    let cfg = m.config().model.clone();
    let obs = synthetic::batch(m.config(), 2, 2, &Device::Cpu).unwrap().obs;
    let mut rec = Recorder::default();
    let out = sample(&m, &obs, SampleOptions::from_config(&m, 3), &mut rec).unwrap();
    let order: Vec<Stream> = m.config().streams();
    assert_eq!(rec.done, order, "streams finish in generation order");
    for (k, s) in order.iter().enumerate() {
        let steps = &rec.steps[s];
        assert_eq!(steps.len(), 8);
        for (i, (step, global, tau, _)) in steps.iter().enumerate() {
            assert_eq!(*step, i);
            assert_eq!(*global, k * 8 + i, "phases run one after another on the timeline");
            assert!((tau - i as f64 / 8.0).abs() < 1e-12);
        }
    }
    let (h, w) = (cfg.image_height, cfg.image_width);
    assert_eq!(rec.steps[&Stream::Modality(modar_core::Modality::Rgb)][0].3, vec![2, 2, 3, h, w]);
    assert_eq!(rec.steps[&Stream::Modality(modar_core::Modality::Depth)][0].3, vec![2, 2, 1, h, w]);
    assert_eq!(rec.steps[&Stream::Modality(modar_core::Modality::Tracks)][0].3, vec![2, 2, cfg.patches(), 3]);
    assert_eq!(rec.steps[&Stream::Actions][0].3, vec![2, 16, 14]);
    assert_eq!(out.streams[&Stream::Actions].dims(), &[2, 16, 14]);
}

#[test]
fn the_same_seed_gives_the_same_sample_and_another_seed_does_not() {
    fast_alloc();
    let m = model(Formulation::ModAr);
    let obs = synthetic::batch(m.config(), 1, 2, &Device::Cpu).unwrap().obs;
    let run = |seed| sample(&m, &obs, SampleOptions::from_config(&m, seed), &mut NoObserver).unwrap();
    let (a, b, c) = (run(5), run(5), run(6));
    for s in m.config().streams() {
        assert_eq!(max_abs_diff(&a.streams[&s], &b.streams[&s]), 0.0, "{s}");
        assert!(max_abs_diff(&a.streams[&s], &c.streams[&s]) > 1e-4, "{s}");
    }
}

#[test]
fn zero_steps_is_an_error() {
    fast_alloc();
    let m = model(Formulation::Unified);
    let obs = synthetic::batch(m.config(), 1, 2, &Device::Cpu).unwrap().obs;
    let opts = SampleOptions { steps_per_stream: 0, ..SampleOptions::from_config(&m, 0) };
    let e = sample(&m, &obs, opts, &mut NoObserver).unwrap_err().to_string();
    assert!(e.contains("steps_per_stream"), "{e}");
}

/// Asks to stop once `after` steps were seen.
struct StopAfter {
    after: usize,
    seen: usize,
}

impl DenoiseObserver for StopAfter {
    fn on_step(&mut self, _s: &DenoiseStep) {
        self.seen += 1;
    }
    fn cancelled(&self) -> bool {
        self.seen >= self.after
    }
}

#[test]
fn an_observer_can_cancel_between_steps() {
    fast_alloc();
    let m = model(Formulation::ModAr);
    let obs = synthetic::batch(m.config(), 1, 2, &Device::Cpu).unwrap().obs;
    // 11 steps: all 8 of tracks and 3 of the next stream; the 12th is never computed.
    let mut stop = StopAfter { after: 11, seen: 0 };
    let e = sample(&m, &obs, SampleOptions::from_config(&m, 0), &mut stop).unwrap_err();
    assert!(matches!(e, modar_core::ModarError::Cancelled { global_step: 11 }), "{e}");
    assert_eq!(stop.seen, 11);
    assert!(e.to_string().contains("cancelled"), "{e}");
}

#[test]
fn cached_and_uncached_sampling_agree_for_every_formulation() {
    fast_alloc();
    for f in Formulation::ALL {
        let m = model(f);
        let obs = synthetic::batch(m.config(), 2, 2, &Device::Cpu).unwrap().obs;
        let cached = SampleOptions::from_config(&m, 9);
        let uncached = SampleOptions { kv_cache: false, ..cached };
        let a = sample(&m, &obs, cached, &mut NoObserver).unwrap();
        let b = sample(&m, &obs, uncached, &mut NoObserver).unwrap();
        assert_eq!(a.evaluations, b.evaluations);
        for s in m.config().streams() {
            let d = max_abs_diff(&a.streams[&s], &b.streams[&s]);
            assert!(d < 1e-4, "{f:?} {s}: cached and uncached differ by {d}");
        }
    }
}

/// (phase, layer, weight dims, key segments, weights) of one attention event.
type AttentionSeen = (usize, usize, Vec<usize>, Vec<(modar_core::formulation::Role, usize)>, candle_core::Tensor);

#[derive(Default)]
struct AttentionRecorder {
    events: Vec<AttentionSeen>,
}

impl DenoiseObserver for AttentionRecorder {
    fn wants_attention(&self, _phase: usize, _step: usize, _steps: usize) -> bool {
        true
    }
    fn on_attention(&mut self, a: &modar_core::sample::AttentionEvent) {
        self.events.push((a.phase, a.layer, a.weights.dims().to_vec(), a.keys.to_vec(), a.weights.clone()));
    }
}

#[test]
fn attention_weights_are_distributions_over_visible_keys_only() {
    fast_alloc();
    use modar_core::formulation::Role;
    for kv_cache in [true, false] {
        let m = model(Formulation::Disjoint);
        let cfg = m.config().clone();
        let obs = synthetic::batch(&cfg, 1, 2, &Device::Cpu).unwrap().obs;
        let mut rec = AttentionRecorder::default();
        let opts = SampleOptions { steps_per_stream: 2, kv_cache, ..SampleOptions::from_config(&m, 1) };
        sample(&m, &obs, opts, &mut rec).unwrap();
        assert_eq!(rec.events.len(), 2 * cfg.model.depth, "one event per layer per step");
        let (_, _, dims, keys, w) = &rec.events[0];
        let phase_tokens: usize = cfg.streams().iter().map(|s| cfg.model.stream_tokens(*s)).sum();
        let key_tokens: usize = keys.iter().map(|k| k.1).sum();
        assert_eq!(dims, &vec![1, phase_tokens, key_tokens]);
        let row_sums = w.sum(2).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
        assert!(row_sums.iter().all(|s| (s - 1.0).abs() < 1e-4));
        // Disjoint: the first phase token (tracks) gives no weight to the dino tokens.
        let mut off = 0;
        for (role, len) in keys {
            if *role == Role::Prediction(Stream::Modality(modar_core::Modality::Dino)) {
                let v = w.get(0).unwrap().get(0).unwrap().narrow(0, off, *len).unwrap();
                assert!(v.sum_all().unwrap().to_scalar::<f32>().unwrap() < 1e-6, "kv_cache={kv_cache}");
            }
            off += len;
        }
    }
}
