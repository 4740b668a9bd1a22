//! The URDF robot posed by joint positions (forward kinematics over the URDF's joint
//! origins), for drawing the predicted and demonstrated action chunks in 3D.

use std::path::Path;

use urdf_rs::{Geometry, JointType, Robot};

use crate::error::{Result, ViewError};

/// Row-major 3x3 rotation and translation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pose {
    pub rot: [f64; 9],
    pub pos: [f64; 3],
}

impl Pose {
    pub const IDENTITY: Pose = Pose { rot: [1., 0., 0., 0., 1., 0., 0., 0., 1.], pos: [0.; 3] };

    fn then(&self, other: &Pose) -> Pose {
        let mut rot = [0.0; 9];
        for r in 0..3 {
            for c in 0..3 {
                rot[r * 3 + c] = (0..3).map(|k| self.rot[r * 3 + k] * other.rot[k * 3 + c]).sum();
            }
        }
        let p = other.pos;
        let mut pos = self.pos;
        for (r, v) in pos.iter_mut().enumerate() {
            *v += (0..3).map(|k| self.rot[r * 3 + k] * p[k]).sum::<f64>();
        }
        Pose { rot, pos }
    }

    fn from_origin(o: &urdf_rs::Pose) -> Pose {
        Pose { rot: modar_core::geometry::rpy_to_mat(o.rpy.0), pos: o.xyz.0 }
    }

    fn axis_angle(a: [f64; 3], t: f64) -> Pose {
        let (s, c) = t.sin_cos();
        let v = 1.0 - c;
        let [x, y, z] = a;
        Pose {
            rot: [
                c + x * x * v,
                x * y * v - z * s,
                x * z * v + y * s,
                y * x * v + z * s,
                c + y * y * v,
                y * z * v - x * s,
                z * x * v - y * s,
                z * y * v + x * s,
                c + z * z * v,
            ],
            pos: [0.0; 3],
        }
    }

    /// The rotation as a quaternion (x, y, z, w).
    pub fn quat_xyzw(&self) -> [f32; 4] {
        let m = &self.rot;
        let t = m[0] + m[4] + m[8];
        let (x, y, z, w) = if t > 0.0 {
            let s = (t + 1.0).sqrt() * 2.0;
            ((m[7] - m[5]) / s, (m[2] - m[6]) / s, (m[3] - m[1]) / s, 0.25 * s)
        } else if m[0] > m[4] && m[0] > m[8] {
            let s = (1.0 + m[0] - m[4] - m[8]).sqrt() * 2.0;
            (0.25 * s, (m[1] + m[3]) / s, (m[2] + m[6]) / s, (m[7] - m[5]) / s)
        } else if m[4] > m[8] {
            let s = (1.0 + m[4] - m[0] - m[8]).sqrt() * 2.0;
            ((m[1] + m[3]) / s, 0.25 * s, (m[5] + m[7]) / s, (m[2] - m[6]) / s)
        } else {
            let s = (1.0 + m[8] - m[0] - m[4]).sqrt() * 2.0;
            ((m[2] + m[6]) / s, (m[5] + m[7]) / s, 0.25 * s, (m[3] - m[1]) / s)
        };
        [x as f32, y as f32, z as f32, w as f32]
    }
}

/// A primitive shape of a link in the link's frame.
#[derive(Debug, Clone, PartialEq)]
pub enum Shape {
    /// Half extents.
    Box([f32; 3]),
    /// Along the local z axis.
    Cylinder {
        radius: f32,
        length: f32,
    },
    Sphere(f32),
}

/// One drawable piece of a link.
#[derive(Debug, Clone)]
pub struct Part {
    pub link: String,
    pub origin: Pose,
    pub shape: Shape,
    pub rgba: [u8; 4],
}

/// A URDF robot ready to pose.
#[derive(Debug, Clone)]
pub struct RobotModel {
    urdf: Robot,
    root: String,
    /// Actuated (non-fixed, non-mimic) joints in URDF order = action order.
    pub actuated: Vec<String>,
    pub parts: Vec<Part>,
}

impl RobotModel {
    pub fn load(path: &Path) -> Result<Self> {
        let bad = |reason: String| ViewError::Urdf { path: path.to_path_buf(), reason };
        let urdf = urdf_rs::read_file(path).map_err(|e| bad(format!("not a valid URDF: {e}")))?;
        let children: Vec<&str> = urdf.joints.iter().map(|j| j.child.link.as_str()).collect();
        let root = urdf
            .links
            .iter()
            .find(|l| !children.contains(&l.name.as_str()))
            .map(|l| l.name.clone())
            .ok_or_else(|| bad("no root link".into()))?;
        let actuated = urdf
            .joints
            .iter()
            .filter(|j| j.mimic.is_none() && !matches!(j.joint_type, JointType::Fixed))
            .map(|j| j.name.clone())
            .collect();
        let color = |m: &Option<urdf_rs::Material>| -> [u8; 4] {
            let rgba = m.as_ref().and_then(|m| {
                m.color.as_ref().map(|c| c.rgba.0).or_else(|| {
                    urdf.materials.iter().find(|x| x.name == m.name).and_then(|x| x.color.as_ref()).map(|c| c.rgba.0)
                })
            });
            let [r, g, b, a] = rgba.unwrap_or([0.7, 0.7, 0.7, 1.0]);
            [(r * 255.0) as u8, (g * 255.0) as u8, (b * 255.0) as u8, (a * 255.0) as u8]
        };
        let mut parts = Vec::new();
        for l in &urdf.links {
            for v in &l.visual {
                let shape = match &v.geometry {
                    Geometry::Box { size } => {
                        Shape::Box([size[0] as f32 / 2.0, size[1] as f32 / 2.0, size[2] as f32 / 2.0])
                    }
                    Geometry::Cylinder { radius, length } => {
                        Shape::Cylinder { radius: *radius as f32, length: *length as f32 }
                    }
                    Geometry::Sphere { radius } => Shape::Sphere(*radius as f32),
                    _ => continue,
                };
                parts.push(Part {
                    link: l.name.clone(),
                    origin: Pose::from_origin(&v.origin),
                    shape,
                    rgba: color(&v.material),
                });
            }
        }
        Ok(Self { urdf, root, actuated, parts })
    }

    /// The tool links whose paths the views draw: the leaf links named `*tcp*` (the
    /// bundled robot's `left_tcp`, `right_tcp`), else every leaf link.
    pub fn tool_links(&self) -> Vec<String> {
        let parents: Vec<&str> = self.urdf.joints.iter().map(|j| j.parent.link.as_str()).collect();
        let leaves: Vec<String> =
            self.urdf.links.iter().filter(|l| !parents.contains(&l.name.as_str())).map(|l| l.name.clone()).collect();
        let tcp: Vec<String> = leaves.iter().filter(|l| l.contains("tcp")).cloned().collect();
        if tcp.is_empty() { leaves } else { tcp }
    }

    /// Where each tool link goes over the chunk `rows` (one joint vector per step):
    /// `(link, one position per step)`, world frame, metres.
    pub fn tool_paths(&self, rows: &[Vec<f32>]) -> Vec<(String, Vec<[f32; 3]>)> {
        let tools = self.tool_links();
        let mut paths: Vec<(String, Vec<[f32; 3]>)> = tools.iter().map(|t| (t.clone(), Vec::new())).collect();
        for q in rows {
            let poses = self.link_poses(q);
            for (tool, path) in &mut paths {
                if let Some((_, p)) = poses.iter().find(|(n, _)| n == tool) {
                    path.push([p.pos[0] as f32, p.pos[1] as f32, p.pos[2] as f32]);
                }
            }
        }
        paths
    }

    /// World pose of every link for actuated joint positions `q` (action order).
    pub fn link_poses(&self, q: &[f32]) -> Vec<(String, Pose)> {
        let value =
            |name: &str| self.actuated.iter().position(|a| a == name).and_then(|i| q.get(i)).copied().unwrap_or(0.0);
        let mut out = Vec::with_capacity(self.urdf.links.len());
        let mut stack = vec![(self.root.clone(), Pose::IDENTITY)];
        while let Some((link, pose)) = stack.pop() {
            for j in self.urdf.joints.iter().filter(|j| j.parent.link == link) {
                let v = match &j.mimic {
                    Some(m) => m.multiplier.unwrap_or(1.0) * value(&m.joint) as f64 + m.offset.unwrap_or(0.0),
                    None => value(&j.name) as f64,
                };
                let a = j.axis.xyz.0;
                let motion = match j.joint_type {
                    JointType::Revolute | JointType::Continuous => Pose::axis_angle(a, v),
                    JointType::Prismatic => Pose { rot: Pose::IDENTITY.rot, pos: [a[0] * v, a[1] * v, a[2] * v] },
                    _ => Pose::IDENTITY,
                };
                stack.push((j.child.link.clone(), pose.then(&Pose::from_origin(&j.origin)).then(&motion)));
            }
            out.push((link, pose));
        }
        out
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn tool_paths_follow_the_tcps_through_the_chunk() {
        let path = Path::new(env!("MODAR_ROOT")).join("assets/urdf/bimanual.urdf");
        let robot = RobotModel::load(&path).unwrap();
        assert_eq!(robot.tool_links(), ["left_tcp", "right_tcp"]);
        // the left shoulder pan swept over 16 steps: the left tool moves, the right stays
        let rows: Vec<Vec<f32>> = (0..16)
            .map(|h| {
                let mut q = vec![0.0; 14];
                q[0] = h as f32 * 0.05;
                q
            })
            .collect();
        let paths = robot.tool_paths(&rows);
        assert_eq!(paths.len(), 2);
        assert!(paths.iter().all(|(_, p)| p.len() == 16));
        let moved = |p: &[[f32; 3]]| (0..3).map(|k| (p[15][k] - p[0][k]).abs()).sum::<f32>();
        assert!(moved(&paths[0].1) > 0.05, "{:?}", paths[0]);
        assert!(moved(&paths[1].1) < 1e-6, "{:?}", paths[1]);
        let tcp = robot.link_poses(&rows[0]).into_iter().find(|(n, _)| n == "left_tcp").unwrap().1.pos;
        assert!((paths[0].1[0][0] - tcp[0] as f32).abs() < 1e-6, "the path starts at the current tool centre");
    }

    #[test]
    fn the_project_robot_loads_and_a_shoulder_turn_moves_the_hand() {
        let path = Path::new(env!("MODAR_ROOT")).join("assets/urdf/bimanual.urdf");
        let robot = RobotModel::load(&path).unwrap();
        assert_eq!(robot.actuated.len(), 14);
        let hand = |q: &[f32]| robot.link_poses(q).into_iter().find(|(n, _)| n == "left_hand").unwrap().1.pos;
        let zero = hand(&[0.0; 14]);
        // straight arm: shoulder at x=-0.06, reach 0.28 + 0.25 + 0.04 + 0.04 along x
        assert!((zero[0] - 0.55).abs() < 1e-9 && (zero[2] - 0.32).abs() < 1e-9, "{zero:?}");
        let mut q = [0f32; 14];
        q[0] = std::f32::consts::FRAC_PI_2;
        let turned = hand(&q);
        assert!((turned[1] - (0.22 + 0.61)).abs() < 1e-5, "{turned:?}");
        let quat = Pose::axis_angle([0.0, 0.0, 1.0], 1.0).quat_xyzw();
        assert!((quat[2] - 0.5f32.sin()).abs() < 1e-6 && (quat[3] - 0.5f32.cos()).abs() < 1e-6);
    }
}
