//! The workbench's in-memory record of an inference: one entry per Euler step and
//! stream, pictures that match the final sample, errors that match core's metrics,
//! progress and cancellation.
#![allow(clippy::unwrap_used)]

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use candle_core::Device;
use modar_core::data::synthetic;
use modar_core::eval::stream_errors;
use modar_core::sampling::{SampleOptions, sample};
use modar_core::{Config, Modality, ModarError, Stream, Wam};
use modar_views::pictures::Painter;
use modar_views::record::{RunControl, StepRecorder, Visual};
use modar_views::rerun_log::AttentionSteps;

fn setup() -> (Wam, modar_core::Batch) {
    let cfg = Config::tiny();
    let model = Wam::new(&cfg, 0, &Device::Cpu).unwrap();
    // Off the zero-initialised output layers, so x_hat depends on x_tau and tau.
    for (_, var) in model.params().vars() {
        let noise =
            (candle_core::Tensor::randn(0f32, 0.05, var.shape(), &Device::Cpu).unwrap() + var.as_tensor()).unwrap();
        var.set(&noise).unwrap();
    }
    let batch = synthetic::batch(&cfg, 1, 4, &Device::Cpu).unwrap();
    (model, batch)
}

#[test]
fn every_step_of_every_stream_is_recorded_and_the_last_one_is_the_sample() {
    let (model, batch) = setup();
    let steps = 4;
    let control = Arc::new(RunControl::default());
    let mut rec = StepRecorder::new(&model, &batch, steps, control.clone()).unwrap();
    rec.attention = AttentionSteps::Last;
    let opts = SampleOptions { steps_per_stream: steps, ..SampleOptions::from_config(&model, 0) };
    let out = sample(&model, &batch.obs, opts, &mut rec).unwrap();
    assert_eq!(rec.failures(), 0);
    let r = rec.finish();
    let cfg = model.config();
    assert_eq!(r.order, cfg.streams());
    let phases = cfg.objective.formulation.sampling_phases(&cfg.modalities()).len();
    assert_eq!(r.total_steps, phases * steps);
    assert_eq!(control.total.load(Ordering::Relaxed), r.total_steps);
    assert_eq!(control.done.load(Ordering::Relaxed), r.total_steps);
    let errors = stream_errors(&out.streams, &batch).unwrap();
    let painter = Painter::new(&model, &batch).unwrap();
    for s in &r.order {
        let sr = &r.streams[s];
        assert_eq!(sr.steps.len(), steps, "{s}");
        for (i, st) in sr.steps.iter().enumerate() {
            assert!((st.tau - i as f64 / steps as f64).abs() < 1e-12);
            let copies = if *s == Stream::Actions { 1 } else { cfg.model.future_times.len() };
            assert_eq!(st.x_hat.len(), copies, "{s}");
            assert_eq!(st.x_tau.len(), copies, "{s}");
            assert!(st.error.is_some_and(f64::is_finite), "{s} step {i}");
        }
        assert_eq!(sr.final_error, errors.get(s).map(|e| e.value), "{s}");
        // x_hat at the last Euler step is the sample itself (x_tau + (x_hat - x_tau), so
        // up to rounding).
        let (a, b) = (sr.steps[steps - 1].error.unwrap(), sr.final_error.unwrap());
        assert!((a - b).abs() <= 1e-5 * b.abs().max(1.0), "{s}: {a} vs {b}");
        assert_eq!(sr.ground_truth.len(), if *s == Stream::Actions { 1 } else { cfg.model.future_times.len() });
    }
    let rgb = Stream::Modality(Modality::Rgb);
    let last = &r.streams[&rgb].steps[steps - 1].x_hat[1];
    let expected = painter.picture(Modality::Rgb, &out.streams[&rgb].get(0).unwrap().get(1).unwrap()).unwrap().unwrap();
    let Visual::Image(last) = last else { panic!("rgb is an image") };
    let off = last.rgb.iter().zip(&expected.rgb).filter(|(a, b)| a.abs_diff(**b) > 1).count();
    assert_eq!((last.width, last.height, off), (expected.width, expected.height, 0));
    let Visual::Image(first) = &r.streams[&rgb].steps[0].x_hat[1] else { panic!("rgb is an image") };
    let moved = first.rgb.iter().zip(&expected.rgb).filter(|(a, b)| a.abs_diff(**b) > 1).count();
    assert!(moved > expected.rgb.len() / 10, "the first step already shows the sample ({moved} values differ)");
    let Visual::Chunk(chunk) = &r.streams[&Stream::Actions].steps[0].x_hat[0] else { panic!("actions are a chunk") };
    assert_eq!((chunk.len(), chunk[0].len()), (cfg.model.horizon, cfg.model.action_dim));
    // Attention at the last step of every phase, one picture per trunk layer.
    assert_eq!(r.attention.len(), phases * cfg.model.depth);
    assert_eq!(r.attention_layers(), cfg.model.depth);
    for a in &r.attention {
        assert_eq!(a.global_step % steps, steps - 1);
        assert_eq!(a.keys.first().map(|k| k.0.as_str()), Some("observation"));
    }
    assert!(r.attention_at(1, r.total_steps, 0).is_some_and(|a| a.phase == 1));
}

#[test]
fn a_set_cancel_flag_stops_the_inference_before_any_step() {
    let (model, batch) = setup();
    let control = Arc::new(RunControl { cancel: AtomicBool::new(true), ..RunControl::default() });
    let mut rec = StepRecorder::new(&model, &batch, 8, control).unwrap();
    let e = sample(&model, &batch.obs, SampleOptions::from_config(&model, 0), &mut rec).unwrap_err();
    assert!(matches!(e, ModarError::Cancelled { global_step: 0 }), "{e}");
    assert!(rec.finish().streams.values().all(|s| s.steps.is_empty()));
}

/// The action plots' per-joint ranges come from the model's action statistics (mean +- 2
/// std, the Rerun chunk plot's span); a model without statistics has none.
#[test]
fn action_spans_follow_the_models_action_statistics() {
    let (mut model, batch) = setup();
    let control = Arc::new(RunControl::default());
    let r = StepRecorder::new(&model, &batch, 2, control.clone()).unwrap().finish();
    assert!(r.action_spans.is_empty(), "{:?}", r.action_spans);
    let n = model.config().model.action_dim;
    let mut std = vec![0.1; n];
    std[n - 1] = 0.01; // a gripper in metres
    let actions = modar_core::model::Moments { mean: vec![0.3; n], std, count: 10 };
    let stats = modar_core::model::NormStats {
        version: modar_core::model::STATS_VERSION,
        episodes: 1,
        frames: 10,
        actions: Some(actions),
        proprio: None,
        depth: None,
        dino: None,
    };
    model.set_stats(Some(&stats)).unwrap();
    let r = StepRecorder::new(&model, &batch, 2, control).unwrap().finish();
    assert_eq!(r.action_spans.len(), n);
    let close = |a: (f32, f32), b: (f32, f32)| (a.0 - b.0).abs() < 1e-6 && (a.1 - b.1).abs() < 1e-6;
    assert!(close(r.action_spans[0], (0.1, 0.5)), "{:?}", r.action_spans[0]);
    assert!(close(r.action_spans[n - 1], (0.28, 0.32)), "{:?}", r.action_spans[n - 1]);
}
