//! `modar sim eval --video DIR`: one MP4 per rollout, at the control rate. Each frame: the
//! camera the policy saw, scaled 2x, and beside it the rgb futures the policy predicted at
//! its last replanning (t+8, t+16 for the shipped models), captioned with the step they
//! were predicted at; the outcome is written over the last 1.5 s.

use std::path::{Path, PathBuf};

use modar_sim::SimError;
use modar_sim::aloha_eval::{AlohaObserver, AlohaOutcome};
use modar_sim::rollout::{Outcome, PredictedFrame, RolloutObserver, StepView};
use modar_sim::world::World;
use modar_views::pictures::Picture;
use modar_views::video::VideoWriter;

/// How much larger than the camera each panel is drawn.
const SCALE: usize = 2;
const GAP: usize = 8;
const HEADER: usize = 32;
const CAPTION: usize = 24;
const BACKGROUND: [u8; 3] = [24, 24, 28];
const TEXT: [u8; 3] = [235, 235, 235];
/// Seconds the outcome is shown for at the end.
const OUTCOME_SECS: f64 = 1.5;

/// The header's text scale: 2 where the line fits in `width` pixels, else 1.
fn fit(text: &str, width: usize) -> usize {
    if text.chars().count() * 16 + 2 * GAP <= width { 2 } else { 1 }
}

fn obs_err(e: impl std::fmt::Display) -> SimError {
    SimError::Observer(format!("writing the video: {e}"))
}

/// Writes the rollouts it watches as videos into a folder.
#[derive(Debug)]
pub struct RolloutVideo {
    dir: PathBuf,
    /// "" or `k_name/` (several checkpoints: one subfolder each).
    prefix: String,
    fps: f64,
    writer: Option<VideoWriter>,
    /// The task, seed and step limit of the episode being written.
    episode: (String, u64, usize),
    /// The last replanning's predicted frames, as pictures.
    futures: Vec<(usize, Picture)>,
    planned_at: usize,
    last: Option<Picture>,
    /// Every video finished so far.
    pub written: Vec<PathBuf>,
}

impl RolloutVideo {
    pub fn new(dir: &Path, prefix: &str, fps: f64) -> Self {
        Self {
            dir: dir.to_path_buf(),
            prefix: prefix.to_string(),
            fps,
            writer: None,
            episode: (String::new(), 0, 0),
            futures: Vec::new(),
            planned_at: 0,
            last: None,
            written: Vec::new(),
        }
    }

    /// One frame: `image` (the camera's RGB of `cam` = (width, height)), the predicted
    /// frames beside it.
    fn compose(&self, image: Option<&[u8]>, cam: (usize, usize), step: usize) -> Picture {
        let (pw, ph) = (cam.0 * SCALE, cam.1 * SCALE);
        let panels = 1 + self.futures.len();
        let width = panels * pw + (panels + 1) * GAP;
        let height = HEADER + ph + CAPTION + GAP;
        let mut c = Picture::filled(width, height, BACKGROUND);
        let (task, seed, max) = &self.episode;
        let header = format!("{task}  seed {seed}  step {step}/{max}");
        c.text(GAP, 8, &header, fit(&header, width), TEXT);
        let y = HEADER;
        match image {
            Some(rgb) => c.blit_rgb(cam, rgb, GAP, y, pw, ph),
            None => c.fill(GAP, y, pw, ph, [0, 0, 0]),
        }
        c.text(GAP, y + ph + 8, "camera", 1, TEXT);
        for (k, (ahead, p)) in self.futures.iter().enumerate() {
            let x = GAP + (k + 1) * (pw + GAP);
            c.blit(p, x, y, pw, ph);
            c.text(x, y + ph + 8, &format!("predicted t+{ahead} at step {}", self.planned_at), 1, TEXT);
        }
        c
    }
}

impl RolloutVideo {
    fn start(&mut self, task: &str, seed: u64, max_steps: usize) {
        self.episode = (task.to_string(), seed, max_steps);
        self.writer = None;
        self.futures.clear();
        self.last = None;
    }

    fn set_futures(&mut self, step: usize, frames: &[PredictedFrame]) {
        self.futures = frames
            .iter()
            .map(|f| (f.ahead, Picture { width: f.width, height: f.height, rgb: f.rgb.clone() }))
            .collect();
        self.planned_at = step;
    }

    /// Writes step `step`'s frame (`image` from a camera of `cam` = (width, height)).
    fn frame(&mut self, image: Option<&[u8]>, cam: (usize, usize), step: usize) -> modar_sim::Result<()> {
        let frame = self.compose(image, cam, step);
        if self.writer.is_none() {
            let (task, seed, _) = &self.episode;
            let path = self.dir.join(format!("{}{task}_{seed:07}.mp4", self.prefix));
            self.writer = Some(VideoWriter::create(&path, frame.width, frame.height, self.fps).map_err(obs_err)?);
        }
        let w = self.writer.as_mut().ok_or_else(|| obs_err("no writer"))?;
        if w.size() != (frame.width, frame.height) {
            // the policy's futures appeared or went: keep the first size, camera only
            return Err(obs_err(format!("{}: the frame size changed mid-episode", w.path().display())));
        }
        w.write(&frame).map_err(obs_err)?;
        self.last = Some(frame);
        Ok(())
    }

    /// Holds the last frame with the outcome `banner` over it, and closes the video.
    fn finish(&mut self, banner: &str, success: bool, policy: &str) -> modar_sim::Result<()> {
        let (Some(mut w), Some(mut last)) = (self.writer.take(), self.last.take()) else {
            return Ok(());
        };
        let color = if success { [30, 140, 60] } else { [170, 40, 40] };
        last.fill(0, 0, last.width, HEADER, color);
        let scale = fit(banner, last.width);
        let used = last.text(GAP, if scale == 2 { 8 } else { 12 }, banner, scale, TEXT);
        last.text(GAP + used + 16, 12, policy, 1, TEXT);
        let hold = (OUTCOME_SECS * self.fps).round().max(1.0) as usize;
        for _ in 0..hold {
            w.write(&last).map_err(obs_err)?;
        }
        let path = w.path().to_path_buf();
        w.finish().map_err(obs_err)?;
        self.written.push(path);
        Ok(())
    }
}

impl RolloutObserver for RolloutVideo {
    fn needs_images(&self) -> bool {
        true
    }
    fn on_start(&mut self, world: &mut World) -> modar_sim::Result<()> {
        self.start(world.task.name, world.seed, world.task.max_steps());
        Ok(())
    }
    fn wants_predicted_frames(&self) -> bool {
        true
    }
    fn on_predicted_frames(&mut self, step: usize, frames: &[PredictedFrame]) -> modar_sim::Result<()> {
        self.set_futures(step, frames);
        Ok(())
    }
    fn on_step(&mut self, world: &mut World, s: &StepView) -> modar_sim::Result<()> {
        let cam = (world.env.camera.width, world.env.camera.height);
        self.frame(s.image.map(|i| i.rgb.as_slice()), cam, s.step)
    }
    fn on_end(&mut self, _world: &mut World, policy: &str, o: &Outcome) -> modar_sim::Result<()> {
        let banner = if o.success {
            format!("SUCCESS in {} steps", o.steps)
        } else {
            format!("FAILED: closest {:.1} cm", 100.0 * o.closest_m)
        };
        self.finish(&banner, o.success, policy)
    }
}

/// ALOHA's rollouts: the `top` camera, the futures, and the reward stage reached.
impl AlohaObserver for RolloutVideo {
    fn begin(&mut self, task: &str, seed: u32) -> modar_sim::Result<()> {
        self.start(task, u64::from(seed), modar_sim::aloha::EPISODE_STEPS);
        Ok(())
    }
    fn planned(&mut self, step: usize, frames: &[PredictedFrame]) -> modar_sim::Result<()> {
        self.set_futures(step, frames);
        Ok(())
    }
    fn step(&mut self, step: usize, rgb: &[u8], size: (usize, usize), _reward: u8) -> modar_sim::Result<()> {
        self.frame(Some(rgb), size, step)
    }
    fn end(&mut self, policy: &str, o: &AlohaOutcome) -> modar_sim::Result<()> {
        let banner = match o.solved_at {
            Some(t) => format!("SUCCESS at step {t}"),
            None => format!("FAILED: reward stage {} of 4", o.best),
        };
        self.finish(&banner, o.success(), policy)
    }
}
