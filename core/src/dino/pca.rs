//! A PCA basis that reduces DINO features (384 channels for ViT-S/14) to a model's
//! `dino_dim`, fit once per dataset and saved beside its statistics
//! (`dino_pca.safetensors`), so every episode (and every later recording) is projected
//! the same way.
//!
//! The eigendecomposition is the cyclic Jacobi method on the C x C covariance (hand-written:
//! nothing in the dependency tree does a symmetric eigendecomposition, and one 384x384 or
//! 768x768 matrix per dataset takes a second or two).

use std::collections::HashMap;
use std::path::Path;

use candle_core::{Device, Tensor};

use crate::error::{ModarError, Result};

/// The file name of a dataset's basis.
pub const PCA_FILE: &str = "dino_pca.safetensors";

/// Sums for the covariance of feature vectors, in f64.
#[derive(Debug, Clone)]
pub struct CovarianceSums {
    n: u64,
    sum: Vec<f64>,
    /// Row-major `C x C` sum of outer products.
    outer: Vec<f64>,
}

impl CovarianceSums {
    pub fn new(channels: usize) -> Self {
        Self { n: 0, sum: vec![0.0; channels], outer: vec![0.0; channels * channels] }
    }

    pub fn samples(&self) -> u64 {
        self.n
    }

    /// Adds the patches of one feature map `[C, rows * cols]` (channel-major, as episodes
    /// store it); the outer products through one GEMM.
    pub fn push(&mut self, features: &[f32]) -> Result<()> {
        let c = self.sum.len();
        if c == 0 || !features.len().is_multiple_of(c) {
            return Err(ModarError::Batch(format!("a feature map of {} values is not {c} channels", features.len())));
        }
        let m = features.len() / c;
        let x = Tensor::from_slice(features, (c, m), &Device::Cpu)?;
        let xx = x.matmul(&x.t()?)?.flatten_all()?.to_vec1::<f32>()?;
        for (o, v) in self.outer.iter_mut().zip(xx) {
            *o += v as f64;
        }
        for (ch, s) in self.sum.iter_mut().enumerate() {
            *s += features[ch * m..(ch + 1) * m].iter().map(|&v| v as f64).sum::<f64>();
        }
        self.n += m as u64;
        Ok(())
    }
}

/// Mean and the leading principal axes of DINO features.
#[derive(Debug, Clone, PartialEq)]
pub struct DinoPca {
    pub mean: Vec<f32>,
    /// `K` unit axes of `C` values, by decreasing variance.
    pub components: Vec<Vec<f32>>,
    /// Variance along each axis.
    pub variance: Vec<f64>,
    /// Total variance of the features (sum over all C channels).
    pub total_variance: f64,
}

impl DinoPca {
    /// The `k` leading axes of the covariance the sums describe.
    pub fn fit(sums: &CovarianceSums, k: usize) -> Result<Self> {
        let c = sums.sum.len();
        if sums.n < 2 || k == 0 || k > c {
            return Err(ModarError::Batch(format!(
                "a PCA of {k} components needs 1 to {c} components and at least 2 samples (have {})",
                sums.n
            )));
        }
        let n = sums.n as f64;
        let mean: Vec<f64> = sums.sum.iter().map(|s| s / n).collect();
        let mut cov = vec![0.0; c * c];
        for i in 0..c {
            for j in 0..c {
                cov[i * c + j] = sums.outer[i * c + j] / n - mean[i] * mean[j];
            }
        }
        let total_variance = (0..c).map(|i| cov[i * c + i]).sum();
        let (values, vectors) = symmetric_eigen(&mut cov, c);
        let mut order: Vec<usize> = (0..c).collect();
        order.sort_by(|&a, &b| values[b].total_cmp(&values[a]));
        let components = order[..k].iter().map(|&e| (0..c).map(|i| vectors[i * c + e] as f32).collect()).collect();
        Ok(Self {
            mean: mean.iter().map(|&m| m as f32).collect(),
            components,
            variance: order[..k].iter().map(|&e| values[e]).collect(),
            total_variance,
        })
    }

    pub fn channels(&self) -> usize {
        self.mean.len()
    }

    pub fn dims(&self) -> usize {
        self.components.len()
    }

    /// Fraction of the total variance the axes keep.
    pub fn explained(&self) -> f64 {
        self.variance.iter().sum::<f64>() / self.total_variance.max(f64::MIN_POSITIVE)
    }

    /// Projects a feature map `[C, m]` (channel-major) to `[K, m]`.
    pub fn project(&self, features: &[f32]) -> Result<Vec<f32>> {
        let c = self.channels();
        if !features.len().is_multiple_of(c) {
            return Err(ModarError::Batch(format!(
                "a feature map of {} values does not have the PCA basis' {c} channels",
                features.len()
            )));
        }
        let m = features.len() / c;
        let x = Tensor::from_slice(features, (c, m), &Device::Cpu)?.broadcast_sub(&Tensor::from_slice(
            &self.mean,
            (c, 1),
            &Device::Cpu,
        )?)?;
        let axes: Vec<f32> = self.components.iter().flatten().copied().collect();
        let w = Tensor::from_vec(axes, (self.dims(), c), &Device::Cpu)?;
        Ok(w.matmul(&x)?.flatten_all()?.to_vec1::<f32>()?)
    }

    /// Writes `mean` [C], `components` [K, C] and `variance` [K] (+ the total in the
    /// metadata) atomically.
    pub fn save(&self, path: &Path) -> Result<()> {
        let err = |e: String| ModarError::Weights { path: path.to_path_buf(), reason: e };
        let axes: Vec<f32> = self.components.iter().flatten().copied().collect();
        let variance: Vec<f32> = self.variance.iter().map(|&v| v as f32).collect();
        let tensors = [
            ("mean", Tensor::from_slice(&self.mean, self.channels(), &Device::Cpu)?),
            ("components", Tensor::from_vec(axes, (self.dims(), self.channels()), &Device::Cpu)?),
            ("variance", Tensor::from_vec(variance, self.dims(), &Device::Cpu)?),
        ];
        let data: Vec<(&str, Vec<u8>, Vec<usize>)> = tensors
            .iter()
            .map(|(n, t)| {
                let v = t.flatten_all()?.to_vec1::<f32>()?;
                Ok((*n, v.iter().flat_map(|x| x.to_le_bytes()).collect(), t.dims().to_vec()))
            })
            .collect::<Result<_>>()?;
        let views: Vec<(&str, safetensors::tensor::TensorView<'_>)> = data
            .iter()
            .map(|(n, bytes, shape)| {
                safetensors::tensor::TensorView::new(safetensors::Dtype::F32, shape.clone(), bytes)
                    .map(|v| (*n, v))
                    .map_err(|e| err(e.to_string()))
            })
            .collect::<Result<_>>()?;
        let meta = HashMap::from([
            ("modar.kind".to_string(), "dino_pca".to_string()),
            ("total_variance".to_string(), self.total_variance.to_string()),
        ]);
        let bytes = safetensors::serialize(views, Some(meta)).map_err(|e| err(e.to_string()))?;
        crate::checkpoint::write_atomic(path, &bytes)
    }

    pub fn load(path: &Path) -> Result<Self> {
        let err = |e: String| ModarError::Weights { path: path.to_path_buf(), reason: format!("PCA basis: {e}") };
        let bytes = std::fs::read(path).map_err(|e| err(e.to_string()))?;
        let st = safetensors::SafeTensors::deserialize(&bytes).map_err(|e| err(e.to_string()))?;
        let (_, header) = safetensors::SafeTensors::read_metadata(&bytes).map_err(|e| err(e.to_string()))?;
        let total_variance = header
            .metadata()
            .as_ref()
            .and_then(|m| m.get("total_variance"))
            .and_then(|v| v.parse::<f64>().ok())
            .ok_or_else(|| err("no total_variance in the metadata".into()))?;
        let get = |name: &str| -> Result<(Vec<usize>, Vec<f32>)> {
            let v = st.tensor(name).map_err(|e| err(format!("`{name}`: {e}")))?;
            if v.dtype() != safetensors::Dtype::F32 {
                return Err(err(format!("`{name}` is not F32")));
            }
            Ok((
                v.shape().to_vec(),
                v.data().chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect(),
            ))
        };
        let (ms, mean) = get("mean")?;
        let (cs, axes) = get("components")?;
        let (vs, variance) = get("variance")?;
        let c = mean.len();
        if ms.len() != 1 || cs.len() != 2 || cs[1] != c || vs != [cs[0]] || cs[0] == 0 {
            return Err(err(format!("inconsistent shapes: mean {ms:?}, components {cs:?}, variance {vs:?}")));
        }
        Ok(Self {
            mean,
            components: axes.chunks_exact(c).map(<[f32]>::to_vec).collect(),
            variance: variance.iter().map(|&v| v as f64).collect(),
            total_variance,
        })
    }
}

/// Eigenvalues and eigenvectors (column e of the row-major `n x n` result) of the symmetric
/// `a` (overwritten), by cyclic Jacobi rotations until the off-diagonal mass is negligible.
fn symmetric_eigen(a: &mut [f64], n: usize) -> (Vec<f64>, Vec<f64>) {
    let mut v = vec![0.0; n * n];
    for i in 0..n {
        v[i * n + i] = 1.0;
    }
    let scale: f64 = a.iter().map(|x| x * x).sum::<f64>().sqrt().max(f64::MIN_POSITIVE);
    for _sweep in 0..60 {
        let off: f64 = (0..n)
            .flat_map(|i| (0..n).filter(move |&j| j != i).map(move |j| (i, j)))
            .map(|(i, j)| a[i * n + j].powi(2))
            .sum();
        if off.sqrt() <= 1e-15 * scale {
            break;
        }
        for p in 0..n {
            for q in p + 1..n {
                let apq = a[p * n + q];
                if apq.abs() <= 1e-300 {
                    continue;
                }
                let theta = (a[q * n + q] - a[p * n + p]) / (2.0 * apq);
                let t = theta.signum() / (theta.abs() + (theta * theta + 1.0).sqrt());
                let t = if theta == 0.0 { 1.0 } else { t };
                let c = 1.0 / (t * t + 1.0).sqrt();
                let s = t * c;
                for k in 0..n {
                    let (akp, akq) = (a[k * n + p], a[k * n + q]);
                    a[k * n + p] = c * akp - s * akq;
                    a[k * n + q] = s * akp + c * akq;
                }
                for k in 0..n {
                    let (apk, aqk) = (a[p * n + k], a[q * n + k]);
                    a[p * n + k] = c * apk - s * aqk;
                    a[q * n + k] = s * apk + c * aqk;
                }
                for k in 0..n {
                    let (vkp, vkq) = (v[k * n + p], v[k * n + q]);
                    v[k * n + p] = c * vkp - s * vkq;
                    v[k * n + q] = s * vkp + c * vkq;
                }
            }
        }
    }
    ((0..n).map(|i| a[i * n + i]).collect(), v)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    #[test]
    fn jacobi_diagonalises_a_random_symmetric_matrix() {
        let n = 23;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let mut a = vec![0.0; n * n];
        for i in 0..n {
            for j in 0..=i {
                let x: f64 = rng.random_range(-1.0..1.0);
                a[i * n + j] = x;
                a[j * n + i] = x;
            }
        }
        let orig = a.clone();
        let (values, v) = symmetric_eigen(&mut a, n);
        for e in 0..n {
            // A v_e = lambda_e v_e, and the vectors are orthonormal.
            for i in 0..n {
                let av: f64 = (0..n).map(|k| orig[i * n + k] * v[k * n + e]).sum();
                assert!((av - values[e] * v[i * n + e]).abs() < 1e-9, "eigenpair {e} row {i}");
            }
            for f in 0..n {
                let d: f64 = (0..n).map(|k| v[k * n + e] * v[k * n + f]).sum();
                assert!((d - if e == f { 1.0 } else { 0.0 }).abs() < 1e-9);
            }
        }
    }

    #[test]
    fn pca_finds_the_planted_directions_and_round_trips_on_disk() {
        // Features along two known orthogonal axes with variances 9 and 1, plus tiny noise.
        let (c, m) = (6, 400);
        let axis1 = [0.5f32, 0.5, 0.5, 0.5, 0.0, 0.0];
        let axis2 = [0.0f32, 0.0, 0.0, 0.0, 0.6, 0.8];
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let mut feats = vec![0f32; c * m];
        for p in 0..m {
            let (a, b): (f32, f32) = (
                3.0 * (rng.random::<f32>() * 2.0 - 1.0) * 3f32.sqrt(),
                (rng.random::<f32>() * 2.0 - 1.0) * 3f32.sqrt(),
            );
            for ch in 0..c {
                feats[ch * m + p] = 2.0 + a * axis1[ch] + b * axis2[ch] + 1e-3 * (rng.random::<f32>() - 0.5);
            }
        }
        let mut sums = CovarianceSums::new(c);
        sums.push(&feats[..]).unwrap();
        let pca = DinoPca::fit(&sums, 2).unwrap();
        let dot = |u: &[f32], w: &[f32]| u.iter().zip(w).map(|(x, y)| x * y).sum::<f32>().abs();
        assert!(dot(&pca.components[0], &axis1) > 0.999, "{:?}", pca.components[0]);
        assert!(dot(&pca.components[1], &axis2) > 0.999, "{:?}", pca.components[1]);
        assert!(pca.variance[0] > 5.0 * pca.variance[1] && pca.explained() > 0.999);
        assert!(pca.mean.iter().all(|&x| (x - 2.0).abs() < 0.5));
        let proj = pca.project(&feats).unwrap();
        assert_eq!(proj.len(), 2 * m);
        let dir = std::env::temp_dir().join(format!("modar-pca-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let file = dir.join(PCA_FILE);
        pca.save(&file).unwrap();
        let back = DinoPca::load(&file).unwrap();
        assert_eq!(back.components, pca.components);
        assert_eq!(back.mean, pca.mean);
        assert!((back.explained() - pca.explained()).abs() < 1e-6);
        assert!(pca.project(&feats[..c * m - 1]).is_err());
        std::fs::write(&file, b"not safetensors").unwrap();
        assert!(DinoPca::load(&file).unwrap_err().to_string().contains(PCA_FILE));
    }
}
