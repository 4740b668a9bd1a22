//! Weights trained at one observation size, resampled for another with the same patch grid
//! (`modar train --init` from a 56x56 checkpoint into a 112x112 config, 14 px patches
//! into 28 px ones). With the same patch side and another grid (56x56 into 112x112, both
//! in 14 px patches: 4x4 into 8x8) every tensor fits as it is and is loaded unchanged:
//! positions are rotary in grid units and the tracks are per patch, so that model is the
//! same network over more, smaller patches — a pretrained start, not an equivalent of the
//! loaded model as the resampling below is.
//!
//! Only the pixel-patch tensors depend on the patch side: the rgb and depth patch
//! embeddings (`embed.input.{rgb,depth}.weight`, `[width, C * p * p]`) and their output
//! heads (`heads.{rgb,depth}.out.{weight,bias}`, `[C * p * p, ..]`). Every other tensor
//! (trunk, experts, DINO features and tracks, which live on the patch grid) is kept.
//!
//! Growing the patch k times per side, the new embedding averages each k x k block of
//! pixels through the old kernel, so the resampled model on a large image computes
//! exactly what the old one computed on that image average-pooled k times; the new heads
//! repeat each predicted pixel over its block. Shrinking it, the embedding sums the old
//! kernel over each block (exact on an image that repeats each pixel k x k times) and the
//! heads average each block's rows. The resampled model therefore starts where the
//! loaded one was; fine-tuning then teaches it the detail the larger patches hold.

use candle_core::{D, Tensor};

use crate::checkpoint::TensorSet;
use crate::config::ModelConfig;
use crate::stream::{Modality, Stream};

/// How a config's observation differs from a checkpoint's.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ObservationChange {
    /// Same size and patch side.
    None,
    /// Same patch grid, another patch side: the patch weights are resampled.
    PatchSide,
    /// Same patch side, another grid: the weights load as they are.
    Grid,
    /// Both (refused by [`resample_patches`]).
    Both,
}

impl ObservationChange {
    pub fn between(from: &ModelConfig, to: &ModelConfig) -> Self {
        let grid = (from.grid_rows(), from.grid_cols()) != (to.grid_rows(), to.grid_cols());
        match (from.patch != to.patch, grid) {
            (false, false) => Self::None,
            (true, false) => Self::PatchSide,
            (false, true) => Self::Grid,
            (true, true) => Self::Both,
        }
    }
}

/// `set`, trained with `from`'s observation size, for a model of `to`'s. Err names what
/// makes the two incompatible (another patch grid, patch sides that do not divide).
pub fn resample_patches(set: &TensorSet, from: &ModelConfig, to: &ModelConfig) -> Result<TensorSet, String> {
    let (p, q) = (from.patch, to.patch);
    let mut out = set.clone();
    match ObservationChange::between(from, to) {
        // Same patch side: every tensor fits as it is, whatever the grid.
        ObservationChange::None | ObservationChange::Grid => return Ok(out),
        ObservationChange::PatchSide => {}
        ObservationChange::Both => {
            return Err(format!(
                "its {}x{} observation in {p} px patches is a {}x{} patch grid, the config's {}x{} in {q} px patches \
             a {}x{} one; patch weights can be resampled to another patch side on the same grid, or loaded as \
             they are into another grid with the same patch side, not both",
                from.image_height,
                from.image_width,
                from.grid_rows(),
                from.grid_cols(),
                to.image_height,
                to.image_width,
                to.grid_rows(),
                to.grid_cols()
            ));
        }
    }
    if p % q != 0 && q % p != 0 {
        return Err(format!("its {p} px patches and the config's {q} px ones: neither side divides the other"));
    }
    let err = |name: &str, e: candle_core::Error| format!("resampling `{name}`: {e}");
    for m in [Modality::Rgb, Modality::Depth] {
        let channels = from.token_dim(Stream::Modality(m)) / (p * p);
        let name = format!("embed.input.{}.weight", m.name());
        if let Some(w) = set.get(&name) {
            out.insert(name.clone(), embedding(w, channels, p, q).map_err(|e| err(&name, e))?);
        }
        for part in ["weight", "bias"] {
            let name = format!("heads.{}.out.{part}", m.name());
            if let Some(t) = set.get(&name) {
                out.insert(name.clone(), head(t, channels, p, q).map_err(|e| err(&name, e))?);
            }
        }
    }
    Ok(out)
}

/// A patch-embedding kernel `[width, C * p * p]` (patch flattened as (channel, dy, dx))
/// for patches of side `q`.
fn embedding(w: &Tensor, c: usize, p: usize, q: usize) -> candle_core::Result<Tensor> {
    let width = w.dim(0)?;
    if q > p {
        let k = q / p;
        w.reshape((width, c, p, 1, p, 1))?
            .broadcast_as((width, c, p, k, p, k))?
            .contiguous()?
            .reshape((width, c * q * q))?
            .affine(1.0 / (k * k) as f64, 0.0)
    } else {
        let k = p / q;
        w.reshape((width, c, q, k, q, k))?.sum(5)?.sum(3)?.reshape((width, c * q * q))
    }
}

/// A patch head's output rows `[C * p * p, ..]` (a weight `[C * p * p, width]` or a bias
/// `[C * p * p]`) for patches of side `q`.
fn head(t: &Tensor, c: usize, p: usize, q: usize) -> candle_core::Result<Tensor> {
    let cols = if t.rank() == 2 { t.dim(D::Minus1)? } else { 1 };
    if q > p {
        let k = q / p;
        t.reshape((c, p, 1, p, 1, cols))?.broadcast_as((c, p, k, p, k, cols))?.contiguous()?.reshape(rows_shape(
            t,
            c * q * q,
            cols,
        ))
    } else {
        let k = p / q;
        t.reshape((c, q, k, q, k, cols))?.mean(4)?.mean(2)?.reshape(rows_shape(t, c * q * q, cols))
    }
}

fn rows_shape(t: &Tensor, rows: usize, cols: usize) -> Vec<usize> {
    if t.rank() == 2 { vec![rows, cols] } else { vec![rows] }
}

#[cfg(test)]
mod tests {
    use candle_core::{Device, Tensor};

    use super::*;

    fn cfg(size: usize, patch: usize) -> ModelConfig {
        let mut m = crate::config::Config::preset("tiny").unwrap().model;
        m.image_height = size;
        m.image_width = size;
        m.patch = patch;
        m
    }

    /// The 14 -> 28 px embedding on a 28x28 patch equals the old one on that patch
    /// average-pooled to 14x14; the head repeats each pixel over its 2x2 block; and
    /// shrinking back gives the original tensors.
    #[test]
    fn grown_patches_compute_the_old_model_on_the_pooled_image() {
        let dev = Device::Cpu;
        let (small, big) = (cfg(56, 14), cfg(112, 28));
        let w = Tensor::randn(0f32, 1.0, (5, 3 * 14 * 14), &dev).unwrap();
        let hw = Tensor::randn(0f32, 1.0, (3 * 14 * 14, 4), &dev).unwrap();
        let hb = Tensor::randn(0f32, 1.0, 3 * 14 * 14, &dev).unwrap();
        let dw = Tensor::randn(0f32, 1.0, (5, 14 * 14), &dev).unwrap();
        let mut set = TensorSet::new();
        set.insert("embed.input.rgb.weight".into(), w.clone());
        set.insert("embed.input.depth.weight".into(), dw.clone());
        set.insert("heads.rgb.out.weight".into(), hw.clone());
        set.insert("heads.rgb.out.bias".into(), hb.clone());
        set.insert("trunk.0.attn.qkv.weight".into(), Tensor::ones((2, 2), candle_core::DType::F32, &dev).unwrap());
        let grown = resample_patches(&set, &small, &big).unwrap();
        assert_eq!(grown["embed.input.rgb.weight"].dims(), [5, 3 * 28 * 28]);
        assert_eq!(grown["embed.input.depth.weight"].dims(), [5, 28 * 28]);
        assert_eq!(grown["heads.rgb.out.weight"].dims(), [3 * 28 * 28, 4]);
        assert_eq!(grown["heads.rgb.out.bias"].dims(), [3 * 28 * 28]);
        assert_eq!(grown["trunk.0.attn.qkv.weight"].to_vec2::<f32>().unwrap(), vec![vec![1.0; 2]; 2]);

        // A 28x28 rgb patch, flattened (c, dy, dx), and the same patch pooled 2x2.
        let x = Tensor::randn(0f32, 1.0, (3, 28, 28), &dev).unwrap();
        let pooled = x.reshape((3, 14, 2, 14, 2)).unwrap().mean(4).unwrap().mean(2).unwrap();
        let new = grown["embed.input.rgb.weight"].matmul(&x.reshape((3 * 28 * 28, 1)).unwrap()).unwrap();
        let old = w.matmul(&pooled.reshape((3 * 14 * 14, 1)).unwrap()).unwrap();
        let gap = (new - old).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
        assert!(gap < 1e-4, "embedding differs from the pooled image's by {gap}");

        // Output pixel (c=2, y=9, x=5) of the grown head is the old head's (2, 4, 2).
        let bias = grown["heads.rgb.out.bias"].to_vec1::<f32>().unwrap();
        let old_bias = hb.to_vec1::<f32>().unwrap();
        assert_eq!(bias[2 * 784 + 9 * 28 + 5], old_bias[2 * 196 + 4 * 14 + 2]);
        assert_ne!(bias[2 * 784 + 9 * 28 + 5], old_bias[2 * 196 + 9 * 14 + 5]);

        let back = resample_patches(&grown, &big, &small).unwrap();
        for (name, t) in &set {
            let gap = (&back[name] - t).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
            assert!(gap < 1e-5, "{name} does not round-trip: {gap}");
        }
    }

    #[test]
    fn other_grids_and_sides_that_do_not_divide_are_refused() {
        let set = TensorSet::new();
        let e = resample_patches(&set, &cfg(56, 14), &cfg(224, 28)).unwrap_err();
        assert!(e.contains("4x4 patch grid") && e.contains("8x8"), "{e}");
        // Another grid with the same patch side: loaded as it is.
        let mut one = TensorSet::new();
        one.insert(
            "embed.input.rgb.weight".into(),
            Tensor::ones((2, 588), candle_core::DType::F32, &Device::Cpu).unwrap(),
        );
        let same = resample_patches(&one, &cfg(56, 14), &cfg(112, 14)).unwrap();
        assert_eq!(same["embed.input.rgb.weight"].dims(), [2, 588]);
        let e = resample_patches(&set, &cfg(56, 14), &cfg(84, 21)).unwrap_err();
        assert!(e.contains("neither side divides"), "{e}");
        assert!(resample_patches(&set, &cfg(56, 14), &cfg(56, 14)).unwrap().is_empty());
    }
}
