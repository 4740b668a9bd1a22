//! Helpers shared by the model tests.
#![allow(clippy::unwrap_used)]
#![allow(dead_code)]

use candle_core::{Device, Tensor};

// Same allocator setup as the `modar` binary (see app/src/main.rs): without it candle's
// per-op buffers page-fault and the CPU tests run several times slower.
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

/// Call first in every test: stops mimalloc from returning freed pages to the OS.
#[allow(unsafe_code)]
pub fn fast_alloc() {
    // SAFETY: mi_option_set only stores an integer option (15 = mi_option_purge_delay).
    unsafe { libmimalloc_sys::mi_option_set(15, -1) }
}
use modar_core::Wam;

/// Replaces every parameter with N(0, std^2) values so zero-initialised (adaLN-Zero) layers
/// are active: with the zero init the heads output 0 and many properties hold vacuously.
pub fn randomize(model: &Wam, std: f64, seed: u64) {
    for (i, (_, var)) in model.params().vars().into_iter().enumerate() {
        let shape = var.shape().clone();
        let n = shape.elem_count();
        let mut state = seed.wrapping_mul(6364136223846793005).wrapping_add(i as u64 * 1442695040888963407 + 1);
        let values: Vec<f32> = (0..n)
            .map(|_| {
                // Sum of 4 uniforms: cheap, deterministic, roughly Gaussian.
                let mut s = 0.0;
                for _ in 0..4 {
                    state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                    s += (state >> 40) as f64 / (1u64 << 24) as f64 - 0.5;
                }
                (s * std * 3f64.sqrt()) as f32
            })
            .collect();
        let t = Tensor::from_vec(values, shape, &Device::Cpu).unwrap();
        var.set(&t).unwrap();
    }
}

pub fn max_abs_diff(a: &Tensor, b: &Tensor) -> f32 {
    (a - b).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap()
}

#[path = "support/data.rs"]
mod data;
#[allow(unused_imports)] // each test binary uses some of them
pub use data::{episode, micro, write_folder};
