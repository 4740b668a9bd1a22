//! Typed errors of modar-sim.

use std::path::PathBuf;

/// Everything that can go wrong in the simulator.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    /// The robot description is unreadable or not one this simulator can use.
    #[error("robot description {path}: {reason}")]
    Urdf { path: PathBuf, reason: String },
    /// MuJoCo refused a scene; `scene` names it (a file or a task).
    #[error("scene {scene}: {reason}")]
    Scene { scene: String, reason: String },
    /// Offscreen rendering failed (EGL, GL context, framebuffer).
    #[error(
        "rendering: {0} (offscreen rendering needs Mesa's EGL: Debian packages libegl1 libegl-mesa0 libgl1-mesa-dri)"
    )]
    Render(String),
    /// An unknown task name.
    #[error("unknown task `{name}` (tasks: {known})")]
    UnknownTask { name: String, known: String },
    /// An unknown camera name.
    #[error("unknown camera `{name}` (cameras: {known})")]
    UnknownCamera { name: String, known: String },
    /// A policy returned something the simulator cannot execute.
    #[error("policy: {0}")]
    Policy(String),
    /// Writing or reading an episode failed.
    #[error(transparent)]
    Episode(#[from] modar_core::ModarError),
    /// Something watching a rollout (a recorder, a logger) failed.
    #[error("rollout observer: {0}")]
    Observer(String),
    #[error("{path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
}

pub type Result<T, E = SimError> = std::result::Result<T, E>;
