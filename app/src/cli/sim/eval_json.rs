//! `modar sim eval`'s results: one row per (policy, task) for the table and its JSON line,
//! with one object per episode.

use std::path::PathBuf;

/// One episode of `modar sim eval` for its JSON line: what it started from (cube
/// centre and yaw, bin and button centres, metres and radians) and where the grasp was
/// aimed, so failures can be read against the layout.
pub(super) fn episode_json(o: &modar_sim::rollout::Outcome) -> serde_json::Value {
    let mut e = serde_json::json!({
        "seed": o.seed,
        "success": o.success,
        "closest_cm": 100.0 * o.closest_m,
    });
    if let Some(l) = &o.layout {
        if let Some((c, yaw)) = l.cube {
            e["cube"] = serde_json::json!(c);
            e["cube_yaw"] = serde_json::json!(yaw);
        }
        if let Some(b) = l.bin {
            e["bin"] = serde_json::json!(b);
        }
        if let Some(b) = l.buttons {
            e["buttons"] = serde_json::json!(b);
        }
    }
    if let Some(g) = &o.grasp {
        e["grasp_step"] = serde_json::json!(g.step);
        e["grasp_offset_cm"] = serde_json::json!(g.offset_m.map(|v| 100.0 * v));
    }
    e
}

/// One (policy, task) line of `modar sim eval`.
pub(super) struct EvalRow {
    pub task: &'static str,
    pub ok: usize,
    pub median_cm: f64,
    pub secs: f64,
    pub policy: String,
    pub checkpoint: Option<PathBuf>,
    /// The context noise the policy sampled with (checkpoints only).
    pub context_tau: Option<f64>,
    /// Control steps it executed from each chunk (the expert: a chunk's 16).
    pub replan_every: usize,
    /// Action chunks it sampled per inference and how it chose among them (checkpoints only).
    pub action_samples: Option<(usize, &'static str)>,
    /// Seeds of the episodes it did not solve, for `--seed S --episodes 1 --record`.
    pub failed_seeds: Vec<u64>,
    /// Median over the episodes that closed their gripper of how far (horizontally) the
    /// tool centre was from the cube at the close command, cm; `None` without a cube or a grasp.
    pub grasp_xy_cm: Option<f64>,
    /// One JSON object per episode: seed, success, closest approach, layout, grasp.
    pub per_episode: Vec<serde_json::Value>,
    /// 95 % Wilson interval of the success rate.
    pub interval: (f64, f64),
}
