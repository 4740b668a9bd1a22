//! Helpers shared by the model tests.
#![allow(clippy::unwrap_used)]
#![allow(dead_code)]

use candle_core::{Device, Tensor};
use modar_core::data::episode::{CameraInfo, Episode, EpisodeMeta, Frame};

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

/// An episode whose every value encodes its frame index, at the tiny model's exact size.
pub fn episode(n: usize, labeled: bool, cfg: &modar_core::config::ModelConfig) -> Episode {
    let (h, w) = (cfg.image_height, cfg.image_width);
    let q = cfg.patches();
    let mut meta = EpisodeMeta::for_model("lift", labeled, cfg, CameraInfo::centred(w, h, 50.0));
    meta.control_rate_hz = 10.0;
    let frames = (0..n)
        .map(|i| Frame {
            rgb: Some(vec![(i % 256) as u8; h * w * 3]),
            depth: Some(vec![i as f32; h * w]),
            proprio: labeled.then(|| vec![i as f32; 14]),
            action: labeled.then(|| vec![100.0 + i as f32; 14]),
            dino: Some(vec![-(i as f32); cfg.dino_dim * q]),
            tracks: vec![(0..2 * q).flat_map(|k| [i as f32, k as f32, 1.0]).collect()],
            plan: None,
        })
        .collect();
    Episode { meta, frames }
}

/// Writes `episode(n, labeled)` files with the given tasks into a fresh folder.
pub fn write_folder(dir: &std::path::Path, cfg: &modar_core::config::ModelConfig, spec: &[(usize, bool, &str)]) {
    std::fs::remove_dir_all(dir).ok();
    std::fs::create_dir_all(dir).unwrap();
    for (i, &(n, labeled, task)) in spec.iter().enumerate() {
        let mut ep = episode(n, labeled, cfg);
        ep.meta.task = task.into();
        let mut w =
            modar_core::data::episode::EpisodeWriter::create(&dir.join(format!("ep{i}.mcap")), &ep.meta).unwrap();
        for f in &ep.frames {
            w.write_frame(f).unwrap();
        }
        w.finish().unwrap();
    }
}

/// The tiny preset cut down to one trunk block at width 64: the same streams and masks,
/// fast enough for training-loop tests.
pub fn micro() -> modar_core::Config {
    let text = "preset = \"tiny\"\n[model]\nwidth = 64\nheads = 1\ndepth = 1\n\
        [model.experts]\ntracks = { blocks = 1, width = 64 }\ndino = { blocks = 1, width = 64 }\n\
        depth = { blocks = 1, width = 64 }\nrgb = { blocks = 1, width = 64 }\nactions = { blocks = 1, width = 64 }\n\
        [train]\nbatch_size = 4\nwarmup_samples = 8\nlr = 1e-3\n";
    modar_core::Config::from_toml_str(text).unwrap()
}
