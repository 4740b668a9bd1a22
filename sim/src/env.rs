//! One simulated scene: MuJoCo model and data, the head camera's renderer, control at
//! 10 Hz with joint targets interpolated over the physics substeps.

use std::sync::Arc;

use modar_core::data::episode::CameraInfo;
use mujoco_rs::prelude::*;
use mujoco_rs::renderer::MjRenderer;

use crate::error::{Result, SimError};
use crate::math::{M3, V3, add, mat_vec, normalize, scale};
use crate::robot::{ACTION_DIM, RobotDescription};
use crate::scene::{CONTROL_HZ, HEAD_CAMERA, HeadCamera, IMAGE_HEIGHT, IMAGE_WIDTH, TIMESTEP_SECS};

/// A joint-target command: left arm (6), left gripper, right arm (6), right gripper.
pub type Action = [f64; ACTION_DIM];

/// One rendered camera frame.
#[derive(Debug, Clone)]
pub struct CameraFrame {
    /// `[H, W, 3]` row-major.
    pub rgb: Vec<u8>,
    /// `[H, W]` planar depth in metres.
    pub depth: Vec<f32>,
}

/// The shape of a [`Solid`], MuJoCo's sizes: half extents, or radius and half length.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum SolidShape {
    Box([f64; 3]),
    Cylinder { radius: f64, half_length: f64 },
    Sphere(f64),
}

/// One geom of the scene that is not the robot (table, objects), posed in the world.
#[derive(Debug, Clone, PartialEq)]
pub struct Solid {
    /// `{body}/{geom index}`: stable across frames, for logging.
    pub name: String,
    pub shape: SolidShape,
    pub pos: V3,
    /// Row-major world rotation.
    pub rot: M3,
    pub rgba: [f32; 4],
}

/// A scene being simulated.
#[derive(Debug)]
pub struct SimEnv {
    pub model: Arc<MjModel>,
    pub data: MjData<Arc<MjModel>>,
    renderer: Option<MjRenderer>,
    pub camera: CameraInfo,
    pub robot: RobotDescription,
    /// qpos address and actuator id of every action dimension.
    qpos_adr: Vec<usize>,
    actuator: Vec<usize>,
    /// The last commanded targets.
    target: Action,
    /// Camera rays through every pixel (camera frame rotated to world), for segmentation.
    pixel_rays: Vec<[f64; 3]>,
    name: String,
}

/// An offscreen renderer of RGB and depth through the model's fixed camera `camera` (an id)
/// at `width` x `height`: the project's scene and ALOHA's both render this way.
pub(crate) fn rgbd_renderer(model: &Arc<MjModel>, camera: usize, width: usize, height: usize) -> Result<MjRenderer> {
    MjRenderer::builder()
        .width(width as u32)
        .height(height as u32)
        .rgb(true)
        .depth(true)
        .camera(MjvCamera::new_fixed(camera))
        .build(model)
        .map_err(|e| SimError::Render(e.to_string()))
}

fn scene_err(name: &str, reason: impl std::fmt::Display) -> SimError {
    SimError::Scene { scene: name.to_string(), reason: reason.to_string() }
}

impl SimEnv {
    /// Compiles `xml` (named `name` in errors); `render` opens the offscreen renderer.
    /// The scene's camera `head` must be [`HEAD_CAMERA`].
    pub fn new(xml: &str, name: &str, robot: RobotDescription, render: bool) -> Result<Self> {
        Self::with_camera(xml, name, robot, render, &HEAD_CAMERA)
    }

    /// [`SimEnv::new`] for a scene whose camera `head` is `head` (as
    /// [`crate::scene::scene_xml_with_camera`] writes it).
    pub fn with_camera(
        xml: &str,
        name: &str,
        robot: RobotDescription,
        render: bool,
        head: &HeadCamera,
    ) -> Result<Self> {
        let model = Arc::new(MjModel::from_xml_string(xml).map_err(|e| scene_err(name, e))?);
        let data = MjData::new(model.clone());
        let mut qpos_adr = Vec::with_capacity(ACTION_DIM);
        let mut actuator = Vec::with_capacity(ACTION_DIM);
        for j in &robot.actuated {
            let jid = model
                .name_to_id(MjtObjBase::mjOBJ_JOINT, j)
                .ok_or_else(|| scene_err(name, format!("no joint `{j}`")))?;
            qpos_adr.push(model.jnt_qposadr()[jid] as usize);
            let aid = model
                .name_to_id(MjtObjBase::mjOBJ_ACTUATOR, j)
                .ok_or_else(|| scene_err(name, format!("no actuator `{j}`")))?;
            actuator.push(aid);
        }
        let cam_id =
            model.name_to_id(MjtObjBase::mjOBJ_CAMERA, "head").ok_or_else(|| scene_err(name, "no camera `head`"))?;
        let renderer = if render { Some(rgbd_renderer(&model, cam_id, IMAGE_WIDTH, IMAGE_HEIGHT)?) } else { None };
        let camera = head.info(IMAGE_WIDTH, IMAGE_HEIGHT);
        let pixel_rays = pixel_rays(&camera);
        let mut env = Self {
            model,
            data,
            renderer,
            camera,
            robot,
            qpos_adr,
            actuator,
            target: [0.0; ACTION_DIM],
            pixel_rays,
            name: name.to_string(),
        };
        env.data.forward();
        Ok(env)
    }

    pub fn name(&self) -> &str {
        &self.name
    }

    /// Resets physics and puts the robot at `q` (targets too).
    pub fn reset_to(&mut self, q: &Action) {
        self.data.reset();
        for (k, &adr) in self.qpos_adr.iter().enumerate() {
            self.data.qpos_mut()[adr] = q[k];
        }
        self.sync_mimic();
        self.target = *q;
        for (k, &a) in self.actuator.iter().enumerate() {
            self.data.ctrl_mut()[a] = q[k];
        }
        self.data.forward();
    }

    /// Copies each gripper's position to its mimic finger (equality constraints hold it
    /// from then on).
    fn sync_mimic(&mut self) {
        let pairs: Vec<(usize, usize)> = self
            .robot
            .urdf
            .joints
            .iter()
            .filter_map(|j| {
                let m = j.mimic.as_ref()?;
                let a = self.model.name_to_id(MjtObjBase::mjOBJ_JOINT, &j.name)?;
                let b = self.model.name_to_id(MjtObjBase::mjOBJ_JOINT, &m.joint)?;
                Some((self.model.jnt_qposadr()[a] as usize, self.model.jnt_qposadr()[b] as usize))
            })
            .collect();
        for (mimic, leader) in pairs {
            self.data.qpos_mut()[mimic] = self.data.qpos()[leader];
        }
    }

    /// Joint positions of the actuated joints, in action order.
    pub fn proprio(&self) -> Action {
        let mut q = [0.0; ACTION_DIM];
        for (k, &adr) in self.qpos_adr.iter().enumerate() {
            q[k] = self.data.qpos()[adr];
        }
        q
    }

    /// The last commanded targets.
    pub fn target(&self) -> Action {
        self.target
    }

    /// One control step: targets move linearly from the last command to `action` over the
    /// physics substeps (targets are clamped to the joint ranges).
    pub fn step(&mut self, action: &Action) -> Result<()> {
        if action.iter().any(|v| !v.is_finite()) {
            return Err(SimError::Policy(format!("non-finite action {action:?}")));
        }
        let limits = self.robot.limits();
        let mut goal = *action;
        for (k, g) in goal.iter_mut().enumerate() {
            *g = g.clamp(limits[k].0, limits[k].1);
        }
        let substeps = (1.0 / (CONTROL_HZ * TIMESTEP_SECS)).round() as usize;
        let start = self.target;
        for s in 1..=substeps {
            let a = s as f64 / substeps as f64;
            for (k, &id) in self.actuator.iter().enumerate() {
                self.data.ctrl_mut()[id] = start[k] + a * (goal[k] - start[k]);
            }
            self.data.step();
        }
        self.target = goal;
        Ok(())
    }

    /// Where the camera is in the world (the translation of its pose).
    pub fn camera_origin(&self) -> V3 {
        let w = &self.camera.world_from_camera;
        [w[3], w[7], w[11]]
    }

    /// Renders the head camera.
    pub fn render(&mut self) -> Result<CameraFrame> {
        let r = self
            .renderer
            .as_mut()
            .ok_or_else(|| SimError::Render("this scene was opened without a renderer".into()))?;
        r.sync_data(&mut self.data).map_err(|e| SimError::Render(e.to_string()))?;
        r.render().map_err(|e| SimError::Render(e.to_string()))?;
        let rgb = r.rgb_flat().ok_or_else(|| SimError::Render("no RGB buffer".into()))?.to_vec();
        let depth = r.depth_flat().ok_or_else(|| SimError::Render("no depth buffer".into()))?.to_vec();
        Ok(CameraFrame { rgb, depth })
    }

    /// Body id seen through every pixel (`[H, W]` row-major; -1 where the ray hits
    /// nothing), by casting MuJoCo rays from the camera centre through pixel centres.
    pub fn segmentation(&mut self) -> Vec<i32> {
        let origin = self.camera_origin();
        let (geoms, _) = self.data.multi_ray(&origin, &self.pixel_rays, None, true, None, 10.0, None);
        let body = self.model.geom_bodyid();
        geoms.into_iter().map(|g| g.map_or(-1, |g| body[g])).collect()
    }

    /// The body hit by the ray through pixel (x, y), and the hit point in the world.
    pub fn ray_through_pixel(&mut self, xy_in_image: [f64; 2]) -> Option<(usize, V3)> {
        let dir = pixel_ray(&self.camera, xy_in_image);
        let origin = self.camera_origin();
        let (geom, dist) = self.data.ray(&origin, &dir, None, true, None, None);
        let g = geom?;
        Some((self.model.geom_bodyid()[g] as usize, add(origin, scale(dir, dist))))
    }

    /// World pose of body `id`: (position, rotation).
    pub fn body_pose(&self, id: usize) -> (V3, M3) {
        (self.data.xpos()[id], self.data.xmat()[id])
    }

    pub fn body_id(&self, name: &str) -> Result<usize> {
        self.model
            .name_to_id(MjtObjBase::mjOBJ_BODY, name)
            .ok_or_else(|| scene_err(&self.name, format!("no body `{name}`")))
    }

    pub fn site_id(&self, name: &str) -> Result<usize> {
        self.model
            .name_to_id(MjtObjBase::mjOBJ_SITE, name)
            .ok_or_else(|| scene_err(&self.name, format!("no site `{name}`")))
    }

    /// qpos address of a named joint (free joints: 7 values from there).
    pub fn joint_qpos(&self, name: &str) -> Result<usize> {
        let id = self
            .model
            .name_to_id(MjtObjBase::mjOBJ_JOINT, name)
            .ok_or_else(|| scene_err(&self.name, format!("no joint `{name}`")))?;
        Ok(self.model.jnt_qposadr()[id] as usize)
    }

    /// Every box, cylinder and sphere geom that is not part of the robot (the table and
    /// the task's objects) at its current world pose; planes are left out.
    pub fn solids(&self) -> Vec<Solid> {
        let links: Vec<&str> = self.robot.urdf.links.iter().map(|l| l.name.as_str()).collect();
        let (types, sizes, bodies, rgba) =
            (self.model.geom_type(), self.model.geom_size(), self.model.geom_bodyid(), self.model.geom_rgba());
        let (xpos, xmat) = (self.data.geom_xpos(), self.data.geom_xmat());
        let mut out = Vec::new();
        for g in 0..types.len() {
            let body = bodies[g] as usize;
            let body_name = self.model.id_to_name(MjtObjBase::mjOBJ_BODY, body).unwrap_or("world");
            if links.contains(&body_name) {
                continue;
            }
            let sz = sizes[g];
            let shape = match MjtGeom::from(types[g]) {
                MjtGeom::mjGEOM_BOX => SolidShape::Box(sz),
                MjtGeom::mjGEOM_CYLINDER => SolidShape::Cylinder { radius: sz[0], half_length: sz[1] },
                MjtGeom::mjGEOM_SPHERE => SolidShape::Sphere(sz[0]),
                _ => continue,
            };
            out.push(Solid { name: format!("{body_name}/{g}"), shape, pos: xpos[g], rot: xmat[g], rgba: rgba[g] });
        }
        out
    }

    /// Seconds of simulated time per control step.
    pub fn control_dt(&self) -> f64 {
        1.0 / CONTROL_HZ
    }
}

/// World-frame direction of the ray through pixel `xy_in_image` (not normalised).
pub fn pixel_ray(cam: &CameraInfo, xy_in_image: [f64; 2]) -> V3 {
    let w = &cam.world_from_camera;
    let ray_in_camera = [(xy_in_image[0] - cam.cx) / cam.fx, (xy_in_image[1] - cam.cy) / cam.fy, 1.0];
    let rot: M3 = [w[0], w[1], w[2], w[4], w[5], w[6], w[8], w[9], w[10]];
    normalize(mat_vec(&rot, ray_in_camera))
}

fn pixel_rays(cam: &CameraInfo) -> Vec<[f64; 3]> {
    let mut out = Vec::with_capacity(cam.width * cam.height);
    for y in 0..cam.height {
        for x in 0..cam.width {
            out.push(pixel_ray(cam, [x as f64 + 0.5, y as f64 + 0.5]));
        }
    }
    out
}
