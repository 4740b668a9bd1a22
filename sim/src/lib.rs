//! modar-sim: MuJoCo bimanual tabletop tasks, scripted experts, demonstration recording
//! with ground-truth point tracks, and closed-loop rollouts.
//!
//! - [`robot`]: the URDF robot and its MJCF twin; [`scene`]: table, camera, lights.
//! - [`env`]: stepping, rendering (RGB, depth, segmentation); [`ik`]: Jacobian IK.
//! - [`tasks`]: tasks, success checks and expert plans; [`world`]: a task ready to run.
//! - [`tracks`]: ground-truth point tracks; [`record`]: demonstrations to MCAP.
//! - [`rollout`]: the policy interface and closed-loop evaluation.
//! - [`aloha`], [`aloha_expert`], [`aloha_eval`]: ALOHA's bimanual tasks (gym-aloha's
//!   scene), their scripted experts, and closed-loop evaluation on them.

pub mod aloha;
pub mod aloha_eval;
pub mod aloha_expert;
pub mod env;
pub mod error;
pub mod ik;
pub mod math;
pub mod model_policy;
pub mod record;
pub mod robot;
pub mod rollout;
pub mod scene;
pub mod tasks;
pub mod tracks;
pub mod world;

pub use env::{Action, SimEnv};
pub use error::{Result, SimError};
pub use world::World;
