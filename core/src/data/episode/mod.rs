//! Demonstration episodes: one MCAP file per episode (spec: `docs/data-format.md`).
//!
//! [`EpisodeWriter`] streams frames into a chunked, zstd-compressed MCAP file written to a
//! temporary name and renamed on `finish`, so a crash never leaves a partial episode under
//! the final name. [`read_episode`] reads one back, checking every record against the
//! metadata; errors name the file, the channel and the frame.

mod proto;
mod read;
mod write;

use serde::{Deserialize, Serialize};

pub use crate::error::Location;
pub use read::{parse_episode_bytes, read_episode};
pub use write::EpisodeWriter;

/// Version of the on-disk format written by this crate.
pub const FORMAT_VERSION: u32 = 1;
/// Name of the MCAP metadata record holding [`EpisodeMeta`] as JSON under key `episode`.
pub const METADATA_NAME: &str = "modar.episode";

pub const TOPIC_RGB: &str = "/camera/rgb";
pub const TOPIC_DEPTH: &str = "/camera/depth";
pub const TOPIC_PROPRIO: &str = "/robot/joint_positions";
pub const TOPIC_ACTION: &str = "/robot/action";
pub const TOPIC_DINO: &str = "/features/dino";
/// The policy's predicted action chunk, on the frames where a rollout replanned.
pub const TOPIC_PLAN: &str = "/policy/chunk";
/// Longest action chunk a `/policy/chunk` message may hold.
pub const MAX_PLAN_LEN: usize = 256;

/// Name of action dimension `j`: the episode's (or robot's) joint `joints[j]`, or
/// `joint_{j}` past the list.
pub fn joint_name(joints: &[String], j: usize) -> String {
    joints.get(j).cloned().unwrap_or_else(|| format!("joint_{j}"))
}

/// Topic of the point tracks recorded for a `rows x cols` query grid.
pub fn tracks_topic(grid: [usize; 2]) -> String {
    format!("/tracks/{}x{}", grid[0], grid[1])
}

/// A pinhole camera. Pixel coordinates: x right, y down, origin at the top-left corner.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraInfo {
    pub width: usize,
    pub height: usize,
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    /// Row-major 4x4 rigid transform: `point_in_world = world_from_camera * point_in_camera`;
    /// camera axes x right, y down, z forward (OpenCV convention).
    pub world_from_camera: [f64; 16],
}

impl CameraInfo {
    /// A camera at the world origin (identity pose) with focal length `focal_px` and the
    /// principal point at the image centre.
    pub fn centred(width: usize, height: usize, focal_px: f64) -> Self {
        Self {
            width,
            height,
            fx: focal_px,
            fy: focal_px,
            cx: width as f64 / 2.0,
            cy: height as f64 / 2.0,
            world_from_camera: [1., 0., 0., 0., 0., 1., 0., 0., 0., 0., 1., 0., 0., 0., 0., 1.],
        }
    }
}

/// Everything about an episode that is not per frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EpisodeMeta {
    pub format_version: u32,
    pub task: String,
    /// True when the episode carries commanded actions (robot demonstrations).
    pub labeled: bool,
    /// Joint order of proprio and actions (left arm 6, left gripper, right arm 6, right gripper).
    pub joint_names: Vec<String>,
    pub control_rate_hz: f64,
    /// The camera, when the episode has images.
    pub camera: Option<CameraInfo>,
    pub has_rgb: bool,
    pub has_depth: bool,
    pub has_proprio: bool,
    /// DINO feature map shape `[channels, rows, cols]`, when present.
    pub dino_shape: Option<[usize; 3]>,
    /// Query grids `[rows, cols]` with recorded point tracks (queries at patch centres).
    pub track_grids: Vec<[usize; 2]>,
    /// Future offsets (control steps) of every track tensor: frame t holds the tracks of
    /// the queries of frame t at t + offset (clamped to the last frame).
    pub track_offsets: Vec<usize>,
    /// Units of each quantity, by channel topic.
    pub units: std::collections::BTreeMap<String, String>,
    /// Set when the episode is a closed-loop rollout of a policy (`modar sim eval
    /// --record`) rather than a demonstration; such episodes may carry `/policy/chunk`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub rollout: Option<RolloutMeta>,
    /// Set when the episode is the scripted expert taking over from a policy part-way
    /// (`modar sim record --takeover`): its first frame is the state the policy left.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub takeover: Option<TakeoverMeta>,
    /// Set when the episode was imported from another dataset format (`modar data import`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub source: Option<SourceMeta>,
}

/// Where an imported episode came from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SourceMeta {
    /// The dataset format and its version, e.g. `lerobot v3.0`.
    pub format: String,
    /// The dataset folder it was read from.
    pub dataset: String,
    /// The episode's index in that dataset.
    pub episode_index: u64,
    /// The dataset's robot, when it names one (LeRobot's `robot_type`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub robot_type: Option<String>,
    /// The dataset's camera (feature key) imported as rgb, and the one imported as depth.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub camera: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub depth_camera: Option<String>,
}

/// Where an expert demonstration that took over from a policy began.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TakeoverMeta {
    /// The policy that drove first, e.g. the checkpoint's path and formulation.
    pub policy: String,
    /// The simulator seed of the episode's initial conditions.
    pub seed: u64,
    /// Control steps the policy drove before the expert replanned from that state.
    pub handover_step: usize,
    /// Whether the policy had already solved the task at the handover.
    pub policy_solved: bool,
}

/// Who drove a rollout episode and how it ended.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RolloutMeta {
    /// The policy, e.g. the checkpoint's path and formulation.
    pub policy: String,
    /// The simulator seed of the episode's initial conditions.
    pub seed: u64,
    pub success: bool,
    /// Closest approach of the tool centre(s) to the task's object, metres.
    pub closest_m: f64,
    /// Control steps executed from each predicted chunk before the policy replanned.
    pub replan_every: usize,
}

/// One control step's data; absent modalities are `None` (or empty `tracks`).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Frame {
    /// `[H, W, 3]` row-major sRGB bytes.
    pub rgb: Option<Vec<u8>>,
    /// `[H, W]` planar depth in metres.
    pub depth: Option<Vec<f32>>,
    /// Joint positions, one per `joint_names`.
    pub proprio: Option<Vec<f32>>,
    /// Commanded joint positions, one per `joint_names`.
    pub action: Option<Vec<f32>>,
    /// `[channels, rows, cols]`
    pub dino: Option<Vec<f32>>,
    /// Per track grid (same order as `track_grids`): `[offsets, rows * cols, 3]` holding
    /// (dx, dy, visibility); dx, dy in pixels.
    pub tracks: Vec<Vec<f32>>,
    /// Rollouts only: the policy's whole predicted chunk `[len, joints]` (row-major), on the
    /// frames where it replanned (its first rows are the actions then executed).
    pub plan: Option<Vec<f32>>,
}

/// A whole episode in memory.
#[derive(Debug, Clone, PartialEq)]
pub struct Episode {
    pub meta: EpisodeMeta,
    pub frames: Vec<Frame>,
}

impl EpisodeMeta {
    /// Metadata for an episode carrying every input and target `model` uses, recorded at the
    /// model's image size, DINO grid and track grid (proprio and actions when `labeled`).
    pub fn for_model(task: &str, labeled: bool, model: &crate::config::ModelConfig, camera: CameraInfo) -> Self {
        let grid = [model.grid_rows(), model.grid_cols()];
        Self {
            format_version: FORMAT_VERSION,
            task: task.into(),
            labeled,
            joint_names: (0..model.action_dim).map(|j| format!("joint_{j}")).collect(),
            control_rate_hz: 20.0,
            camera: Some(camera),
            has_rgb: true,
            has_depth: true,
            has_proprio: labeled,
            dino_shape: Some([model.dino_dim, grid[0], grid[1]]),
            track_grids: vec![grid],
            track_offsets: model.future_times.clone(),
            units: [(TOPIC_DEPTH, "m"), (TOPIC_PROPRIO, "rad"), (TOPIC_ACTION, "rad")]
                .into_iter()
                .map(|(k, v)| (k.to_string(), v.to_string()))
                .collect(),
            rollout: None,
            takeover: None,
            source: None,
        }
    }

    /// Topics this metadata says every frame carries.
    pub fn topics(&self) -> Vec<String> {
        let mut t = Vec::new();
        if self.has_rgb {
            t.push(TOPIC_RGB.to_string());
        }
        if self.has_depth {
            t.push(TOPIC_DEPTH.to_string());
        }
        if self.has_proprio {
            t.push(TOPIC_PROPRIO.to_string());
        }
        if self.labeled {
            t.push(TOPIC_ACTION.to_string());
        }
        if self.dino_shape.is_some() {
            t.push(TOPIC_DINO.to_string());
        }
        t.extend(self.track_grids.iter().map(|&g| tracks_topic(g)));
        t
    }

    /// Image `(height, width)`, required when the episode has rgb or depth.
    pub fn image_size(&self) -> Option<(usize, usize)> {
        self.camera.as_ref().map(|c| (c.height, c.width))
    }
}

#[cfg(test)]
mod tests;
