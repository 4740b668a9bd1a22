//! CPU against CUDA: every custom op (forward and gradients), one training step and a full
//! sample, with the same weights, batch and noise on both.
//!
//! These need a CUDA build (`--features cuda`, see scripts/cuda-env) and a GPU. A default
//! build lists them as ignored with that reason; a CUDA build where the driver is installed
//! but no GPU can be opened prints `SKIPPED: ...` with the driver's error for each (outside
//! the captured output, so it shows in the log) — neither passes silently. (Without the
//! driver a CUDA build does not start at all: it links `libcuda.so.1`.)
#![allow(clippy::unwrap_used)]

mod common;

use candle_core::{D, DType, Device, Tensor, Var};
use common::{fast_alloc, micro};
use modar_core::data::synthetic;
use modar_core::nn::rope::{Position, RopeTables};
use modar_core::nn::{adaln, attention, bias, gelu};
use modar_core::sampling::{NoObserver, SampleOptions, sample};
use modar_core::train::Trainer;

/// The GPU, or `None` after saying why the test is skipped.
fn gpu(test: &str) -> Option<Device> {
    match Device::new_cuda(0) {
        Ok(d) => Some(d),
        Err(e) => {
            use std::io::Write;
            let line = format!("SKIPPED: {test}: no CUDA device ({e})\n");
            // Straight to the stream: libtest captures only the print macros.
            let _ = std::io::stderr().write_all(line.as_bytes());
            None
        }
    }
}

fn rel(a: &Tensor, b: &Tensor) -> f32 {
    let a = a.to_device(&Device::Cpu).unwrap().to_dtype(DType::F32).unwrap();
    let b = b.to_device(&Device::Cpu).unwrap().to_dtype(DType::F32).unwrap();
    let d = (&a - &b).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
    d / b.abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap().max(1e-6)
}

/// `f` on CPU f32 (the fused kernels) and on the GPU (the fallbacks and the attention's
/// CUDA path): outputs and the gradients of every input under the same upstream weights.
fn compare(name: &str, dev: &Device, inputs: &[Tensor], f: impl Fn(&[Tensor]) -> Tensor) {
    let run = |d: &Device| {
        let vars: Vec<Var> = inputs.iter().map(|t| Var::from_tensor(&t.to_device(d).unwrap()).unwrap()).collect();
        let ts: Vec<Tensor> = vars.iter().map(|v| v.as_tensor().clone()).collect();
        let y = f(&ts);
        let w = Tensor::ones_like(&y).unwrap().affine(0.5, 0.25).unwrap();
        let w = (w * y.detach().sin().unwrap()).unwrap();
        let g = (&y * w).unwrap().sum_all().unwrap().backward().unwrap();
        let grads: Vec<Tensor> = vars.iter().map(|v| g.get(v.as_tensor()).unwrap().clone()).collect();
        (y, grads)
    };
    let (y_cpu, g_cpu) = run(&Device::Cpu);
    let (y_gpu, g_gpu) = run(dev);
    assert!(y_gpu.device().is_cuda(), "{name}: the result left the GPU");
    assert!(rel(&y_gpu, &y_cpu) < 1e-4, "{name} forward: {}", rel(&y_gpu, &y_cpu));
    for (i, (a, b)) in g_gpu.iter().zip(&g_cpu).enumerate() {
        assert!(rel(a, b) < 1e-4, "{name} gradient of input {i}: {}", rel(a, b));
    }
}

fn randn(shape: &[usize], std: f32) -> Tensor {
    Tensor::randn(0f32, std, shape, &Device::Cpu).unwrap()
}

#[test]
#[cfg_attr(not(feature = "cuda"), ignore = "needs a CUDA build (--features cuda, scripts/cuda-env) and a GPU")]
fn every_custom_op_and_its_gradients_match_on_cuda() {
    let Some(dev) = gpu("every_custom_op_and_its_gradients_match_on_cuda") else { return };
    compare("gelu", &dev, &[randn(&[3, 77], 2.0)], |t| gelu::gelu(&t[0]).unwrap());
    compare("add_bias", &dev, &[randn(&[9, 384], 1.0), randn(&[384], 1.0)], |t| bias::add_bias(&t[0], &t[1]).unwrap());
    for per_token in [1usize, 13] {
        let (x, m) = (randn(&[2, 13, 96], 2.0), [2, per_token, 96]);
        compare("ln_modulate", &dev, &[x.clone(), randn(&m, 0.5), randn(&m, 0.5)], |t| {
            adaln::ln_modulate(&t[0], &t[1], &t[2], None).unwrap()
        });
        compare("gated_residual", &dev, &[x.clone(), randn(&[2, 13, 96], 1.0), randn(&m, 0.5)], |t| {
            adaln::gated_residual(&t[0], &t[1], &t[2], None).unwrap()
        });
    }
    let pos: Vec<Position> = (0..29).map(|i| [(i % 7) as f32, (i % 3) as f32, (i / 3) as f32]).collect();
    let (cpu_tables, gpu_tables) = (
        RopeTables::new(&pos, [16, 24, 24], 1e4, &Device::Cpu).unwrap(),
        RopeTables::new(&pos, [16, 24, 24], 1e4, &dev).unwrap(),
    );
    compare("rope", &dev, &[randn(&[2, 3, 29, 64], 1.0)], |t| {
        let tables = if t[0].device().is_cpu() { &cpu_tables } else { &gpu_tables };
        tables.apply(&t[0]).unwrap()
    });
    // Attention with a block-causal additive mask and more keys than queries (KV cache).
    let (nq, nk) = (37, 53);
    let mask: Vec<f32> = (0..nq * nk).map(|i| if (i % nk) > (i / nk) + 16 { f32::NEG_INFINITY } else { 0.0 }).collect();
    let mask = Tensor::from_vec(mask, (nq, nk), &Device::Cpu).unwrap();
    compare(
        "attention",
        &dev,
        &[randn(&[2, 3, nq, 32], 1.0), randn(&[2, 3, nk, 32], 1.0), randn(&[2, 3, nk, 32], 1.0)],
        |t| {
            let m = mask.to_device(t[0].device()).unwrap();
            attention::attention(&t[0], &t[1], &t[2], Some(&m)).unwrap()
        },
    );
    // Softmax over the last dim sums to one on the GPU too.
    let p = attention::probabilities(
        &randn(&[1, 2, 5, 8], 1.0).to_device(&dev).unwrap(),
        &randn(&[1, 2, 7, 8], 1.0).to_device(&dev).unwrap(),
        None,
    )
    .unwrap();
    let sums = p.sum(D::Minus1).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
    assert!(sums.iter().all(|s| (s - 1.0).abs() < 1e-5), "{sums:?}");
}

#[test]
#[cfg_attr(not(feature = "cuda"), ignore = "needs a CUDA build (--features cuda, scripts/cuda-env) and a GPU")]
fn one_training_step_matches_on_cuda() {
    fast_alloc();
    let Some(dev) = gpu("one_training_step_matches_on_cuda") else { return };
    let cfg = micro();
    let batch = synthetic::batch(&cfg, 4, 3, &Device::Cpu).unwrap();
    let mut cpu = Trainer::new(&cfg, None, vec!["lift".into()], &Device::Cpu).unwrap();
    let mut gpu = Trainer::new(&cfg, None, vec!["lift".into()], &dev).unwrap();
    for ((name, a), (_, b)) in cpu.model().params().vars().into_iter().zip(gpu.model().params().vars()) {
        assert_eq!(rel(b.as_tensor(), a.as_tensor()), 0.0, "initial {name} differs");
    }
    for _ in 0..2 {
        let (ra, rb) = (cpu.step(&batch).unwrap(), gpu.step(&batch).unwrap());
        assert!((ra.loss - rb.loss).abs() <= 1e-4 * ra.loss.abs().max(1.0), "loss {} vs {}", ra.loss, rb.loss);
    }
    for ((name, a), (_, b)) in cpu.model().params().vars().into_iter().zip(gpu.model().params().vars()) {
        assert!(b.as_tensor().device().is_cuda());
        // Two AdamW steps: the updates are lr-sized, so compare the weights' change too.
        assert!(
            rel(b.as_tensor(), a.as_tensor()) < 1e-3,
            "{name} after two steps: {}",
            rel(b.as_tensor(), a.as_tensor())
        );
    }
}

#[test]
#[cfg_attr(not(feature = "cuda"), ignore = "needs a CUDA build (--features cuda, scripts/cuda-env) and a GPU")]
fn a_full_sample_matches_on_cuda() {
    fast_alloc();
    let Some(dev) = gpu("a_full_sample_matches_on_cuda") else { return };
    let cfg = micro();
    let cpu = modar_core::Wam::new(&cfg, 5, &Device::Cpu).unwrap();
    common::randomize(&cpu, 0.05, 9);
    let gpu = modar_core::Wam::new(&cfg, 5, &dev).unwrap();
    for ((_, a), (_, b)) in cpu.params().vars().into_iter().zip(gpu.params().vars()) {
        b.set(&a.as_tensor().to_device(&dev).unwrap()).unwrap();
    }
    let obs = synthetic::batch(&cfg, 2, 1, &Device::Cpu).unwrap().obs;
    let a = sample(&cpu, &obs, SampleOptions::from_config(&cpu, 7), &mut NoObserver).unwrap();
    let b = sample(&gpu, &obs.to_device(&dev).unwrap(), SampleOptions::from_config(&gpu, 7), &mut NoObserver).unwrap();
    assert_eq!(a.streams.keys().collect::<Vec<_>>(), b.streams.keys().collect::<Vec<_>>());
    for (s, x) in &a.streams {
        // Forty Euler steps of f32 on two backends: agreement to 1e-3 of the stream's range.
        assert!(rel(&b.streams[s], x) < 1e-3, "{s:?}: {}", rel(&b.streams[s], x));
    }
}
