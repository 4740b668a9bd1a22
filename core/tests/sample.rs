//! Sampling plans, determinism and the observer's events.
#![allow(clippy::unwrap_used)]

mod common;

use std::collections::BTreeMap;

use candle_core::Device;
use common::{fast_alloc, max_abs_diff, randomize};
use modar_core::data::synthetic;
use modar_core::sampling::{
    DenoiseObserver, DenoiseStep, NoObserver, SampleOptions, SampleRanks, sample, sample_given, sample_policy,
    sample_split,
};
use modar_core::{Config, Formulation, Modality, ModarError, Stream, Wam};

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
fn repeating_an_observation_samples_each_copy_with_its_own_noise() {
    fast_alloc();
    let m = model(Formulation::ModAr);
    let obs = synthetic::batch(m.config(), 2, 3, &Device::Cpu).unwrap().obs;
    let rep = obs.repeat_each(3).unwrap();
    assert_eq!(rep.batch_size().unwrap(), 6);
    // sample 0 three times, then sample 1 three times, in every tensor
    let rows = |t: &candle_core::Tensor, i: usize| t.narrow(0, i, 1).unwrap();
    let tensors = |o: &modar_core::Observation| {
        let mut v: Vec<candle_core::Tensor> = o.frames.values().cloned().collect();
        v.extend([o.proprio.clone(), o.has_proprio.to_dtype(candle_core::DType::F32).unwrap()]);
        v.push(o.task.to_dtype(candle_core::DType::F32).unwrap());
        v
    };
    for (orig, r) in tensors(&obs).iter().zip(tensors(&rep)) {
        for i in 0..6 {
            assert_eq!(max_abs_diff(&rows(&r, i), &rows(orig, i / 3)), 0.0, "row {i} of {:?}", r.dims());
        }
        assert!(max_abs_diff(&rows(orig, 0), &rows(orig, 1)) > 0.0 || orig.dims().len() == 1, "the fixture differs");
    }
    assert!(obs.repeat_each(0).is_err());
    // one pass over the repeated batch: different noise per copy, so different actions
    let out = sample(&m, &rep, SampleOptions::from_config(&m, 5), &mut NoObserver).unwrap();
    let a = &out.streams[&Stream::Actions];
    assert!(max_abs_diff(&rows(a, 0), &rows(a, 1)) > 1e-4, "copies of one observation draw their own noise");
}

#[test]
fn the_consensus_of_action_chunks_is_their_mean_or_their_most_typical_draw() {
    use modar_core::config::ActionConsensus;
    use modar_core::sampling::action_consensus;
    // four 2x1 chunks: three close together, one far off
    let v = [0.0f32, 0.0, 0.1, 0.0, -0.1, 0.0, 5.0, 5.0];
    let chunks = candle_core::Tensor::from_slice(&v, (4, 2, 1), &Device::Cpu).unwrap();
    let mean: Vec<f32> =
        action_consensus(&chunks, ActionConsensus::Mean).unwrap().flatten_all().unwrap().to_vec1().unwrap();
    assert!((mean[0] - 1.25).abs() < 1e-6 && (mean[1] - 1.25).abs() < 1e-6, "{mean:?}");
    // the outlier drags the mean, never the medoid: the chunk nearest the other three
    let med: Vec<f32> =
        action_consensus(&chunks, ActionConsensus::Medoid).unwrap().flatten_all().unwrap().to_vec1().unwrap();
    assert_eq!(med, vec![0.0, 0.0]);
    // one chunk: itself, either way
    let one = chunks.narrow(0, 3, 1).unwrap();
    for how in [ActionConsensus::Mean, ActionConsensus::Medoid] {
        let c: Vec<f32> = action_consensus(&one, how).unwrap().flatten_all().unwrap().to_vec1().unwrap();
        assert_eq!(c, vec![5.0, 5.0], "{how:?}");
    }
    assert_eq!(ActionConsensus::by_name("mean").unwrap(), ActionConsensus::Mean);
    assert!(ActionConsensus::by_name("median").unwrap_err().to_string().contains("sampling.action_consensus"));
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

#[test]
fn a_batch_split_across_cpu_ranks_samples_what_the_whole_batch_does() {
    fast_alloc();
    let (two, three) = (SampleRanks::new(2, 1).unwrap(), SampleRanks::new(3, 1).unwrap());
    for f in Formulation::ALL {
        let m = model(f);
        // 5 distinct observations: uneven shards (3 + 2, and 2 + 2 + 1)
        let obs = synthetic::batch(m.config(), 5, 4, &Device::Cpu).unwrap().obs;
        // context noise on, so its draws must line up across the shards too
        let opts = SampleOptions { context_tau: 0.5, ..SampleOptions::from_config(&m, 11) };
        let whole = sample(&m, &obs, opts, &mut NoObserver).unwrap();
        for ranks in [&two, &three] {
            let split = sample_split(&m, &obs, opts, ranks).unwrap();
            assert_eq!(split.evaluations, whole.evaluations);
            for s in m.config().streams() {
                assert_eq!(split.streams[&s].dims(), whole.streams[&s].dims(), "{f:?} {s}");
                let d = max_abs_diff(&split.streams[&s], &whole.streams[&s]);
                assert!(d < 1e-4, "{f:?} {s}: {} ranks differ from one batch by {d}", ranks.len());
            }
        }
        // another seed is another sample: the shards do not all draw the same noise
        let other = sample_split(&m, &obs, SampleOptions { seed: 12, ..opts }, &two).unwrap();
        assert!(max_abs_diff(&other.streams[&Stream::Actions], &whole.streams[&Stream::Actions]) > 1e-3);
    }
    // a policy's 8 draws of one observation: the same executed chunk with or without ranks
    let m = model(Formulation::ModAr);
    let obs = synthetic::batch(m.config(), 1, 5, &Device::Cpu).unwrap().obs;
    let opts = SampleOptions::from_config(&m, 3);
    let medoid = modar_core::config::ActionConsensus::Medoid;
    let (one, all) = sample_policy(&m, &obs, 8, medoid, opts, &mut NoObserver, None).unwrap();
    let (split, split_all) = sample_policy(&m, &obs, 8, medoid, opts, &mut NoObserver, Some(&two)).unwrap();
    assert!(max_abs_diff(&one, &split) < 1e-4);
    assert!(max_abs_diff(&all.streams[&Stream::Actions], &split_all.streams[&Stream::Actions]) < 1e-4);
    // an observer that wants events sees the whole inference, unsplit
    let mut rec = Recorder::default();
    sample_policy(&m, &obs, 8, medoid, opts, &mut rec, Some(&two)).unwrap();
    assert_eq!(rec.done.len(), m.config().streams().len());
    assert!(rec.steps.values().flatten().all(|e| e.3[0] == 8), "events carry all 8 draws");
    assert!(SampleRanks::new(0, 1).is_err());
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
    fn on_attention(&mut self, a: &modar_core::sampling::AttentionEvent) {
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
        let dino = Role::Prediction(Stream::Modality(modar_core::Modality::Dino));
        let off: usize = keys.iter().take_while(|(role, _)| *role != dino).map(|k| k.1).sum();
        let len = keys.iter().find(|(role, _)| *role == dino).map(|k| k.1);
        let len = len.unwrap_or_else(|| panic!("no dino key segment among {keys:?}"));
        let v = w.get(0).unwrap().get(0).unwrap().narrow(0, off, len).unwrap();
        assert!(v.sum_all().unwrap().to_scalar::<f32>().unwrap() < 1e-6, "kv_cache={kv_cache}");
        // ... while it does attend to its own (tracks) keys.
        let tracks = Role::Prediction(Stream::Modality(modar_core::Modality::Tracks));
        let off: usize = keys.iter().take_while(|(role, _)| *role != tracks).map(|k| k.1).sum();
        let len = keys.iter().find(|(role, _)| *role == tracks).map(|k| k.1).unwrap();
        let own = w.get(0).unwrap().get(0).unwrap().narrow(0, off, len).unwrap();
        assert!(own.sum_all().unwrap().to_scalar::<f32>().unwrap() > 1e-3);
    }
}

/// Per-stream summaries of every attention event (phase, summaries).
#[derive(Default)]
struct Summaries {
    cfg: Option<modar_core::config::ModelConfig>,
    seen: Vec<(usize, Vec<modar_core::sampling::StreamAttention>)>,
}

impl DenoiseObserver for Summaries {
    fn wants_attention(&self, _phase: usize, _step: usize, _steps: usize) -> bool {
        true
    }
    fn on_attention(&mut self, a: &modar_core::sampling::AttentionEvent) {
        let cfg = self.cfg.as_ref().unwrap();
        self.seen.push((a.phase, a.per_stream(cfg, 0).unwrap()));
    }
}

/// The summary a view draws over the camera frame: each stream's mass per key group sums
/// to 1, each observed modality's patches sum to its group, and what the mask hides gets
/// nothing (ModAR's tracks never see depth or rgb; its actions see every context).
#[test]
fn per_stream_attention_sums_to_one_and_respects_the_mask() {
    fast_alloc();
    use modar_core::sampling::KeyGroup;
    for f in [Formulation::ModAr, Formulation::Unified] {
        let m = model(f);
        let cfg = m.config().clone();
        let obs = synthetic::batch(&cfg, 1, 2, &Device::Cpu).unwrap().obs;
        let mut rec = Summaries { cfg: Some(cfg.model.clone()), seen: Vec::new() };
        let opts = SampleOptions { steps_per_stream: 1, ..SampleOptions::from_config(&m, 3) };
        sample(&m, &obs, opts, &mut rec).unwrap();
        let phases: std::collections::BTreeSet<usize> = rec.seen.iter().map(|s| s.0).collect();
        assert_eq!(rec.seen.len(), phases.len() * cfg.model.depth, "{f:?}: one event per layer per phase");
        let mut streams_seen = std::collections::BTreeSet::new();
        for (_, per) in &rec.seen {
            for a in per {
                streams_seen.insert(a.stream);
                let total: f32 = a.groups.iter().map(|g| g.1).sum();
                assert!((total - 1.0).abs() < 1e-3, "{f:?} {}: groups sum to {total}", a.stream);
                assert_eq!(a.patches.len(), cfg.model.observation.len());
                for (modality, p) in &a.patches {
                    assert_eq!(p.len(), cfg.model.patches());
                    let sum: f32 = p.iter().sum();
                    assert!((sum - a.mass(KeyGroup::Patches(*modality))).abs() < 1e-5);
                    assert!(p.iter().all(|v| *v >= 0.0));
                }
                assert!(a.mass(KeyGroup::TrackQueries) > 0.0, "the track queries are observation keys");
            }
        }
        assert_eq!(streams_seen.len(), cfg.streams().len(), "{f:?}: every stream summarised");
        if f == Formulation::ModAr {
            let of = |s: Stream| rec.seen.iter().flat_map(|p| &p.1).find(|a| a.stream == s).unwrap().clone();
            let tracks = of(Stream::Modality(Modality::Tracks));
            assert_eq!(tracks.mass(KeyGroup::Context(Modality::Depth)), 0.0);
            assert!(!tracks.groups.iter().any(|g| matches!(g.0, KeyGroup::Context(_))), "tracks come first");
            let actions = of(Stream::Actions);
            for &s in cfg.streams().iter().filter(|s| **s != Stream::Actions) {
                let Stream::Modality(m) = s else { continue };
                assert!(actions.mass(KeyGroup::Context(m)) > 0.0, "actions read the {m} context");
            }
        }
    }
}

/// Records every stream's x_tau at every step.
#[derive(Default)]
struct States(BTreeMap<Stream, Vec<(f64, candle_core::Tensor)>>);

impl DenoiseObserver for States {
    fn on_step(&mut self, s: &DenoiseStep) {
        self.0.entry(s.stream).or_default().push((s.tau, s.x_tau.clone()));
    }
}

/// Euler integration of v = (x_hat - x_tau) / (1 - tau) on a network whose every head
/// outputs a constant c: the state follows the straight line tau * c + (1 - tau) * x_0
/// and the last step lands on c exactly, in every formulation's plan and step count.
#[test]
fn euler_on_a_constant_prediction_lands_on_it_exactly() {
    fast_alloc();
    let dev = Device::Cpu;
    for f in Formulation::ALL {
        let m = model(f);
        let cfg = m.config().clone();
        let mut constant = BTreeMap::new();
        for (name, var) in m.params().vars() {
            let Some(rest) = name.strip_prefix("heads.") else { continue };
            if name.ends_with(".out.weight") {
                var.set(&var.as_tensor().zeros_like().unwrap()).unwrap();
            } else if name.ends_with(".out.bias") {
                let n = var.elem_count();
                let c: Vec<f32> = (0..n).map(|i| 0.25 * (i % 7) as f32 - 0.6).collect();
                var.set(&candle_core::Tensor::from_vec(c, n, &dev).unwrap()).unwrap();
                constant.insert(rest.trim_end_matches(".out.bias").to_string(), var.as_tensor().clone());
            }
        }
        assert_eq!(constant.len(), cfg.streams().len(), "{f:?}: one head per stream");
        let obs = synthetic::batch(&cfg, 2, 2, &dev).unwrap().obs;
        for steps in [8, 5] {
            let mut states = States::default();
            let opts = SampleOptions { steps_per_stream: steps, ..SampleOptions::from_config(&m, 4) };
            let out = sample(&m, &obs, opts, &mut states).unwrap();
            for s in cfg.streams() {
                let c = &constant[s.name()];
                let shape = (2, cfg.model.stream_tokens(s), cfg.model.token_dim(s));
                let c = modar_core::sampling::untokenize(
                    &m,
                    s,
                    &c.reshape((1, 1, shape.2)).unwrap().broadcast_as(shape).unwrap().contiguous().unwrap(),
                )
                .unwrap();
                let d = max_abs_diff(&out.streams[&s], &c);
                assert!(d < 1e-5, "{f:?} {s} ({steps} steps): the sample is {d} from the constant prediction");
                let trajectory = &states.0[&s];
                assert_eq!(trajectory.len(), steps);
                let x0 = &trajectory[0].1;
                for (tau, x) in trajectory {
                    let line = ((&c * *tau).unwrap() + (x0 * (1.0 - tau)).unwrap()).unwrap();
                    let d = max_abs_diff(x, &line);
                    assert!(d < 1e-5, "{f:?} {s}: x_tau at tau {tau} is {d} off the straight line");
                }
            }
        }
    }
}

/// In the sampler, a later modality is generated from the *sampled* earlier ones: change
/// only the tracks head and every later ModAR stream changes (same seed, same noise);
/// under Disjoint, where targets never see each other, they stay the same.
#[test]
fn later_modalities_are_sampled_from_the_earlier_samples() {
    fast_alloc();
    let dev = Device::Cpu;
    for f in [Formulation::ModAr, Formulation::Disjoint] {
        let (a, b) = (model(f), model(f));
        for (name, var) in b.params().vars() {
            if name.starts_with("heads.tracks.out.bias") {
                var.set(&(var.as_tensor() + 0.5).unwrap()).unwrap();
            }
        }
        let obs = synthetic::batch(a.config(), 1, 2, &dev).unwrap().obs;
        let sa = sample(&a, &obs, SampleOptions::from_config(&a, 3), &mut NoObserver).unwrap();
        let sb = sample(&b, &obs, SampleOptions::from_config(&b, 3), &mut NoObserver).unwrap();
        let tracks = Stream::Modality(modar_core::Modality::Tracks);
        assert!(max_abs_diff(&sa.streams[&tracks], &sb.streams[&tracks]) > 0.1);
        for s in a.config().streams().into_iter().filter(|&s| s != tracks) {
            let d = max_abs_diff(&sa.streams[&s], &sb.streams[&s]);
            match f {
                Formulation::ModAr => assert!(d > 1e-4, "ModAR {s} ignores the sampled tracks ({d})"),
                _ => assert!(d < 1e-6, "Disjoint {s} saw the tracks ({d})"),
            }
        }
    }
}

/// Mixed precision: bf16 activations over the same f32 weights sample what f32 samples (to
/// bf16's resolution), and hand back f32 predictions.
#[test]
fn bf16_mixed_precision_samples_close_to_f32() {
    fast_alloc();
    let m = model(Formulation::ModAr);
    let half = m.clone().with_compute_dtype(candle_core::DType::BF16);
    let obs = synthetic::batch(m.config(), 1, 2, &Device::Cpu).unwrap().obs;
    let a = sample(&m, &obs, SampleOptions::from_config(&m, 5), &mut NoObserver).unwrap();
    let b = sample(&half, &obs, SampleOptions::from_config(&half, 5), &mut NoObserver).unwrap();
    for s in m.config().streams() {
        let (x, y) = (&a.streams[&s], &b.streams[&s]);
        assert_eq!(y.dtype(), candle_core::DType::F32, "{s}");
        let scale = x.abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap().max(1e-3);
        let d = max_abs_diff(x, y) / scale;
        assert!(d < 0.05, "{s}: bf16 differs from f32 by {d} of the stream's range");
        // Not the same computation: bf16 rounding shows.
        assert!(d > 0.0, "{s}: bf16 gave f32's result bit for bit");
    }
}

/// Conditioning on given modalities: giving the sampler its own generated futures back
/// reproduces its actions (the same random draws), giving other futures (the batch's
/// ground truth) changes them, and giving only the first modality makes the later ones
/// follow it. Given modalities are not denoised and not in the result. With and without
/// the KV cache.
#[test]
fn given_modalities_stand_in_for_the_generated_ones() {
    fast_alloc();
    let dev = Device::Cpu;
    let m = model(Formulation::ModAr);
    let order = m.config().modalities();
    let batch = synthetic::batch(m.config(), 1, 2, &dev).unwrap();
    for kv_cache in [true, false] {
        let opts = SampleOptions { kv_cache, ..SampleOptions::from_config(&m, 3) };
        let free = sample(&m, &batch.obs, opts, &mut NoObserver).unwrap();
        let own: BTreeMap<Modality, _> =
            order.iter().map(|&o| (o, free.streams[&Stream::Modality(o)].clone())).collect();
        let again = sample_given(&m, &batch.obs, &own, opts, &mut NoObserver).unwrap();
        assert_eq!(again.streams.keys().copied().collect::<Vec<_>>(), vec![Stream::Actions]);
        assert_eq!(again.evaluations, opts.steps_per_stream, "only the actions are denoised");
        let d = max_abs_diff(&again.streams[&Stream::Actions], &free.streams[&Stream::Actions]);
        assert!(d < 1e-4, "own futures given back changed the actions by {d} (kv cache {kv_cache})");

        let truth: BTreeMap<Modality, _> = order.iter().map(|&o| (o, batch.targets[&o].clone())).collect();
        let given = sample_given(&m, &batch.obs, &truth, opts, &mut NoObserver).unwrap();
        let d = max_abs_diff(&given.streams[&Stream::Actions], &free.streams[&Stream::Actions]);
        assert!(d > 1e-3, "the actions ignore the given futures ({d})");

        let first: BTreeMap<Modality, _> = [(order[0], truth[&order[0]].clone())].into();
        let part = sample_given(&m, &batch.obs, &first, opts, &mut NoObserver).unwrap();
        assert!(!part.streams.contains_key(&Stream::Modality(order[0])));
        for &later in &order[1..] {
            let s = Stream::Modality(later);
            let d = max_abs_diff(&part.streams[&s], &free.streams[&s]);
            assert!(d > 1e-4, "{later} was not generated from the given {} ({d})", order[0]);
        }
    }
}

/// A given modality needs a phase of its own, must be one the model generates and must
/// have the observation's batch; each mistake is an error saying which.
#[test]
fn given_modalities_that_do_not_fit_are_errors() {
    fast_alloc();
    let dev = Device::Cpu;
    let m = model(Formulation::Unified);
    let batch = synthetic::batch(m.config(), 1, 2, &dev).unwrap();
    let tracks: BTreeMap<Modality, _> = [(Modality::Tracks, batch.targets[&Modality::Tracks].clone())].into();
    let opts = SampleOptions::from_config(&m, 3);
    let e = sample_given(&m, &batch.obs, &tracks, opts, &mut NoObserver).unwrap_err();
    assert!(matches!(e, ModarError::Given(_)) && e.to_string().contains("unified"), "{e}");

    let mut cfg = Config::tiny();
    cfg.model.modalities = vec![Modality::Tracks, Modality::Depth];
    let m = Wam::new(&cfg, 0, &dev).unwrap();
    let batch = synthetic::batch(m.config(), 2, 2, &dev).unwrap();
    let rgb: BTreeMap<Modality, _> = [(Modality::Rgb, batch.targets[&Modality::Depth].clone())].into();
    let e = sample_given(&m, &batch.obs, &rgb, opts, &mut NoObserver).unwrap_err();
    assert!(e.to_string().contains("rgb is not one of"), "{e}");

    let one = batch.targets[&Modality::Depth].narrow(0, 0, 1).unwrap();
    let depth: BTreeMap<Modality, _> = [(Modality::Depth, one)].into();
    let e = sample_given(&m, &batch.obs, &depth, opts, &mut NoObserver).unwrap_err();
    assert!(e.to_string().contains("batch 1"), "{e}");
}

/// Context noise at inference (`context_tau` below 1): finished streams enter as context
/// mixed with fresh noise, `tau * x + (1 - tau) * eps`. The first modality has no context
/// and stays the same sample (the initial noise does not depend on `context_tau`); later
/// streams change; the result is deterministic and the KV cache agrees with recomputing.
/// At `context_tau` 0 the context is pure noise, so the actions no longer depend on which
/// futures were given; at 1 they do.
#[test]
fn context_noise_at_inference_mixes_the_context_with_fresh_noise() {
    fast_alloc();
    let dev = Device::Cpu;
    let m = model(Formulation::ModAr);
    let order = m.config().modalities();
    let batch = synthetic::batch(m.config(), 1, 2, &dev).unwrap();
    let clean = SampleOptions::from_config(&m, 5);
    assert_eq!(clean.context_tau, 1.0, "the tiny preset samples with clean context");
    let noisy = SampleOptions { context_tau: 0.5, ..clean };
    let a = sample(&m, &batch.obs, clean, &mut NoObserver).unwrap();
    let b = sample(&m, &batch.obs, noisy, &mut NoObserver).unwrap();
    let first = Stream::Modality(order[0]);
    assert!(max_abs_diff(&a.streams[&first], &b.streams[&first]) < 1e-6, "the first modality has no context");
    for s in order[1..].iter().map(|&o| Stream::Modality(o)).chain([Stream::Actions]) {
        let d = max_abs_diff(&a.streams[&s], &b.streams[&s]);
        assert!(d > 1e-4, "{s:?} ignores the context noise ({d})");
    }
    let again = sample(&m, &batch.obs, noisy, &mut NoObserver).unwrap();
    let uncached = sample(&m, &batch.obs, SampleOptions { kv_cache: false, ..noisy }, &mut NoObserver).unwrap();
    for s in a.streams.keys() {
        assert_eq!(max_abs_diff(&again.streams[s], &b.streams[s]), 0.0, "{s:?} is not deterministic");
        let d = max_abs_diff(&uncached.streams[s], &b.streams[s]);
        assert!(d < 1e-4, "{s:?}: cached and uncached differ by {d} with context noise");
    }

    let own: BTreeMap<Modality, _> = order.iter().map(|&o| (o, a.streams[&Stream::Modality(o)].clone())).collect();
    let truth: BTreeMap<Modality, _> = order.iter().map(|&o| (o, batch.targets[&o].clone())).collect();
    let actions = |given: &BTreeMap<Modality, _>, tau: f64| {
        let opts = SampleOptions { context_tau: tau, ..clean };
        sample_given(&m, &batch.obs, given, opts, &mut NoObserver).unwrap().streams[&Stream::Actions].clone()
    };
    let d = max_abs_diff(&actions(&own, 0.0), &actions(&truth, 0.0));
    assert!(d < 1e-5, "at context tau 0 the given futures still reach the actions ({d})");
    let d = max_abs_diff(&actions(&own, 1.0), &actions(&truth, 1.0));
    assert!(d > 1e-3, "at context tau 1 the actions ignore the given futures ({d})");

    for tau in [-0.1, 1.5, f64::NAN] {
        let opts = SampleOptions { context_tau: tau, ..clean };
        let e = sample(&m, &batch.obs, opts, &mut NoObserver).unwrap_err();
        assert!(e.to_string().contains("context_tau"), "{tau}: {e}");
    }
}
