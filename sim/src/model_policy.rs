//! A trained ModAR checkpoint as a closed-loop policy: each chunk is one inference
//! (every stream of the formulation, then the action chunk) on the live camera frame.

use std::path::Path;

use candle_core::Device;
use modar_core::Wam;
use modar_core::checkpoint::{Checkpoint, WeightSet};
use modar_core::data::live_observation;
use modar_core::sampling::{NoObserver, SampleOptions, sample};
use modar_core::stream::Stream;

use crate::env::Action;
use crate::error::{Result, SimError};
use crate::robot::ACTION_DIM;
use crate::rollout::{CHUNK, Policy, PolicyInput};
use crate::world::World;

/// A checkpoint driving the robot.
#[derive(Debug)]
pub struct ModelPolicy {
    model: Wam,
    task: u32,
    label: String,
    seed: u64,
    calls: u64,
    /// Actions executed from each chunk before the next inference.
    execute: usize,
    /// The last predicted chunk, whole.
    last: Vec<Action>,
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
        let label = format!("{} ({})", path.display(), model.config().objective.formulation.name());
        Ok(Self { model, task: id as u32, label, seed: 0, calls: 0, execute: CHUNK, last: Vec::new() })
    }

    /// Executes only the first `steps` actions (1 to [`CHUNK`]) of each predicted chunk
    /// before replanning (default: the whole chunk).
    pub fn replanning_every(mut self, steps: usize) -> Self {
        self.execute = steps.clamp(1, CHUNK);
        if self.execute != CHUNK {
            self.label = format!("{}, replan every {}", self.label, self.execute);
        }
        self
    }
}

impl Policy for ModelPolicy {
    fn name(&self) -> String {
        self.label.clone()
    }
    fn reset(&mut self, world: &World) -> Result<()> {
        self.seed = world.seed;
        self.calls = 0;
        Ok(())
    }
    fn act(&mut self, _world: &mut World, input: &PolicyInput) -> Result<Vec<Action>> {
        let image = input.image.ok_or_else(|| SimError::Policy("the model needs the camera image".into()))?;
        let cfg = &self.model.config().model;
        let q: Vec<f32> = input.proprio.iter().map(|&v| v as f32).collect();
        let size = (crate::scene::IMAGE_HEIGHT, crate::scene::IMAGE_WIDTH);
        let obs = live_observation(cfg, &image.rgb, &image.depth, size, Some(&q), self.task, &Device::Cpu)?;
        let opts = SampleOptions::from_config(&self.model, self.seed.wrapping_add(self.calls));
        self.calls += 1;
        let out = sample(&self.model, &obs, opts, &mut NoObserver)?;
        let a = out.streams.get(&Stream::Actions).ok_or_else(|| SimError::Policy("no action chunk sampled".into()))?;
        let rows = a.squeeze(0).and_then(|t| t.to_vec2::<f32>()).map_err(modar_core::ModarError::from)?;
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
    fn needs_image(&self) -> bool {
        true
    }
    fn plan(&self) -> Option<&[Action]> {
        Some(&self.last)
    }
}
