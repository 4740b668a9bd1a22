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
    /// The actions sampled with every generated modality given as ground truth
    /// ([`crate::sampling::sample_given`]); empty unless asked for.
    pub actions_given_futures: Option<f64>,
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
    given: (f64, usize),
}

impl Sums {
    fn add(&mut self, model: &BTreeMap<Stream, StreamError>, mean: &BTreeMap<Stream, StreamError>, given: Option<f64>) {
        for (map, errs) in [(&mut self.model, model), (&mut self.mean, mean)] {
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

    fn table(&self) -> ErrorTable {
        let avg = |m: &BTreeMap<Stream, (f64, usize)>| m.iter().map(|(&s, a)| (s, a.0 / a.1 as f64)).collect();
        ErrorTable {
            frames: self.model.iter().map(|(&s, a)| (s, a.1)).collect(),
            model: avg(&self.model),
            data_mean: avg(&self.mean),
            actions_given_futures: (self.given.1 > 0).then(|| self.given.0 / self.given.1 as f64),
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

/// Samples `frames_per_episode` frames of each episode (spread evenly over it, the k-th
/// frame overall with noise seed `opts.seed + k`) and averages each stream's error, the
/// data-mean predictor's beside it. With `given_futures`, each frame's actions are also
/// sampled with the ground-truth future modalities as context (ModAR only): how much of
/// the action error the generated futures cause. `progress(done, total)` after each frame.
pub fn heldout(
    model: &Wam,
    tasks: &[String],
    episodes: &[crate::data::EpisodeEntry],
    frames_per_episode: usize,
    opts: crate::sampling::SampleOptions,
    given_futures: bool,
    progress: &mut dyn FnMut(usize, usize),
) -> Result<HeldoutReport> {
    use crate::sampling::{NoObserver, sample, sample_given};
    let cfg = model.config();
    if given_futures && cfg.objective.formulation != crate::Formulation::ModAr {
        return Err(ModarError::Given(format!(
            "the {} formulation does not generate the futures in phases of their own; \
             ground-truth futures apply to ModAR checkpoints",
            cfg.objective.formulation.name()
        )));
    }
    let device = model.device();
    let total: usize = episodes.iter().map(|e| spread_frames(e.frames, frames_per_episode).len()).sum();
    let (mut all, mut by_task) = (Sums::default(), BTreeMap::<String, Sums>::new());
    let mut k = 0;
    for entry in episodes {
        let path = &entry.path;
        let ep = crate::data::episode::read_episode(path)?;
        for t in spread_frames(ep.frames.len(), frames_per_episode) {
            let batch = crate::data::frame_batch(&ep, path, t, &cfg.model, tasks, device)?;
            let o = crate::sampling::SampleOptions { seed: opts.seed + k as u64, ..opts };
            let out = sample(model, &batch.obs, o, &mut NoObserver)?;
            let errs = stream_errors(&out.streams, &batch)?;
            let mean = match model.normalizer().stats() {
                Some(_) => stream_errors(&data_mean_prediction(model, 1)?, &batch)?,
                None => BTreeMap::new(),
            };
            let given = if given_futures && errs.contains_key(&Stream::Actions) {
                let truth: BTreeMap<Modality, Tensor> =
                    cfg.modalities().iter().filter_map(|m| Some((*m, batch.targets.get(m)?.clone()))).collect();
                let out = sample_given(model, &batch.obs, &truth, o, &mut NoObserver)?;
                stream_errors(&out.streams, &batch)?.get(&Stream::Actions).map(|e| e.value)
            } else {
                None
            };
            all.add(&errs, &mean, given);
            by_task.entry(ep.meta.task.clone()).or_default().add(&errs, &mean, given);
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
    fn frames_spread_over_the_episode_without_repeats() {
        assert_eq!(spread_frames(48, 4), vec![6, 18, 30, 42]);
        assert_eq!(spread_frames(2, 4), vec![0, 1]);
        assert_eq!(spread_frames(5, 1), vec![2]);
        assert!(spread_frames(0, 3).is_empty());
    }

    #[test]
    fn ground_truth_futures_need_a_modar_checkpoint() {
        let mut cfg = Config::tiny();
        cfg.objective.formulation = crate::Formulation::Unified;
        let m = Wam::new(&cfg, 0, &Device::Cpu).unwrap();
        let opts = crate::sampling::SampleOptions::from_config(&m, 0);
        let e = heldout(&m, &[], &[], 2, opts, true, &mut |_, _| {}).unwrap_err();
        assert!(e.to_string().contains("unified") && e.to_string().contains("ModAR"), "{e}");
        let r = heldout(&m, &[], &[], 2, opts, false, &mut |_, _| {}).unwrap();
        assert_eq!(r, HeldoutReport::default());
    }
}
