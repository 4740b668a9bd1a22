//! Closed-loop evaluation on ALOHA's tasks, run as ACT's and LeRobot's evaluations run
//! it: from the initial conditions gym-aloha draws for a seed, [`EPISODE_STEPS`] control
//! steps at 50 Hz, an episode solved when the reward reaches [`MAX_REWARD`] at any step.
//! A checkpoint sees what its training episodes recorded (the `top` camera's RGB and depth
//! at their size, the 14-D joint state) and replans every `sampling.replan_every` steps.

use crate::aloha::{AlohaEnv, EPISODE_STEPS, MAX_REWARD};
use crate::aloha_expert::AlohaExpert;
use crate::error::{Result, SimError};
use crate::model_policy::ModelPolicy;

/// What drives ALOHA's arms.
#[derive(Debug)]
pub enum AlohaPolicy {
    /// The scripted expert (privileged object poses).
    Expert,
    /// A trained checkpoint.
    Model(Box<ModelPolicy>),
}

impl AlohaPolicy {
    pub fn name(&self) -> String {
        match self {
            Self::Expert => "scripted expert".into(),
            Self::Model(m) => crate::rollout::Policy::name(m.as_ref()),
        }
    }
}

/// The environment a checkpoint is evaluated in: `task` rendered by the ALOHA `top` camera
/// at the size of the episodes it was trained on. Refused, naming the checkpoint, where
/// they came from another camera.
pub fn env_for(policy: &ModelPolicy, checkpoint: &std::path::Path, task: &str) -> Result<AlohaEnv> {
    let info = policy.trained_camera().ok_or_else(|| {
        SimError::Policy(format!(
            "{}: the checkpoint records no camera; ALOHA evaluation needs a model trained on `modar sim record --task {task}` episodes",
            checkpoint.display()
        ))
    })?;
    let mut env = AlohaEnv::new(task, Some((info.width, info.height)))?;
    env.reset(0);
    let top = env.top_camera()?;
    let same_pose = top.world_from_camera.iter().zip(&info.world_from_camera).all(|(a, b)| (a - b).abs() < 1e-6);
    if !same_pose || (top.fy - info.fy).abs() > 1e-6 * top.fy {
        return Err(SimError::Policy(format!(
            "{}: trained on episodes from a camera that is not {task}'s `top` camera at {}x{}",
            checkpoint.display(),
            info.height,
            info.width
        )));
    }
    Ok(env)
}

/// One evaluated episode.
#[derive(Debug, Clone, PartialEq)]
pub struct AlohaOutcome {
    pub seed: u32,
    /// The objects' initial poses (x y z, qw qx qy qz): the cube; or the peg, then the socket.
    pub objects: Vec<crate::aloha::Pose7>,
    /// The highest reward reached (gym-aloha's stages 0-4).
    pub best: u8,
    /// The first step at the maximum reward.
    pub solved_at: Option<usize>,
    /// Inferences the policy made (0 for the expert).
    pub inferences: usize,
}

impl AlohaOutcome {
    pub fn success(&self) -> bool {
        self.best >= MAX_REWARD
    }
}

/// Each control step as it is shown to a watcher (a rollout video): the `top` camera's
/// RGB before the step (`size` = (width, height)), the reward after it, and the frames a
/// model predicted when it replanned.
pub trait AlohaObserver {
    fn begin(&mut self, task: &str, seed: u32) -> Result<()>;
    fn planned(&mut self, _step: usize, _frames: &[crate::rollout::PredictedFrame]) -> Result<()> {
        Ok(())
    }
    fn step(&mut self, step: usize, rgb: &[u8], size: (usize, usize), reward: u8) -> Result<()>;
    fn end(&mut self, policy: &str, outcome: &AlohaOutcome) -> Result<()>;
}

/// Runs `policy` on `env` (opened with a renderer at the policy's camera size; any size for
/// the expert without an observer) from `seed`'s initial conditions for `steps` steps.
pub fn rollout_aloha(
    env: &mut AlohaEnv,
    policy: &mut AlohaPolicy,
    seed: u32,
    steps: usize,
    mut observer: Option<&mut dyn AlohaObserver>,
) -> Result<AlohaOutcome> {
    let objects = env.reset(seed);
    let mut expert = match policy {
        AlohaPolicy::Expert => Some(AlohaExpert::new(env, &objects)?),
        AlohaPolicy::Model(m) => {
            m.begin_episode(u64::from(seed));
            None
        }
    };
    if let Some(o) = observer.as_deref_mut() {
        o.begin(env.task(), seed)?;
    }
    let mut queue = std::collections::VecDeque::new();
    let (mut best, mut solved_at, mut inferences) = (0, None, 0);
    for t in 0..steps {
        let replans = matches!(policy, AlohaPolicy::Model(_)) && queue.is_empty();
        let frame = if replans || observer.is_some() { Some(env.render_rgbd()?) } else { None };
        let action = match (&mut *policy, expert.as_mut()) {
            (_, Some(e)) => e.act(t),
            (AlohaPolicy::Model(m), None) => {
                if queue.is_empty() {
                    let (rgb, depth) = frame.as_ref().ok_or_else(|| SimError::Render("no frame".into()))?;
                    let (w, h) =
                        env.render_size().ok_or_else(|| SimError::Render("opened without a renderer".into()))?;
                    queue.extend(m.infer(rgb, depth, (h, w), &env.qpos())?);
                    inferences += 1;
                    if let Some(o) = observer.as_deref_mut() {
                        o.planned(t, &m.future_frames()?)?;
                    }
                }
                queue.pop_front().ok_or_else(|| SimError::Policy("the policy answered no actions".into()))?
            }
            (AlohaPolicy::Expert, None) => unreachable!("the expert is made above"),
        };
        let reward = env.step(&action)?;
        best = best.max(reward);
        if reward >= MAX_REWARD && solved_at.is_none() {
            solved_at = Some(t);
        }
        if let (Some(o), Some((rgb, _)), Some(size)) = (observer.as_deref_mut(), &frame, env.render_size()) {
            o.step(t, rgb, size, reward)?;
        }
    }
    let outcome = AlohaOutcome { seed, objects, best, solved_at, inferences };
    if let Some(o) = observer {
        o.end(&policy.name(), &outcome)?;
    }
    Ok(outcome)
}

/// [`rollout_aloha`] over the 400 steps of ACT's and LeRobot's evaluations.
pub fn evaluate_episode(
    env: &mut AlohaEnv,
    policy: &mut AlohaPolicy,
    seed: u32,
    observer: Option<&mut dyn AlohaObserver>,
) -> Result<AlohaOutcome> {
    rollout_aloha(env, policy, seed, EPISODE_STEPS, observer)
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    struct Count {
        frames: usize,
        rewards: Vec<u8>,
        ended: Option<AlohaOutcome>,
    }

    impl AlohaObserver for Count {
        fn begin(&mut self, task: &str, seed: u32) -> Result<()> {
            assert_eq!((task, seed), ("aloha_transfer_cube", 4));
            Ok(())
        }
        fn step(&mut self, _step: usize, rgb: &[u8], size: (usize, usize), reward: u8) -> Result<()> {
            assert_eq!((rgb.len(), size), (64 * 48 * 3, (64, 48)));
            self.frames += 1;
            self.rewards.push(reward);
            Ok(())
        }
        fn end(&mut self, policy: &str, outcome: &AlohaOutcome) -> Result<()> {
            assert_eq!(policy, "scripted expert");
            self.ended = Some(outcome.clone());
            Ok(())
        }
    }

    /// The evaluation loop reproduces the expert's own run (same seed, same reward
    /// stages and first solved step), and a watcher sees every step's frame and reward.
    #[test]
    fn the_evaluation_loop_scores_the_expert_as_its_own_run_does() {
        if !crate::aloha::assets_dir().join(crate::aloha::SCENES[0].1).exists() {
            eprintln!("skipped: no ALOHA assets (scripts/setup fetches them)");
            return;
        }
        let mut env = AlohaEnv::new("aloha_transfer_cube", Some((64, 48))).unwrap();
        let own = crate::aloha_expert::run_expert_episode(&mut env, 4, EPISODE_STEPS).unwrap();
        let mut watch = Count { frames: 0, rewards: Vec::new(), ended: None };
        let o = evaluate_episode(&mut env, &mut AlohaPolicy::Expert, 4, Some(&mut watch)).unwrap();
        assert_eq!((o.best, o.solved_at), (own.best, own.solved_at));
        assert!(o.success() && o.inferences == 0);
        assert_eq!(watch.frames, EPISODE_STEPS);
        assert_eq!(watch.rewards.iter().max().copied(), Some(MAX_REWARD));
        assert_eq!(watch.ended, Some(o));
    }
}
