//! `modar sim eval`'s Rerun log: a rollout observer that hands every control step, replan
//! and outcome of the simulator to `modar_views::rollout_log::RolloutLog`.

use modar_sim::SimError;
use modar_sim::env::SolidShape;
use modar_sim::rollout::{Outcome, RolloutObserver, StepView};
use modar_sim::world::World;
use modar_views::robot::{Pose, Shape};
use modar_views::rollout_log::{RolloutLog, SceneSolid};

/// Logs the rollouts it watches.
#[derive(Debug)]
pub struct RolloutRerun<'a> {
    pub log: RolloutLog<'a>,
}

fn obs_err(e: impl std::fmt::Display) -> SimError {
    SimError::Observer(format!("logging to Rerun: {e}"))
}

fn as_f32(q: &[f64]) -> Vec<f32> {
    q.iter().map(|&v| v as f32).collect()
}

impl RolloutObserver for RolloutRerun<'_> {
    fn needs_images(&self) -> bool {
        true
    }
    fn on_start(&mut self, world: &mut World) -> modar_sim::Result<()> {
        self.log.start(world.task.name, world.seed).map_err(obs_err)
    }
    fn on_plan(&mut self, _world: &mut World, step: usize, plan: &[modar_sim::Action]) -> modar_sim::Result<()> {
        let rows: Vec<Vec<f32>> = plan.iter().map(|a| as_f32(a)).collect();
        self.log.plan(step, &rows).map_err(obs_err)
    }
    fn on_step(&mut self, world: &mut World, s: &StepView) -> modar_sim::Result<()> {
        let solids = world.env.solids();
        let named: Vec<SceneSolid> = solids
            .iter()
            .map(|o| SceneSolid {
                name: &o.name,
                shape: match o.shape {
                    SolidShape::Box(h) => Shape::Box(h.map(|v| v as f32)),
                    SolidShape::Cylinder { radius, half_length } => {
                        Shape::Cylinder { radius: radius as f32, length: 2.0 * half_length as f32 }
                    }
                    SolidShape::Sphere(r) => Shape::Sphere(r as f32),
                },
                pose: Pose { rot: o.rot, pos: o.pos },
                rgba: o.rgba.map(|c| (c.clamp(0.0, 1.0) * 255.0).round() as u8),
            })
            .collect();
        let cam = &world.env.camera;
        let gap = world.task.gap_m(&world.env);
        self.log
            .step(
                s.step,
                (cam.height, cam.width),
                s.image.map(|i| i.rgb.as_slice()),
                s.image.map(|i| i.depth.as_slice()),
                &as_f32(&s.proprio),
                &named,
                gap,
            )
            .map_err(obs_err)
    }
    fn on_end(&mut self, _world: &mut World, policy: &str, o: &Outcome) -> modar_sim::Result<()> {
        self.log.end(o.steps, o.success, o.closest_m, o.grasp.map(|g| (g.step, g.offset_m)), policy).map_err(obs_err)
    }
}
