//! The ALOHA bimanual simulation scene (two ViperX 300s arms, the benchmark of ACT and
//! LeRobot's evaluation): gym-aloha 0.1.5's MJCF files and STL meshes, unchanged, which
//! `scripts/setup-aloha` unpacks into `.aloha/` (Apache-2.0; the licence travels with them).
//! This module finds and loads them and reads from the MJCF what the tasks need: the
//! actuated joints (their names come from the MJCF, not from this code) and the cameras.
//! [`AlohaEnv`] runs a task as gym-aloha does (its `tasks/sim.py`, `utils.py` and
//! `constants.py` 0.1.5, matched as facts): 50 Hz control over the scene's 2 ms physics
//! step, the 14-D action with normalised grippers, the start pose, the initial conditions
//! drawn for a seed exactly as numpy's `RandomState(seed)` draws them, the four
//! contact-based reward stages, success at reward 4.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use mujoco_rs::prelude::*;
use mujoco_rs::renderer::MjRenderer;

use crate::error::{Result, SimError};

/// The ALOHA tasks and their scene files.
pub const SCENES: [(&str, &str); 2] = [
    ("aloha_transfer_cube", "bimanual_viperx_transfer_cube.xml"),
    ("aloha_insertion", "bimanual_viperx_insertion.xml"),
];

/// Whether `task` is one of ALOHA's (`aloha_transfer_cube`, `aloha_insertion`).
pub fn is_task(task: &str) -> bool {
    SCENES.iter().any(|(t, _)| *t == task)
}

/// Where the scene's files are: `MODAR_ALOHA_ASSETS`, else `<repo>/.aloha/assets`.
pub fn assets_dir() -> PathBuf {
    std::env::var_os("MODAR_ALOHA_ASSETS")
        .map(PathBuf::from)
        .unwrap_or_else(|| Path::new(env!("MODAR_ROOT")).join(".aloha/assets"))
}

/// One ALOHA scene, compiled.
#[derive(Debug)]
pub struct AlohaScene {
    pub task: &'static str,
    pub path: PathBuf,
    pub model: Arc<MjModel>,
    /// The position actuators in the MJCF's order (6 per arm plus 2 finger slides each).
    pub actuators: Vec<String>,
    /// The joint each actuator drives.
    pub actuated_joints: Vec<String>,
    pub cameras: Vec<String>,
}

fn err(task: &str, reason: impl std::fmt::Display) -> SimError {
    SimError::Scene { scene: task.to_string(), reason: reason.to_string() }
}

/// Loads the scene of `task` (`aloha_transfer_cube` or `aloha_insertion`).
pub fn load(task: &str) -> Result<AlohaScene> {
    let (name, file) = SCENES.iter().find(|(t, _)| *t == task).copied().ok_or_else(|| SimError::UnknownTask {
        name: task.to_string(),
        known: SCENES.iter().map(|s| s.0).collect::<Vec<_>>().join(", "),
    })?;
    let path = assets_dir().join(file);
    if !path.exists() {
        return Err(err(
            name,
            format!(
                "{} is missing: the ALOHA scene is installed by scripts/setup-aloha (scripts/setup runs it)",
                path.display()
            ),
        ));
    }
    let model = Arc::new(MjModel::from_xml(&path).map_err(|e| err(name, format!("{}: {e}", path.display())))?);
    let names = |kind: MjtObjBase, n: usize| -> Vec<String> {
        (0..n).map(|i| model.id_to_name(kind, i).unwrap_or_default().to_string()).collect()
    };
    let m = model.ffi();
    let actuators = names(MjtObjBase::mjOBJ_ACTUATOR, m.nu as usize);
    let cameras = names(MjtObjBase::mjOBJ_CAMERA, m.ncam as usize);
    let actuated_joints = model
        .actuator_trnid()
        .iter()
        .map(|t| model.id_to_name(MjtObjBase::mjOBJ_JOINT, t[0].max(0) as usize).unwrap_or_default().to_string())
        .collect();
    Ok(AlohaScene { task: name, path, model, actuators, actuated_joints, cameras })
}

/// Control period: 50 Hz (gym-aloha's `DT`), ten 2 ms physics steps.
pub const DT: f64 = 0.02;
/// Episode length of ACT's and LeRobot's evaluation (gym-aloha registers 300).
pub const EPISODE_STEPS: usize = 400;
/// Both arms' start pose (waist, shoulder, elbow, forearm roll, wrist angle, wrist rotate).
pub const START_ARM: [f64; 6] = [0.0, -0.96, 1.16, 0.0, -0.3, 0.0];
/// The fingers' start position (the left finger; the right one mirrored).
pub const START_FINGER: f64 = 0.02239;
/// Finger positions of the normalised gripper's 0 (closed) and 1 (open).
pub const GRIPPER_CLOSED: f64 = 0.01844;
pub const GRIPPER_OPEN: f64 = 0.05800;
/// The reward at which an episode counts as solved.
pub const MAX_REWARD: u8 = 4;

/// The finger position of normalised gripper value `g`.
pub fn finger_of(g: f64) -> f64 {
    GRIPPER_CLOSED + g * (GRIPPER_OPEN - GRIPPER_CLOSED)
}

/// The normalised gripper value of finger position `x`.
pub fn gripper_of(x: f64) -> f64 {
    (x - GRIPPER_CLOSED) / (GRIPPER_OPEN - GRIPPER_CLOSED)
}

/// numpy's legacy `RandomState(seed)`: MT19937 seeded by `init_genrand`, doubles from two
/// 32-bit draws (53 bits), `uniform(lo, hi) = lo + (hi - lo) * random_sample()`.
#[derive(Debug)]
pub struct NumpyRandomState(rand_mt::Mt);

impl NumpyRandomState {
    pub fn new(seed: u32) -> Self {
        Self(rand_mt::Mt::new(seed))
    }

    pub fn random_sample(&mut self) -> f64 {
        let a = (self.0.next_u32() >> 5) as f64;
        let b = (self.0.next_u32() >> 6) as f64;
        (a * 67_108_864.0 + b) / 9_007_199_254_740_992.0
    }

    /// One draw per range, in order, as `rng.uniform(ranges[:, 0], ranges[:, 1])`.
    pub fn uniform(&mut self, ranges: &[(f64, f64)]) -> Vec<f64> {
        ranges.iter().map(|&(lo, hi)| lo + (hi - lo) * self.random_sample()).collect()
    }
}

/// A free body's pose: position and quaternion (w, x, y, z), as MuJoCo's qpos holds it.
pub type Pose7 = [f64; 7];

fn pose(position: &[f64]) -> Pose7 {
    [position[0], position[1], position[2], 1.0, 0.0, 0.0, 0.0]
}

/// The cube's pose for `seed` (gym-aloha's `sample_box_pose`).
pub fn sample_box_pose(seed: u32) -> Pose7 {
    pose(&NumpyRandomState::new(seed).uniform(&[(0.0, 0.2), (0.4, 0.6), (0.05, 0.05)]))
}

/// The peg's and the socket's poses for `seed` (gym-aloha's `sample_insertion_pose`: one
/// generator, the peg drawn first).
pub fn sample_insertion_pose(seed: u32) -> (Pose7, Pose7) {
    let mut r = NumpyRandomState::new(seed);
    let peg = pose(&r.uniform(&[(0.1, 0.2), (0.4, 0.6), (0.05, 0.05)]));
    let socket = pose(&r.uniform(&[(-0.2, -0.1), (0.4, 0.6), (0.05, 0.05)]));
    (peg, socket)
}

/// An ALOHA task running: reset to a seed's initial conditions, stepped at 50 Hz with
/// 14-D actions, rewarded by contacts.
pub struct AlohaEnv {
    pub scene: AlohaScene,
    pub data: MjData<Arc<MjModel>>,
    /// Geom ids by name, for the reward's contact pairs.
    geoms: std::collections::HashMap<String, usize>,
    renderer: Option<(MjRenderer, usize, usize)>,
    /// The `top` camera's id.
    top: Option<usize>,
}

impl std::fmt::Debug for AlohaEnv {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("AlohaEnv").field("task", &self.scene.task).finish()
    }
}

/// The actuators' order in both scenes: per arm 6 joints then 2 finger slides, left first.
const ARM_JOINTS: [&str; 6] = ["waist", "shoulder", "elbow", "forearm_roll", "wrist_angle", "wrist_rotate"];

impl AlohaEnv {
    /// Loads `task`'s scene; `render` = Some((width, height)) opens a renderer on `top`.
    pub fn new(task: &str, render: Option<(usize, usize)>) -> Result<Self> {
        let scene = load(task)?;
        // gym-aloha writes qpos[:16] and ctrl[:16] in this order: check the MJCF agrees
        let mut expected = Vec::new();
        for side in ["left", "right"] {
            expected.extend(ARM_JOINTS.iter().map(|j| format!("vx300s_{side}/{j}")));
            expected.push(format!("vx300s_{side}/left_finger"));
            expected.push(format!("vx300s_{side}/right_finger"));
        }
        if scene.actuated_joints != expected {
            return Err(err(scene.task, format!("actuators drive {:?}, expected {expected:?}", scene.actuated_joints)));
        }
        let model = scene.model.clone();
        let mut geoms = std::collections::HashMap::new();
        for g in 0..model.ffi().ngeom as usize {
            if let Some(name) = model.id_to_name(MjtObjBase::mjOBJ_GEOM, g) {
                geoms.insert(name.to_string(), g);
            }
        }
        let renderer = match render {
            None => None,
            Some((w, h)) => {
                let cam = model
                    .name_to_id(MjtObjBase::mjOBJ_CAMERA, "top")
                    .ok_or_else(|| err(scene.task, "no camera `top`"))?;
                Some((crate::env::rgbd_renderer(&model, cam, w, h)?, w, h))
            }
        };
        let top = model.name_to_id(MjtObjBase::mjOBJ_CAMERA, "top");
        let data = MjData::new(model);
        Ok(Self { scene, data, geoms, renderer, top })
    }

    pub fn task(&self) -> &'static str {
        self.scene.task
    }

    /// Resets to the start pose with the objects of `seed` (the poses gym-aloha's
    /// `reset(seed=seed)` draws); returns the objects' poses.
    pub fn reset(&mut self, seed: u32) -> Vec<Pose7> {
        let objects = match self.scene.task {
            "aloha_insertion" => {
                let (peg, socket) = sample_insertion_pose(seed);
                vec![peg, socket]
            }
            _ => vec![sample_box_pose(seed)],
        };
        self.reset_to(&objects);
        objects
    }

    /// Resets to the start pose with the objects (the cube; or the peg, then the socket)
    /// at `objects`.
    pub fn reset_to(&mut self, objects: &[Pose7]) {
        self.data.reset();
        let mut start = Vec::with_capacity(16);
        for _ in 0..2 {
            start.extend_from_slice(&START_ARM);
            start.extend_from_slice(&[START_FINGER, -START_FINGER]);
        }
        let nq = self.scene.model.ffi().nq as usize;
        self.data.qpos_mut()[..16].copy_from_slice(&start);
        self.data.ctrl_mut()[..16].copy_from_slice(&start);
        let first = nq - 7 * objects.len();
        for (k, p) in objects.iter().enumerate() {
            self.data.qpos_mut()[first + 7 * k..first + 7 * (k + 1)].copy_from_slice(p);
        }
        self.data.forward();
    }

    /// One control step: the 14-D action (per arm 6 joint angles and the normalised
    /// gripper, 1 open) held for ten physics steps; the reward after it.
    pub fn step(&mut self, action: &[f64; 14]) -> Result<u8> {
        if action.iter().any(|v| !v.is_finite()) {
            return Err(SimError::Policy(format!("non-finite action {action:?}")));
        }
        let mut ctrl = [0.0; 16];
        for (a, c) in [(0usize, 0usize), (7, 8)] {
            ctrl[c..c + 6].copy_from_slice(&action[a..a + 6]);
            let p = finger_of(action[a + 6]);
            ctrl[c + 6] = p;
            ctrl[c + 7] = -p;
        }
        self.data.ctrl_mut()[..16].copy_from_slice(&ctrl);
        let substeps = (DT / self.scene.model.opt().timestep).round() as usize;
        for _ in 0..substeps {
            self.data.step();
        }
        Ok(self.reward())
    }

    /// The 14-D joint state as gym-aloha's `agent_pos`: arm joints, grippers normalised
    /// from the left finger's position.
    pub fn qpos(&self) -> [f64; 14] {
        let q = self.data.qpos();
        let mut out = [0.0; 14];
        for (a, o) in [(0usize, 0usize), (8, 7)] {
            out[o..o + 6].copy_from_slice(&q[a..a + 6]);
            out[o + 6] = gripper_of(q[a + 6]);
        }
        out
    }

    /// The geom pairs in contact now, by name (each pair in MuJoCo's order).
    pub fn contact_pairs(&self) -> Vec<(String, String)> {
        let name = |g: i32| {
            self.scene.model.id_to_name(MjtObjBase::mjOBJ_GEOM, g.max(0) as usize).unwrap_or_default().to_string()
        };
        self.data.contact().iter().map(|c| (name(c.geom1), name(c.geom2))).collect()
    }

    /// gym-aloha's reward: 0-4 from the contact pairs (either order of a pair counts).
    pub fn reward(&self) -> u8 {
        let pairs = self.contact_pairs();
        let touch = |a: &str, b: &str| pairs.iter().any(|(x, y)| (x == a && y == b) || (x == b && y == a));
        let right_finger = "vx300s_right/10_right_gripper_finger";
        let left_finger = "vx300s_left/10_left_gripper_finger";
        if self.scene.task == "aloha_insertion" {
            let sockets = ["socket-1", "socket-2", "socket-3", "socket-4"];
            let right = touch("red_peg", right_finger);
            let left = sockets.iter().any(|s| touch(s, left_finger));
            let peg_table = touch("red_peg", "table");
            let socket_table = sockets.iter().any(|s| touch(s, "table"));
            let peg_socket = sockets.iter().any(|s| touch("red_peg", s));
            let mut r = 0;
            if left && right {
                r = 1;
            }
            if left && right && !peg_table && !socket_table {
                r = 2;
            }
            if peg_socket && !peg_table && !socket_table {
                r = 3;
            }
            if touch("red_peg", "pin") {
                r = 4;
            }
            r
        } else {
            let right = touch("red_box", right_finger);
            let left = touch("red_box", left_finger);
            let table = touch("red_box", "table");
            let mut r = 0;
            if right {
                r = 1;
            }
            if right && !table {
                r = 2;
            }
            if left {
                r = 3;
            }
            if left && !table {
                r = 4;
            }
            r
        }
    }

    /// World position of geom `name` (its centre).
    pub fn geom_position(&self, name: &str) -> Result<[f64; 3]> {
        let g = *self.geoms.get(name).ok_or_else(|| err(self.scene.task, format!("no geom `{name}`")))?;
        let p = &self.data.geom_xpos()[g];
        Ok([p[0], p[1], p[2]])
    }

    /// The renderer's (width, height), when opened with one.
    pub fn render_size(&self) -> Option<(usize, usize)> {
        self.renderer.as_ref().map(|(_, w, h)| (*w, *h))
    }

    /// The `top` camera's RGB, `[height, width, 3]`.
    pub fn render(&mut self) -> Result<Vec<u8>> {
        Ok(self.render_rgbd()?.0)
    }

    /// The `top` camera's RGB `[height, width, 3]` and depth `[height, width]` (metres).
    pub fn render_rgbd(&mut self) -> Result<(Vec<u8>, Vec<f32>)> {
        let (r, _, _) = self.renderer.as_mut().ok_or_else(|| SimError::Render("opened without a renderer".into()))?;
        r.sync_data(&mut self.data).map_err(|e| SimError::Render(e.to_string()))?;
        r.render().map_err(|e| SimError::Render(e.to_string()))?;
        let rgb = r.rgb_flat().ok_or_else(|| SimError::Render("no RGB buffer".into()))?.to_vec();
        let depth = r.depth_flat().ok_or_else(|| SimError::Render("no depth buffer".into()))?.to_vec();
        Ok((rgb, depth))
    }

    /// The `top` camera in the episode format's convention (pinhole from its fovy; x
    /// right, y down, z forward), at the renderer's size.
    pub fn top_camera(&self) -> Result<modar_core::data::episode::CameraInfo> {
        let (_, w, h) = self.renderer.as_ref().ok_or_else(|| SimError::Render("opened without a renderer".into()))?;
        let cam = self.top.ok_or_else(|| err(self.scene.task, "no camera `top`"))?;
        let fovy = self.scene.model.cam_fovy()[cam];
        let fy = (*h as f64 / 2.0) / (fovy.to_radians() / 2.0).tan();
        let p = self.data.cam_xpos()[cam];
        let m = self.data.cam_xmat()[cam];
        // MuJoCo's camera looks along -z with y up: OpenCV's axes are (x, -y, -z)
        let world_from_camera =
            [m[0], -m[1], -m[2], p[0], m[3], -m[4], -m[5], p[1], m[6], -m[7], -m[8], p[2], 0.0, 0.0, 0.0, 1.0];
        Ok(modar_core::data::episode::CameraInfo {
            width: *w,
            height: *h,
            fx: fy,
            fy,
            cx: *w as f64 / 2.0,
            cy: *h as f64 / 2.0,
            world_from_camera,
        })
    }

    /// Names of the 14 action dimensions: the MJCF's arm joints, and each arm's normalised
    /// gripper.
    pub fn joint_names(&self) -> Vec<String> {
        let mut names = Vec::new();
        for side in ["left", "right"] {
            names.extend(ARM_JOINTS.iter().map(|j| format!("vx300s_{side}/{j}")));
            names.push(format!("vx300s_{side}/gripper"));
        }
        names
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    /// The scene as gym-aloha ships it, compiled by the project's MuJoCo (3.17): the sizes
    /// measured when planning, both arms' joints, the top camera.
    #[test]
    fn both_scenes_load_with_the_robot_and_cameras_of_the_benchmark() {
        if !assets_dir().join(SCENES[0].1).exists() {
            panic!("{} is missing: scripts/setup (which scripts/test runs) installs it", assets_dir().display());
        }
        for (task, nq) in [("aloha_transfer_cube", 23), ("aloha_insertion", 30)] {
            let s = load(task).unwrap();
            assert_eq!(s.model.ffi().nq, nq, "{task}");
            assert_eq!(s.actuators.len(), 16, "{task}: 6 joints and 2 finger slides per arm");
            for side in ["left", "right"] {
                for j in ["waist", "shoulder", "elbow", "forearm_roll", "wrist_angle", "wrist_rotate"] {
                    let name = format!("vx300s_{side}/{j}");
                    assert!(
                        s.actuated_joints.contains(&name),
                        "{task}: no actuator drives {name}: {:?}",
                        s.actuated_joints
                    );
                }
            }
            assert!(s.cameras.iter().any(|c| c == "top"), "{task}: cameras {:?}", s.cameras);
        }
        assert!(load("aloha_stack").unwrap_err().to_string().contains("aloha_transfer_cube, aloha_insertion"));
    }

    /// numpy's draws (values printed by numpy 2.x: `RandomState(0).uniform(...)` etc.), so a
    /// seed here gives gym-aloha's initial conditions for the same seed.
    #[test]
    fn initial_conditions_are_numpys_for_the_same_seed() {
        let b = sample_box_pose(0);
        assert_eq!(b[..3], [0.10976270078546496, 0.5430378732744838, 0.05]);
        assert_eq!(b[3..], [1.0, 0.0, 0.0, 0.0]);
        let (peg, socket) = sample_insertion_pose(7);
        assert_eq!(peg[..3], [0.10763082893739573, 0.555983758448023, 0.05]);
        assert_eq!(socket[..3], [-0.12765348221690587, 0.5955979023993205, 0.05]);
        assert_eq!(NumpyRandomState::new(u32::MAX).random_sample(), 0.0976320289940138);
    }

    #[test]
    fn gripper_values_map_to_finger_positions_and_back() {
        assert_eq!(finger_of(0.0), GRIPPER_CLOSED);
        assert!((finger_of(1.0) - GRIPPER_OPEN).abs() < 1e-12);
        assert!((gripper_of(finger_of(0.3)) - 0.3).abs() < 1e-12);
    }

    /// The reset holds gym-aloha's start; the arms hold a commanded pose and the fingers
    /// open and close; the reward stages fire on their contacts (an object placed on a
    /// finger in the air, on the table, on the pin).
    #[test]
    fn the_environment_resets_steps_and_rewards_like_gym_aloha() {
        let mut env = AlohaEnv::new("aloha_transfer_cube", None).unwrap();
        let objects = env.reset(0);
        let nq = env.scene.model.ffi().nq as usize;
        assert_eq!(env.data.qpos()[nq - 7..nq - 4], objects[0][..3]);
        let q = env.qpos();
        assert_eq!(q[..6], START_ARM);
        assert!((q[6] - gripper_of(START_FINGER)).abs() < 1e-12);
        assert_eq!(env.reward(), 0, "the cube rests on the table: {:?}", env.contact_pairs());
        // hold the start pose with the grippers open for 1 s: the arms stay, the fingers open
        let mut open = [0.0; 14];
        open[..6].copy_from_slice(&START_ARM);
        open[7..13].copy_from_slice(&START_ARM);
        open[6] = 1.0;
        open[13] = 1.0;
        for _ in 0..50 {
            env.step(&open).unwrap();
        }
        let q = env.qpos();
        assert!(q[6] > 0.9 && q[13] > 0.9, "open grippers: {q:?}");
        for (k, want) in START_ARM.iter().enumerate() {
            assert!((q[k] - want).abs() < 0.05, "left joint {k} drifted to {}", q[k]);
        }
        assert!(env.step(&[f64::NAN; 14]).is_err());
        // the cube on the right finger in the air: lifted (2); on the left finger: transferred (4)
        for (finger, other, want) in [
            ("vx300s_right/10_right_gripper_finger", "vx300s_right/10_left_gripper_finger", 2),
            ("vx300s_left/10_left_gripper_finger", "vx300s_left/10_right_gripper_finger", 4),
        ] {
            env.reset(0);
            let (p, o) = (env.geom_position(finger).unwrap(), env.geom_position(other).unwrap());
            // the finger meshes' origins sit near the opposite finger: the cube goes as far
            // again beyond this finger's origin, touching this finger only
            let c: Vec<f64> = (0..3).map(|k| 2.0 * p[k] - o[k]).collect();
            env.reset_to(&[[c[0], c[1], c[2], 1.0, 0.0, 0.0, 0.0]]);
            let pairs = env.contact_pairs();
            assert_eq!(env.reward(), want, "cube at {finger}: {pairs:?}");
            // gym-aloha tests ordered pairs, the object first: MuJoCo 3.17 orders them so too
            assert!(pairs.iter().any(|(a, b)| a == "red_box" && b == finger), "{pairs:?}");
        }
        let mut env = AlohaEnv::new("aloha_insertion", None).unwrap();
        let objects = env.reset(7);
        assert_eq!(env.reward(), 0);
        let pin = env.geom_position("pin").unwrap();
        env.reset_to(&[[pin[0], pin[1], pin[2], 1.0, 0.0, 0.0, 0.0], objects[1]]);
        assert_eq!(env.reward(), MAX_REWARD, "the peg on the pin: {:?}", env.contact_pairs());
    }

    /// The `top` camera at gym-aloha's 640x480 sees the red cube where the seed put it:
    /// red pixels appear, and move right in the image when the cube does (+x).
    #[test]
    fn the_top_camera_sees_the_cube_move_with_the_seed() {
        let mut env = AlohaEnv::new("aloha_transfer_cube", Some((640, 480))).unwrap();
        let mut centres = Vec::new();
        for x in [0.0, 0.2] {
            env.reset_to(&[[x, 0.5, 0.05, 1.0, 0.0, 0.0, 0.0]]);
            let rgb = env.render().unwrap();
            assert_eq!(rgb.len(), 640 * 480 * 3);
            let red: Vec<usize> =
                (0..640 * 480).filter(|&i| rgb[3 * i] > 150 && rgb[3 * i + 1] < 60 && rgb[3 * i + 2] < 60).collect();
            assert!(red.len() > 100, "the cube at x = {x} shows {} red pixels", red.len());
            centres.push(red.iter().map(|i| (i % 640) as f64).sum::<f64>() / red.len() as f64);
            if let Ok(dir) = std::env::var("MODAR_ALOHA_FRAMES") {
                let img = image::RgbImage::from_raw(640, 480, rgb).unwrap();
                img.save(format!("{dir}/top_x{x}.png")).unwrap();
            }
        }
        assert!(centres[1] > centres[0] + 30.0, "the cube moved +0.2 m in x: image columns {centres:?}");
    }
}
