//! Per-stream normalisation between modality space (what episodes hold and observers see)
//! and the network's token space.
//!
//! Each stream gets an affine map `token = (x - shift) / scale` per token channel:
//! - rgb in [0, 1] -> [-1, 1] (fixed);
//! - tracks: (dx, dy) in model pixels divided by the patch side (displacements in
//!   patches), visibility {0, 1} -> {-1, 1} (fixed);
//! - depth (metres, one scalar) and DINO (per feature channel) from [`NormStats`];
//! - actions and proprio per dimension from [`NormStats`].
//!
//! Without statistics the data-driven maps are the identity. The model owns its normaliser
//! (it is saved in checkpoints with the statistics), so everything outside the model stays
//! in physical units.

use std::collections::BTreeMap;

use candle_core::{Device, Tensor};

use crate::config::ModelConfig;
use crate::error::{ModarError, Result};
use crate::model::{Moments, NormStats};
use crate::stream::{Modality, Stream};

/// Smallest standard deviation used for scaling: constant dimensions (a gripper that never
/// moves in the data) must not blow up at inference.
pub const MIN_STD: f64 = 1e-2;

/// One affine map over the last dimension.
#[derive(Debug, Clone)]
struct Affine {
    /// `[dim]`
    shift: Tensor,
    /// `[dim]`
    scale: Tensor,
}

impl Affine {
    fn new(shift: Vec<f32>, scale: Vec<f32>, device: &Device) -> Result<Self> {
        let n = shift.len();
        Ok(Self { shift: Tensor::from_vec(shift, n, device)?, scale: Tensor::from_vec(scale, n, device)? })
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        Ok(x.broadcast_sub(&self.shift)?.broadcast_div(&self.scale)?)
    }

    fn inverse(&self, x: &Tensor) -> Result<Tensor> {
        Ok(x.broadcast_mul(&self.scale)?.broadcast_add(&self.shift)?)
    }
}

/// Maps of every stream and of proprio.
#[derive(Debug, Clone)]
pub struct Normalizer {
    streams: BTreeMap<Stream, Affine>,
    proprio: Option<Affine>,
    stats: Option<NormStats>,
}

fn moments(m: &Option<Moments>, name: &str, dim: usize) -> Result<Option<(Vec<f32>, Vec<f32>)>> {
    let Some(m) = m else { return Ok(None) };
    if m.mean.len() != dim || m.std.len() != dim {
        return Err(ModarError::Batch(format!(
            "normalisation statistics: {name} has {} dimensions but the model has {dim}",
            m.mean.len()
        )));
    }
    Ok(Some((m.mean.iter().map(|&v| v as f32).collect(), m.std.iter().map(|&s| s.max(MIN_STD) as f32).collect())))
}

impl Normalizer {
    /// The maps for a model of shape `cfg`, data-driven ones from `stats` where given.
    pub fn new(cfg: &ModelConfig, stats: Option<&NormStats>, device: &Device) -> Result<Self> {
        let p2 = cfg.patch * cfg.patch;
        let mut streams = BTreeMap::new();
        streams.insert(Stream::Modality(Modality::Rgb), Affine::new(vec![0.5; 3 * p2], vec![0.5; 3 * p2], device)?);
        let patch = cfg.patch as f32;
        streams.insert(
            Stream::Modality(Modality::Tracks),
            Affine::new(vec![0.0, 0.0, 0.5], vec![patch, patch, 0.5], device)?,
        );
        let mut proprio = None;
        if let Some(s) = stats {
            if let Some((mean, std)) = moments(&s.depth, "depth", 1)? {
                streams.insert(
                    Stream::Modality(Modality::Depth),
                    Affine::new(vec![mean[0]; p2], vec![std[0]; p2], device)?,
                );
            }
            if let Some((mean, std)) = moments(&s.dino, "dino", cfg.dino_dim)? {
                streams.insert(Stream::Modality(Modality::Dino), Affine::new(mean, std, device)?);
            }
            if let Some((mean, std)) = moments(&s.actions, "actions", cfg.action_dim)? {
                streams.insert(Stream::Actions, Affine::new(mean, std, device)?);
            }
            if let Some((mean, std)) = moments(&s.proprio, "proprio", cfg.proprio_dim)? {
                proprio = Some(Affine::new(mean, std, device)?);
            }
        }
        Ok(Self { streams, proprio, stats: stats.cloned() })
    }

    /// The statistics the maps came from.
    pub fn stats(&self) -> Option<&NormStats> {
        self.stats.as_ref()
    }

    /// Modality-space tokens of `stream` `[.., token_dim]` -> network space.
    pub fn normalize(&self, stream: Stream, x: &Tensor) -> Result<Tensor> {
        match self.streams.get(&stream) {
            Some(a) => a.forward(x),
            None => Ok(x.clone()),
        }
    }

    /// Network-space tokens of `stream` -> modality space.
    pub fn denormalize(&self, stream: Stream, x: &Tensor) -> Result<Tensor> {
        match self.streams.get(&stream) {
            Some(a) => a.inverse(x),
            None => Ok(x.clone()),
        }
    }

    /// Proprio `[B, proprio_dim]` -> network space.
    pub fn normalize_proprio(&self, q: &Tensor) -> Result<Tensor> {
        match &self.proprio {
            Some(a) => a.forward(q),
            None => Ok(q.clone()),
        }
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use crate::config::Config;

    fn stats(cfg: &ModelConfig) -> NormStats {
        let m = |n: usize, mean: f64, std: f64| Moments { mean: vec![mean; n], std: vec![std; n], count: 10 };
        NormStats {
            version: crate::model::STATS_VERSION,
            episodes: 1,
            frames: 10,
            actions: Some(Moments { std: vec![0.0; cfg.action_dim], ..m(cfg.action_dim, 0.3, 2.0) }),
            proprio: Some(m(cfg.proprio_dim, -1.0, 0.5)),
            depth: Some(m(1, 1.2, 0.4)),
            dino: Some(m(cfg.dino_dim, 0.1, 3.0)),
        }
    }

    #[test]
    fn maps_invert_and_use_the_statistics() {
        let cfg = Config::tiny().model;
        let n = Normalizer::new(&cfg, Some(&stats(&cfg)), &Device::Cpu).unwrap();
        let all = Modality::ALL.map(Stream::Modality).into_iter().chain([Stream::Actions]);
        for s in all {
            let d = cfg.token_dim(s);
            let x = Tensor::randn(0f32, 1.0, (2, 3, d), &Device::Cpu).unwrap();
            let back = n.denormalize(s, &n.normalize(s, &x).unwrap()).unwrap();
            let err = (back - &x).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
            assert!(err < 1e-5, "{s}: {err}");
        }
        let depth = Tensor::full(1.6f32, (1, 1, cfg.patch * cfg.patch), &Device::Cpu).unwrap();
        let z = n.normalize(Stream::Modality(Modality::Depth), &depth).unwrap();
        assert!((z.max_all().unwrap().to_scalar::<f32>().unwrap() - 1.0).abs() < 1e-5);
        // a constant action dimension is scaled by MIN_STD, not divided by zero
        let a = Tensor::full(0.3f32 + MIN_STD as f32, (1, 1, cfg.action_dim), &Device::Cpu).unwrap();
        let z = n.normalize(Stream::Actions, &a).unwrap();
        assert!((z.max_all().unwrap().to_scalar::<f32>().unwrap() - 1.0).abs() < 1e-3);
        let rgb = Tensor::ones((1, 1, 3 * cfg.patch * cfg.patch), candle_core::DType::F32, &Device::Cpu).unwrap();
        let z = n.normalize(Stream::Modality(Modality::Rgb), &rgb).unwrap();
        assert_eq!(z.min_all().unwrap().to_scalar::<f32>().unwrap(), 1.0);
    }

    #[test]
    fn statistics_of_the_wrong_size_are_an_error() {
        let cfg = Config::tiny().model;
        let mut s = stats(&cfg);
        s.actions = Some(Moments { mean: vec![0.0; 3], std: vec![1.0; 3], count: 1 });
        let e = Normalizer::new(&cfg, Some(&s), &Device::Cpu).unwrap_err().to_string();
        assert!(e.contains("actions has 3 dimensions"), "{e}");
    }
}
