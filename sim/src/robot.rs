//! The bimanual robot: read from `assets/urdf/bimanual.urdf` and turned into an MJCF body
//! tree, so the URDF is the one description of the robot (the Rerun views render the same
//! file). Conversion rules:
//! - a link becomes a body at its joint's origin, with the URDF inertial (`fullinertia`);
//! - revolute/continuous joints become hinges, prismatic ones slides (limits, damping);
//! - collision shapes become the geoms (box, cylinder, sphere), coloured by the visual at
//!   the same index (in this robot visual and collision shapes are the same);
//! - a `mimic` joint becomes a joint equality constraint;
//! - a massless link without geometry behind a fixed joint becomes a site (tool frames);
//! - every actuated (non-mimic, non-fixed) joint gets a position actuator.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use urdf_rs::{Geometry, JointType, Robot};

use crate::error::{Result, SimError};
use crate::math::{M3, rpy_to_mat, rpy_to_quat};

/// Actuated joints the model's action vector uses: left arm, left gripper, right arm,
/// right gripper.
pub const ACTION_DIM: usize = 14;

/// The default robot description shipped with the project.
pub fn default_urdf() -> PathBuf {
    Path::new(env!("MODAR_ROOT")).join("assets/urdf/bimanual.urdf")
}

/// A parsed robot and its MJCF fragments.
#[derive(Debug, Clone)]
pub struct RobotDescription {
    pub path: PathBuf,
    pub urdf: Robot,
    /// Actuated joints in action order.
    pub actuated: Vec<String>,
    /// The root link (welded to the world).
    pub root: String,
}

fn f(v: f64) -> String {
    let s = format!("{v:.6}");
    let s = s.trim_end_matches('0').trim_end_matches('.');
    if s.is_empty() || s == "-" { "0".into() } else { s.to_string() }
}

fn v3(v: &[f64; 3]) -> String {
    format!("{} {} {}", f(v[0]), f(v[1]), f(v[2]))
}

fn quat(rpy: &[f64; 3]) -> String {
    let q = rpy_to_quat(*rpy);
    format!("{} {} {} {}", f(q[0]), f(q[1]), f(q[2]), f(q[3]))
}

impl RobotDescription {
    /// Reads and checks a URDF: one root, the 14 actuated joints, limits on all of them.
    pub fn load(path: &Path) -> Result<Self> {
        let bad = |reason: String| SimError::Urdf { path: path.to_path_buf(), reason };
        if !path.is_file() {
            return Err(bad("no such file".into()));
        }
        let urdf = urdf_rs::read_file(path).map_err(|e| bad(format!("not a valid URDF: {e}")))?;
        let children: Vec<&str> = urdf.joints.iter().map(|j| j.child.link.as_str()).collect();
        let roots: Vec<&str> = urdf.links.iter().map(|l| l.name.as_str()).filter(|n| !children.contains(n)).collect();
        let [root] = roots[..] else {
            return Err(bad(format!("needs exactly one root link, found {roots:?}")));
        };
        for j in &urdf.joints {
            for link in [&j.parent.link, &j.child.link] {
                if !urdf.links.iter().any(|l| &l.name == link) {
                    return Err(bad(format!("joint `{}` names a missing link `{link}`", j.name)));
                }
            }
        }
        let actuated: Vec<String> = urdf
            .joints
            .iter()
            .filter(|j| j.mimic.is_none() && !matches!(j.joint_type, JointType::Fixed))
            .map(|j| j.name.clone())
            .collect();
        if actuated.len() != ACTION_DIM {
            return Err(bad(format!(
                "has {} actuated joints ({}), the action space needs {ACTION_DIM} (two 6-DoF arms + two grippers)",
                actuated.len(),
                actuated.join(", ")
            )));
        }
        for j in &urdf.joints {
            let movable = matches!(j.joint_type, JointType::Revolute | JointType::Prismatic);
            if movable && j.limit.lower >= j.limit.upper {
                return Err(bad(format!(
                    "joint `{}` has an empty range [{}, {}]",
                    j.name, j.limit.lower, j.limit.upper
                )));
            }
            if !matches!(
                j.joint_type,
                JointType::Revolute | JointType::Prismatic | JointType::Continuous | JointType::Fixed
            ) {
                return Err(bad(format!("joint `{}`: only revolute, continuous, prismatic and fixed joints", j.name)));
            }
        }
        Ok(Self { path: path.to_path_buf(), actuated, root: root.to_string(), urdf })
    }

    fn material_rgba(&self, name: &str) -> Option<[f64; 4]> {
        self.urdf.materials.iter().find(|m| m.name == name).and_then(|m| m.color.as_ref()).map(|c| c.rgba.0)
    }

    /// The robot's body tree (root body at `base_pos`), for a scene's `<worldbody>`.
    pub fn mjcf_bodies(&self, base_pos: [f64; 3]) -> Result<String> {
        let mut out = String::new();
        self.body(&self.root, None, base_pos, &mut out, 2)?;
        Ok(out)
    }

    fn body(
        &self,
        link: &str,
        joint: Option<&urdf_rs::Joint>,
        pos: [f64; 3],
        out: &mut String,
        indent: usize,
    ) -> Result<()> {
        let bad = |reason: String| SimError::Urdf { path: self.path.clone(), reason };
        let l = self.urdf.links.iter().find(|l| l.name == link).ok_or_else(|| bad(format!("no link `{link}`")))?;
        let pad = " ".repeat(indent);
        let rpy = joint.map_or([0.0; 3], |j| j.origin.rpy.0);
        let _ =
            writeln!(out, "{pad}<body name=\"{link}\" pos=\"{}\" quat=\"{}\" gravcomp=\"1\">", v3(&pos), quat(&rpy));
        let i = &l.inertial;
        let mass = i.mass.value.max(1e-4);
        let inn = &i.inertia;
        // The URDF inertia is given in the inertial frame (rotated by its rpy); MJCF's
        // fullinertia is in the body frame: I_body = R I R^T.
        let tensor = [inn.ixx, inn.ixy, inn.ixz, inn.ixy, inn.iyy, inn.iyz, inn.ixz, inn.iyz, inn.izz];
        let b = rotate_inertia(&rpy_to_mat(i.origin.rpy.0), &tensor);
        let _ = writeln!(
            out,
            "{pad}  <inertial pos=\"{}\" mass=\"{}\" fullinertia=\"{} {} {} {} {} {}\"/>",
            v3(&i.origin.xyz.0),
            f(mass),
            f(b[0].max(1e-7)),
            f(b[4].max(1e-7)),
            f(b[8].max(1e-7)),
            f(b[1]),
            f(b[2]),
            f(b[5])
        );
        if let Some(j) = joint {
            let axis = v3(&j.axis.xyz.0);
            let lim = &j.limit;
            let damping = j.dynamics.as_ref().map_or(0.0, |d| d.damping);
            match j.joint_type {
                JointType::Revolute => {
                    let _ = writeln!(
                        out,
                        "{pad}  <joint name=\"{}\" type=\"hinge\" axis=\"{axis}\" range=\"{} {}\" damping=\"{}\" armature=\"0.01\"/>",
                        j.name,
                        f(lim.lower),
                        f(lim.upper),
                        f(damping)
                    );
                }
                JointType::Continuous => {
                    let _ = writeln!(
                        out,
                        "{pad}  <joint name=\"{}\" type=\"hinge\" axis=\"{axis}\" limited=\"false\" damping=\"{}\" armature=\"0.01\"/>",
                        j.name,
                        f(damping)
                    );
                }
                JointType::Prismatic => {
                    let _ = writeln!(
                        out,
                        "{pad}  <joint name=\"{}\" type=\"slide\" axis=\"{axis}\" range=\"{} {}\" damping=\"{}\" armature=\"0.01\"/>",
                        j.name,
                        f(lim.lower),
                        f(lim.upper),
                        f(damping)
                    );
                }
                _ => {}
            }
        }
        for (k, c) in l.collision.iter().enumerate() {
            let rgba = l
                .visual
                .get(k)
                .and_then(|v| v.material.as_ref())
                .and_then(|m| m.color.as_ref().map(|c| c.rgba.0).or_else(|| self.material_rgba(&m.name)))
                .unwrap_or([0.7, 0.7, 0.7, 1.0]);
            let (kind, size) = match &c.geometry {
                Geometry::Box { size } => ("box", v3(&[size[0] / 2.0, size[1] / 2.0, size[2] / 2.0])),
                Geometry::Cylinder { radius, length } => ("cylinder", format!("{} {}", f(*radius), f(length / 2.0))),
                Geometry::Sphere { radius } => ("sphere", f(*radius)),
                Geometry::Capsule { radius, length } => ("capsule", format!("{} {}", f(*radius), f(length / 2.0))),
                Geometry::Mesh { filename, .. } => {
                    return Err(bad(format!(
                        "link `{link}`: mesh geometry ({filename}) is not supported; use primitives"
                    )));
                }
            };
            let fingertip = link.contains("finger");
            let friction = if fingertip { " friction=\"2 0.05 0.001\" condim=\"4\"" } else { "" };
            let _ = writeln!(
                out,
                "{pad}  <geom name=\"{link}_{k}\" type=\"{kind}\" size=\"{size}\" pos=\"{}\" quat=\"{}\" rgba=\"{} {} {} {}\"{friction}/>",
                v3(&c.origin.xyz.0),
                quat(&c.origin.rpy.0),
                f(rgba[0]),
                f(rgba[1]),
                f(rgba[2]),
                f(rgba[3])
            );
        }
        for j in self.urdf.joints.iter().filter(|j| j.parent.link == link) {
            let child = self.urdf.links.iter().find(|l| l.name == j.child.link);
            let is_frame = matches!(j.joint_type, JointType::Fixed)
                && child.is_some_and(|c| c.visual.is_empty() && c.collision.is_empty() && c.inertial.mass.value == 0.0);
            if is_frame {
                let _ = writeln!(
                    out,
                    "{pad}  <site name=\"{}\" pos=\"{}\" quat=\"{}\" size=\"0.006\" rgba=\"1 0 1 0\"/>",
                    j.child.link,
                    v3(&j.origin.xyz.0),
                    quat(&j.origin.rpy.0)
                );
            } else {
                self.body(&j.child.link, Some(j), j.origin.xyz.0, out, indent + 2)?;
            }
        }
        let _ = writeln!(out, "{pad}</body>");
        Ok(())
    }

    /// Position actuators of the actuated joints, in action order.
    pub fn mjcf_actuators(&self) -> String {
        let mut out = String::new();
        for name in &self.actuated {
            let Some(j) = self.urdf.joints.iter().find(|j| &j.name == name) else { continue };
            let (kp, range) = match j.joint_type {
                JointType::Prismatic => (2000.0, format!(" ctrlrange=\"{} {}\"", f(j.limit.lower), f(j.limit.upper))),
                JointType::Continuous => (20.0 * j.limit.effort.max(1.0), String::new()),
                _ => (
                    20.0 * j.limit.effort.max(1.0),
                    format!(" ctrlrange=\"{} {}\"", f(j.limit.lower), f(j.limit.upper)),
                ),
            };
            let effort = j.limit.effort.max(1.0);
            let _ = writeln!(
                out,
                "    <position name=\"{name}\" joint=\"{name}\" kp=\"{}\" dampratio=\"1\"{range} forcerange=\"{} {}\"/>",
                f(kp),
                f(-effort),
                f(effort)
            );
        }
        out
    }

    /// Equality constraints of mimic joints.
    pub fn mjcf_equalities(&self) -> String {
        let mut out = String::new();
        for j in &self.urdf.joints {
            if let Some(m) = &j.mimic {
                let _ = writeln!(
                    out,
                    "    <joint joint1=\"{}\" joint2=\"{}\" polycoef=\"{} {} 0 0 0\" solref=\"0.005 1\"/>",
                    j.name,
                    m.joint,
                    f(m.offset.unwrap_or(0.0)),
                    f(m.multiplier.unwrap_or(1.0))
                );
            }
        }
        out
    }

    /// Lower and upper limit of each actuated joint, in action order.
    pub fn limits(&self) -> Vec<(f64, f64)> {
        self.actuated
            .iter()
            .filter_map(|n| self.urdf.joints.iter().find(|j| &j.name == n))
            .map(|j| match j.joint_type {
                JointType::Continuous => (-std::f64::consts::PI, std::f64::consts::PI),
                _ => (j.limit.lower, j.limit.upper),
            })
            .collect()
    }
}

/// `r * i * r^T` for row-major 3x3 matrices.
fn rotate_inertia(r: &M3, i: &M3) -> M3 {
    let mut ri = [0.0; 9];
    let mut out = [0.0; 9];
    for a in 0..3 {
        for b in 0..3 {
            ri[a * 3 + b] = (0..3).map(|k| r[a * 3 + k] * i[k * 3 + b]).sum();
        }
    }
    for a in 0..3 {
        for b in 0..3 {
            out[a * 3 + b] = (0..3).map(|k| ri[a * 3 + k] * r[b * 3 + k]).sum();
        }
    }
    out
}
