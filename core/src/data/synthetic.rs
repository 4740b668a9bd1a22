//! Generated batches with the shapes a config expects: for smoke runs, benchmarks and
//! tests before real episodes exist. Values are Gaussian (targets) or uniform (images).

use std::collections::BTreeMap;

use candle_core::{Device, Tensor};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

use crate::config::Config;
use crate::error::Result;
use crate::model::Batch;
use crate::model::Observation;
use crate::model::tokens::frame_shape;

fn normal(rng: &mut ChaCha8Rng, shape: Vec<usize>, device: &Device) -> Result<Tensor> {
    let n = shape.iter().product();
    let v: Vec<f32> = (0..n).map(|_| StandardNormal.sample(rng)).collect();
    Ok(Tensor::from_vec(v, shape, device)?)
}

/// A batch of `batch` samples: the first half action-labeled with proprio, the second half
/// actionless without proprio (so both pools and the null proprio embedding are exercised).
pub fn batch(cfg: &Config, batch: usize, seed: u64, device: &Device) -> Result<Batch> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let m = &cfg.model;
    let mut frames = BTreeMap::new();
    for &modality in &m.observation {
        let mut shape = vec![batch];
        shape.extend(frame_shape(m, modality));
        frames.insert(modality, normal(&mut rng, shape, device)?);
    }
    let mut targets = BTreeMap::new();
    for &modality in &m.modalities {
        let mut shape = vec![batch, m.future_times.len()];
        shape.extend(frame_shape(m, modality));
        targets.insert(modality, normal(&mut rng, shape, device)?);
    }
    let labeled: Vec<f32> = (0..batch).map(|i| if i < batch.div_ceil(2) { 1.0 } else { 0.0 }).collect();
    let task: Vec<u32> = (0..batch).map(|_| rng.random_range(0..m.n_tasks as u32)).collect();
    let obs = Observation {
        frames,
        proprio: normal(&mut rng, vec![batch, m.proprio_dim], device)?,
        has_proprio: Tensor::from_vec(labeled.clone(), batch, device)?,
        task: Tensor::from_vec(task, batch, device)?,
    };
    Ok(Batch {
        obs,
        targets,
        actions: normal(&mut rng, vec![batch, m.horizon, m.action_dim], device)?,
        action_valid: Tensor::ones((batch, m.horizon), candle_core::DType::F32, device)?,
        labeled: Tensor::from_vec(labeled, batch, device)?,
    })
}
