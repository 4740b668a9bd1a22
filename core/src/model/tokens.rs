//! Tokenisers: modality space <-> token space (the paper's §3.2 "Modality tokenization":
//! patchified rgb and depth, DINOv2 patch features, one token per tracked point and time).
//!
//! Token order inside a visual modality is (future time j, row, col); one rgb/depth token
//! is a patch flattened as (channel, dy, dx), the layout of a ViT patch-embedding kernel.
//! DINO tokens are the feature vectors of the patch grid. Tracks are one token per
//! (future time, query point) holding (dx, dy, visibility). Actions are one token per step.

use candle_core::Tensor;

use crate::config::ModelConfig;
use crate::error::{ModarError, Result};
use crate::stream::Modality;

/// Shape of one future copy of `modality` in modality space, without batch and time:
/// rgb [3,H,W], depth [1,H,W], dino [C,rows,cols], tracks [Q,3].
pub fn frame_shape(cfg: &ModelConfig, modality: Modality) -> Vec<usize> {
    match modality {
        Modality::Rgb => vec![3, cfg.image_height, cfg.image_width],
        Modality::Depth => vec![1, cfg.image_height, cfg.image_width],
        Modality::Dino => vec![cfg.dino_dim, cfg.grid_rows(), cfg.grid_cols()],
        Modality::Tracks => vec![cfg.patches(), 3],
    }
}

/// Checks that `x` is `[batch, frames, ..frame_shape]`.
pub fn check_frames(cfg: &ModelConfig, modality: Modality, name: &str, x: &Tensor, frames: usize) -> Result<usize> {
    let dims = x.dims();
    let want = frame_shape(cfg, modality);
    if dims.len() != want.len() + 2 || dims[1] != frames || dims[2..] != want[..] {
        return Err(ModarError::Shape {
            name: name.into(),
            got: dims.to_vec(),
            expected: format!(
                "[batch, {frames}, {}]",
                want.iter().map(|d| d.to_string()).collect::<Vec<_>>().join(", ")
            ),
        });
    }
    Ok(dims[0])
}

/// `[B, J, ..frame]` in modality space -> `[B, J * tokens_per_frame, token_dim]`.
pub fn to_tokens(cfg: &ModelConfig, modality: Modality, x: &Tensor) -> Result<Tensor> {
    let (b, j) = (x.dim(0)?, x.dim(1)?);
    let (rows, cols, p) = (cfg.grid_rows(), cfg.grid_cols(), cfg.patch);
    let t = match modality {
        Modality::Rgb | Modality::Depth => {
            let c = x.dim(2)?;
            // [B,J,C,R,p,Cc,p] -> [B,J,R,Cc,C,p,p]
            x.reshape(vec![b, j, c, rows, p, cols, p])?.permute(vec![0, 1, 3, 5, 2, 4, 6])?.reshape((
                b,
                j * rows * cols,
                c * p * p,
            ))?
        }
        Modality::Dino => {
            let c = x.dim(2)?;
            x.reshape((b, j, c, rows * cols))?.transpose(2, 3)?.reshape((b, j * rows * cols, c))?
        }
        Modality::Tracks => x.reshape((b, j * cfg.patches(), 3))?,
    };
    Ok(t.contiguous()?)
}

/// Inverse of [`to_tokens`]: `[B, J * tokens_per_frame, token_dim]` -> `[B, J, ..frame]`.
pub fn from_tokens(cfg: &ModelConfig, modality: Modality, tokens: &Tensor) -> Result<Tensor> {
    let b = tokens.dim(0)?;
    let per_frame = cfg.patches();
    let j = tokens.dim(1)? / per_frame;
    let (rows, cols, p) = (cfg.grid_rows(), cfg.grid_cols(), cfg.patch);
    let t = match modality {
        Modality::Rgb | Modality::Depth => {
            let c = if modality == Modality::Rgb { 3 } else { 1 };
            tokens.reshape(vec![b, j, rows, cols, c, p, p])?.permute(vec![0, 1, 4, 2, 5, 3, 6])?.reshape(vec![
                b,
                j,
                c,
                rows * p,
                cols * p,
            ])?
        }
        Modality::Dino => {
            let c = tokens.dim(2)?;
            tokens.reshape((b, j, rows * cols, c))?.transpose(2, 3)?.reshape(vec![b, j, c, rows, cols])?
        }
        Modality::Tracks => tokens.reshape((b, j, per_frame, 3))?,
    };
    Ok(t.contiguous()?)
}

/// Actions `[B, H, A]` are already tokens; this only checks the shape.
pub fn check_actions(cfg: &ModelConfig, name: &str, x: &Tensor) -> Result<usize> {
    let dims = x.dims();
    if dims.len() != 3 || dims[1] != cfg.horizon || dims[2] != cfg.action_dim {
        return Err(ModarError::Shape {
            name: name.into(),
            got: dims.to_vec(),
            expected: format!("[batch, {}, {}]", cfg.horizon, cfg.action_dim),
        });
    }
    Ok(dims[0])
}

/// Track query points: the patch centres, normalised to [-1, 1] as (x, y). `[Q, 2]`.
pub fn track_query_grid(cfg: &ModelConfig) -> Vec<[f32; 2]> {
    let (rows, cols) = (cfg.grid_rows(), cfg.grid_cols());
    let mut out = Vec::with_capacity(rows * cols);
    for r in 0..rows {
        for c in 0..cols {
            let x = (c as f32 + 0.5) / cols as f32 * 2.0 - 1.0;
            let y = (r as f32 + 0.5) / rows as f32 * 2.0 - 1.0;
            out.push([x, y]);
        }
    }
    out
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use crate::config::Config;
    use candle_core::Device;

    #[test]
    fn patchify_round_trips_and_puts_one_patch_in_one_token() {
        let cfg = Config::tiny().model;
        let (h, w, p) = (cfg.image_height, cfg.image_width, cfg.patch);
        let n = 2 * 2 * 3 * h * w;
        let x = Tensor::arange(0f32, n as f32, &Device::Cpu).unwrap().reshape(vec![2, 2, 3, h, w]).unwrap();
        let t = to_tokens(&cfg, Modality::Rgb, &x).unwrap();
        assert_eq!(t.dims(), &[2, 2 * cfg.patches(), 3 * p * p]);
        let back = from_tokens(&cfg, Modality::Rgb, &t).unwrap();
        assert_eq!(
            back.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
            x.flatten_all().unwrap().to_vec1::<f32>().unwrap()
        );
        // token 1 of frame 0 of sample 0 is the patch at row 0, col 1: its first value is
        // channel 0, pixel (0, p).
        let v = t.get(0).unwrap().get(1).unwrap().to_vec1::<f32>().unwrap();
        assert_eq!(v[0], p as f32);
        assert_eq!(v[1], (p + 1) as f32);
        assert_eq!(v[p], (w + p) as f32); // next row of the patch
        assert_eq!(v[p * p], (h * w + p) as f32); // channel 1
    }

    #[test]
    fn dino_and_tracks_round_trip() {
        let cfg = Config::tiny().model;
        for m in [Modality::Dino, Modality::Tracks, Modality::Depth] {
            let mut shape = vec![3, 2];
            shape.extend(frame_shape(&cfg, m));
            let x = Tensor::randn(0f32, 1.0, shape, &Device::Cpu).unwrap();
            check_frames(&cfg, m, "x", &x, 2).unwrap();
            let back = from_tokens(&cfg, m, &to_tokens(&cfg, m, &x).unwrap()).unwrap();
            let d = (back - &x).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
            assert_eq!(d, 0.0, "{m}");
        }
    }

    #[test]
    fn wrong_shape_names_the_tensor() {
        let cfg = Config::tiny().model;
        let x = Tensor::zeros((1, 2, 3, 10, 10), candle_core::DType::F32, &Device::Cpu).unwrap();
        let e = check_frames(&cfg, Modality::Rgb, "targets.rgb", &x, 2).unwrap_err().to_string();
        assert!(e.contains("targets.rgb") && e.contains("[1, 2, 3, 10, 10]"), "{e}");
    }
}
