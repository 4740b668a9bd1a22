//! GELU (tanh approximation) as one fused op with a fused backward.
//!
//! candle's `gelu` is differentiable, but its backward is built from a dozen tensor ops
//! (two `powf`, a `tanh`, several full-size temporaries); on the tiny preset that was ~18 %
//! of a training step. Here forward and backward are single elementwise passes.

use candle_core::{CpuStorage, CustomOp1, CustomOp2, Layout, Shape, Tensor};

use crate::error::Result;
use crate::nn::cpu::f32_slice;

const SQRT_2_OVER_PI: f32 = 0.797_884_6;
const COEFF: f32 = 0.044_715;

/// gelu(x) = 0.5 x (1 + tanh(sqrt(2/pi) (x + 0.044715 x^3))), differentiable.
/// Fused on the CPU in f32, `composed::gelu` elsewhere.
pub fn gelu(x: &Tensor) -> Result<Tensor> {
    if !crate::nn::composed::fused(x) {
        return Ok(crate::nn::composed::gelu(x)?);
    }
    Ok(x.contiguous()?.apply_op1(Gelu)?)
}

// 0.5 (1 + tanh(z)) = sigmoid(2 z): one exp per element instead of a tanh (and expm1).
#[inline(always)]
fn gelu_scalar(x: f32) -> f32 {
    let z2 = 2.0 * SQRT_2_OVER_PI * (x + COEFF * x * x * x);
    x / (1.0 + crate::nn::fastmath::exp(-z2))
}

#[inline(always)]
fn gelu_derivative(x: f32) -> f32 {
    let x2 = x * x;
    let s = 1.0 / (1.0 + crate::nn::fastmath::exp(-2.0 * SQRT_2_OVER_PI * x * (1.0 + COEFF * x2)));
    s + x * s * (1.0 - s) * 2.0 * SQRT_2_OVER_PI * (1.0 + 3.0 * COEFF * x2)
}

/// Elements per parallel chunk: large enough to amortise a task, small enough to balance.
const PAR_CHUNK: usize = 1 << 14;

/// `f(x[i], y[i])` for every element (`y` None: `f(x[i], 0)`), in parallel chunks
/// compiled for the widest vectors (`f` must be `#[inline(always)]`), into a buffer that
/// is not zero-filled first.
#[inline(always)]
fn par_map(x: &[f32], y: Option<&[f32]>, f: impl Fn(f32, f32) -> f32 + Sync) -> Vec<f32> {
    use rayon::prelude::*;
    let mut out = Vec::<f32>::with_capacity(x.len());
    out.spare_capacity_mut()[..x.len()].par_chunks_mut(PAR_CHUNK).zip(x.par_chunks(PAR_CHUNK)).enumerate().for_each(
        |(c, (o, xs))| {
            crate::nn::simd::wide(
                #[inline(always)]
                || match y {
                    Some(y) => {
                        let ys = &y[c * PAR_CHUNK..c * PAR_CHUNK + xs.len()];
                        o.iter_mut().zip(xs.iter().zip(ys)).for_each(|(o, (&x, &y))| {
                            o.write(f(x, y));
                        })
                    }
                    None => o.iter_mut().zip(xs).for_each(|(o, &x)| {
                        o.write(f(x, 0.0));
                    }),
                },
            )
        },
    );
    // SAFETY: the chunks above cover the first x.len() slots and wrote every one of them.
    #[allow(unsafe_code)]
    unsafe {
        out.set_len(x.len())
    };
    out
}

/// gelu of every value (the fused kernel, for ops that apply it inside, `bias::gelu_linear`).
pub(crate) fn gelu_values(x: &[f32]) -> Vec<f32> {
    par_map(
        x,
        None,
        #[inline(always)]
        |v, _| gelu_scalar(v),
    )
}

/// `g * gelu'(x)` elementwise, written over `g`.
pub(crate) fn gelu_grad_in_place(x: &[f32], g: &mut [f32]) {
    use rayon::prelude::*;
    g.par_chunks_mut(PAR_CHUNK).zip(x.par_chunks(PAR_CHUNK)).for_each(|(gs, xs)| {
        crate::nn::simd::wide(
            #[inline(always)]
            || gs.iter_mut().zip(xs).for_each(|(g, &x)| *g *= gelu_derivative(x)),
        )
    });
}

struct Gelu;

impl CustomOp1 for Gelu {
    fn name(&self) -> &'static str {
        "modar-gelu"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        let x = f32_slice("gelu", s, l)?;
        Ok((CpuStorage::F32(gelu_values(x)), l.shape().clone()))
    }

    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad_res: &Tensor) -> candle_core::Result<Option<Tensor>> {
        Ok(Some(arg.detach().apply_op2_no_bwd(&grad_res.detach().contiguous()?, &GeluGrad)?))
    }
}

/// (x, upstream gradient) -> upstream * gelu'(x).
struct GeluGrad;

impl CustomOp2 for GeluGrad {
    fn name(&self) -> &'static str {
        "modar-gelu-grad"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let (x, g) = (f32_slice("gelu backward", s1, l1)?, f32_slice("gelu backward", s2, l2)?);
        if x.len() != g.len() {
            candle_core::bail!("gelu backward: {} values vs {} gradients", x.len(), g.len());
        }
        let out = par_map(
            x,
            Some(g),
            #[inline(always)]
            |x, g| g * gelu_derivative(x),
        );
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    #[test]
    fn matches_candle_gelu_and_its_gradient() {
        let x = Var::from_tensor(&Tensor::randn(0f32, 2.0, (3, 50), &Device::Cpu).unwrap()).unwrap();
        let w = Tensor::randn(0f32, 1.0, (3, 50), &Device::Cpu).unwrap();
        let ours = gelu(&x).unwrap();
        let theirs = crate::nn::composed::gelu(&x).unwrap();
        let d = (&ours - &theirs).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
        assert!(d < 1e-5, "{d}");
        let g1 = (ours * &w).unwrap().sum_all().unwrap().backward().unwrap();
        let g2 = (theirs * &w).unwrap().sum_all().unwrap().backward().unwrap();
        let (a, b) = (g1.get(&x).unwrap(), g2.get(&x).unwrap());
        let d = (a - b).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
        assert!(d < 1e-4, "{d}");
    }
}
