//! Scripted experts for the ALOHA tasks, following the waypoint plans of ACT's scripted
//! policies (facts: the meet point, approach heights, grasp and hand-over timings), driven
//! through this project's Jacobian IK on the joint-controlled scene instead of ACT's mocap
//! weld (which MuJoCo 3.x resolves differently from the 2.3.7 ACT pinned).
//!
//! A plan is a list of waypoints per arm: a step index, a tool-centre-point position, an
//! orientation and a gripper value (1 open), made at step 0 from the objects' poses and
//! interpolated linearly between waypoints (the quaternion componentwise, then
//! normalised, as ACT does). The tool centre is the point ACT's mocap bodies hold: 0.1347 m
//! ahead of `gripper_link` along its x axis and 0.002 m below; its orientation is the
//! mocap's composed with the arm's mounting (the right arm's base is turned half a turn).

use std::sync::Arc;

use mujoco_rs::prelude::*;

use crate::aloha::{AlohaEnv, Pose7};
use crate::error::{Result, SimError};
use crate::ik::dls_step;
use crate::math::{M3, V3, add, mat_vec, norm, orientation_error, scale, sub};

/// The tool centre in `gripper_link`'s frame.
pub const TCP_IN_GRIPPER: V3 = [0.1347, 0.0, -0.002];

/// A quaternion (w, x, y, z).
pub type Quat = [f64; 4];

const IDENTITY: Quat = [1.0, 0.0, 0.0, 0.0];

fn axis_angle(axis: V3, degrees: f64) -> Quat {
    let (s, c) = (degrees.to_radians() / 2.0).sin_cos();
    [c, axis[0] * s, axis[1] * s, axis[2] * s]
}

fn quat_mul(a: Quat, b: Quat) -> Quat {
    [
        a[0] * b[0] - a[1] * b[1] - a[2] * b[2] - a[3] * b[3],
        a[0] * b[1] + a[1] * b[0] + a[2] * b[3] - a[3] * b[2],
        a[0] * b[2] - a[1] * b[3] + a[2] * b[0] + a[3] * b[1],
        a[0] * b[3] + a[1] * b[2] - a[2] * b[1] + a[3] * b[0],
    ]
}

/// Row-major rotation matrix of a unit quaternion.
fn quat_to_mat(q: Quat) -> M3 {
    let [w, x, y, z] = q;
    [
        1.0 - 2.0 * (y * y + z * z),
        2.0 * (x * y - w * z),
        2.0 * (x * z + w * y),
        2.0 * (x * y + w * z),
        1.0 - 2.0 * (x * x + z * z),
        2.0 * (y * z - w * x),
        2.0 * (x * z - w * y),
        2.0 * (y * z + w * x),
        1.0 - 2.0 * (x * x + y * y),
    ]
}

/// One waypoint of one arm.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Waypoint {
    pub t: usize,
    pub xyz: V3,
    pub quat: Quat,
    pub gripper: f64,
}

/// Both arms' waypoints (left, right), each starting at step 0.
#[derive(Debug, Clone, PartialEq)]
pub struct Plan {
    pub left: Vec<Waypoint>,
    pub right: Vec<Waypoint>,
}

/// The mocap poses ACT starts from at the start pose (its end-effector scene's reset).
const INIT_LEFT: V3 = [-0.31718881 + 0.1, 0.5, 0.29525084];
const INIT_RIGHT: V3 = [0.31718881 - 0.1, 0.49999888, 0.29525084];

fn wp(t: usize, xyz: V3, quat: Quat, gripper: f64) -> Waypoint {
    Waypoint { t, xyz, quat, gripper }
}

/// ACT's transfer-cube plan for a cube at `cube`: the right arm picks it and brings it to
/// the meet point, the left arm takes it there.
pub fn transfer_cube_plan(cube: V3) -> Plan {
    let meet = [0.0, 0.5, 0.25];
    let pick = quat_mul(IDENTITY, axis_angle([0.0, 1.0, 0.0], -60.0));
    let meet_left = axis_angle([1.0, 0.0, 0.0], 90.0);
    let at = |base: V3, d: V3| add(base, d);
    Plan {
        left: vec![
            wp(0, INIT_LEFT, IDENTITY, 0.0),
            wp(100, at(meet, [-0.1, 0.0, -0.02]), meet_left, 1.0),
            wp(260, at(meet, [0.02, 0.0, -0.02]), meet_left, 1.0),
            wp(310, at(meet, [0.02, 0.0, -0.02]), meet_left, 0.0),
            wp(360, at(meet, [-0.1, 0.0, -0.02]), meet_left, 0.0),
            wp(400, at(meet, [-0.1, 0.0, -0.02]), meet_left, 0.0),
        ],
        right: vec![
            wp(0, INIT_RIGHT, IDENTITY, 0.0),
            wp(90, at(cube, [0.0, 0.0, 0.08]), pick, 1.0),
            wp(130, at(cube, [0.0, 0.0, -0.015]), pick, 1.0),
            wp(170, at(cube, [0.0, 0.0, -0.015]), pick, 0.0),
            wp(200, at(meet, [0.05, 0.0, 0.0]), pick, 0.0),
            wp(220, meet, pick, 0.0),
            wp(310, meet, pick, 1.0),
            wp(360, at(meet, [0.1, 0.0, 0.0]), pick, 1.0),
            wp(400, at(meet, [0.1, 0.0, 0.0]), pick, 1.0),
        ],
    }
}

/// How far from the meet point each hand ends in the insertion: ACT's plan stops at
/// 0.05 m, where the peg's end just reaches the pin (peg half-length 0.06 + pin half-length
/// 0.04 = 0.10 m between the objects' centres), so any slip in the grasps misses it.
const PUSH: f64 = 0.04;

/// ACT's insertion plan: each arm picks its object (left the socket, right the peg) and
/// both bring them together at the meet point, the right arm 7.15 mm higher.
pub fn insertion_plan(peg: V3, socket: V3) -> Plan {
    let meet = [0.0, 0.5, 0.15];
    let lift_right = 0.00715;
    let left_pick = quat_mul(IDENTITY, axis_angle([0.0, 1.0, 0.0], 60.0));
    let right_pick = quat_mul(IDENTITY, axis_angle([0.0, 1.0, 0.0], -60.0));
    let at = |base: V3, d: V3| add(base, d);
    Plan {
        left: vec![
            wp(0, INIT_LEFT, IDENTITY, 0.0),
            wp(120, at(socket, [0.0, 0.0, 0.08]), left_pick, 1.0),
            wp(170, at(socket, [0.0, 0.0, -0.03]), left_pick, 1.0),
            wp(220, at(socket, [0.0, 0.0, -0.03]), left_pick, 0.0),
            wp(285, at(meet, [-0.1, 0.0, 0.0]), left_pick, 0.0),
            wp(340, at(meet, [-0.05, 0.0, 0.0]), left_pick, 0.0),
            wp(380, at(meet, [-PUSH, 0.0, 0.0]), left_pick, 0.0),
            wp(400, at(meet, [-PUSH, 0.0, 0.0]), left_pick, 0.0),
        ],
        right: vec![
            wp(0, INIT_RIGHT, IDENTITY, 0.0),
            wp(120, at(peg, [0.0, 0.0, 0.08]), right_pick, 1.0),
            wp(170, at(peg, [0.0, 0.0, -0.03]), right_pick, 1.0),
            wp(220, at(peg, [0.0, 0.0, -0.03]), right_pick, 0.0),
            wp(285, at(meet, [0.1, 0.0, lift_right]), right_pick, 0.0),
            wp(340, at(meet, [0.05, 0.0, lift_right]), right_pick, 0.0),
            wp(380, at(meet, [PUSH, 0.0, lift_right]), right_pick, 0.0),
            wp(400, at(meet, [PUSH, 0.0, lift_right]), right_pick, 0.0),
        ],
    }
}

/// The plan's pose and gripper at step `t` (held after the last waypoint).
pub fn interpolate(wps: &[Waypoint], t: usize) -> (V3, Quat, f64) {
    let last = wps[wps.len() - 1];
    let Some(k) = wps.iter().position(|w| w.t > t) else { return (last.xyz, last.quat, last.gripper) };
    if k == 0 {
        return (wps[0].xyz, wps[0].quat, wps[0].gripper);
    }
    let (a, b) = (wps[k - 1], wps[k]);
    let f = (t - a.t) as f64 / (b.t - a.t) as f64;
    let xyz = add(a.xyz, scale(sub(b.xyz, a.xyz), f));
    let mut q = [0.0; 4];
    for i in 0..4 {
        q[i] = a.quat[i] + (b.quat[i] - a.quat[i]) * f;
    }
    let n = q.iter().map(|v| v * v).sum::<f64>().sqrt();
    (xyz, q.map(|v| v / n), a.gripper + (b.gripper - a.gripper) * f)
}

/// IK for the two ViperX arms on a scratch copy of the scene's data.
#[derive(Debug)]
pub struct AlohaIk {
    data: MjData<Arc<MjModel>>,
    /// Per arm (left, right): gripper_link body, qpos and dof addresses of the six joints,
    /// joint limits, and the arm's mounting rotation (the gripper's orientation relative to
    /// ACT's mocap frame).
    arms: [(usize, [usize; 6], [usize; 6], [(f64, f64); 6], Quat); 2],
}

impl AlohaIk {
    pub fn new(model: Arc<MjModel>) -> Result<Self> {
        let bad = |r: String| SimError::Scene { scene: "aloha ik".into(), reason: r };
        let mut arms = Vec::new();
        for (side, mount) in [("left", IDENTITY), ("right", axis_angle([0.0, 0.0, 1.0], 180.0))] {
            let body = model
                .name_to_id(MjtObjBase::mjOBJ_BODY, &format!("vx300s_{side}/gripper_link"))
                .ok_or_else(|| bad(format!("no body vx300s_{side}/gripper_link")))?;
            let (mut qpos, mut dof, mut limits) = ([0; 6], [0; 6], [(0.0, 0.0); 6]);
            for (k, j) in
                ["waist", "shoulder", "elbow", "forearm_roll", "wrist_angle", "wrist_rotate"].iter().enumerate()
            {
                let name = format!("vx300s_{side}/{j}");
                let id =
                    model.name_to_id(MjtObjBase::mjOBJ_JOINT, &name).ok_or_else(|| bad(format!("no joint {name}")))?;
                qpos[k] = model.jnt_qposadr()[id] as usize;
                dof[k] = model.jnt_dofadr()[id] as usize;
                let r = model.jnt_range()[id];
                limits[k] = (r[0], r[1]);
            }
            arms.push((body, qpos, dof, limits, mount));
        }
        let arms = [arms[0], arms[1]];
        Ok(Self { data: MjData::new(model), arms })
    }

    fn set(&mut self, q: &[f64; 12]) {
        for (a, arm) in self.arms.iter().enumerate() {
            for k in 0..6 {
                self.data.qpos_mut()[arm.1[k]] = q[6 * a + k];
            }
        }
        self.data.kinematics();
        self.data.com_pos();
    }

    /// The tool centre's world position and the gripper's rotation for arm `a` (0 left).
    pub fn tcp(&mut self, q: &[f64; 12], a: usize) -> (V3, M3) {
        self.set(q);
        self.tcp_now(a)
    }

    fn tcp_now(&self, a: usize) -> (V3, M3) {
        let body = self.arms[a].0;
        let (p, r) = (self.data.xpos()[body], self.data.xmat()[body]);
        (add(p, mat_vec(&r, TCP_IN_GRIPPER)), r)
    }

    /// Joints near `q` putting arm `a`'s tool centre at `xyz` with ACT's mocap orientation
    /// `quat`; returns the residual position error (m).
    pub fn solve(&mut self, q: &mut [f64; 12], a: usize, xyz: V3, quat: Quat) -> f64 {
        let (body, _, dof, limits, mount) = self.arms[a];
        let target = quat_to_mat(quat_mul(quat, mount));
        let nv = self.data.model().ffi().nv as usize;
        let mut residual = f64::INFINITY;
        for _ in 0..40 {
            self.set(q);
            let (x, r) = self.tcp_now(a);
            let ep = sub(xyz, x);
            let er = orientation_error(&r, &target);
            residual = norm(ep);
            if residual < 2e-4 && norm(er) < 2e-3 {
                break;
            }
            let (jp, jr) = self.data.jac(true, true, &x, body);
            let e = [ep[0], ep[1], ep[2], 0.25 * er[0], 0.25 * er[1], 0.25 * er[2]];
            let dq = dls_step(&jp, &jr, nv, &dof, &e, 0.25, 0.02, 0.2);
            for k in 0..6 {
                q[6 * a + k] = (q[6 * a + k] + dq[k]).clamp(limits[k].0, limits[k].1);
            }
        }
        residual
    }
}

/// A scripted expert: the plan made from the objects' poses at reset, each step's targets
/// through IK, as 14-D actions.
#[derive(Debug)]
pub struct AlohaExpert {
    plan: Plan,
    ik: AlohaIk,
    q: [f64; 12],
    /// Largest IK residual so far (m).
    pub worst_residual: f64,
}

impl AlohaExpert {
    /// The expert for `env`'s task with its objects at `objects` (what `reset` returned).
    pub fn new(env: &AlohaEnv, objects: &[Pose7]) -> Result<Self> {
        let xyz = |p: &Pose7| [p[0], p[1], p[2]];
        let plan = match env.task() {
            "aloha_insertion" => insertion_plan(xyz(&objects[0]), xyz(&objects[1])),
            _ => transfer_cube_plan(xyz(&objects[0])),
        };
        let mut q = [0.0; 12];
        q[..6].copy_from_slice(&crate::aloha::START_ARM);
        q[6..].copy_from_slice(&crate::aloha::START_ARM);
        Ok(Self { plan, ik: AlohaIk::new(env.scene.model.clone())?, q, worst_residual: 0.0 })
    }

    pub fn plan(&self) -> &Plan {
        &self.plan
    }

    /// The action at step `t`.
    pub fn act(&mut self, t: usize) -> [f64; 14] {
        let mut action = [0.0; 14];
        for (a, wps) in [&self.plan.left, &self.plan.right].into_iter().enumerate() {
            let (xyz, quat, g) = interpolate(wps, t);
            let r = self.ik.solve(&mut self.q, a, xyz, quat);
            self.worst_residual = self.worst_residual.max(r);
            action[7 * a..7 * a + 6].copy_from_slice(&self.q[6 * a..6 * a + 6]);
            action[7 * a + 6] = g;
        }
        action
    }
}

/// What one expert episode did.
#[derive(Debug, Clone, PartialEq)]
pub struct ExpertEpisode {
    /// The highest reward reached (4: solved).
    pub best: u8,
    /// The reward after the last step.
    pub last: u8,
    /// The first step at reward 4.
    pub solved_at: Option<usize>,
    /// Contact pairs at the end, by name.
    pub final_contacts: Vec<(String, String)>,
}

/// Runs the expert on `env` for `seed` over `steps` control steps.
pub fn run_expert_episode(env: &mut AlohaEnv, seed: u32, steps: usize) -> Result<ExpertEpisode> {
    let objects = env.reset(seed);
    let mut expert = AlohaExpert::new(env, &objects)?;
    let (mut best, mut last, mut solved_at) = (0, 0, None);
    for t in 0..steps {
        let a = expert.act(t);
        last = env.step(&a)?;
        best = best.max(last);
        if last == crate::aloha::MAX_REWARD && solved_at.is_none() {
            solved_at = Some(t);
        }
    }
    Ok(ExpertEpisode { best, last, solved_at, final_contacts: env.contact_pairs() })
}

/// Records the expert's episode `seed` on `env` (opened with a renderer) into
/// `dir/{task}_{seed:05}.mcap`: per control step the `top` camera's RGB and depth before
/// the step, the 14-D joint state and the action; written only when the expert solves it
/// (reward 4 reached). Returns the file, or None for a failed episode.
pub fn record_expert_episode(
    env: &mut AlohaEnv,
    seed: u32,
    dir: &std::path::Path,
) -> Result<Option<std::path::PathBuf>> {
    use modar_core::data::episode::{EpisodeMeta, EpisodeWriter, FORMAT_VERSION, Frame, TOPIC_DEPTH};
    let objects = env.reset(seed);
    let mut expert = AlohaExpert::new(env, &objects)?;
    let camera = env.top_camera()?;
    let meta = EpisodeMeta {
        format_version: FORMAT_VERSION,
        task: env.task().to_string(),
        labeled: true,
        joint_names: env.joint_names(),
        control_rate_hz: 1.0 / crate::aloha::DT,
        camera: Some(camera),
        has_rgb: true,
        has_depth: true,
        has_proprio: true,
        dino_shape: None,
        track_grids: Vec::new(),
        track_offsets: Vec::new(),
        units: [(TOPIC_DEPTH.to_string(), "m".to_string())].into(),
        rollout: None,
        takeover: None,
        source: None,
    };
    std::fs::create_dir_all(dir).map_err(|e| SimError::Io { path: dir.to_path_buf(), source: e })?;
    let path = dir.join(format!("{}_{seed:05}.mcap", env.task()));
    let mut writer = EpisodeWriter::create(&path, &meta)?;
    let mut best = 0;
    for t in 0..crate::aloha::EPISODE_STEPS {
        let (rgb, depth) = env.render_rgbd()?;
        let proprio = env.qpos().map(|v| v as f32).to_vec();
        let action = expert.act(t);
        writer.write_frame(&Frame {
            rgb: Some(rgb),
            depth: Some(depth),
            proprio: Some(proprio),
            action: Some(action.map(|v| v as f32).to_vec()),
            ..Default::default()
        })?;
        best = best.max(env.step(&action)?);
    }
    if best < crate::aloha::MAX_REWARD {
        return Ok(None); // the writer, dropped unfinished, removes its partial file
    }
    Ok(Some(writer.finish()?))
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    /// At the model's reference pose (all joints 0) the tool centre is where ACT's mocap
    /// bodies sit in its end-effector scene (0.095 / -0.095, 0.5, 0.425): the offset and
    /// the mounting rotation are right.
    #[test]
    fn the_tool_centre_is_actes_mocap_point() {
        let env = AlohaEnv::new("aloha_transfer_cube", None).unwrap();
        let mut ik = AlohaIk::new(env.scene.model.clone()).unwrap();
        let (l, rl) = ik.tcp(&[0.0; 12], 0);
        let (r, rr) = ik.tcp(&[0.0; 12], 1);
        for (got, want) in [(l, [0.095, 0.5, 0.425]), (r, [-0.095, 0.5, 0.425])] {
            assert!(norm(sub(got, want)) < 1e-3, "tcp {got:?}, mocap at {want:?}");
        }
        assert!(norm(orientation_error(&rl, &quat_to_mat(IDENTITY))) < 1e-9);
        assert!(
            norm(orientation_error(&rr, &quat_to_mat(axis_angle([0.0, 0.0, 1.0], 180.0)))) < 1e-4,
            "the MJCF turns the right base by 3.1416, not pi"
        );
    }

    /// A recorded expert episode reads back whole: 400 frames of the top camera at the
    /// asked size, depth in metres (the table about a metre below the camera), the joint
    /// state and actions under the MJCF's joint names; the camera's pose is the MJCF's.
    #[test]
    fn an_expert_episode_records_and_reads_back() {
        let dir = std::env::temp_dir().join(format!("modar-aloha-rec-{}", std::process::id()));
        let mut env = AlohaEnv::new("aloha_transfer_cube", Some((160, 120))).unwrap();
        let path = record_expert_episode(&mut env, 3, &dir).unwrap().expect("the expert solves seed 3");
        let ep = modar_core::data::episode::read_episode(&path).unwrap();
        assert_eq!(ep.frames.len(), crate::aloha::EPISODE_STEPS);
        let m = &ep.meta;
        assert_eq!((m.control_rate_hz, m.image_size()), (50.0, Some((120, 160))));
        assert_eq!(m.joint_names[0], "vx300s_left/waist");
        assert_eq!(m.joint_names[13], "vx300s_right/gripper");
        let cam = m.camera.as_ref().unwrap();
        // the MJCF's `top` camera: at (0, 0.6, 0.8) looking down at the table
        let w = &cam.world_from_camera;
        assert!((w[3] - 0.0).abs() < 1e-6 && (w[7] - 0.6).abs() < 1e-6 && (w[11] - 0.8).abs() < 1e-6, "{w:?}");
        assert!(w[10] < -0.9, "its optical axis (z) points down: {w:?}");
        let centre = ep.frames[0].depth.as_ref().unwrap()[60 * 160 + 80];
        assert!((centre - 0.8).abs() < 0.1, "depth at the image centre {centre} m: the table 0.8 m below");
        let a = ep.frames[100].action.as_ref().unwrap();
        assert!((0.0..=1.0).contains(&a[6]) && (0.0..=1.0).contains(&a[13]), "normalised grippers {a:?}");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn plans_interpolate_between_waypoints() {
        let p = transfer_cube_plan([0.1, 0.5, 0.05]);
        let (xyz, _, g) = interpolate(&p.right, 110);
        assert!((xyz[2] - (0.05 + 0.08 + (-0.015 - 0.08) * 0.5)).abs() < 1e-12 && (g - 1.0).abs() < 1e-12);
        assert_eq!(interpolate(&p.left, 1000).0, p.left.last().unwrap().xyz);
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod benchmark {
    use super::*;
    use crate::aloha::EPISODE_STEPS;

    /// The bar: at least 95 % on 50 seeds for transfer cube and 80 % for insertion
    /// (gym-aloha's seeds 0-49: the same initial conditions). The transfer is a real
    /// hand-over (the episode ends with the cube in the left gripper alone, off the table,
    /// the right fingers clear of it), since reward 4 alone can be reached without one.
    #[test]
    fn the_scripted_experts_solve_the_aloha_tasks() {
        for (task, need) in [("aloha_transfer_cube", 48), ("aloha_insertion", 40)] {
            let mut env = AlohaEnv::new(task, None).unwrap();
            let mut solved = 0;
            let mut failed = Vec::new();
            for seed in 0..50 {
                let ep = run_expert_episode(&mut env, seed, EPISODE_STEPS).unwrap();
                let handed_over = task != "aloha_transfer_cube"
                    || (ep.last == 4
                        && !ep.final_contacts.iter().any(|(a, b)| {
                            (a == "red_box" || b == "red_box")
                                && (a.starts_with("vx300s_right/") || b.starts_with("vx300s_right/"))
                        }));
                if ep.best == 4 && handed_over {
                    solved += 1;
                } else {
                    failed.push((seed, ep.best, ep.last));
                }
            }
            eprintln!("{task}: the scripted expert solves {solved}/50 (failed: {failed:?})");
            // MODAR_ALOHA_FRAMES=DIR: seed 0's top view at a few steps, to look at
            if let Ok(dir) = std::env::var("MODAR_ALOHA_FRAMES") {
                let mut env = AlohaEnv::new(task, Some((640, 480))).unwrap();
                let objects = env.reset(0);
                let mut expert = AlohaExpert::new(&env, &objects).unwrap();
                for t in 0..EPISODE_STEPS {
                    let r = env.step(&expert.act(t)).unwrap();
                    if [100, 200, 300, 399].contains(&t) {
                        let img = image::RgbImage::from_raw(640, 480, env.render().unwrap()).unwrap();
                        img.save(format!("{dir}/{task}_t{t}_r{r}.png")).unwrap();
                    }
                }
            }
            assert!(solved >= need, "{task}: {solved}/50 solved, at least {need} needed; failed {failed:?}");
        }
    }
}
