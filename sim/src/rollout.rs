//! Closed-loop rollouts: a policy sees the camera and joint positions, answers with an
//! action chunk (up to 16 steps), and is asked again when the chunk has run out.

use crate::env::{Action, CameraFrame};
use crate::error::{Result, SimError};
use crate::tasks::Plan;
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
}

/// Runs `policy` on episode `seed` of `world`'s task until the task's step limit.
pub fn rollout(world: &mut World, policy: &mut dyn Policy, seed: u64) -> Result<Outcome> {
    world.reset(seed)?;
    policy.reset(world)?;
    let max = world.task.max_steps();
    let mut step = 0;
    let mut closest = world.task.gap_m(&world.env).unwrap_or(f64::INFINITY);
    while step < max {
        let image = if policy.needs_image() { Some(world.env.render()?) } else { None };
        let input = PolicyInput { task: world.task.name, step, image: image.as_ref(), proprio: world.env.proprio() };
        let chunk = policy.act(world, &input)?;
        if chunk.is_empty() || chunk.len() > CHUNK {
            return Err(SimError::Policy(format!(
                "{} returned {} actions (1 to {CHUNK} expected)",
                policy.name(),
                chunk.len()
            )));
        }
        for a in chunk.iter().take(max - step) {
            world.env.step(a)?;
            world.task.update(&world.env);
            closest = closest.min(world.task.gap_m(&world.env).unwrap_or(f64::INFINITY));
            step += 1;
        }
    }
    Ok(Outcome { seed, success: world.task.success(&world.env), steps: step, closest_m: closest })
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
