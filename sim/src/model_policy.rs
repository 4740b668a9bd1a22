//! A trained ModAR checkpoint as a closed-loop policy: each chunk is one inference
//! (every stream of the formulation, then the action chunk) on the live camera frame.

use std::path::Path;
use std::sync::Arc;

use candle_core::Device;
use modar_core::Wam;
use modar_core::checkpoint::{Checkpoint, WeightSet};
use modar_core::config::ActionConsensus;
use modar_core::data::{LiveFrame, live_observation};
use modar_core::dino::Dinov2;
use modar_core::dino::pca::DinoPca;
use modar_core::sampling::{NoObserver, SampleOptions, SampleRanks, sample_policy};
use modar_core::stream::{Modality, Stream};

use crate::env::Action;
use crate::error::{Result, SimError};
use crate::robot::ACTION_DIM;
use crate::rollout::{CHUNK, Policy, PolicyInput, PredictedFrame};
use crate::world::World;

/// DINO features of the live frames, for a model that observes DINO: the encoder (and
/// PCA basis) its training episodes were annotated with.
#[derive(Debug, Clone)]
pub struct LiveDino {
    pub encoder: Arc<Dinov2>,
    pub pca: Option<Arc<DinoPca>>,
    pub grid: [usize; 2],
}

/// A checkpoint driving the robot.
#[derive(Debug)]
pub struct ModelPolicy {
    dino: Option<LiveDino>,
    model: Wam,
    task: u32,
    /// The checkpoint and its formulation.
    label: String,
    seed: u64,
    calls: u64,
    /// Actions executed from each chunk before the next inference.
    execute: usize,
    /// Flow time finished streams are re-embedded at as context (default: the config's).
    context_tau: f64,
    /// Action chunks sampled per inference (independent noises, one batch) and how the
    /// executed one is made of them.
    action_samples: usize,
    consensus: ActionConsensus,
    /// The last predicted chunk, whole.
    last: Vec<Action>,
    /// The rgb futures `[J, 3, H, W]` of the last inference's first draw (when the model
    /// predicts rgb), turned into frames only when asked.
    futures: Option<candle_core::Tensor>,
    /// The scene camera the checkpoint's training episodes were recorded with (`None`
    /// for an ALOHA task: its `top` camera, checked by [`crate::aloha_eval`]).
    camera: Option<crate::scene::HeadCamera>,
    /// Those episodes' camera as the checkpoint stores it.
    trained_camera: Option<modar_core::data::episode::CameraInfo>,
    /// CPU ranks the action samples are split across (`None`: one batch on every core).
    ranks: Option<std::sync::Arc<SampleRanks>>,
}

impl ModelPolicy {
    /// Loads `path` (EMA weights) for `task`, which must be one the model was trained on.
    pub fn load(path: &Path, task: &str) -> Result<Self> {
        let ckpt = Checkpoint::load(path)?;
        let model = ckpt.model(WeightSet::Ema, path, &Device::Cpu)?;
        let id = ckpt.tasks.iter().position(|t| t == task).ok_or_else(|| {
            SimError::Policy(format!("{}: trained on tasks {:?}, not `{task}`", path.display(), ckpt.tasks))
        })?;
        if model.config().model.action_dim != ACTION_DIM {
            return Err(SimError::Policy(format!(
                "{}: the model's actions are not the robot's 14 joints",
                path.display()
            )));
        }
        // Checkpoints from before cameras were recorded were all trained on `head` episodes.
        let camera = match &ckpt.camera {
            _ if crate::aloha::is_task(task) => None,
            None => Some(crate::scene::HEAD_CAMERA),
            Some(info) => Some(crate::scene::HeadCamera::matching(info).ok_or_else(|| {
                SimError::Policy(format!(
                    "{}: trained on episodes from a camera that is none of the simulator's ({}); its \
                     policy cannot be evaluated here",
                    path.display(),
                    crate::scene::CAMERAS.iter().map(|c| c.name).collect::<Vec<_>>().join(", ")
                ))
            })?),
        };
        let label = format!("{} ({})", path.display(), model.config().objective.formulation.name());
        let context_tau = model.config().sampling.context_tau;
        let execute = model.config().sampling.replan_every.unwrap_or(CHUNK).clamp(1, CHUNK);
        let (action_samples, consensus) =
            (model.config().sampling.action_samples, model.config().sampling.action_consensus);
        Ok(Self {
            dino: None,
            model,
            task: id as u32,
            label,
            seed: 0,
            calls: 0,
            execute,
            context_tau,
            action_samples,
            consensus,
            last: Vec::new(),
            futures: None,
            camera,
            trained_camera: ckpt.camera.clone(),
            ranks: None,
        })
    }

    /// The scene camera to evaluate the policy through: the one its training episodes
    /// were recorded with (`None` for an ALOHA task).
    pub fn camera(&self) -> Option<crate::scene::HeadCamera> {
        self.camera
    }

    /// The camera of the checkpoint's training episodes (size and intrinsics), where the
    /// checkpoint records it.
    pub fn trained_camera(&self) -> Option<&modar_core::data::episode::CameraInfo> {
        self.trained_camera.as_ref()
    }

    /// Starts an episode: the sampling seed of each inference follows `seed`.
    pub fn begin_episode(&mut self, seed: u64) {
        self.seed = seed;
        self.calls = 0;
    }

    /// One inference on a live frame (RGB `[h, w, 3]` bytes and depth `[h, w]` metres of
    /// `size` (h, w)) and the joint state: the actions to execute before replanning.
    pub fn infer(&mut self, rgb: &[u8], depth: &[f32], size: (usize, usize), proprio: &[f64]) -> Result<Vec<Action>> {
        let cfg = &self.model.config().model;
        let q: Vec<f32> = proprio.iter().map(|&v| v as f32).collect();
        let dino = match (&self.dino, self.observes_dino()) {
            (Some(d), true) => {
                let f = d.encoder.encode_rgb(&[rgb], size.0, size.1, d.grid)?.remove(0);
                let f = match &d.pca {
                    Some(p) => p.project(&f)?,
                    None => f,
                };
                let c = f.len() / (d.grid[0] * d.grid[1]);
                Some((f, [c, d.grid[0], d.grid[1]]))
            }
            _ => None,
        };
        let live = LiveFrame {
            rgb,
            depth,
            size,
            depth_size: size,
            dino: dino.as_ref().map(|(f, shape)| (f.as_slice(), *shape)),
        };
        let obs = live_observation(cfg, &live, Some(&q), self.task, &Device::Cpu)?;
        let opts = SampleOptions {
            context_tau: self.context_tau,
            ..SampleOptions::from_config(&self.model, self.seed.wrapping_add(self.calls))
        };
        self.calls += 1;
        // k draws in one batch -> the executed chunk [T, D] (k = 1: the one draw, unchanged)
        let (chunk, sample) = sample_policy(
            &self.model,
            &obs,
            self.action_samples,
            self.consensus,
            opts,
            &mut NoObserver,
            self.ranks.as_deref(),
        )?;
        self.futures = sample
            .streams
            .get(&Stream::Modality(Modality::Rgb))
            .map(|rgb| rgb.get(0))
            .transpose()
            .map_err(modar_core::ModarError::from)?;
        let rows = chunk.to_vec2::<f32>().map_err(modar_core::ModarError::from)?;
        self.last = rows
            .iter()
            .map(|r| {
                let mut act = [0.0; ACTION_DIM];
                for (k, v) in r.iter().take(ACTION_DIM).enumerate() {
                    act[k] = *v as f64;
                }
                act
            })
            .collect();
        Ok(self.last.iter().take(self.execute).copied().collect())
    }

    /// The rgb futures of the last inference as frames (empty when the model predicts none).
    pub fn future_frames(&self) -> Result<Vec<PredictedFrame>> {
        match &self.futures {
            Some(rgb) => rgb_frames(rgb, &self.model.config().model.future_times),
            None => Ok(Vec::new()),
        }
    }

    /// Whether the model observes DINO features (and so needs [`Self::with_dino`]).
    pub fn observes_dino(&self) -> bool {
        self.model.config().model.observation.contains(&modar_core::Modality::Dino)
    }

    /// Computes DINO features of every live frame with `dino`.
    pub fn with_dino(mut self, dino: LiveDino) -> Self {
        self.dino = Some(dino);
        self
    }

    /// Splits each inference's action samples across `ranks` (the same draws, up to float
    /// rounding; faster for a small model on a few cores).
    pub fn with_cpu_ranks(mut self, ranks: std::sync::Arc<SampleRanks>) -> Self {
        self.ranks = Some(ranks);
        self
    }

    /// Executes only the first `steps` actions (1 to [`CHUNK`]) of each predicted chunk
    /// before replanning (default: the checkpoint's `sampling.replan_every`, else the
    /// whole chunk).
    pub fn replanning_every(mut self, steps: usize) -> Self {
        self.execute = steps.clamp(1, CHUNK);
        self
    }

    /// Actions executed from each chunk before the next inference.
    pub fn replan_every(&self) -> usize {
        self.execute
    }
}

impl ModelPolicy {
    /// Re-embeds each finished stream as context at flow time `tau` (1 = clean), mixed
    /// with fresh noise as the training's context copies are: context noise at inference.
    pub fn with_context_tau(mut self, tau: f64) -> Result<Self> {
        if !(0.0..=1.0).contains(&tau) {
            return Err(SimError::Policy(format!("context tau {tau} is not in [0, 1]")));
        }
        self.context_tau = tau;
        Ok(self)
    }

    /// Samples `k` action chunks per inference (the whole pipeline, every stream, with `k`
    /// independent initial noises in one batch) and executes their consensus (1 = one
    /// draw; default: the checkpoint's `sampling.action_samples`).
    pub fn with_action_samples(mut self, k: usize) -> Result<Self> {
        use modar_core::config::MAX_ACTION_SAMPLES;
        if !(1..=MAX_ACTION_SAMPLES).contains(&k) {
            return Err(SimError::Policy(format!("action samples {k} is not in 1..={MAX_ACTION_SAMPLES}")));
        }
        self.action_samples = k;
        Ok(self)
    }

    /// How the sampled chunks become the executed one (default: the checkpoint's
    /// `sampling.action_consensus`).
    pub fn with_action_consensus(mut self, how: ActionConsensus) -> Self {
        self.consensus = how;
        self
    }

    /// Action chunks sampled per inference.
    pub fn action_samples(&self) -> usize {
        self.action_samples
    }

    /// How they become the executed one.
    pub fn action_consensus(&self) -> ActionConsensus {
        self.consensus
    }

    /// The flow time finished streams are re-embedded at as context: the checkpoint's
    /// `sampling.context_tau` unless [`Self::with_context_tau`] changed it.
    pub fn context_tau(&self) -> f64 {
        self.context_tau
    }
}

impl Policy for ModelPolicy {
    fn name(&self) -> String {
        // what differs from one draw of the whole chunk at the checkpoint's context tau
        let mut name = self.label.clone();
        if self.context_tau != self.model.config().sampling.context_tau {
            name = format!("{name}, context tau {}", self.context_tau);
        }
        if self.execute != CHUNK {
            name = format!("{name}, replan every {}", self.execute);
        }
        if self.action_samples != 1 {
            name = format!("{name}, {} of {} samples", self.consensus.name(), self.action_samples);
        }
        name
    }
    fn reset(&mut self, world: &World) -> Result<()> {
        self.begin_episode(world.seed);
        Ok(())
    }
    fn act(&mut self, _world: &mut World, input: &PolicyInput) -> Result<Vec<Action>> {
        let image = input.image.ok_or_else(|| SimError::Policy("the model needs the camera image".into()))?;
        let size = (crate::scene::IMAGE_HEIGHT, crate::scene::IMAGE_WIDTH);
        self.infer(&image.rgb, &image.depth, size, &input.proprio)
    }
    fn needs_image(&self) -> bool {
        true
    }
    fn plan(&self) -> Option<&[Action]> {
        Some(&self.last)
    }
    fn predicted_frames(&self) -> Result<Vec<PredictedFrame>> {
        self.future_frames()
    }
}

/// rgb futures `[J, 3, H, W]` (values in [0, 1]) as 8-bit frames, one per future time.
fn rgb_frames(rgb: &candle_core::Tensor, future_times: &[usize]) -> Result<Vec<PredictedFrame>> {
    let (j, c, h, w) = rgb.dims4().map_err(modar_core::ModarError::from)?;
    let v = rgb.flatten_all().and_then(|t| t.to_vec1::<f32>()).map_err(modar_core::ModarError::from)?;
    let plane = h * w;
    let mut frames = Vec::new();
    for (f, &ahead) in future_times.iter().enumerate().take(j) {
        let at = f * c * plane;
        let mut rgb = Vec::with_capacity(plane * 3);
        for i in 0..plane {
            for ch in 0..3 {
                rgb.push((v[at + ch.min(c - 1) * plane + i].clamp(0.0, 1.0) * 255.0).round() as u8);
            }
        }
        frames.push(PredictedFrame { ahead, height: h, width: w, rgb });
    }
    Ok(frames)
}
