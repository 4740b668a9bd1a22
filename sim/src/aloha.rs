//! The ALOHA bimanual simulation scene (two ViperX 300s arms, the benchmark of ACT and
//! LeRobot's evaluation): gym-aloha 0.1.5's MJCF files and STL meshes, unchanged, which
//! `scripts/setup-aloha` unpacks into `.aloha/` (Apache-2.0; the licence travels with them).
//! This module finds and loads them and reads from the MJCF what the tasks need: the
//! actuated joints (their names come from the MJCF, not from this code) and the cameras.

use std::path::{Path, PathBuf};

use mujoco_rs::prelude::*;

use crate::error::{Result, SimError};

/// The ALOHA tasks and their scene files.
pub const SCENES: [(&str, &str); 2] = [
    ("aloha_transfer_cube", "bimanual_viperx_transfer_cube.xml"),
    ("aloha_insertion", "bimanual_viperx_insertion.xml"),
];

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
    pub model: MjModel,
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
    let model = MjModel::from_xml(&path).map_err(|e| err(name, format!("{}: {e}", path.display())))?;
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
}
