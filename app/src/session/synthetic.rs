//! Generated episodes (noise images, smooth joint trajectories) in the episode format: for
//! exercising pipelines and benchmarks before real recordings exist, and for tests.

use std::path::Path;

use anyhow::{Context, Result};
use modar_core::Config;
use modar_core::data::episode::{CameraInfo, EpisodeMeta, EpisodeWriter, Frame};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Writes `episodes` episodes of `frames` frames shaped for `preset`'s model into `out`
/// (every other one actionless with `mixed`); returns the image size `(height, width)`.
pub fn write_episodes(out: &Path, episodes: usize, frames: usize, preset: &str, mixed: bool) -> Result<(usize, usize)> {
    let cfg = Config::preset(preset)?.model;
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let (h, w) = (cfg.image_height, cfg.image_width);
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    for e in 0..episodes {
        let labeled = !(mixed && e % 2 == 1);
        let camera = CameraInfo::centred(w, h, w as f64);
        let meta = EpisodeMeta::for_model(&format!("synthetic_{}", e % 3), labeled, &cfg, camera);
        let path = out.join(format!("episode_{e:04}.mcap"));
        let mut writer = EpisodeWriter::create(&path, &meta)?;
        for t in 0..frames {
            let q: Vec<f32> = (0..cfg.action_dim).map(|j| ((t as f32) * 0.05 + j as f32).sin()).collect();
            writer.write_frame(&Frame {
                rgb: Some((0..h * w * 3).map(|_| rng.random::<u8>()).collect()),
                depth: Some((0..h * w).map(|_| rng.random_range(0.3f32..2.0)).collect()),
                proprio: labeled.then(|| q.clone()),
                action: labeled.then_some(q),
                dino: Some((0..cfg.dino_dim * cfg.patches()).map(|_| rng.random_range(-1f32..1.0)).collect()),
                tracks: vec![(0..cfg.future_times.len() * cfg.patches()).flat_map(|_| [1.0, -1.0, 1.0]).collect()],
                plan: None,
            })?;
        }
        writer.finish()?;
    }
    Ok((h, w))
}
