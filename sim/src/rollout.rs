//! Closed-loop rollouts: a policy sees the camera and joint positions, answers with an
//! action chunk (up to 16 steps), and is asked again when the chunk has run out.

use crate::env::{Action, CameraFrame};
use crate::error::{Result, SimError};
use crate::tasks::{Layout, Plan};
use crate::world::World;

/// Replanning period: the action chunk length of the model.
pub const CHUNK: usize = 16;

/// What a policy sees.
#[derive(Debug)]
pub struct PolicyInput<'a> {
    pub task: &'a str,
    /// Control steps since the episode started.
    pub step: usize,
    /// The head camera, when the rollout renders.
    pub image: Option<&'a CameraFrame>,
    /// Joint positions in action order.
    pub proprio: Action,
}

/// Something that drives the robot.
pub trait Policy {
    fn name(&self) -> String;
    /// Called at the start of each episode (after the world was reset).
    fn reset(&mut self, world: &World) -> Result<()>;
    /// The next action chunk (1 to [`CHUNK`] actions). `world` gives scripted policies
    /// their privileged state; a learned policy uses `input` only.
    fn act(&mut self, world: &mut World, input: &PolicyInput) -> Result<Vec<Action>>;
    /// Whether `input.image` must be rendered.
    fn needs_image(&self) -> bool;
    /// The whole chunk the last `act` predicted, where it executes only a part of it (a
    /// learned policy replanning early); `None`: what `act` returned is the plan.
    fn plan(&self) -> Option<&[Action]> {
        None
    }
    /// The camera frames the last `act` predicted (a world-action model's rgb futures),
    /// made on request (only observers that show them ask); empty for a policy that
    /// predicts none.
    fn predicted_frames(&self) -> Result<Vec<PredictedFrame>> {
        Ok(Vec::new())
    }
}

/// A future camera frame a policy predicted when it planned: `ahead` control steps after
/// the observation, 8-bit RGB, row-major `[height, width, 3]`.
#[derive(Debug, Clone, PartialEq)]
pub struct PredictedFrame {
    pub ahead: usize,
    pub height: usize,
    pub width: usize,
    pub rgb: Vec<u8>,
}

/// One control step as an observer sees it, before `action` is executed.
#[derive(Debug)]
pub struct StepView<'a> {
    /// Control steps since the episode started.
    pub step: usize,
    /// The head camera (rendered when the policy or an observer needs it).
    pub image: Option<&'a CameraFrame>,
    /// Joint positions in action order.
    pub proprio: Action,
    /// The command about to be executed.
    pub action: Action,
}

/// Watches rollouts step by step (to record or log them); an error from any hook stops
/// the rollout with that error.
pub trait RolloutObserver {
    /// Whether every control step must render the camera, not only the policy's.
    fn needs_images(&self) -> bool {
        false
    }
    /// After the world was reset for an episode.
    fn on_start(&mut self, _world: &mut World) -> Result<()> {
        Ok(())
    }
    /// The policy replanned at control step `step`: its whole predicted chunk.
    fn on_plan(&mut self, _world: &mut World, _step: usize, _plan: &[Action]) -> Result<()> {
        Ok(())
    }
    /// Whether [`RolloutObserver::on_predicted_frames`] is wanted (the policy's frames are
    /// only made then).
    fn wants_predicted_frames(&self) -> bool {
        false
    }
    /// The frames the policy predicted when it replanned at `step` (after `on_plan`; only
    /// for policies that predict any, and observers that want them).
    fn on_predicted_frames(&mut self, _step: usize, _frames: &[PredictedFrame]) -> Result<()> {
        Ok(())
    }
    /// Before every control step.
    fn on_step(&mut self, world: &mut World, step: &StepView) -> Result<()>;
    /// After the last step, with the policy's name and the outcome.
    fn on_end(&mut self, _world: &mut World, _policy: &str, _outcome: &Outcome) -> Result<()> {
        Ok(())
    }
}

/// The scripted expert as a policy (privileged: it plans from the true object poses).
#[derive(Debug, Default)]
pub struct ExpertPolicy {
    plan: Option<Plan>,
}

impl Policy for ExpertPolicy {
    fn name(&self) -> String {
        "scripted expert".into()
    }
    fn reset(&mut self, world: &World) -> Result<()> {
        self.plan = Some(world.expert()?);
        Ok(())
    }
    fn act(&mut self, world: &mut World, _input: &PolicyInput) -> Result<Vec<Action>> {
        let plan = self.plan.as_mut().ok_or_else(|| SimError::Policy("act before reset".into()))?;
        Ok((0..CHUNK).map(|_| plan.next(&mut world.ik)).collect())
    }
    fn needs_image(&self) -> bool {
        false
    }
}

/// One rollout's outcome.
#[derive(Debug, Clone)]
pub struct Outcome {
    pub seed: u64,
    pub success: bool,
    pub steps: usize,
    /// Closest approach of the tool centre(s) to the task's object over the episode (m).
    pub closest_m: f64,
    /// Where the episode's objects started.
    pub layout: Option<Layout>,
    /// The first time the grasping arm's gripper was commanded closed after being open
    /// (lift, place_in_bin): where its tool centre was relative to the cube. `None` when it
    /// never closed on anything, or the task has no cube.
    pub grasp: Option<Grasp>,
}

/// The moment a rollout first commanded its gripper closed.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Grasp {
    /// The control step of the close command.
    pub step: usize,
    /// Tool centre minus cube centre (world frame, metres) just before that step ran: how
    /// far the grasp was aimed off the cube.
    pub offset_m: [f64; 3],
}

/// Runs `policy` on episode `seed` of `world`'s task until the task's step limit.
pub fn rollout(world: &mut World, policy: &mut dyn Policy, seed: u64) -> Result<Outcome> {
    rollout_observed(world, policy, seed, &mut [])
}

/// [`rollout`], with `observers` watching every step.
pub fn rollout_observed(
    world: &mut World,
    policy: &mut dyn Policy,
    seed: u64,
    observers: &mut [&mut dyn RolloutObserver],
) -> Result<Outcome> {
    world.reset(seed)?;
    policy.reset(world)?;
    for o in observers.iter_mut() {
        o.on_start(world)?;
    }
    let every_frame = observers.iter().any(|o| o.needs_images());
    let max = world.task.max_steps();
    let mut step = 0;
    let mut closest = world.task.gap_m(&world.env).unwrap_or(f64::INFINITY);
    let layout = world.task.layout().cloned();
    let (mut grasp, mut was_open) = (None, false);
    while step < max {
        let mut image = if policy.needs_image() || every_frame { Some(world.env.render()?) } else { None };
        let chunk = ask(world, policy, step, image.as_ref())?;
        if !observers.is_empty() {
            let plan = policy.plan().map(<[Action]>::to_vec).unwrap_or_else(|| chunk.clone());
            let frames = if observers.iter().any(|o| o.wants_predicted_frames()) {
                policy.predicted_frames()?
            } else {
                Vec::new()
            };
            for o in observers.iter_mut() {
                o.on_plan(world, step, &plan)?;
                if !frames.is_empty() && o.wants_predicted_frames() {
                    o.on_predicted_frames(step, &frames)?;
                }
            }
        }
        for (k, a) in chunk.iter().take(max - step).enumerate() {
            if !observers.is_empty() {
                if k > 0 && every_frame {
                    image = Some(world.env.render()?);
                }
                let view = StepView { step, image: image.as_ref(), proprio: world.env.proprio(), action: *a };
                for o in observers.iter_mut() {
                    o.on_step(world, &view)?;
                }
            }
            let closing = world.task.commands_grasp(a);
            if closing && was_open && grasp.is_none() {
                grasp = world.task.grasp_offset(&world.env).map(|offset_m| Grasp { step, offset_m });
            }
            was_open = !closing;
            world.env.step(a)?;
            world.task.update(&world.env);
            closest = closest.min(world.task.gap_m(&world.env).unwrap_or(f64::INFINITY));
            step += 1;
        }
    }
    let outcome =
        Outcome { seed, success: world.task.success(&world.env), steps: step, closest_m: closest, layout, grasp };
    let name = policy.name();
    for o in observers.iter_mut() {
        o.on_end(world, &name, &outcome)?;
    }
    Ok(outcome)
}

/// Asks `policy` for its next chunk at control step `step` (seeing `image` when rendered),
/// refusing an empty or over-long one.
pub(crate) fn ask(
    world: &mut World,
    policy: &mut dyn Policy,
    step: usize,
    image: Option<&CameraFrame>,
) -> Result<Vec<Action>> {
    let input = PolicyInput { task: world.task.name, step, image, proprio: world.env.proprio() };
    let chunk = policy.act(world, &input)?;
    if chunk.is_empty() || chunk.len() > CHUNK {
        return Err(SimError::Policy(format!(
            "{} returned {} actions (1 to {CHUNK} expected)",
            policy.name(),
            chunk.len()
        )));
    }
    Ok(chunk)
}

/// The 95 % Wilson score interval (z = 1.96) of a success rate of `successes` out of
/// `trials`: unlike the normal approximation it stays inside [0, 1] and is not empty
/// at 0 or `trials` successes. `(0, 1)` for no trials.
pub fn wilson_interval(successes: usize, trials: usize) -> (f64, f64) {
    if trials == 0 {
        return (0.0, 1.0);
    }
    let z = 1.959_963_984_540_054_f64;
    let n = trials as f64;
    let p = successes.min(trials) as f64 / n;
    let denom = 1.0 + z * z / n;
    let centre = (p + z * z / (2.0 * n)) / denom;
    let half = z * (p * (1.0 - p) / n + z * z / (4.0 * n * n)).sqrt() / denom;
    ((centre - half).max(0.0), (centre + half).min(1.0))
}

#[cfg(test)]
mod tests {
    use super::wilson_interval;

    fn close(a: (f64, f64), b: (f64, f64)) -> bool {
        (a.0 - b.0).abs() < 5e-4 && (a.1 - b.1).abs() < 5e-4
    }

    #[test]
    fn wilson_intervals_match_published_values() {
        // Reference values of the Wilson score interval at 95 %.
        assert!(close(wilson_interval(0, 20), (0.0, 0.1611)), "{:?}", wilson_interval(0, 20));
        assert!(close(wilson_interval(10, 20), (0.2993, 0.7007)), "{:?}", wilson_interval(10, 20));
        assert!(close(wilson_interval(20, 20), (0.8389, 1.0)), "{:?}", wilson_interval(20, 20));
        assert!(close(wilson_interval(40, 50), (0.6696, 0.8876)), "{:?}", wilson_interval(40, 50));
        assert_eq!(wilson_interval(0, 0), (0.0, 1.0));
    }
}
