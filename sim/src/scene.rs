//! Scene assembly: the table, light, fixed head camera and robot (from the URDF), plus a
//! task's objects, as one MJCF document.

use std::fmt::Write as _;

use modar_core::data::episode::CameraInfo;

use crate::math::{V3, cross, normalize, sub};
use crate::robot::RobotDescription;

/// Recorded image size (the paper's observation size).
pub const IMAGE_HEIGHT: usize = 168;
pub const IMAGE_WIDTH: usize = 224;
/// Physics step and control period.
pub const TIMESTEP_SECS: f64 = 0.002;
pub const CONTROL_HZ: f64 = 10.0;

/// A fixed scene camera (MuJoCo camera `head`): where it is, where it looks, its
/// vertical field of view.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HeadCamera {
    /// The name `--camera` takes.
    pub name: &'static str,
    pub pos: V3,
    pub target: V3,
    pub fovy_deg: f64,
}

/// Above and behind the robot, looking down at the whole table: arms, bases and objects.
/// The camera of every episode recorded before camera choices existed.
pub const HEAD_CAMERA: HeadCamera =
    HeadCamera { name: "head", pos: [-0.22, 0.0, 0.78], target: [0.34, 0.0, 0.0], fovy_deg: 55.0 };

/// Framing the strip where the objects are placed (x 0.27-0.40 m, y -0.26-0.26 m) from
/// above and slightly behind, so the objects cover several times more pixels of a
/// downscaled frame (a 4 cm cube is about 2x2 px of a 56x56 `head` frame).
pub const WORKSPACE_CAMERA: HeadCamera =
    HeadCamera { name: "workspace", pos: [-0.02, 0.0, 0.72], target: [0.30, 0.0, 0.04], fovy_deg: 46.0 };

/// Every camera the simulator offers, the default first.
pub const CAMERAS: [HeadCamera; 2] = [HEAD_CAMERA, WORKSPACE_CAMERA];

impl HeadCamera {
    /// The camera called `name`.
    pub fn by_name(name: &str) -> crate::error::Result<Self> {
        CAMERAS.iter().copied().find(|c| c.name == name).ok_or_else(|| crate::error::SimError::UnknownCamera {
            name: name.to_string(),
            known: CAMERAS.iter().map(|c| c.name).collect::<Vec<_>>().join(", "),
        })
    }

    /// The camera whose frames `info` describes (an episode's or a checkpoint's record of
    /// the camera), if it is one of [`CAMERAS`].
    pub fn matching(info: &CameraInfo) -> Option<Self> {
        CAMERAS.iter().copied().find(|c| {
            let mine = c.info(info.width, info.height);
            mine.world_from_camera.iter().zip(&info.world_from_camera).all(|(a, b)| (a - b).abs() < 1e-6)
                && (mine.fy - info.fy).abs() < 1e-6 * mine.fy
        })
    }

    /// (right, up, forward) unit vectors in the world.
    pub fn axes(&self) -> (V3, V3, V3) {
        let forward = normalize(sub(self.target, self.pos));
        let right = normalize(cross(forward, [0.0, 0.0, 1.0]));
        let up = cross(right, forward);
        (right, up, forward)
    }

    /// Pinhole intrinsics and pose in the episode format's convention (x right, y down,
    /// z forward).
    pub fn info(&self, width: usize, height: usize) -> CameraInfo {
        let fy = (height as f64 / 2.0) / (self.fovy_deg.to_radians() / 2.0).tan();
        let (r, u, f) = self.axes();
        let d = [-u[0], -u[1], -u[2]];
        let p = self.pos;
        CameraInfo {
            width,
            height,
            fx: fy,
            fy,
            cx: width as f64 / 2.0,
            cy: height as f64 / 2.0,
            world_from_camera: [
                r[0], d[0], f[0], p[0], r[1], d[1], f[1], p[1], r[2], d[2], f[2], p[2], 0.0, 0.0, 0.0, 1.0,
            ],
        }
    }
}

/// The whole scene for a task whose objects are `objects` (MJCF bodies) and whose extra
/// assets are `assets`.
pub fn scene_xml(task: &str, robot: &RobotDescription, objects: &str) -> crate::error::Result<String> {
    scene_xml_with_camera(task, robot, objects, &HEAD_CAMERA)
}

/// [`scene_xml`] seen through `cam`.
pub fn scene_xml_with_camera(
    task: &str,
    robot: &RobotDescription,
    objects: &str,
    cam: &HeadCamera,
) -> crate::error::Result<String> {
    let cam = *cam;
    let (r, u, _) = cam.axes();
    let bodies = robot.mjcf_bodies([0.0, 0.0, 0.0])?;
    let mut x = String::new();
    let _ = write!(
        x,
        r#"<mujoco model="{task}">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{TIMESTEP_SECS}" integrator="implicitfast" cone="elliptic" impratio="10"/>
  <visual>
    <global offwidth="{IMAGE_WIDTH}" offheight="{IMAGE_HEIGHT}"/>
    <quality shadowsize="1024" offsamples="0"/>
    <map znear="0.05" zfar="4"/>
    <headlight ambient="0.35 0.35 0.35" diffuse="0.4 0.4 0.4" specular="0.1 0.1 0.1"/>
  </visual>
  <default>
    <geom friction="1 0.02 0.001" solref="0.01 1"/>
  </default>
  <asset>
    <texture name="floor" type="2d" builtin="checker" rgb1="0.28 0.3 0.33" rgb2="0.22 0.24 0.27" width="256" height="256"/>
    <material name="floor" texture="floor" texrepeat="8 8"/>
    <texture name="table" type="2d" builtin="flat" rgb1="0.62 0.5 0.38" width="64" height="64"/>
    <material name="table" texture="table" specular="0.1"/>
  </asset>
  <worldbody>
    <light name="sun" pos="0.3 -0.4 1.6" dir="-0.1 0.3 -1" diffuse="0.7 0.7 0.7" castshadow="true"/>
    <geom name="floor" type="plane" size="3 3 0.1" pos="0 0 -0.76" material="floor"/>
    <geom name="table" type="box" size="0.4 0.55 0.02" pos="0.3 0 -0.02" material="table"/>
    <camera name="head" pos="{} {} {}" xyaxes="{} {} {} {} {} {}" fovy="{}"/>
{bodies}{objects}  </worldbody>
  <actuator>
{}  </actuator>
  <equality>
{}  </equality>
</mujoco>
"#,
        cam.pos[0],
        cam.pos[1],
        cam.pos[2],
        r[0],
        r[1],
        r[2],
        u[0],
        u[1],
        u[2],
        cam.fovy_deg,
        robot.mjcf_actuators(),
        robot.mjcf_equalities(),
    );
    Ok(x)
}
