//! Closed-loop rollouts as Rerun recordings (`modar sim eval --save/--spawn/--connect`):
//! one entity root per episode, `rollouts/{task}_{seed}` (`rollouts/{k}_{checkpoint}/...`
//! for several policies), on the `sim_step` timeline
//! (control steps since the episode started).
//!
//! Entities under the root: `camera/rgb`, `camera/depth` (what the policy saw);
//! `scene/robot/{link}` (the URDF robot posed by the measured joints, as `modar inspect`
//! draws it), `scene/objects/{body}/{geom}` (table and task objects at their simulated
//! poses), `scene/plan/{left,right}` (at every replan: the tool centre paths of the
//! predicted chunk, by forward kinematics), `scene/trail` (where the tool centres went);
//! `joints/measured/{joint}` and `joints/plan/{joint}` (the chunk as future joint curves,
//! from the step it was predicted at); `gap_cm` (tool centre to object); `outcome` (a text
//! document at the last step: success, closest approach, policy).

use modar_core::data::episode::joint_name;
use rerun::RecordingStream;

use crate::error::{Result, ViewError};
use crate::rerun_log::{log_robot_geometry, log_robot_pose, log_shape};
use crate::robot::{Pose, RobotModel, Shape};

/// Timeline of control steps within one rollout.
pub const SIM_STEP: &str = "sim_step";

/// Colours of the two arms' paths: left, right.
const ARM_COLORS: [[u8; 4]; 2] = [[255, 140, 40, 255], [60, 200, 255, 255]];

fn rr_err(e: impl std::fmt::Display) -> ViewError {
    ViewError::Rerun(e.to_string())
}

/// The entity root of episode `seed` of `task`; `prefix` ("" or ending in `/`) tells
/// several policies apart in one recording.
pub fn rollout_root(prefix: &str, task: &str, seed: u64) -> String {
    format!("rollouts/{prefix}{task}_{seed:05}")
}

/// A scene object to draw: its shape in its own frame and its world pose now.
#[derive(Debug, Clone)]
pub struct SceneSolid<'a> {
    /// Unique within the scene (e.g. `cube/31`).
    pub name: &'a str,
    pub shape: Shape,
    pub pose: Pose,
    pub rgba: [u8; 4],
}

/// Logs rollouts of one policy on one robot into a recording.
#[derive(Debug)]
pub struct RolloutLog<'a> {
    rec: &'a RecordingStream,
    robot: &'a RobotModel,
    /// Tool-centre links, left then right (absent links are skipped).
    tcp: [String; 2],
    prefix: String,
    root: String,
    /// Objects whose shapes were logged in this episode.
    shaped: Vec<String>,
    trail: [Vec<[f32; 3]>; 2],
}

impl<'a> RolloutLog<'a> {
    /// `prefix`: see [`rollout_root`].
    pub fn new(rec: &'a RecordingStream, robot: &'a RobotModel, prefix: &str) -> Self {
        Self {
            rec,
            robot,
            tcp: ["left_tcp".into(), "right_tcp".into()],
            prefix: prefix.to_string(),
            root: String::new(),
            shaped: Vec::new(),
            trail: [Vec::new(), Vec::new()],
        }
    }

    /// The root of the episode being logged.
    pub fn root(&self) -> &str {
        &self.root
    }

    /// Starts episode `seed` of `task`: its robot geometry (static) under a fresh root.
    pub fn start(&mut self, task: &str, seed: u64) -> Result<()> {
        self.root = rollout_root(&self.prefix, task, seed);
        self.shaped.clear();
        self.trail = [Vec::new(), Vec::new()];
        log_robot_geometry(self.rec, &format!("{}/scene/robot", self.root), self.robot, None)
    }

    fn at(&self, step: usize) {
        self.rec.set_time_sequence(SIM_STEP, step as i64);
    }

    /// Tool-centre positions (left, right) among link `poses`.
    fn tcp_positions(&self, poses: &[(String, Pose)]) -> [Option<[f32; 3]>; 2] {
        std::array::from_fn(|arm| poses.iter().find(|(l, _)| *l == self.tcp[arm]).map(|(_, p)| p.pos.map(|v| v as f32)))
    }

    /// One control step: the camera frame (`rgb` `[H, W, 3]`, `depth` `[H, W]` metres),
    /// the measured joints `q`, the scene's objects and the tool-to-object gap.
    #[allow(clippy::too_many_arguments)]
    pub fn step(
        &mut self,
        step: usize,
        size: (usize, usize),
        rgb: Option<&[u8]>,
        depth: Option<&[f32]>,
        q: &[f32],
        solids: &[SceneSolid],
        gap_m: Option<f64>,
    ) -> Result<()> {
        self.at(step);
        let r = &self.root;
        let (h, w) = size;
        if let Some(rgb) = rgb {
            self.rec
                .log(format!("{r}/camera/rgb"), &rerun::Image::from_rgb24(rgb.to_vec(), [w as u32, h as u32]))
                .map_err(rr_err)?;
        }
        if let Some(depth) = depth {
            let bytes: Vec<u8> = depth.iter().flat_map(|x| x.to_le_bytes()).collect();
            let img =
                rerun::DepthImage::from_data_type_and_bytes(bytes, [w as u32, h as u32], rerun::ChannelDatatype::F32)
                    .with_meter(1.0)
                    .with_colormap(rerun::components::Colormap::Turbo);
            self.rec.log(format!("{r}/camera/depth"), &img).map_err(rr_err)?;
        }
        let poses = log_robot_pose(self.rec, &format!("{r}/scene/robot"), self.robot, q)?;
        for s in solids {
            let path = format!("{r}/scene/objects/{}", s.name);
            if !self.shaped.iter().any(|n| n == s.name) {
                log_shape(self.rec, &path, &s.shape, s.rgba, true)?;
                self.shaped.push(s.name.to_string());
            }
            let t = rerun::Transform3D::from_translation_rotation(
                s.pose.pos.map(|v| v as f32),
                rerun::Quaternion::from_xyzw(s.pose.quat_xyzw()),
            );
            self.rec.log(path, &t).map_err(rr_err)?;
        }
        for (arm, p) in self.tcp_positions(&poses).into_iter().enumerate() {
            if let Some(p) = p {
                self.trail[arm].push(p);
            }
        }
        let strips = rerun::LineStrips3D::new(self.trail.clone())
            .with_colors(ARM_COLORS.map(|c| rerun::Color::from_unmultiplied_rgba(c[0], c[1], c[2], 120)))
            .with_radii([0.002]);
        self.rec.log(format!("{r}/scene/trail"), &strips).map_err(rr_err)?;
        for (j, v) in q.iter().enumerate() {
            let name = joint_name(&self.robot.actuated, j);
            self.rec.log(format!("{r}/joints/measured/{name}"), &rerun::Scalars::single(*v as f64)).map_err(rr_err)?;
        }
        if let Some(g) = gap_m.filter(|g| g.is_finite()) {
            self.rec.log(format!("{r}/gap_cm"), &rerun::Scalars::single(100.0 * g)).map_err(rr_err)?;
        }
        Ok(())
    }

    /// The policy replanned at `step` with `chunk` (rows of joint targets): the tool
    /// paths in 3D at `step`, and the joint curves at `step`, `step + 1`, ...
    pub fn plan(&mut self, step: usize, chunk: &[Vec<f32>]) -> Result<()> {
        let r = self.root.clone();
        let mut paths: [Vec<[f32; 3]>; 2] = [Vec::new(), Vec::new()];
        for q in chunk {
            for (arm, p) in self.tcp_positions(&self.robot.link_poses(q)).into_iter().enumerate() {
                if let Some(p) = p {
                    paths[arm].push(p);
                }
            }
        }
        self.at(step);
        for (arm, side) in ["left", "right"].iter().enumerate() {
            let c = ARM_COLORS[arm];
            let color = rerun::Color::from_unmultiplied_rgba(c[0], c[1], c[2], c[3]);
            self.rec
                .log(
                    format!("{r}/scene/plan/{side}"),
                    &rerun::LineStrips3D::new([paths[arm].clone()]).with_colors([color]).with_radii([0.004]),
                )
                .map_err(rr_err)?;
            self.rec
                .log(
                    format!("{r}/scene/plan/{side}/points"),
                    &rerun::Points3D::new(paths[arm].clone()).with_colors([color]).with_radii([0.006]),
                )
                .map_err(rr_err)?;
        }
        for (h, q) in chunk.iter().enumerate() {
            self.at(step + h);
            for (j, v) in q.iter().enumerate() {
                let name = joint_name(&self.robot.actuated, j);
                self.rec.log(format!("{r}/joints/plan/{name}"), &rerun::Scalars::single(*v as f64)).map_err(rr_err)?;
            }
        }
        self.at(step);
        Ok(())
    }

    /// The episode ended after `steps` control steps. `grasp`: the control step the
    /// gripper was first commanded closed and the tool centre's offset from the cube then
    /// (world x, y, z, metres), for tasks with a cube.
    pub fn end(
        &mut self,
        steps: usize,
        success: bool,
        closest_m: f64,
        grasp: Option<(usize, [f64; 3])>,
        policy: &str,
    ) -> Result<()> {
        self.at(steps);
        let grasp = match grasp {
            Some((step, [x, y, z])) => format!(
                " Gripper first closed at step {step}, the tool centre {:.1} cm from the cube horizontally (x {:+.1}, y {:+.1}, z {:+.1} cm).",
                100.0 * x.hypot(y),
                100.0 * x,
                100.0 * y,
                100.0 * z
            ),
            None => String::new(),
        };
        let text = format!(
            "# {}\n\n**{}** after {steps} steps; closest approach of the tool centre to the object {:.1} cm.{grasp}\n\nPolicy: {policy}\n",
            self.root.trim_start_matches("rollouts/"),
            if success { "success" } else { "failure" },
            100.0 * closest_m,
        );
        self.rec.log(format!("{}/outcome", self.root), &rerun::TextDocument::from_markdown(text)).map_err(rr_err)?;
        self.rec
            .log(format!("{}/success", self.root), &rerun::Scalars::single(f64::from(u8::from(success))))
            .map_err(rr_err)
    }
}

/// One tab per episode root: the camera (rgb, depth) beside the 3D scene (robot, objects,
/// predicted and travelled tool paths), the joint curves (measured and planned) and the
/// gap to the object, with the outcome; on the `sim_step` timeline.
pub fn rollout_blueprint(roots: &[String]) -> rerun::blueprint::Blueprint {
    use rerun::blueprint::{
        ContainerLike, Horizontal, Spatial2DView, Spatial3DView, Tabs, TextDocumentView, TimeSeriesView, Vertical,
    };
    let mut tabs: Vec<ContainerLike> = Vec::new();
    for root in roots {
        let camera = Vertical::new([
            ContainerLike::from(Spatial2DView::new("camera rgb").with_origin(format!("{root}/camera/rgb"))),
            Spatial2DView::new("camera depth").with_origin(format!("{root}/camera/depth")).into(),
        ]);
        let scene = Spatial3DView::new("robot, objects, predicted tool paths").with_origin(format!("{root}/scene"));
        let curves = Vertical::new([
            ContainerLike::from(
                TimeSeriesView::new("joints: measured and planned").with_origin(format!("{root}/joints")),
            ),
            TimeSeriesView::new("tool to object (cm)").with_origin(format!("{root}/gap_cm")).into(),
            TextDocumentView::new("outcome").with_origin(format!("{root}/outcome")).into(),
        ])
        .with_row_shares([2.0, 1.0, 1.0]);
        let body = Horizontal::new([ContainerLike::from(camera), scene.into(), curves.into()])
            .with_column_shares([1.0, 2.0, 1.5]);
        tabs.push(Vertical::new([ContainerLike::from(body)]).with_name(root.trim_start_matches("rollouts/")).into());
    }
    let root: ContainerLike = if tabs.len() == 1 { tabs.remove(0) } else { Tabs::new(tabs).into() };
    // Following: a live evaluation shows the robot as it moves, a saved one opens at the
    // end of the episode (outcome shown, whole trail drawn).
    let time = rerun::blueprint::TimePanel::new()
        .with_timeline(SIM_STEP)
        .with_fps(10.0)
        .with_play_state(rerun::blueprint::components::PlayState::Following);
    rerun::blueprint::Blueprint::new(root).with_time_panel(time)
}
