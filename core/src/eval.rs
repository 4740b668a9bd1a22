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
}
