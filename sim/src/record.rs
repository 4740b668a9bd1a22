//! Demonstrations: the scripted expert run in a task's world, each frame rendered and
//! tracked, written as one episode file in the project's MCAP format.

use std::path::{Path, PathBuf};
use std::time::Instant;

use modar_core::data::episode::{
    EpisodeMeta, EpisodeWriter, FORMAT_VERSION, Frame, TOPIC_ACTION, TOPIC_DEPTH, TOPIC_PROPRIO,
};

use crate::error::Result;
use crate::scene::CONTROL_HZ;
use crate::tracks::{TrackFrame, query_pixels, tracks_for};
use crate::world::World;

/// Future offsets of the recorded tracks (the paper's t+8, t+16).
pub const TRACK_OFFSETS: [usize; 2] = [8, 16];

/// What to record.
#[derive(Debug, Clone)]
pub struct RecordOptions {
    /// Track query grids `[rows, cols]` (default: the paper's 12x16 and the tiny preset's 4x4).
    pub grids: Vec<[usize; 2]>,
    /// Leave out actions and proprio (video-only demonstrations).
    pub actionless: bool,
}

impl Default for RecordOptions {
    fn default() -> Self {
        Self { grids: vec![[12, 16], [4, 4]], actionless: false }
    }
}

/// The outcome of one recorded episode.
#[derive(Debug, Clone)]
pub struct Recorded {
    pub seed: u64,
    pub success: bool,
    pub frames: usize,
    /// Wall time per frame (physics + render + rays), and for the tracks and file.
    pub sim_ms_per_frame: f64,
    pub post_ms_per_frame: f64,
    pub path: Option<PathBuf>,
}

/// Runs the expert on episode `seed` and, when it succeeds (or `keep_failures`), writes
/// the episode to `dir/{task}_{seed}.mcap`.
pub fn record_episode(
    world: &mut World,
    seed: u64,
    dir: &Path,
    opts: &RecordOptions,
    keep_failures: bool,
) -> Result<Recorded> {
    world.reset(seed)?;
    let mut plan = world.expert()?;
    let steps = plan.len().min(world.task.max_steps());
    let cam = world.env.camera.clone();
    let queries: Vec<Vec<[f64; 2]>> = opts.grids.iter().map(|&g| query_pixels(g, cam.width, cam.height)).collect();
    let nbody = world.env.model.ffi().nbody as usize;
    let t0 = Instant::now();
    let mut frames = Vec::with_capacity(steps);
    let mut track_frames = Vec::with_capacity(steps);
    for _ in 0..steps {
        let image = world.env.render()?;
        let poses = (0..nbody).map(|b| world.env.body_pose(b)).collect();
        let hit_bodies = queries
            .iter()
            .map(|qs| qs.iter().map(|&xy| world.env.ray_through_pixel(xy).map(|(b, _)| b)).collect())
            .collect();
        let q = world.env.proprio();
        let action = plan.next(&mut world.ik);
        world.env.step(&action)?;
        world.task.update(&world.env);
        track_frames.push(TrackFrame { depth: image.depth.clone(), poses, hit_bodies });
        frames.push((image, q, action));
    }
    let success = world.task.success(&world.env);
    let sim_secs = t0.elapsed().as_secs_f64();
    let t1 = Instant::now();
    let mut path = None;
    if success || keep_failures {
        let meta = EpisodeMeta {
            format_version: FORMAT_VERSION,
            task: world.task.name.to_string(),
            labeled: !opts.actionless,
            joint_names: world.env.robot.actuated.clone(),
            control_rate_hz: CONTROL_HZ,
            camera: Some(cam.clone()),
            has_rgb: true,
            has_depth: true,
            has_proprio: !opts.actionless,
            dino_shape: None,
            track_grids: opts.grids.clone(),
            track_offsets: TRACK_OFFSETS.to_vec(),
            units: [
                (TOPIC_DEPTH, "m"),
                (TOPIC_PROPRIO, "rad (arms), m (grippers)"),
                (TOPIC_ACTION, "rad (arms), m (grippers)"),
            ]
            .into_iter()
            .map(|(k, v)| (k.to_string(), v.to_string()))
            .collect(),
        };
        std::fs::create_dir_all(dir).map_err(|e| crate::error::SimError::Io { path: dir.to_path_buf(), source: e })?;
        let file = dir.join(format!("{}_{seed:05}.mcap", world.task.name));
        let mut w = EpisodeWriter::create(&file, &meta)?;
        for (t, (image, q, action)) in frames.into_iter().enumerate() {
            let tracks = (0..opts.grids.len())
                .map(|g| tracks_for(&track_frames, &cam, opts.grids[g], g, t, &TRACK_OFFSETS))
                .collect();
            let as_f32 = |v: &[f64]| v.iter().map(|&x| x as f32).collect::<Vec<f32>>();
            w.write_frame(&Frame {
                rgb: Some(image.rgb),
                depth: Some(image.depth),
                proprio: (!opts.actionless).then(|| as_f32(&q)),
                action: (!opts.actionless).then(|| as_f32(&action)),
                dino: None,
                tracks,
            })?;
        }
        w.finish()?;
        path = Some(file);
    }
    let n = steps.max(1) as f64;
    Ok(Recorded {
        seed,
        success,
        frames: steps,
        sim_ms_per_frame: sim_secs * 1e3 / n,
        post_ms_per_frame: t1.elapsed().as_secs_f64() * 1e3 / n,
        path,
    })
}

/// A contact sheet of the expert's episode `seed`: `panels` frames evenly spaced from the
/// first to the last step, side by side. Returns (width, height, RGB bytes) and success.
pub fn contact_sheet(world: &mut World, seed: u64, panels: usize) -> Result<(usize, usize, Vec<u8>, bool)> {
    world.reset(seed)?;
    let mut plan = world.expert()?;
    let steps = plan.len().min(world.task.max_steps());
    let panels = panels.max(1);
    let picks: Vec<usize> = (0..panels).map(|k| k * steps.saturating_sub(1) / (panels - 1).max(1)).collect();
    let (w, h) = (world.env.camera.width, world.env.camera.height);
    let mut sheet = vec![0u8; panels * w * h * 3];
    for t in 0..steps {
        if let Some(p) = picks.iter().position(|&s| s == t) {
            let img = world.env.render()?;
            for y in 0..h {
                let dst = (y * panels * w + p * w) * 3;
                sheet[dst..dst + w * 3].copy_from_slice(&img.rgb[y * w * 3..(y + 1) * w * 3]);
            }
        }
        let a = plan.next(&mut world.ik);
        world.env.step(&a)?;
        world.task.update(&world.env);
    }
    Ok((panels * w, h, sheet, world.task.success(&world.env)))
}
