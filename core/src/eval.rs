//! Per-stream error of a sample against ground truth, in modality space (physical units):
//! what `modar sample`, `modar compare`, the workbench and the results tables report.

use std::collections::BTreeMap;

use candle_core::{DType, Tensor};

use crate::error::{ModarError, Result};
use crate::model::Batch;
use crate::model::Wam;
use crate::sampling::untokenize;
use crate::stream::{Modality, Stream};

/// One stream's error.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StreamError {
    pub value: f64,
    /// What `value` measures, with its unit.
    pub metric: &'static str,
}

/// The metric of each stream.
pub fn metric(stream: Stream) -> &'static str {
    match stream {
        Stream::Modality(Modality::Rgb) => "RMSE (intensity 0-1)",
        Stream::Modality(Modality::Depth) => "RMSE (m)",
        Stream::Modality(Modality::Dino) => "RMSE (feature units)",
        Stream::Modality(Modality::Tracks) => "end-point error of visible points (px)",
        Stream::Actions => "RMSE over valid steps (action units)",
    }
}

fn scalar(t: Tensor) -> Result<f64> {
    Ok(t.to_dtype(DType::F64)?.to_scalar::<f64>()?)
}

/// The data-mean predictor for `batch` samples: every stream of `model` predicted as the
/// per-dimension mean of its training statistics (a zero token in the model's normalised
/// space). The baseline a trained model must beat; without statistics it predicts zeros.
pub fn data_mean_prediction(model: &Wam, batch: usize) -> Result<BTreeMap<Stream, Tensor>> {
    let m = &model.config().model;
    let mut out = BTreeMap::new();
    for s in model.config().streams() {
        let zeros = Tensor::zeros((batch, m.stream_tokens(s), m.token_dim(s)), DType::F32, model.device())?;
        out.insert(s, untokenize(model, s, &zeros)?);
    }
    Ok(out)
}

/// The no-change predictor for `batch`: every future frame of an observed modality (rgb,
/// depth, DINO) predicted as the current observation, every track point as not moving.
/// The baseline a world model must beat to show that it predicts what changes rather than
/// copying its input; modalities the model does not observe are left out (and actions:
/// holding still is not an action in every action space).
pub fn no_change_prediction(batch: &Batch) -> Result<BTreeMap<Stream, Tensor>> {
    let mut out = BTreeMap::new();
    for (&modality, target) in &batch.targets {
        let pred = if modality == Modality::Tracks {
            // [B, J, Q, 3]: zero displacement, visible
            let (b, j, q, _) = target.dims4()?;
            let still = Tensor::zeros((b, j, q, 2), DType::F32, target.device())?;
            Tensor::cat(&[still, Tensor::ones((b, j, q, 1), DType::F32, target.device())?], 3)?
        } else {
            let Some(now) = batch.obs.frames.get(&modality) else { continue };
            // [B, C, H, W] -> [B, J, C, H, W]
            now.unsqueeze(1)?.broadcast_as(target.dims())?.contiguous()?
        };
        out.insert(Stream::Modality(modality), pred);
    }
    Ok(out)
}

/// Errors of every sampled stream that has ground truth in `batch` (actions only where
/// the batch is labeled).
pub fn stream_errors(streams: &BTreeMap<Stream, Tensor>, batch: &Batch) -> Result<BTreeMap<Stream, StreamError>> {
    let mut out = BTreeMap::new();
    for (&s, pred) in streams {
        let value = match s {
            Stream::Modality(Modality::Tracks) => {
                let Some(gt) = batch.targets.get(&Modality::Tracks) else { continue };
                check(s, pred, gt)?;
                // [B, J, Q, 3]: (dx, dy) distance, weighted by ground-truth visibility
                let d = (pred.narrow(3, 0, 2)? - gt.narrow(3, 0, 2)?)?.sqr()?.sum(3)?.sqrt()?;
                let vis = gt.narrow(3, 2, 1)?.squeeze(3)?.ge(0.5)?.to_dtype(DType::F32)?;
                let n = scalar(vis.sum_all()?)?;
                if n == 0.0 {
                    continue;
                }
                scalar((d * vis)?.sum_all()?)? / n
            }
            Stream::Modality(m) => {
                let Some(gt) = batch.targets.get(&m) else { continue };
                check(s, pred, gt)?;
                scalar((pred - gt)?.sqr()?.mean_all()?)?.sqrt()
            }
            Stream::Actions => {
                check(s, pred, &batch.actions)?;
                // [B, H] weights: valid steps of labeled samples
                let w = batch.action_valid.broadcast_mul(&batch.labeled.unsqueeze(1)?)?;
                let n = scalar(w.sum_all()?)?;
                if n == 0.0 {
                    continue;
                }
                let sq = (pred - &batch.actions)?.sqr()?.mean(2)?;
                (scalar((sq * w)?.sum_all()?)? / n).sqrt()
            }
        };
        out.insert(s, StreamError { value, metric: metric(s) });
    }
    Ok(out)
}

/// Mean per-stream errors over held-out frames ([`heldout`]).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ErrorTable {
    /// Frames each stream's mean is over (actions: labeled frames only).
    pub frames: BTreeMap<Stream, usize>,
    /// The model's sample.
    pub model: BTreeMap<Stream, f64>,
    /// The data-mean predictor (empty without training statistics).
    pub data_mean: BTreeMap<Stream, f64>,
    /// The no-change predictor ([`no_change_prediction`]): the future streams the model
    /// also observes, and tracks.
    pub no_change: BTreeMap<Stream, f64>,
    /// The actions sampled with every generated modality given as ground truth
    /// ([`crate::sampling::sample_given`]); empty unless asked for.
    pub actions_given_futures: Option<f64>,
    /// Per action dimension (the episodes' joint names), the RMSE over every valid step
    /// of every labeled frame: the model's, and with ground-truth futures when asked for.
    /// A joint whose target depends on where the object is (an arm's base yaw) shows
    /// here whether the policy follows the scene or plays back the average motion.
    pub joints: Vec<JointError>,
}

/// One action dimension's error in [`ErrorTable::joints`].
#[derive(Debug, Clone, PartialEq)]
pub struct JointError {
    pub name: String,
    pub model: f64,
    pub given_futures: Option<f64>,
    /// The data-mean predictor's (when the model has statistics).
    pub data_mean: Option<f64>,
}

/// What [`heldout`] measured: over all frames and per task.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct HeldoutReport {
    pub overall: ErrorTable,
    pub by_task: BTreeMap<String, ErrorTable>,
}

#[derive(Default)]
struct Sums {
    model: BTreeMap<Stream, (f64, usize)>,
    mean: BTreeMap<Stream, (f64, usize)>,
    still: BTreeMap<Stream, (f64, usize)>,
    given: (f64, usize),
    /// Joint names and, per joint, summed squared errors (model, given, data mean) and
    /// the number of valid steps.
    joint_names: Vec<String>,
    joint_sq: Vec<[f64; 3]>,
    joint_n: f64,
}

/// Per action dimension, summed squared errors over valid steps of labeled samples and
/// the number of those steps (`[D]`, n).
pub fn joint_squared_errors(pred: &Tensor, batch: &Batch) -> Result<(Vec<f64>, f64)> {
    check(Stream::Actions, pred, &batch.actions)?;
    let w = batch.action_valid.broadcast_mul(&batch.labeled.unsqueeze(1)?)?;
    let n = scalar(w.sum_all()?)?;
    let sq = (pred - &batch.actions)?.sqr()?.broadcast_mul(&w.unsqueeze(2)?)?.sum((0, 1))?;
    Ok((sq.to_dtype(DType::F64)?.to_vec1::<f64>()?, n))
}

impl Sums {
    fn add(&mut self, errs: [&BTreeMap<Stream, StreamError>; 3], given: Option<f64>) {
        for (map, errs) in [&mut self.model, &mut self.mean, &mut self.still].into_iter().zip(errs) {
            for (&s, e) in errs {
                let a = map.entry(s).or_default();
                a.0 += e.value;
                a.1 += 1;
            }
        }
        if let Some(g) = given {
            self.given.0 += g;
            self.given.1 += 1;
        }
    }

    fn add_joints(&mut self, names: &[String], errors: [Option<&(Vec<f64>, f64)>; 3]) {
        let Some((model, n)) = errors[0] else { return };
        if self.joint_sq.is_empty() {
            self.joint_names = names.to_vec();
            self.joint_sq = vec![[0.0; 3]; model.len()];
        }
        for (k, e) in errors.iter().enumerate() {
            if let Some((sq, _)) = e {
                for (acc, v) in self.joint_sq.iter_mut().zip(sq) {
                    acc[k] += v;
                }
            }
        }
        self.joint_n += n;
    }

    fn table(&self) -> ErrorTable {
        let avg = |m: &BTreeMap<Stream, (f64, usize)>| m.iter().map(|(&s, a)| (s, a.0 / a.1 as f64)).collect();
        let rms = |sq: f64| (sq / self.joint_n).sqrt();
        let joints = if self.joint_n > 0.0 {
            self.joint_sq
                .iter()
                .enumerate()
                .map(|(j, sq)| JointError {
                    name: crate::data::episode::joint_name(&self.joint_names, j),
                    model: rms(sq[0]),
                    given_futures: (self.given.1 > 0).then(|| rms(sq[1])),
                    data_mean: (!self.mean.is_empty()).then(|| rms(sq[2])),
                })
                .collect()
        } else {
            Vec::new()
        };
        ErrorTable {
            joints,
            frames: self.model.iter().map(|(&s, a)| (s, a.1)).collect(),
            model: avg(&self.model),
            data_mean: avg(&self.mean),
            no_change: avg(&self.still),
            actions_given_futures: (self.given.1 > 0).then(|| self.given.0 / self.given.1 as f64),
        }
    }
}

/// Errors unless `model` generates each future modality in a phase of its own (ModAR), the
/// precondition of giving it ground-truth futures.
pub fn futures_can_be_given(model: &Wam) -> Result<()> {
    let f = model.config().objective.formulation;
    if f != crate::Formulation::ModAr {
        return Err(ModarError::Given(format!(
            "the {} formulation does not generate the futures in phases of their own; \
             ground-truth futures apply to ModAR checkpoints",
            f.name()
        )));
    }
    Ok(())
}

/// The batch's ground-truth futures of every modality `model` generates, for
/// [`crate::sampling::sample_given`] (ModAR models only).
pub fn ground_truth_futures(model: &Wam, batch: &Batch) -> Result<BTreeMap<Modality, Tensor>> {
    futures_can_be_given(model)?;
    Ok(model.config().modalities().iter().filter_map(|m| Some((*m, batch.targets.get(m)?.clone()))).collect())
}

/// Which frames of each episode [`heldout`] samples.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Frames {
    /// This many, spread evenly over the episode ([`spread_frames`]).
    Spread(usize),
    /// These frame indices (those past an episode's end are skipped).
    At(Vec<usize>),
}

impl Frames {
    /// The frames of an episode of `n` frames.
    pub fn pick(&self, n: usize) -> Vec<usize> {
        match self {
            Frames::Spread(k) => spread_frames(n, *k),
            Frames::At(list) => list.iter().copied().filter(|&t| t < n).collect(),
        }
    }
}

/// `k` frames spread evenly over an episode of `n` frames (each the middle of one of `k`
/// equal parts; fewer when the episode is shorter).
pub fn spread_frames(n: usize, k: usize) -> Vec<usize> {
    let mut out: Vec<usize> = (0..k).map(|i| ((2 * i + 1) * n) / (2 * k)).filter(|&t| t < n).collect();
    out.dedup();
    out
}

/// Samples `frames` of each episode (the k-th frame overall with noise seed
/// `opts.seed + k`) and averages each stream's error, the
/// data-mean and no-change predictors' beside it. With `given_modalities`, each frame's actions are also
/// sampled with those modalities' ground truth as context and the others generated after
/// them (ModAR only): how much of the action error those generated futures cause (all of
/// them: the world model's share; one: that modality's). `progress(done, total)` after
/// each frame.
pub fn heldout(
    model: &Wam,
    tasks: &[String],
    episodes: &[crate::data::EpisodeEntry],
    frames: &Frames,
    opts: crate::sampling::SampleOptions,
    given_modalities: &[Modality],
    progress: &mut dyn FnMut(usize, usize),
) -> Result<HeldoutReport> {
    use crate::sampling::{NoObserver, sample, sample_given};
    let cfg = model.config();
    if !given_modalities.is_empty() {
        futures_can_be_given(model)?;
    }
    let device = model.device();
    let total: usize = episodes.iter().map(|e| frames.pick(e.frames).len()).sum();
    let (mut all, mut by_task) = (Sums::default(), BTreeMap::<String, Sums>::new());
    let mean_pred = model.normalizer().stats().map(|_| data_mean_prediction(model, 1)).transpose()?;
    let mut k = 0;
    for entry in episodes {
        let path = &entry.path;
        let ep = crate::data::episode::read_episode(path)?;
        for t in frames.pick(ep.frames.len()) {
            let batch = crate::data::frame_batch(&ep, path, t, &cfg.model, tasks, device)?;
            let o = crate::sampling::SampleOptions { seed: opts.seed + k as u64, ..opts };
            let out = sample(model, &batch.obs, o, &mut NoObserver)?;
            let errs = stream_errors(&out.streams, &batch)?;
            let mean = match &mean_pred {
                Some(p) => stream_errors(p, &batch)?,
                None => BTreeMap::new(),
            };
            let still = stream_errors(&no_change_prediction(&batch)?, &batch)?;
            let labeled = errs.contains_key(&Stream::Actions);
            let (mut given, mut given_joints) = (None, None);
            if !given_modalities.is_empty() && labeled {
                let mut truth = ground_truth_futures(model, &batch)?;
                truth.retain(|m, _| given_modalities.contains(m));
                let out = sample_given(model, &batch.obs, &truth, o, &mut NoObserver)?;
                given = stream_errors(&out.streams, &batch)?.get(&Stream::Actions).map(|e| e.value);
                given_joints = Some(joint_squared_errors(&out.streams[&Stream::Actions], &batch)?);
            }
            let (model_joints, mean_joints) = if labeled {
                let mean_joints = match &mean_pred {
                    Some(p) => Some(joint_squared_errors(&p[&Stream::Actions], &batch)?),
                    None => None,
                };
                (Some(joint_squared_errors(&out.streams[&Stream::Actions], &batch)?), mean_joints)
            } else {
                (None, None)
            };
            let joints = [model_joints.as_ref(), given_joints.as_ref(), mean_joints.as_ref()];
            for sums in [&mut all, by_task.entry(ep.meta.task.clone()).or_default()] {
                sums.add([&errs, &mean, &still], given);
                sums.add_joints(&ep.meta.joint_names, joints);
            }
            k += 1;
            progress(k, total);
        }
    }
    Ok(HeldoutReport { overall: all.table(), by_task: by_task.iter().map(|(t, s)| (t.clone(), s.table())).collect() })
}

fn check(s: Stream, pred: &Tensor, gt: &Tensor) -> Result<()> {
    if pred.dims() != gt.dims() {
        return Err(ModarError::Shape {
            name: format!("sampled {s}"),
            got: pred.dims().to_vec(),
            expected: format!("the ground truth's {:?}", gt.dims()),
        });
    }
    Ok(())
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use crate::Config;
    use crate::data::synthetic;
    use candle_core::Device;

    #[test]
    fn ground_truth_scores_zero_and_a_known_offset_scores_its_size() {
        let cfg = Config::tiny();
        let batch = synthetic::batch(&cfg, 2, 0, &Device::Cpu).unwrap();
        let mut exact: BTreeMap<Stream, Tensor> =
            batch.targets.iter().map(|(&m, t)| (Stream::Modality(m), t.clone())).collect();
        exact.insert(Stream::Actions, batch.actions.clone());
        for (s, e) in stream_errors(&exact, &batch).unwrap() {
            assert!(e.value.abs() < 1e-6, "{s}: {}", e.value);
        }
        let mut off = exact.clone();
        off.insert(Stream::Modality(Modality::Depth), (&exact[&Stream::Modality(Modality::Depth)] + 0.25).unwrap());
        // shift every track by (3, 4) px: end-point error 5 px
        let t = &exact[&Stream::Modality(Modality::Tracks)];
        let shift = Tensor::new(&[3f32, 4.0, 0.0], &Device::Cpu).unwrap();
        off.insert(Stream::Modality(Modality::Tracks), t.broadcast_add(&shift).unwrap());
        let e = stream_errors(&off, &batch).unwrap();
        assert!((e[&Stream::Modality(Modality::Depth)].value - 0.25).abs() < 1e-5);
        // The synthetic batch's visibilities are Gaussian, so some points count as visible
        // (>= 0.5) and the end-point error is measured on them.
        let vis = batch.targets[&Modality::Tracks].narrow(3, 2, 1).unwrap().ge(0.5).unwrap();
        let visible = vis.to_dtype(DType::F32).unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap();
        assert!(visible > 0.0, "the batch has no visible track point");
        assert!((e[&Stream::Modality(Modality::Tracks)].value - 5.0).abs() < 1e-4);
    }

    #[test]
    fn the_no_change_predictor_copies_the_observation_and_holds_every_track_still() {
        let cfg = Config::tiny();
        let mut batch = synthetic::batch(&cfg, 2, 0, &Device::Cpu).unwrap();
        let still = no_change_prediction(&batch).unwrap();
        let expected: Vec<Stream> = cfg.model.modalities.iter().map(|&m| Stream::Modality(m)).collect();
        assert_eq!(still.keys().copied().collect::<Vec<_>>(), expected, "every future stream, no actions");
        // Each future frame of an observed modality is the current observation.
        for m in [Modality::Rgb, Modality::Depth, Modality::Dino] {
            let now = &batch.obs.frames[&m];
            for j in 0..cfg.model.future_times.len() {
                let d = (still[&Stream::Modality(m)].narrow(1, j, 1).unwrap().squeeze(1).unwrap() - now).unwrap();
                assert_eq!(scalar(d.abs().unwrap().sum_all().unwrap()).unwrap(), 0.0, "{m} future {j}");
            }
        }
        // Futures equal to the present score zero; a depth change of 0.3 everywhere scores
        // 0.3; tracks score their mean displacement over visible points (here all 5 px).
        let depth_now = &batch.obs.frames[&Modality::Depth];
        let depth_target = batch.targets[&Modality::Depth].dims().to_vec();
        let future = (depth_now.unsqueeze(1).unwrap().broadcast_as(depth_target).unwrap() + 0.3).unwrap();
        batch.targets.insert(Modality::Depth, future);
        let rgb_target = batch.targets[&Modality::Rgb].dims().to_vec();
        let rgb_now = batch.obs.frames[&Modality::Rgb].unsqueeze(1).unwrap().broadcast_as(rgb_target).unwrap();
        batch.targets.insert(Modality::Rgb, rgb_now.contiguous().unwrap());
        let (b, j, q, _) = batch.targets[&Modality::Tracks].dims4().unwrap();
        let moved: Vec<f32> = (0..b * j * q).flat_map(|_| [3.0, -4.0, 1.0]).collect();
        batch.targets.insert(Modality::Tracks, Tensor::from_vec(moved, (b, j, q, 3), &Device::Cpu).unwrap());
        let e = stream_errors(&no_change_prediction(&batch).unwrap(), &batch).unwrap();
        assert!(e[&Stream::Modality(Modality::Rgb)].value.abs() < 1e-6);
        assert!((e[&Stream::Modality(Modality::Depth)].value - 0.3).abs() < 1e-5);
        assert!((e[&Stream::Modality(Modality::Tracks)].value - 5.0).abs() < 1e-5);
        // A modality the model does not observe has no no-change prediction.
        batch.obs.frames.remove(&Modality::Dino);
        assert!(!no_change_prediction(&batch).unwrap().contains_key(&Stream::Modality(Modality::Dino)));
    }

    #[test]
    fn frames_spread_over_the_episode_without_repeats() {
        assert_eq!(spread_frames(48, 4), vec![6, 18, 30, 42]);
        assert_eq!(spread_frames(2, 4), vec![0, 1]);
        assert_eq!(spread_frames(5, 1), vec![2]);
        assert!(spread_frames(0, 3).is_empty());
        assert_eq!(Frames::At(vec![0, 16, 60]).pick(48), vec![0, 16]);
        assert_eq!(Frames::Spread(1).pick(48), vec![24]);
    }

    #[test]
    fn ground_truth_futures_need_a_modar_checkpoint() {
        let mut cfg = Config::tiny();
        cfg.objective.formulation = crate::Formulation::Unified;
        let m = Wam::new(&cfg, 0, &Device::Cpu).unwrap();
        let opts = crate::sampling::SampleOptions::from_config(&m, 0);
        let e = heldout(&m, &[], &[], &Frames::Spread(2), opts, &[Modality::Tracks], &mut |_, _| {}).unwrap_err();
        assert!(e.to_string().contains("unified") && e.to_string().contains("ModAR"), "{e}");
        let r = heldout(&m, &[], &[], &Frames::Spread(2), opts, &[], &mut |_, _| {}).unwrap();
        assert_eq!(r, HeldoutReport::default());
    }

    #[test]
    fn joint_errors_are_per_dimension_over_valid_labeled_steps() {
        let cfg = Config::tiny();
        let mut batch = synthetic::batch(&cfg, 2, 0, &Device::Cpu).unwrap();
        let (b, h, d) = batch.actions.dims3().unwrap();
        // Offset joint 3 by 0.5 on every step; mark the second half of the horizon invalid.
        let mut off = vec![0f32; d];
        off[3] = 0.5;
        let pred = batch.actions.broadcast_add(&Tensor::new(off, &Device::Cpu).unwrap()).unwrap();
        let valid: Vec<f32> = (0..b * h).map(|i| if i % h < h / 2 { 1.0 } else { 0.0 }).collect();
        batch.action_valid = Tensor::from_vec(valid, (b, h), &Device::Cpu).unwrap();
        batch.labeled = Tensor::ones(b, DType::F32, &Device::Cpu).unwrap();
        let (sq, n) = joint_squared_errors(&pred, &batch).unwrap();
        assert_eq!(n, (b * h / 2) as f64);
        assert_eq!(sq.len(), d);
        for (j, v) in sq.iter().enumerate() {
            let expected = if j == 3 { 0.25 * n } else { 0.0 };
            assert!((v - expected).abs() < 1e-4, "joint {j}: {v} vs {expected}");
        }
    }
}
