//! Demonstrations: the scripted expert run in a task's world, each frame rendered and
//! tracked, written as one episode file in the project's MCAP format; rollouts of a
//! policy written the same way.

use std::path::{Path, PathBuf};
use std::time::Instant;

use modar_core::data::episode::{
    EpisodeMeta, EpisodeWriter, FORMAT_VERSION, Frame, RolloutMeta, TOPIC_ACTION, TOPIC_DEPTH, TOPIC_PROPRIO,
    TakeoverMeta,
};

use crate::env::{Action, CameraFrame};
use crate::error::{Result, SimError};
use crate::rollout::{Outcome, Policy, RolloutObserver, StepView};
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

/// One episode being captured frame by frame: camera images, joint positions, commands
/// (and a policy's chunks) plus what the ground-truth tracks need; written as one file.
#[derive(Debug)]
pub struct Capture {
    grids: Vec<[usize; 2]>,
    queries: Vec<Vec<[f64; 2]>>,
    frames: Vec<Frame>,
    track_frames: Vec<TrackFrame>,
}

impl Capture {
    /// A capture of `world`'s current episode with track query grids `grids`.
    pub fn new(world: &World, grids: &[[usize; 2]]) -> Self {
        let cam = &world.env.camera;
        let queries = grids.iter().map(|&g| query_pixels(g, cam.width, cam.height)).collect();
        Self { grids: grids.to_vec(), queries, frames: Vec::new(), track_frames: Vec::new() }
    }

    /// Adds the frame before `action` is executed: the rendered `image`, the joint
    /// positions `q` then, the command and (rollouts) the chunk predicted at this frame.
    pub fn frame(
        &mut self,
        world: &mut World,
        image: CameraFrame,
        q: &Action,
        action: &Action,
        plan: Option<Vec<f32>>,
    ) {
        let nbody = world.env.model.ffi().nbody as usize;
        let poses = (0..nbody).map(|b| world.env.body_pose(b)).collect();
        let hit_bodies = self
            .queries
            .iter()
            .map(|qs| qs.iter().map(|&xy| world.env.ray_through_pixel(xy).map(|(b, _)| b)).collect())
            .collect();
        self.track_frames.push(TrackFrame { depth: image.depth.clone(), poses, hit_bodies });
        let as_f32 = |v: &[f64]| v.iter().map(|&x| x as f32).collect::<Vec<f32>>();
        self.frames.push(Frame {
            rgb: Some(image.rgb),
            depth: Some(image.depth),
            proprio: Some(as_f32(q)),
            action: Some(as_f32(action)),
            dino: None,
            tracks: Vec::new(),
            plan,
        });
    }

    /// Frames captured so far.
    pub fn len(&self) -> usize {
        self.frames.len()
    }

    pub fn is_empty(&self) -> bool {
        self.frames.is_empty()
    }

    /// Writes the episode to `dir/{task}_{seed:05}.mcap` (atomically): the tracks of every
    /// frame are computed now that the whole episode is known. `actionless` leaves out
    /// proprio and actions; `source` says who drove it.
    pub fn write(self, world: &World, dir: &Path, actionless: bool, source: Source) -> Result<PathBuf> {
        let (rollout, takeover) = match source {
            Source::Expert => (None, None),
            Source::Rollout(r) => (Some(r), None),
            Source::Takeover(t) => (None, Some(t)),
        };
        let cam = world.env.camera.clone();
        let meta = EpisodeMeta {
            format_version: FORMAT_VERSION,
            task: world.task.name.to_string(),
            labeled: !actionless,
            joint_names: world.env.robot.actuated.clone(),
            control_rate_hz: CONTROL_HZ,
            camera: Some(cam.clone()),
            has_rgb: true,
            has_depth: true,
            has_proprio: !actionless,
            dino_shape: None,
            track_grids: self.grids.clone(),
            track_offsets: TRACK_OFFSETS.to_vec(),
            units: [
                (TOPIC_DEPTH, "m"),
                (TOPIC_PROPRIO, "rad (arms), m (grippers)"),
                (TOPIC_ACTION, "rad (arms), m (grippers)"),
            ]
            .into_iter()
            .map(|(k, v)| (k.to_string(), v.to_string()))
            .collect(),
            rollout,
            takeover,
            source: None,
        };
        std::fs::create_dir_all(dir).map_err(|e| crate::error::SimError::Io { path: dir.to_path_buf(), source: e })?;
        let file = dir.join(format!("{}_{:05}.mcap", world.task.name, world.seed));
        let mut w = EpisodeWriter::create(&file, &meta)?;
        for (t, mut frame) in self.frames.into_iter().enumerate() {
            frame.tracks = (0..self.grids.len())
                .map(|g| tracks_for(&self.track_frames, &cam, self.grids[g], g, t, &TRACK_OFFSETS))
                .collect();
            if actionless {
                (frame.proprio, frame.action) = (None, None);
            }
            w.write_frame(&frame)?;
        }
        Ok(w.finish()?)
    }
}

/// Who drove a captured episode.
#[derive(Debug, Clone)]
pub enum Source {
    /// The scripted expert from the first frame (a demonstration).
    Expert,
    /// A policy's closed-loop rollout (`modar sim eval --record`).
    Rollout(RolloutMeta),
    /// The scripted expert, from the state a policy left it (`modar sim record --takeover`).
    Takeover(TakeoverMeta),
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
    let plan = world.expert()?;
    record_plan(world, plan, dir, opts, keep_failures, Source::Expert)
}

/// Lets `policy` drive episode `seed` for its first `handover` control steps, then the
/// scripted expert replans from the state it left ([`crate::tasks::Task::replan`]) and
/// finishes; only the expert's part is recorded, as a demonstration that starts where the
/// policy was (its metadata names the policy and the handover step). When it succeeds (or
/// `keep_failures`) it is written to `dir/{task}_{seed}.mcap`. Demonstrations of recovering
/// from the states a policy actually reaches — a grasp closed on air, a cube pushed aside —
/// which the expert's own episodes never visit (the DAgger idea, with the expert executing
/// its labels so the recorded future frames follow from the recorded actions).
pub fn record_takeover(
    world: &mut World,
    policy: &mut dyn Policy,
    seed: u64,
    handover: usize,
    dir: &Path,
    opts: &RecordOptions,
    keep_failures: bool,
) -> Result<Recorded> {
    world.reset(seed)?;
    policy.reset(world)?;
    let mut step = 0;
    while step < handover {
        let image = if policy.needs_image() { Some(world.env.render()?) } else { None };
        let chunk = crate::rollout::ask(world, policy, step, image.as_ref())?;
        for a in chunk.iter().take(handover - step) {
            world.env.step(a)?;
            world.task.update(&world.env);
            step += 1;
        }
    }
    let meta = TakeoverMeta {
        policy: policy.name(),
        seed,
        handover_step: handover,
        policy_solved: world.task.success(&world.env),
    };
    let plan = world.task.replan(&world.env, world.env.target())?;
    record_plan(world, plan, dir, opts, keep_failures, Source::Takeover(meta))
}

/// Executes `plan` from the world's current state (up to the task's step limit), capturing
/// every frame, and writes the episode when it succeeds or `keep_failures`.
fn record_plan(
    world: &mut World,
    mut plan: crate::tasks::Plan,
    dir: &Path,
    opts: &RecordOptions,
    keep_failures: bool,
    source: Source,
) -> Result<Recorded> {
    let steps = plan.len().min(world.task.max_steps());
    let t0 = Instant::now();
    let mut capture = Capture::new(world, &opts.grids);
    for _ in 0..steps {
        let image = world.env.render()?;
        let q = world.env.proprio();
        let action = plan.next(&mut world.ik);
        capture.frame(world, image, &q, &action, None);
        world.env.step(&action)?;
        world.task.update(&world.env);
    }
    let success = world.task.success(&world.env);
    let sim_secs = t0.elapsed().as_secs_f64();
    let t1 = Instant::now();
    let path = if success || keep_failures { Some(capture.write(world, dir, opts.actionless, source)?) } else { None };
    let n = steps.max(1) as f64;
    Ok(Recorded {
        seed: world.seed,
        success,
        frames: steps,
        sim_ms_per_frame: sim_secs * 1e3 / n,
        post_ms_per_frame: t1.elapsed().as_secs_f64() * 1e3 / n,
        path,
    })
}

/// Writes every rollout it watches as an episode file (`modar sim eval --record DIR`): the
/// camera and joints of every step, the executed commands as actions, the policy's whole
/// chunk on each replanning frame, ground-truth tracks, and who drove it and how it ended.
#[derive(Debug)]
pub struct RolloutRecorder {
    dir: PathBuf,
    grids: Vec<[usize; 2]>,
    replan_every: usize,
    capture: Option<Capture>,
    plan: Option<Vec<f32>>,
    /// Files written so far.
    pub written: Vec<PathBuf>,
}

impl RolloutRecorder {
    pub fn new(dir: &Path, grids: &[[usize; 2]], replan_every: usize) -> Self {
        Self {
            dir: dir.to_path_buf(),
            grids: grids.to_vec(),
            replan_every,
            capture: None,
            plan: None,
            written: Vec::new(),
        }
    }
}

impl RolloutObserver for RolloutRecorder {
    fn needs_images(&self) -> bool {
        true
    }
    fn on_start(&mut self, world: &mut World) -> Result<()> {
        self.capture = Some(Capture::new(world, &self.grids));
        Ok(())
    }
    fn on_plan(&mut self, _world: &mut World, _step: usize, plan: &[Action]) -> Result<()> {
        self.plan = Some(plan.iter().flat_map(|a| a.iter().map(|&v| v as f32)).collect());
        Ok(())
    }
    fn on_step(&mut self, world: &mut World, s: &StepView) -> Result<()> {
        let capture = self.capture.as_mut().ok_or_else(|| SimError::Policy("rollout step before its start".into()))?;
        let image = s.image.ok_or_else(|| SimError::Render("the recorder needs every frame rendered".into()))?;
        capture.frame(world, image.clone(), &s.proprio, &s.action, self.plan.take());
        Ok(())
    }
    fn on_end(&mut self, world: &mut World, policy: &str, outcome: &Outcome) -> Result<()> {
        let capture = self.capture.take().ok_or_else(|| SimError::Policy("rollout end before its start".into()))?;
        let meta = RolloutMeta {
            policy: policy.to_string(),
            seed: outcome.seed,
            success: outcome.success,
            closest_m: outcome.closest_m,
            replan_every: self.replan_every,
        };
        self.written.push(capture.write(world, &self.dir, false, Source::Rollout(meta))?);
        Ok(())
    }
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
