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
