//! The fused ops' definitions from basic candle ops, for every device and dtype.
//!
//! The fused kernels (`gelu`, `bias`, `adaln`, `rope`) are CPU f32 loops. On another device
//! (CUDA) or dtype (bf16) their public functions fall back to these op-by-op versions, which
//! candle differentiates itself and runs with its own kernels. The unit tests of each fused op
//! compare it against the function here — values and every gradient — so the fallback is the
//! same function the fused kernel is pinned to.

use candle_core::{D, Tensor};

use crate::nn::adaln::LN_EPS;

/// Whether `t` takes the fused CPU kernels (f32 on the CPU) rather than these versions.
pub(crate) fn fused(t: &Tensor) -> bool {
    t.device().is_cpu() && t.dtype() == candle_core::DType::F32
}

/// GELU, tanh approximation (candle's `gelu`).
pub fn gelu(x: &Tensor) -> candle_core::Result<Tensor> {
    x.gelu()
}

/// `x + bias` over the last dim.
pub fn add_bias(x: &Tensor, bias: &Tensor) -> candle_core::Result<Tensor> {
    x.broadcast_add(bias)
}

/// `layer_norm(x) * (1 + scale) + shift` over the last dim (no affine, eps `LN_EPS`); the
/// statistics in f32 whatever x's dtype.
pub fn ln_modulate(x: &Tensor, shift: &Tensor, scale: &Tensor) -> candle_core::Result<Tensor> {
    let dtype = x.dtype();
    let x32 = x.to_dtype(candle_core::DType::F32)?;
    let mean = x32.mean_keepdim(D::Minus1)?;
    let c = x32.broadcast_sub(&mean)?;
    let var = c.sqr()?.mean_keepdim(D::Minus1)?;
    let n = c.broadcast_div(&(var + LN_EPS as f64)?.sqrt()?)?.to_dtype(dtype)?;
    n.broadcast_mul(&(scale + 1.0)?)?.broadcast_add(shift)
}

/// `x + gate * y`.
pub fn gated_residual(x: &Tensor, y: &Tensor, gate: &Tensor) -> candle_core::Result<Tensor> {
    x + y.broadcast_mul(gate)?
}

/// Rotates interleaved channel pairs of x `[B, heads, N, 2 half]` by the angles whose cos
/// and sin are `[N, half]`.
pub fn rotate_pairs(x: &Tensor, cos: &Tensor, sin: &Tensor) -> candle_core::Result<Tensor> {
    let (b, h, n, d) = x.dims4()?;
    let (cos, sin) = (cos.to_dtype(x.dtype())?, sin.to_dtype(x.dtype())?);
    let pairs = x.reshape((b, h, n, d / 2, 2))?;
    let x0 = pairs.narrow(4, 0, 1)?.squeeze(4)?;
    let x1 = pairs.narrow(4, 1, 1)?.squeeze(4)?;
    let r0 = (x0.broadcast_mul(&cos)? - x1.broadcast_mul(&sin)?)?;
    let r1 = (x0.broadcast_mul(&sin)? + x1.broadcast_mul(&cos)?)?;
    Tensor::stack(&[r0, r1], 4)?.reshape((b, h, n, d))
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use crate::nn::rope::{Position, RopeTables};
    use candle_core::{DType, Device};

    fn max_abs(a: &Tensor, b: &Tensor) -> f32 {
        let (a, b) = (a.to_dtype(DType::F32).unwrap(), b.to_dtype(DType::F32).unwrap());
        (a - b).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap()
    }

    /// The public functions dispatch: f64 (like bf16, or a CUDA tensor) takes the composed
    /// path, and it computes what the fused f32 kernel computes.
    #[test]
    fn other_dtypes_take_the_composed_path_and_agree_with_the_fused_kernels() {
        let dev = Device::Cpu;
        let x = Tensor::randn(0f32, 2.0, (2, 5, 12), &dev).unwrap();
        let s = Tensor::randn(0f32, 0.5, (2, 1, 12), &dev).unwrap();
        let c = Tensor::randn(0f32, 0.5, (2, 1, 12), &dev).unwrap();
        let f64s = |t: &Tensor| t.to_dtype(DType::F64).unwrap();
        assert!(fused(&x) && !fused(&f64s(&x)));

        let a = crate::nn::gelu::gelu(&x).unwrap();
        let b = crate::nn::gelu::gelu(&f64s(&x)).unwrap();
        assert_eq!(b.dtype(), DType::F64);
        assert!(max_abs(&a, &b) < 1e-4, "gelu {}", max_abs(&a, &b));

        let a = crate::nn::adaln::ln_modulate(&x, &s, &c, None).unwrap();
        let b = crate::nn::adaln::ln_modulate(&f64s(&x), &f64s(&s), &f64s(&c), None).unwrap();
        assert!(max_abs(&a, &b) < 1e-4, "ln_modulate {}", max_abs(&a, &b));

        let a = crate::nn::adaln::gated_residual(&x, &x, &c, None).unwrap();
        let b = crate::nn::adaln::gated_residual(&f64s(&x), &f64s(&x), &f64s(&c), None).unwrap();
        assert!(max_abs(&a, &b) < 1e-5, "gated_residual {}", max_abs(&a, &b));

        let rows = x.reshape((10, 12)).unwrap();
        let bias = Tensor::randn(0f32, 1.0, 12, &dev).unwrap();
        let a = crate::nn::bias::add_bias(&rows, &bias).unwrap();
        let b = crate::nn::bias::add_bias(&f64s(&rows), &f64s(&bias)).unwrap();
        assert!(max_abs(&a, &b) < 1e-6, "add_bias {}", max_abs(&a, &b));

        let pos: Vec<Position> = (0..5).map(|i| [i as f32, 1.0, 2.0]).collect();
        let t = RopeTables::new(&pos, [4, 4, 4], 1e4, &dev).unwrap();
        let q = x.reshape((2, 1, 5, 12)).unwrap();
        let a = t.apply(&q).unwrap();
        let b = t.apply(&f64s(&q)).unwrap();
        assert_eq!(b.dtype(), DType::F64);
        assert!(max_abs(&a, &b) < 1e-5, "rope {}", max_abs(&a, &b));
    }

    #[test]
    fn bf16_runs_through_the_composed_ops() {
        let dev = Device::Cpu;
        let x = Tensor::randn(0f32, 1.0, (1, 3, 8), &dev).unwrap();
        let z = Tensor::zeros((1, 1, 8), DType::F32, &dev).unwrap();
        let a = crate::nn::adaln::ln_modulate(&x, &z, &z, None).unwrap();
        let bf = |t: &Tensor| t.to_dtype(DType::BF16).unwrap();
        let b = crate::nn::adaln::ln_modulate(&bf(&x), &bf(&z), &bf(&z), None).unwrap();
        assert_eq!(b.dtype(), DType::BF16);
        // bf16 keeps 8 bits of mantissa: a normalised value is within 1/64 of f32's.
        assert!(max_abs(&a, &b) < 3e-2, "{}", max_abs(&a, &b));
    }
}
