//! DINOv2 image encoder (ViT-S/14, ViT-B/14, ..., with or without registers) in candle,
//! loading checkpoints in the Hugging Face layout (`facebook/dinov2-small`, `-base`,
//! `facebook/dinov2-with-registers-*`: one `model.safetensors` and its `config.json`).
//!
//! It computes what `transformers`' `Dinov2Model` / `Dinov2WithRegistersModel` compute:
//! ImageNet normalisation, a 14x14 patch embedding, the CLS token (and registers), the
//! positional embeddings interpolated from the published 37x37 grid to the image's patch
//! grid (bicubic as PyTorch does it: plain for DINOv2, antialiased for the register
//! variant, as `transformers` does), pre-norm blocks with layer scale, exact-erf GELU, and
//! the final layer norm. The patch tokens of the last layer are the DINO features the
//! model observes and predicts (`[C, rows, cols]`, the paper's 12x16 grid at 168x224).
//!
//! Parity with `transformers` is pinned by `core/tests/dino.rs` against a fixture that
//! `scripts/dino-fixture.py` writes. [`pca`] reduces the channels to a model's
//! `dino_dim`; [`annotate`] adds the features to episode files.

pub mod annotate;
mod layout;
pub mod pca;

use std::path::{Path, PathBuf};

use candle_core::safetensors::Load;
use candle_core::{DType, Device, Tensor};

use crate::error::{ModarError, Result};
use crate::nn::attention::attention;
use crate::nn::layers::Linear;

pub use layout::{DinoConfig, check_layout};

/// ImageNet channel means and standard deviations (the DINOv2 image processor's).
const MEAN: [f32; 3] = [0.485, 0.456, 0.406];
const STD: [f32; 3] = [0.229, 0.224, 0.225];

/// The paper's DINO grid: 12x16 patches of a 168x224 image.
pub const PAPER_GRID: [usize; 2] = [12, 16];

/// Where to get weights (the error when none are given names this).
pub const WEIGHTS_HINT: &str = "download model.safetensors and config.json of facebook/dinov2-small \
     (https://huggingface.co/facebook/dinov2-small/tree/main) into one folder and pass that file";

struct Layer {
    norm1: (Tensor, Tensor),
    /// q, k and v fused into one `[3C, C]` projection.
    qkv: Linear,
    out: Linear,
    scale1: Tensor,
    norm2: (Tensor, Tensor),
    fc1: Linear,
    fc2: Linear,
    scale2: Tensor,
}

/// A loaded DINOv2 encoder (inference only).
pub struct Dinov2 {
    cfg: DinoConfig,
    path: PathBuf,
    /// Patch embedding as a GEMM: `[C, 3 * patch^2]` (the conv kernel flattened).
    patch: Linear,
    cls: Tensor,
    registers: Option<Tensor>,
    /// `[1 + grid^2, C]`: the CLS position, then the published grid row-major.
    pos: Tensor,
    layers: Vec<Layer>,
    norm: (Tensor, Tensor),
    device: Device,
}

impl std::fmt::Debug for Dinov2 {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Dinov2").field("path", &self.path).field("config", &self.cfg).finish()
    }
}

fn weights_err(path: &Path, reason: impl std::fmt::Display) -> ModarError {
    ModarError::Weights { path: path.to_path_buf(), reason: reason.to_string() }
}

impl Dinov2 {
    /// Loads `model.safetensors` (and `config.json` beside it, when there; without it the
    /// heads are hidden/64 as in every published DINOv2). Every tensor is checked by name
    /// and shape first; a file that is not a DINOv2 checkpoint says what is wrong with it.
    pub fn load(path: &Path, device: &Device) -> Result<Self> {
        if !path.is_file() {
            return Err(weights_err(path, format!("no such file; {WEIGHTS_HINT}")));
        }
        let bytes = std::fs::read(path).map_err(|e| weights_err(path, e))?;
        let config_file = path.with_file_name("config.json");
        let config_json = if config_file.is_file() {
            let text = std::fs::read_to_string(&config_file).map_err(|e| weights_err(&config_file, e))?;
            Some(serde_json::from_str::<serde_json::Value>(&text).map_err(|e| weights_err(&config_file, e))?)
        } else {
            None
        };
        Self::from_bytes(&bytes, config_json.as_ref(), path, device)
    }

    /// [`Dinov2::load`] on the bytes of `model.safetensors` and its parsed `config.json`
    /// (if any); `path` names the file in errors.
    pub fn from_bytes(
        bytes: &[u8],
        config_json: Option<&serde_json::Value>,
        path: &Path,
        device: &Device,
    ) -> Result<Self> {
        let st = safetensors::SafeTensors::deserialize(bytes)
            .map_err(|e| weights_err(path, format!("not a safetensors file: {e}")))?;
        let shapes: Vec<(String, Vec<usize>)> =
            st.tensors().into_iter().map(|(name, view)| (name, view.shape().to_vec())).collect();
        let (cfg, names) = check_layout(&shapes, config_json).map_err(|e| weights_err(path, e))?;
        let get = |key: &str| -> Result<Tensor> {
            let name = names.get(key).ok_or_else(|| weights_err(path, format!("no tensor for `{key}`")))?;
            let view = st.tensor(name).map_err(|e| weights_err(path, e))?;
            let t = view.load(device).map_err(|e| weights_err(path, format!("tensor `{name}`: {e}")))?;
            Ok(t.to_dtype(DType::F32)?)
        };
        let c = cfg.hidden;
        let p = cfg.patch;
        let patch = Linear::new(get("patch.weight")?.reshape((c, 3 * p * p))?, get("patch.bias")?);
        let cls = get("cls")?.reshape((1, c))?;
        let registers = if cfg.registers > 0 { Some(get("registers")?.reshape((cfg.registers, c))?) } else { None };
        let pos = get("pos")?.reshape((1 + cfg.pos_grid * cfg.pos_grid, c))?;
        let mut layers = Vec::with_capacity(cfg.layers);
        for i in 0..cfg.layers {
            let l = |k: &str| get(&format!("layer.{i}.{k}"));
            let qkv_w = Tensor::cat(&[l("q.weight")?, l("k.weight")?, l("v.weight")?], 0)?;
            let qkv_b = Tensor::cat(&[l("q.bias")?, l("k.bias")?, l("v.bias")?], 0)?;
            layers.push(Layer {
                norm1: (l("norm1.weight")?, l("norm1.bias")?),
                qkv: Linear::new(qkv_w, qkv_b),
                out: Linear::new(l("o.weight")?, l("o.bias")?),
                scale1: l("scale1")?,
                norm2: (l("norm2.weight")?, l("norm2.bias")?),
                fc1: Linear::new(l("fc1.weight")?, l("fc1.bias")?),
                fc2: Linear::new(l("fc2.weight")?, l("fc2.bias")?),
                scale2: l("scale2")?,
            });
        }
        let norm = (get("norm.weight")?, get("norm.bias")?);
        Ok(Self { cfg, path: path.to_path_buf(), patch, cls, registers, pos, layers, norm, device: device.clone() })
    }

    pub fn config(&self) -> &DinoConfig {
        &self.cfg
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Feature channels (the hidden size: 384 for ViT-S/14, 768 for ViT-B/14).
    pub fn channels(&self) -> usize {
        self.cfg.hidden
    }

    /// Patch features of images `[B, 3, H, W]` with values in [0, 1] (H, W multiples of the
    /// patch size): `[B, C, H / 14, W / 14]`, the last layer's normed patch tokens.
    pub fn features(&self, images: &Tensor) -> Result<Tensor> {
        let (b, ch, h, w) = images.dims4()?;
        let p = self.cfg.patch;
        if ch != 3 || h % p != 0 || w % p != 0 || h == 0 || w == 0 {
            return Err(ModarError::Shape {
                name: "dino input".into(),
                got: images.dims().to_vec(),
                expected: format!("[B, 3, H, W] with H, W positive multiples of {p}"),
            });
        }
        let (rows, cols) = (h / p, w / p);
        let c = self.cfg.hidden;
        let mean = Tensor::from_slice(&MEAN, (1, 3, 1, 1), &self.device)?;
        let std = Tensor::from_slice(&STD, (1, 3, 1, 1), &self.device)?;
        let x = images.to_dtype(DType::F32)?.broadcast_sub(&mean)?.broadcast_div(&std)?;
        // [B, 3, rows, p, cols, p] -> [B, rows, cols, 3, p, p]: each patch flattened as the
        // conv kernel is (channel, y, x).
        let x = x.reshape((b, 3, rows, p, cols, p))?.permute((0, 2, 4, 1, 3, 5))?.contiguous()?;
        let x = self.patch.forward(&x.reshape((b, rows * cols, 3 * p * p))?)?;
        let pos = self.positions(rows, cols, h == w)?;
        let cls = self.cls.unsqueeze(0)?.broadcast_as((b, 1, c))?;
        let x = Tensor::cat(&[&cls, &x], 1)?.broadcast_add(&pos.unsqueeze(0)?)?;
        let x = match &self.registers {
            Some(r) => {
                let r = r.unsqueeze(0)?.broadcast_as((b, self.cfg.registers, c))?;
                Tensor::cat(&[&x.narrow(1, 0, 1)?, &r, &x.narrow(1, 1, rows * cols)?], 1)?
            }
            None => x,
        };
        let mut x = x.contiguous()?;
        for layer in &self.layers {
            x = self.layer(layer, &x)?;
        }
        let x = candle_nn::ops::layer_norm(&x, &self.norm.0, &self.norm.1, self.cfg.layer_norm_eps as f32)?;
        let patches = x.narrow(1, 1 + self.cfg.registers, rows * cols)?;
        Ok(patches.reshape((b, rows, cols, c))?.permute((0, 3, 1, 2))?.contiguous()?)
    }

    fn layer(&self, l: &Layer, x: &Tensor) -> Result<Tensor> {
        let (b, n, c) = x.dims3()?;
        let heads = self.cfg.heads;
        let hd = c / heads;
        let eps = self.cfg.layer_norm_eps as f32;
        let y = candle_nn::ops::layer_norm(x, &l.norm1.0, &l.norm1.1, eps)?;
        let qkv = l.qkv.forward(&y)?.reshape((b, n, 3, heads, hd))?;
        let part = |i: usize| -> Result<Tensor> { Ok(qkv.narrow(2, i, 1)?.squeeze(2)?.transpose(1, 2)?) };
        let a = attention(&part(0)?, &part(1)?, &part(2)?, None)?;
        let a = l.out.forward(&a.transpose(1, 2)?.reshape((b, n, c))?)?;
        let x = (x + a.broadcast_mul(&l.scale1)?)?;
        let y = candle_nn::ops::layer_norm(&x, &l.norm2.0, &l.norm2.1, eps)?;
        let y = l.fc2.forward(&l.fc1.forward(&y)?.gelu_erf()?)?;
        Ok((x + y.broadcast_mul(&l.scale2)?)?)
    }

    /// Positional embeddings `[1 + rows * cols, C]` for a `rows x cols` patch grid: the
    /// published grid resampled as `transformers` does (`square` marks a square image,
    /// where a matching grid is used as it is).
    fn positions(&self, rows: usize, cols: usize, square: bool) -> Result<Tensor> {
        let g = self.cfg.pos_grid;
        if rows * cols == g * g && square {
            return Ok(self.pos.clone());
        }
        let (wy, wx) = if self.cfg.antialias_positions {
            (resample_weights_aa(g, rows), resample_weights_aa(g, cols))
        } else {
            (resample_weights(g, rows), resample_weights(g, cols))
        };
        // out[(i, j)] = sum_{a, b} wy[i][a] wx[j][b] grid[(a, b)]: one [rows*cols, g*g] GEMM.
        let mut m = vec![0f32; rows * cols * g * g];
        for i in 0..rows {
            for j in 0..cols {
                let row = &mut m[(i * cols + j) * g * g..][..g * g];
                for (a, &ya) in wy[i].iter().enumerate().filter(|(_, w)| **w != 0.0) {
                    for (bb, &xb) in wx[j].iter().enumerate().filter(|(_, w)| **w != 0.0) {
                        row[a * g + bb] = (ya * xb) as f32;
                    }
                }
            }
        }
        let m = Tensor::from_vec(m, (rows * cols, g * g), &self.device)?;
        let grid = self.pos.narrow(0, 1, g * g)?;
        Ok(Tensor::cat(&[&self.pos.narrow(0, 0, 1)?, &m.matmul(&grid)?], 0)?)
    }

    /// Features of RGB frames (`[H, W, 3]` sRGB bytes, all `height x width`) on a
    /// `grid` of patches: each frame is resized to `grid * 14` pixels first (triangle filter)
    /// unless it already has that size. Returns one `[C, rows, cols]` vector per frame.
    pub fn encode_rgb(&self, frames: &[&[u8]], height: usize, width: usize, grid: [usize; 2]) -> Result<Vec<Vec<f32>>> {
        let p = self.cfg.patch;
        let (h, w) = (grid[0] * p, grid[1] * p);
        let mut pixels = Vec::with_capacity(frames.len() * 3 * h * w);
        for (i, f) in frames.iter().enumerate() {
            let planar = crate::data::resize_rgb(f, (height, width), (h, w)).ok_or_else(|| ModarError::Shape {
                name: format!("rgb frame {i}"),
                got: vec![f.len()],
                expected: format!("{height} x {width} x 3 bytes"),
            })?;
            pixels.extend(planar);
        }
        let x = Tensor::from_vec(pixels, (frames.len(), 3, h, w), &self.device)?;
        let f = self.features(&x)?;
        let per = self.cfg.hidden * grid[0] * grid[1];
        let flat = f.flatten_all()?.to_vec1::<f32>()?;
        Ok(flat.chunks_exact(per).map(<[f32]>::to_vec).collect())
    }
}

/// PyTorch's `interpolate(mode="bicubic", align_corners=False)` from `n_in` to `n_out`
/// samples as weights `[n_out][n_in]`: Keys' cubic with a = -0.75, four taps, border
/// samples repeated.
fn resample_weights(n_in: usize, n_out: usize) -> Vec<Vec<f64>> {
    const A: f64 = -0.75;
    let scale = n_in as f64 / n_out as f64;
    (0..n_out)
        .map(|i| {
            let src = scale * (i as f64 + 0.5) - 0.5;
            let x0 = src.floor();
            let t = src - x0;
            let taps = [cubic2(t + 1.0, A), cubic1(t, A), cubic1(1.0 - t, A), cubic2(2.0 - t, A)];
            let mut w = vec![0.0; n_in];
            for (k, tap) in taps.iter().enumerate() {
                let idx = (x0 as i64 - 1 + k as i64).clamp(0, n_in as i64 - 1) as usize;
                w[idx] += tap;
            }
            w
        })
        .collect()
}

/// The same with `antialias=True`: when shrinking, the cubic (a = -0.5) is stretched by the
/// scale so every input sample contributes, and each output's weights are normalised.
fn resample_weights_aa(n_in: usize, n_out: usize) -> Vec<Vec<f64>> {
    const A: f64 = -0.5;
    let scale = n_in as f64 / n_out as f64;
    let support = if scale >= 1.0 { 2.0 * scale } else { 2.0 };
    let inv = if scale >= 1.0 { 1.0 / scale } else { 1.0 };
    (0..n_out)
        .map(|i| {
            let centre = scale * (i as f64 + 0.5);
            // Truncation toward zero, as the C++ casts do.
            let lo = ((centre - support + 0.5) as i64).max(0) as usize;
            let hi = ((centre + support + 0.5) as i64).min(n_in as i64) as usize;
            let mut w = vec![0.0; n_in];
            let mut total = 0.0;
            for (j, wj) in w.iter_mut().enumerate().take(hi).skip(lo) {
                let x = ((j as f64 - centre + 0.5) * inv).abs();
                *wj = if x < 1.0 {
                    cubic1(x, A)
                } else if x < 2.0 {
                    cubic2(x, A)
                } else {
                    0.0
                };
                total += *wj;
            }
            if total != 0.0 {
                w.iter_mut().for_each(|v| *v /= total);
            }
            w
        })
        .collect()
}

fn cubic1(x: f64, a: f64) -> f64 {
    ((a + 2.0) * x - (a + 3.0)) * x * x + 1.0
}

fn cubic2(x: f64, a: f64) -> f64 {
    ((a * x - 5.0 * a) * x + 8.0 * a) * x - 4.0 * a
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn resampling_to_the_same_size_is_the_identity_and_weights_sum_to_one() {
        for weights in [resample_weights(37, 37), resample_weights_aa(37, 37)] {
            for (i, w) in weights.iter().enumerate() {
                for (j, v) in w.iter().enumerate() {
                    assert!((v - if i == j { 1.0 } else { 0.0 }).abs() < 1e-12, "{i} {j} {v}");
                }
            }
        }
        for (n_in, n_out) in [(37, 12), (37, 16), (37, 4), (5, 11)] {
            for w in resample_weights(n_in, n_out).iter().chain(&resample_weights_aa(n_in, n_out)) {
                assert!((w.iter().sum::<f64>() - 1.0).abs() < 1e-9);
            }
        }
        // Antialiased shrinking spreads each output over more than four inputs; plain does not.
        assert!(resample_weights_aa(37, 12)[5].iter().filter(|w| **w != 0.0).count() > 4);
        assert!(resample_weights(37, 12)[5].iter().filter(|w| **w != 0.0).count() <= 4);
    }
}
