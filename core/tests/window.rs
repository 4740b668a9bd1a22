//! Dataset windows: targets at t+8 and t+16, the action chunk t..t+15, end padding.
#![allow(clippy::unwrap_used)]

mod common;

use std::path::Path;

use candle_core::Device;
use common::{episode, fast_alloc};
use modar_core::data::{collate, window};
use modar_core::train::objective::{TrainingNoise, training_loss};
use modar_core::{Config, Modality, Wam};
use rand::SeedableRng;

#[test]
fn targets_are_the_frames_at_each_future_time_and_actions_the_next_sixteen() {
    fast_alloc();
    let cfg = Config::tiny().model;
    let ep = episode(40, true, &cfg);
    let w = window(&ep, Path::new("ep.mcap"), 5, &cfg, 2).unwrap();
    let plane = cfg.image_height * cfg.image_width;
    assert_eq!(w.obs[&Modality::Depth][0], 5.0);
    let depth = &w.targets[&Modality::Depth];
    assert_eq!((depth[0], depth[plane]), (13.0, 21.0), "t+8 and t+16");
    let dino = &w.targets[&Modality::Dino];
    assert_eq!((dino[0], dino[dino.len() - 1]), (-13.0, -21.0));
    assert_eq!(
        w.actions.chunks(14).map(|a| a[0]).collect::<Vec<_>>(),
        (5..21).map(|i| 100.0 + i as f32).collect::<Vec<_>>()
    );
    assert!(w.action_valid.iter().all(|&v| v == 1.0));
    assert_eq!(w.proprio.as_ref().unwrap()[0], 5.0);
    assert_eq!(w.targets[&Modality::Tracks][0], 5.0, "tracks are those recorded at frame t");
    assert_eq!(w.task, 2);
}

#[test]
fn episode_end_repeats_the_last_frame_and_masks_padded_actions() {
    fast_alloc();
    let cfg = Config::tiny().model;
    let ep = episode(30, true, &cfg);
    let w = window(&ep, Path::new("ep.mcap"), 20, &cfg, 0).unwrap();
    let plane = cfg.image_height * cfg.image_width;
    let depth = &w.targets[&Modality::Depth];
    assert_eq!((depth[0], depth[plane]), (28.0, 29.0), "t+16 clamps to the last frame");
    let firsts: Vec<f32> = w.actions.chunks(14).map(|a| a[0]).collect();
    assert_eq!(&firsts[..10], &(20..30).map(|i| 100.0 + i as f32).collect::<Vec<_>>()[..]);
    assert!(firsts[10..].iter().all(|&a| a == 129.0), "padding repeats the last action");
    assert_eq!(w.action_valid, [vec![1.0; 10], vec![0.0; 6]].concat());
    let e = window(&ep, Path::new("ep.mcap"), 30, &cfg, 0).unwrap_err().to_string();
    assert!(e.contains("ep.mcap") && e.contains("frame 30"), "{e}");
}

#[test]
fn actionless_windows_have_no_valid_actions_and_batches_train() {
    fast_alloc();
    let cfg = Config::tiny();
    let labeled = episode(24, true, &cfg.model);
    let human = episode(24, false, &cfg.model);
    let w = window(&human, Path::new("human.mcap"), 3, &cfg.model, 1).unwrap();
    assert!(!w.labeled && w.proprio.is_none() && w.action_valid.iter().all(|&v| v == 0.0));
    let windows = vec![window(&labeled, Path::new("robot.mcap"), 0, &cfg.model, 0).unwrap(), w];
    let batch = collate(&windows, &cfg.model, &Device::Cpu).unwrap();
    assert_eq!(batch.obs.has_proprio.to_vec1::<f32>().unwrap(), vec![1.0, 0.0]);
    assert_eq!(batch.targets[&Modality::Rgb].dims(), &[2, 2, 3, cfg.model.image_height, cfg.model.image_width]);
    let model = Wam::new(&cfg, 0, &Device::Cpu).unwrap();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
    let noise = TrainingNoise::sample(&cfg, 2, &mut rng, &Device::Cpu).unwrap();
    let loss = training_loss(&model, &batch, &noise).unwrap();
    assert!(loss.total.to_scalar::<f32>().unwrap().is_finite());
}

#[test]
fn missing_track_grid_is_an_error_naming_the_file() {
    fast_alloc();
    let cfg = Config::tiny().model;
    let mut ep = episode(20, true, &cfg);
    ep.meta.track_grids = vec![[12, 16]];
    let e = window(&ep, Path::new("paper-grid.mcap"), 0, &cfg, 0).unwrap_err().to_string();
    assert!(e.contains("paper-grid.mcap") && e.contains("4x4"), "{e}");
}

#[test]
fn larger_recordings_are_resized_to_the_model_and_track_pixels_rescaled() {
    fast_alloc();
    let cfg = Config::tiny().model;
    let mut big = cfg.clone();
    (big.image_height, big.image_width) = (2 * cfg.image_height, 4 * cfg.image_width);
    let mut ep = episode(20, true, &big);
    ep.meta.track_grids = vec![[cfg.grid_rows(), cfg.grid_cols()]];
    let q = cfg.patches();
    for f in &mut ep.frames {
        f.dino = Some(vec![0.5; cfg.dino_dim * big.patches()]);
        f.tracks = vec![(0..2 * q).flat_map(|_| [8.0, 8.0, 1.0]).collect()];
    }
    let w = window(&ep, Path::new("big.mcap"), 2, &cfg, 0).unwrap();
    assert_eq!(w.obs[&Modality::Rgb].len(), 3 * cfg.image_height * cfg.image_width);
    assert!(w.obs[&Modality::Depth].iter().all(|&d| (d - 2.0).abs() < 1e-5), "constant depth stays constant");
    assert!(w.obs[&Modality::Dino].iter().all(|&d| (d - 0.5).abs() < 1e-5));
    assert_eq!(w.obs[&Modality::Dino].len(), cfg.dino_dim * q);
    let t = &w.targets[&Modality::Tracks];
    assert_eq!((t[0], t[1], t[2]), (2.0, 4.0, 1.0), "dx / 4 and dy / 2 into the model's pixels");
}

#[test]
fn shapes_from_the_file_are_checked_against_the_config_naming_both() {
    fast_alloc();
    let cfg = Config::tiny().model;
    // DINO features of another encoder width (a 32-channel PCA for a 384-wide model)
    let mut ep = episode(24, true, &cfg);
    let [_, r, c] = ep.meta.dino_shape.unwrap();
    ep.meta.dino_shape = Some([32, r, c]);
    let model = modar_core::config::ModelConfig { dino_dim: 384, ..cfg.clone() };
    let e = window(&ep, Path::new("annotated.mcap"), 0, &model, 0).unwrap_err().to_string();
    for part in ["annotated.mcap", "/features/dino", "32 channels", "dino_shape [32", "model.dino_dim = 384"] {
        assert!(e.contains(part), "`{part}` missing from: {e}");
    }
    // proprio and actions of another robot
    let mut ep = episode(24, true, &cfg);
    for f in &mut ep.frames {
        f.proprio.as_mut().unwrap().truncate(6);
    }
    let e = window(&ep, Path::new("arm6.mcap"), 3, &cfg, 0).unwrap_err().to_string();
    assert!(e.contains("arm6.mcap") && e.contains("6 joint positions") && e.contains("model.proprio_dim = 14"), "{e}");
    let mut ep = episode(24, true, &cfg);
    for f in &mut ep.frames {
        f.action.as_mut().unwrap().truncate(7);
    }
    let e = window(&ep, Path::new("arm7.mcap"), 3, &cfg, 0).unwrap_err().to_string();
    assert!(e.contains("/robot/action") && e.contains("7 action values") && e.contains("model.action_dim = 14"), "{e}");
    // a camera the episode does not have
    let mut ep = episode(24, true, &cfg);
    ep.meta.has_depth = false;
    let e = window(&ep, Path::new("rgb-only.mcap"), 3, &cfg, 0).unwrap_err().to_string();
    assert!(e.contains("/camera/depth") && e.contains("no depth frames"), "{e}");
}

/// The dataset's cache keeps episodes fitted to the model (`fit_episode`): every window of
/// a larger recording, with each kind of observation and target, is the raw episode's bit
/// for bit, in a fraction of the memory; channels the model does not read are dropped.
#[test]
fn an_episode_fitted_to_the_model_gives_the_same_windows_in_less_memory() {
    use modar_core::data::fit_episode;
    fast_alloc();
    let cfg = Config::tiny().model;
    let mut big = cfg.clone();
    (big.image_height, big.image_width) = (cfg.image_height + 8, cfg.image_width + 24);
    let mut ep = episode(30, true, &big);
    // Two grids recorded, the model's second: only it is kept.
    ep.meta.track_grids = vec![[2, 3], [cfg.grid_rows(), cfg.grid_cols()]];
    let (q, bq) = (cfg.patches(), big.patches());
    let mut rng = rand::rngs::StdRng::seed_from_u64(7);
    use rand::Rng;
    for f in &mut ep.frames {
        f.rgb = Some((0..big.image_height * big.image_width * 3).map(|_| rng.random::<u8>()).collect());
        f.depth = Some((0..big.image_height * big.image_width).map(|_| rng.random_range(0.2f32..3.0)).collect());
        f.dino = Some((0..cfg.dino_dim * bq).map(|_| rng.random_range(-1f32..1.0)).collect());
        let mut points = |n: usize| -> Vec<f32> {
            (0..n).flat_map(|_| [rng.random_range(0f32..50.0), rng.random_range(0f32..30.0), 1.0]).collect()
        };
        f.tracks = vec![points(2 * 6), points(2 * q)];
    }
    let bytes = |e: &modar_core::data::episode::Episode| -> usize {
        e.frames
            .iter()
            .map(|f| {
                f.rgb.as_ref().map_or(0, Vec::len)
                    + 4 * f.depth.as_ref().map_or(0, Vec::len)
                    + 4 * f.dino.as_ref().map_or(0, Vec::len)
            })
            .sum()
    };
    let path = Path::new("big.mcap");
    // (observed, predicted, the most the fitted frames may take of the raw ones' bytes)
    let all = vec![Modality::Tracks, Modality::Dino, Modality::Depth, Modality::Rgb];
    for (observation, modalities, most) in
        [(cfg.observation.clone(), all, 0.7), (vec![Modality::Rgb], vec![Modality::Depth], 0.45)]
    {
        let mut m = cfg.clone();
        (m.observation, m.modalities) = (observation, modalities.clone());
        let fitted = fit_episode(ep.clone(), path, &m).unwrap();
        for t in [0, 7, 29] {
            let (a, b) = (window(&ep, path, t, &m, 1).unwrap(), window(&fitted, path, t, &m, 1).unwrap());
            assert_eq!(a.obs, b.obs, "{modalities:?}, t {t}: observation");
            assert_eq!(a.targets, b.targets, "{modalities:?}, t {t}: targets");
            assert_eq!((a.actions, a.proprio), (b.actions, b.proprio));
        }
        assert_eq!(fitted.meta.image_size(), Some((cfg.image_height, cfg.image_width)));
        let share = bytes(&fitted) as f64 / bytes(&ep) as f64;
        assert!(share < most, "{modalities:?}: {share:.2} of the raw episode's bytes");
        let kept = if modalities.contains(&Modality::Tracks) { 1 } else { 0 };
        assert!(fitted.frames.iter().all(|f| f.tracks.len() == kept), "the model's track grid alone is kept");
        if !modalities.contains(&Modality::Tracks) {
            assert!(
                fitted.frames.iter().all(|f| f.tracks.is_empty() && f.dino.is_none()),
                "unread channels are dropped"
            );
        }
    }
    // A frame that cannot be resized is refused naming the file, channel and frame.
    ep.frames[4].rgb = Some(vec![0; 5]);
    let e = fit_episode(ep, path, &cfg).unwrap_err().to_string();
    assert!(e.contains("big.mcap") && e.contains("/camera/rgb") && e.contains("frame 4"), "{e}");
}
