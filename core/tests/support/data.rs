//! Episodes and a micro config for the tests, without an allocator of their own (the
//! fuzz tests bound theirs; the others use mimalloc through `common`).
#![allow(clippy::unwrap_used)]
#![allow(dead_code)]

use modar_core::data::episode::{CameraInfo, Episode, EpisodeMeta, Frame};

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
