//! A task's scene ready to run: environment, task state and IK, reset by seed.

use std::path::Path;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::env::{Action, SimEnv};
use crate::error::Result;
use crate::ik::{Arm, Ik};
use crate::robot::RobotDescription;
use crate::scene::{HEAD_CAMERA, HeadCamera, scene_xml_with_camera};
use crate::tasks::{GRIPPER_OPEN, Plan, Task, home_targets};

/// Arm-joint noise (radians) added to the home pose at every reset.
const HOME_NOISE_RAD: f64 = 0.04;

/// A task's simulated world.
#[derive(Debug)]
pub struct World {
    pub env: SimEnv,
    pub task: Task,
    pub ik: Ik,
    pub home: Action,
    /// Seed of the current episode.
    pub seed: u64,
}

impl World {
    /// Builds the scene of `task` with the robot of `urdf`; `render` opens the camera.
    pub fn new(task: &str, urdf: &Path, render: bool) -> Result<Self> {
        Self::with_camera(task, urdf, render, &HEAD_CAMERA)
    }

    /// [`World::new`] seen through `camera`.
    pub fn with_camera(task: &str, urdf: &Path, render: bool, camera: &HeadCamera) -> Result<Self> {
        let task = Task::by_name(task)?;
        let robot = RobotDescription::load(urdf)?;
        let xml = scene_xml_with_camera(task.name, &robot, &task.objects_xml(), camera)?;
        let limits = robot.limits();
        let actuated = robot.actuated.clone();
        let env = SimEnv::with_camera(&xml, task.name, robot, render, camera)?;
        let mut ik = Ik::new(env.model.clone(), &actuated, &limits)?;
        // Home: tool-down poses solved from a bent-elbow seed.
        let mut home = [0.0, 0.3, 1.3, 0.0, 1.2, 0.0, GRIPPER_OPEN, 0.0, 0.3, 1.3, 0.0, 1.2, 0.0, GRIPPER_OPEN];
        for (arm, (pos, rot)) in Arm::BOTH.into_iter().zip(home_targets()) {
            let (q, _) = ik.solve(&home, arm, pos, &rot);
            home[arm.offset()..arm.offset() + 6].copy_from_slice(&q[arm.offset()..arm.offset() + 6]);
        }
        Ok(Self { env, task, ik, home, seed: 0 })
    }

    /// Starts episode `seed`: the robot near home, objects at a layout drawn from the seed.
    pub fn reset(&mut self, seed: u64) -> Result<()> {
        self.seed = seed;
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x7a5c_0000_0000_0001);
        let mut q = self.home;
        for arm in Arm::BOTH {
            for k in 0..6 {
                q[arm.offset() + k] += rng.random_range(-HOME_NOISE_RAD..HOME_NOISE_RAD);
            }
        }
        self.env.reset_to(&q);
        let layout = self.task.sample_layout(&mut rng);
        self.task.apply(&mut self.env, layout)?;
        // Let objects settle on the table before the episode starts.
        for _ in 0..3 {
            self.env.step(&q)?;
        }
        Ok(())
    }

    /// The scripted expert's plan from the current state.
    pub fn expert(&self) -> Result<Plan> {
        self.task.expert(self.env.target())
    }
}
