//! The training recipe: exact resume, guards, checkpoints that refuse the wrong model,
//! and a loss that falls.
#![allow(clippy::unwrap_used)]

mod common;

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};

use candle_core::Device;
use common::{fast_alloc, max_abs_diff, micro, write_folder};
use modar_core::checkpoint::{Checkpoint, TensorSet, WeightSet};
use modar_core::data::Dataset;
use modar_core::model::NormStats;
use modar_core::sampling::{NoObserver, SampleOptions, sample};
use modar_core::train::Trainer;
use modar_core::train::parallel::GradReduce;
use modar_core::{Config, ModarError, Stream};

fn data(name: &str, cfg: &Config) -> (PathBuf, Dataset, NormStats) {
    let dir = std::env::temp_dir().join(format!("modar-train-{}-{name}", std::process::id()));
    write_folder(&dir, &cfg.model, &[(30, true, "lift"), (24, true, "stack"), (30, false, "lift")]);
    let ds = Dataset::open(&dir, &cfg.model).unwrap();
    let files: Vec<PathBuf> = ds.episodes().iter().map(|e| e.path.clone()).collect();
    let stats = NormStats::compute(&files).unwrap();
    (dir, ds, stats)
}

/// A micro-config trainer on its own folder `name`, after `steps` steps.
fn trained(name: &str, steps: u64) -> (PathBuf, Dataset, Trainer) {
    let cfg = micro();
    let (dir, ds, stats) = data(name, &cfg);
    let mut trainer = Trainer::new(&cfg, Some(stats), ds.tasks().to_vec(), &Device::Cpu).unwrap();
    run(&mut trainer, &ds, 0, steps);
    (dir, ds, trainer)
}

/// Losses of steps `from..to`.
fn run(trainer: &mut Trainer, ds: &Dataset, from: u64, to: u64) -> Vec<f32> {
    let t = trainer.config().train.clone();
    (from..to)
        .map(|step| {
            assert_eq!(trainer.state().step, step);
            let batch = ds.batch(t.batch_size, t.seed, step, &Device::Cpu).unwrap();
            trainer.step(&batch).unwrap().loss
        })
        .collect()
}

fn assert_sets_equal(a: &TensorSet, b: &TensorSet, what: &str) {
    assert_eq!(a.len(), b.len());
    for (name, x) in a {
        assert_eq!(max_abs_diff(x, &b[name]), 0.0, "{what}/{name} differs");
    }
}

#[test]
fn resume_from_a_checkpoint_is_exact() {
    fast_alloc();
    let cfg = micro();
    let (dir, ds, stats) = data("resume", &cfg);
    let tasks = ds.tasks().to_vec();
    let mut straight = Trainer::new(&cfg, Some(stats.clone()), tasks.clone(), &Device::Cpu).unwrap();
    let init = straight.checkpoint().unwrap();
    let all = run(&mut straight, &ds, 0, 5);

    let mut first = Trainer::new(&cfg, Some(stats), tasks, &Device::Cpu).unwrap();
    let mut losses = run(&mut first, &ds, 0, 3);
    let path = dir.join("step-3.safetensors");
    first.checkpoint().unwrap().save(&path).unwrap();
    drop(first);
    let ckpt = Checkpoint::load(&path).unwrap();
    assert_eq!(ckpt.state.step, 3);
    let mut resumed = Trainer::resume(&ckpt, None, &path, &Device::Cpu).unwrap();
    losses.extend(run(&mut resumed, &ds, 3, 5));
    assert_eq!(losses, all, "the resumed run's losses differ");

    let (a, b) = (straight.checkpoint().unwrap(), resumed.checkpoint().unwrap());
    assert_sets_equal(&a.weights, &b.weights, "weights");
    assert_sets_equal(a.ema.as_ref().unwrap(), b.ema.as_ref().unwrap(), "ema");
    assert_sets_equal(&a.adam.as_ref().unwrap().1, &b.adam.as_ref().unwrap().1, "adam_v");
    assert_eq!(a.state.adam_step, 5);
    // Not vacuous: five steps moved the weights, and the EMA lags behind them.
    let moved: f32 = a.weights.iter().map(|(n, w)| max_abs_diff(w, &init.weights[n])).fold(0.0, f32::max);
    assert!(moved > 1e-4, "{moved}");
    let lag: f32 = a.weights.iter().map(|(n, w)| max_abs_diff(w, &a.ema.as_ref().unwrap()[n])).fold(0.0, f32::max);
    assert!(lag > 0.0);
}

#[test]
fn a_non_finite_loss_stops_without_touching_the_weights() {
    fast_alloc();
    let (_, ds, mut trainer) = trained("nan", 1);
    let before = trainer.checkpoint().unwrap();
    let mut batch = ds.batch(4, 0, 1, &Device::Cpu).unwrap();
    batch.actions = (batch.actions.ones_like().unwrap() * f64::NAN).unwrap();
    let e = trainer.step(&batch).unwrap_err();
    assert!(matches!(e, ModarError::NonFinite { step: 2, .. }), "{e}");
    assert!(e.to_string().contains("not finite"), "{e}");
    let after = trainer.checkpoint().unwrap();
    assert_eq!(after.state.step, 1);
    assert_sets_equal(&before.weights, &after.weights, "weights");
    assert_sets_equal(before.ema.as_ref().unwrap(), after.ema.as_ref().unwrap(), "ema");
}

#[test]
fn a_checkpoint_of_another_shape_or_a_broken_file_is_refused_by_name() {
    fast_alloc();
    let cfg = micro();
    let trainer = Trainer::new(&cfg, None, vec!["lift".into()], &Device::Cpu).unwrap();
    let dir = std::env::temp_dir().join(format!("modar-train-{}-shape", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("micro.safetensors");
    trainer.checkpoint().unwrap().save(&path).unwrap();
    let ckpt = Checkpoint::load(&path).unwrap();
    let e = Trainer::resume(&ckpt, Some(&Config::tiny()), &path, &Device::Cpu).unwrap_err().to_string();
    assert!(e.contains("micro.safetensors") && e.contains("has shape [") && e.contains("in the model"), "{e}");
    assert!(e.contains("weights/"), "names the tensor: {e}");

    let bytes = std::fs::read(&path).unwrap();
    let cut = dir.join("cut.safetensors");
    std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
    let e = Checkpoint::load(&cut).unwrap_err().to_string();
    assert!(e.contains("cut.safetensors") && e.contains("not a safetensors file"), "{e}");
    let e = Checkpoint::load(Path::new("/nonexistent/x.safetensors")).unwrap_err().to_string();
    assert!(e.contains("/nonexistent/x.safetensors"), "{e}");
}

#[test]
fn an_inference_export_samples_like_the_ema_model() {
    fast_alloc();
    let (dir, ds, trainer) = trained("export", 2);
    let path = dir.join("export.safetensors");
    let full = trainer.checkpoint().unwrap();
    full.for_inference().save(&path).unwrap();
    let export = Checkpoint::load(&path).unwrap();
    assert!(export.ema.is_none() && export.adam.is_none());
    assert!(export.stats.is_some());
    let model = export.model(WeightSet::Ema, &path, &Device::Cpu).unwrap();
    let obs = ds.batch(2, 0, 0, &Device::Cpu).unwrap().obs;
    let opts = SampleOptions::from_config(&model, 3);
    let a = sample(&model, &obs, opts, &mut NoObserver).unwrap();
    let b = sample(trainer.ema_model(), &obs, opts, &mut NoObserver).unwrap();
    for (s, x) in &a.streams {
        assert_eq!(max_abs_diff(x, &b.streams[s]), 0.0, "{s}");
    }
    // and the raw weights give a different model
    let raw = full.model(WeightSet::Raw, &path, &Device::Cpu).unwrap();
    let c = sample(&raw, &obs, opts, &mut NoObserver).unwrap();
    assert!(max_abs_diff(&c.streams[&Stream::Actions], &a.streams[&Stream::Actions]) > 0.0);
}

#[test]
fn a_checkpoint_samples_a_subset_of_its_modalities() {
    fast_alloc();
    let (dir, ds, trainer) = trained("subset", 1);
    let cfg = trainer.config().clone();
    let path = dir.join("subset.safetensors");
    trainer.checkpoint().unwrap().save(&path).unwrap();
    let ckpt = Checkpoint::load(&path).unwrap();
    let order = cfg.modalities();
    assert!(order.len() >= 3, "{order:?}");
    let obs = ds.batch(1, 0, 0, &Device::Cpu).unwrap().obs;
    let full = ckpt.model(WeightSet::Ema, &path, &Device::Cpu).unwrap();
    let opts = SampleOptions::from_config(&full, 3);
    let a = sample(&full, &obs, opts, &mut NoObserver).unwrap();
    // Drop the second modality: the first sees only the observation in both, so it is
    // the same sample; the dropped one is not predicted; the actions lose its context.
    let kept = vec![order[0], order[2]];
    let sub_cfg = ckpt.config.clone().with_modalities(kept).unwrap();
    let sub = ckpt.model_as(&sub_cfg, WeightSet::Ema, &path, &Device::Cpu).unwrap();
    assert!(sub.params().count() < full.params().count());
    let b = sample(&sub, &obs, opts, &mut NoObserver).unwrap();
    let first = Stream::Modality(order[0]);
    assert_eq!(max_abs_diff(&a.streams[&first], &b.streams[&first]), 0.0);
    assert!(!b.streams.contains_key(&Stream::Modality(order[1])));
    assert!(max_abs_diff(&a.streams[&Stream::Actions], &b.streams[&Stream::Actions]) > 0.0);
    // A checkpoint missing a modality's tensors is still refused, naming the tensor.
    let mut fewer = ckpt.clone();
    let dropped = format!(".{}", order[1]);
    for set in [Some(&mut fewer.weights), fewer.ema.as_mut()].into_iter().flatten() {
        set.retain(|k, _| !k.contains(&dropped));
    }
    match fewer.model_as(&cfg, WeightSet::Ema, &path, &Device::Cpu) {
        Ok(_) => panic!("a checkpoint without the {} tensors loaded", order[1]),
        Err(e) => assert!(e.to_string().contains("has no tensor"), "{e}"),
    }
}

#[test]
fn per_stream_losses_fall_on_learnable_episodes() {
    fast_alloc();
    let (_, ds, mut trainer) = trained("falls", 0);
    let t = trainer.config().train.clone();
    let mut per_stream: Vec<std::collections::BTreeMap<Stream, f32>> = Vec::new();
    for step in 0..60 {
        let batch = ds.batch(t.batch_size, t.seed, step, &Device::Cpu).unwrap();
        per_stream.push(trainer.step(&batch).unwrap().per_stream);
    }
    let mean = |range: std::ops::Range<usize>, s: Stream| {
        per_stream[range.clone()].iter().map(|p| p[&s]).sum::<f32>() / range.len() as f32
    };
    for s in trainer.config().streams() {
        let (early, late) = (mean(0..10, s), mean(50..60, s));
        assert!(late < 0.7 * early, "{s}: {early} -> {late}");
    }
}

/// bf16 mixed-precision training on the same batches and noise as an f32 run: its loss
/// curve tracks f32's step for step, and the weights stay f32 and close to f32's.
#[test]
fn bf16_mixed_precision_training_tracks_f32_and_keeps_f32_weights() {
    fast_alloc();
    let cfg = micro();
    let (dir, ds, stats) = data("bf16", &cfg);
    let tasks = ds.tasks().to_vec();
    let mut full = Trainer::new(&cfg, Some(stats.clone()), tasks.clone(), &Device::Cpu).unwrap();
    let mut half = Trainer::new(&cfg, Some(stats), tasks, &Device::Cpu).unwrap();
    half.set_compute_dtype(candle_core::DType::BF16);
    let a = run(&mut full, &ds, 0, 12);
    let b = run(&mut half, &ds, 0, 12);
    for (k, (x, y)) in a.iter().zip(&b).enumerate() {
        assert!((x - y).abs() < 0.03 * x, "step {k}: loss f32 {x} vs bf16 {y}");
    }
    assert!(a.iter().zip(&b).any(|(x, y)| x != y), "bf16 gave f32's losses bit for bit");
    for ((name, v), (_, w)) in half.model().params().vars().into_iter().zip(full.model().params().vars()) {
        assert_eq!(v.dtype(), candle_core::DType::F32, "{name}");
        let d = max_abs_diff(v.as_tensor(), w.as_tensor());
        assert!(d < 0.05, "{name}: bf16 and f32 runs drifted apart by {d}");
    }
    std::fs::remove_dir_all(dir).ok();
}

/// Four samples from two synthetic batches of two, `first` then `second` (each a
/// [labeled, actionless] pair) interleaved by `order` (indices into the four).
fn mixed_batch(cfg: &Config, order: [usize; 4]) -> modar_core::Batch {
    use candle_core::Tensor;
    let halves: Vec<_> =
        (0..2).map(|k| modar_core::data::synthetic::batch(cfg, 2, 10 + k, &Device::Cpu).unwrap()).collect();
    let idx = Tensor::new(&order.map(|i| i as u32), &Device::Cpu).unwrap();
    let pick = |f: &dyn Fn(&modar_core::Batch) -> Tensor| {
        Tensor::cat(&[f(&halves[0]), f(&halves[1])], 0).unwrap().index_select(&idx, 0).unwrap()
    };
    let mut batch = halves[0].clone();
    batch.actions = pick(&|b| b.actions.clone());
    batch.action_valid = pick(&|b| b.action_valid.clone());
    batch.labeled = pick(&|b| b.labeled.clone());
    batch.obs.proprio = pick(&|b| b.obs.proprio.clone());
    batch.obs.has_proprio = pick(&|b| b.obs.has_proprio.clone());
    batch.obs.task = pick(&|b| b.obs.task.clone());
    for m in halves[0].obs.frames.keys() {
        batch.obs.frames.insert(*m, pick(&|b| b.obs.frames[m].clone()));
    }
    for m in halves[0].targets.keys() {
        batch.targets.insert(*m, pick(&|b| b.targets[m].clone()));
    }
    batch
}

/// Three steps of `two` (data parallel) and of `one` on `batch`: the same losses, gradient
/// norms, weights, EMA and samples seen.
fn assert_steps_alike(one: &mut Trainer, two: &mut Trainer, batch: &modar_core::Batch) {
    for _ in 0..3 {
        let (a, b) = (one.step(batch).unwrap(), two.step(batch).unwrap());
        assert!((a.loss - b.loss).abs() < 1e-5 * a.loss.abs().max(1.0), "loss {} vs {}", a.loss, b.loss);
        assert!((a.grad_norm - b.grad_norm).abs() < 1e-4 * a.grad_norm.max(1.0), "{} vs {}", a.grad_norm, b.grad_norm);
        for (s, v) in &a.per_stream {
            assert!((v - b.per_stream[s]).abs() < 1e-5 * v.abs().max(1.0), "{s}: {v} vs {}", b.per_stream[s]);
        }
    }
    let (ca, cb) = (one.checkpoint().unwrap(), two.checkpoint().unwrap());
    for (what, x, y) in
        [("weights", &ca.weights, &cb.weights), ("ema", ca.ema.as_ref().unwrap(), cb.ema.as_ref().unwrap())]
    {
        assert_eq!(x.len(), y.len());
        for (name, t) in x {
            let d = max_abs_diff(t, &y[name]);
            assert!(d < 1e-5, "{what}/{name} differs by {d}");
        }
    }
    assert_eq!(ca.state.samples_seen, cb.state.samples_seen);
}

/// Data parallel: two ranks, each on half of every batch, averaging gradients, take the
/// same steps as one trainer on the whole batch (weights, EMA and moments), and a batch
/// that does not split evenly is refused.
#[test]
fn data_parallel_ranks_step_like_one_trainer_on_the_whole_batch() {
    use modar_core::train::parallel::LocalReduce;
    fast_alloc();
    let cfg = micro();
    // [labeled, actionless, labeled, actionless]: one labeled sample per half.
    let batch = mixed_batch(&cfg, [0, 1, 2, 3]);
    assert_eq!(batch.labeled.to_vec1::<f32>().unwrap(), [1.0, 0.0, 1.0, 0.0]);
    let mut one = lift_trainer(&cfg);
    let mut two = lift_trainer(&cfg);
    two.replicate(&[Device::Cpu], Box::new(LocalReduce::new(2))).unwrap();
    assert_eq!(two.world(), 2);
    assert_steps_alike(&mut one, &mut two, &batch);
    let three = modar_core::data::synthetic::batch(&cfg, 3, 1, &Device::Cpu).unwrap();
    assert!(two.step(&three).unwrap_err().to_string().contains("does not split evenly"));
}

/// A fresh trainer of `cfg` for the one task `lift` (the data-parallel tests' reference and ranks).
fn lift_trainer(cfg: &Config) -> Trainer {
    Trainer::new(cfg, None, vec!["lift".to_string()], &Device::Cpu).unwrap()
}

/// A reduction that counts its calls.
#[derive(Debug)]
struct Counted(modar_core::train::parallel::LocalReduce, Arc<AtomicUsize>);

impl GradReduce for Counted {
    fn world(&self) -> usize {
        self.0.world()
    }
    fn mean(
        &self,
        rank: usize,
        grads: Vec<candle_core::Tensor>,
        scalars: &[f32],
    ) -> modar_core::Result<(Vec<candle_core::Tensor>, Vec<f32>)> {
        self.1.fetch_add(1, Ordering::SeqCst);
        self.0.mean(rank, grads, scalars)
    }
}

/// One rank with a reduction (`modar train --gpus 1`: a one-GPU NCCL communicator) steps
/// through it, and like a trainer without one.
#[test]
fn a_single_rank_reduction_steps_like_no_reduction() {
    use modar_core::train::parallel::LocalReduce;
    fast_alloc();
    let cfg = micro();
    let batch = mixed_batch(&cfg, [0, 1, 2, 3]);
    let mut plain = lift_trainer(&cfg);
    let mut reduced = lift_trainer(&cfg);
    let calls = Arc::new(AtomicUsize::new(0));
    reduced.replicate(&[], Box::new(Counted(LocalReduce::new(1), calls.clone()))).unwrap();
    assert_eq!(reduced.world(), 1);
    assert_steps_alike(&mut plain, &mut reduced, &batch);
    assert_eq!(calls.load(Ordering::SeqCst), 3, "every step goes through the reduction");
    // a reduction of two ranks without the replica to match is refused
    let mut wrong = lift_trainer(&cfg);
    assert!(wrong.replicate(&[], Box::new(LocalReduce::new(2))).unwrap_err().to_string().contains("2 ranks"));
}

/// CPU ranks on their own thread pools (`--cpu-ranks`) step like one trainer too, also
/// when the labeled samples all fall into one rank's shard: the action term divides by the
/// whole batch's labeled count, not the shard's (a shard-local mean would weigh rank 0's
/// two labeled samples by 1/2 each and give rank 1's none, doubling the action term).
#[test]
fn cpu_ranks_step_like_one_trainer_when_the_labeled_samples_are_uneven() {
    fast_alloc();
    let cfg = micro();
    // [labeled, labeled, actionless, actionless]: rank 0 holds both labeled samples.
    let batch = mixed_batch(&cfg, [0, 2, 1, 3]);
    assert_eq!(batch.labeled.to_vec1::<f32>().unwrap(), [1.0, 1.0, 0.0, 0.0]);
    let mut one = lift_trainer(&cfg);
    let mut two = lift_trainer(&cfg);
    two.replicate_on_cpu(2, 1).unwrap();
    assert_eq!(two.world(), 2);
    assert_steps_alike(&mut one, &mut two, &batch);
    // A rank count that does not divide the configured batch is refused up front.
    let mut three = lift_trainer(&cfg);
    let e = three.replicate_on_cpu(3, 1).unwrap_err().to_string();
    assert!(e.contains("3 CPU ranks") && e.contains("batch_size 4"), "{e}");
}

/// Two nodes meeting over TCP (threads here; processes or machines in use), each stepping
/// on its half of every batch, take the same steps as one trainer on the whole batch, and
/// exactly the same steps as each other; node 0 keeps the EMA and counts both nodes'
/// samples.
#[test]
fn nodes_over_tcp_step_like_one_trainer_on_the_whole_batch() {
    use modar_core::train::cluster::{Cluster, Endpoint, NodeSpec};
    use modar_core::train::objective::TrainingNoise;
    use modar_core::train::step_rng;
    fast_alloc();
    let cfg = micro();
    // [labeled, actionless, labeled, actionless]: one labeled sample per node.
    let batch = mixed_batch(&cfg, [0, 1, 2, 3]);
    let tasks = vec!["lift".to_string()];
    let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
    let endpoint = Endpoint::Tcp(format!("127.0.0.1:{port}"));
    let noise = |step: u64| TrainingNoise::sample(&cfg, 4, &mut step_rng(cfg.train.seed, step), &Device::Cpu).unwrap();
    let mut one = Trainer::new(&cfg, None, tasks.clone(), &Device::Cpu).unwrap();
    let reference: Vec<_> = (0..3).map(|s| one.step_with_noise(&batch, &noise(s)).unwrap()).collect();
    let nodes: Vec<(Vec<modar_core::train::StepReport>, Checkpoint)> = std::thread::scope(|s| {
        let hs: Vec<_> = (0..2)
            .map(|rank| {
                let (batch, tasks, endpoint, noise, cfg) = (&batch, tasks.clone(), endpoint.clone(), &noise, &cfg);
                s.spawn(move || {
                    let mut t = Trainer::new(cfg, None, tasks, &Device::Cpu).unwrap();
                    let cluster = Cluster::join(NodeSpec::new(2, rank, endpoint).unwrap()).unwrap();
                    t.join_nodes(rank, 2, Some(Box::new(cluster))).unwrap();
                    let part = batch.shard(2 * rank, 2).unwrap();
                    let reports = (0..3)
                        .map(|s| t.step_with_noise(&part, &noise(s).shard(2 * rank, 2, &Device::Cpu).unwrap()).unwrap())
                        .collect();
                    (reports, t.checkpoint().unwrap())
                })
            })
            .collect();
        hs.into_iter().map(|h| h.join().unwrap()).collect()
    });
    for (a, b) in reference.iter().zip(&nodes[0].0) {
        assert!((a.loss - b.loss).abs() < 1e-5 * a.loss.abs().max(1.0), "loss {} vs {}", a.loss, b.loss);
        assert!((a.grad_norm - b.grad_norm).abs() < 1e-4 * a.grad_norm.max(1.0), "{} vs {}", a.grad_norm, b.grad_norm);
    }
    let want = one.checkpoint().unwrap();
    let (c0, c1) = (&nodes[0].1, &nodes[1].1);
    assert_sets_equal(&c0.weights, &c1.weights, "node 1's weights against node 0's");
    assert_eq!((c0.state.samples_seen, c1.state.samples_seen), (want.state.samples_seen, want.state.samples_seen));
    for (what, x, y) in
        [("weights", &want.weights, &c0.weights), ("ema", want.ema.as_ref().unwrap(), c0.ema.as_ref().unwrap())]
    {
        for (name, t) in x {
            let d = max_abs_diff(t, &y[name]);
            assert!(d < 1e-5, "{what}/{name} differs by {d}");
        }
    }
    // Node 1 keeps no EMA of its own: its checkpoint's EMA is the starting weights'.
    let start = Trainer::new(&cfg, None, tasks, &Device::Cpu).unwrap().checkpoint().unwrap();
    assert_sets_equal(start.ema.as_ref().unwrap(), c1.ema.as_ref().unwrap(), "node 1's EMA");
}
