//! An action chunk `[horizon, joints]` as small multiples: one cell per joint, the chunk's
//! horizon along x and the joint's value along y on a fixed scale, the training data's mean
//! +- [`SPAN_STD`] standard deviations, so every joint (an elbow in radians, a gripper in
//! metres) fills its cell the same way and a cell does not rescale while the chunk is
//! denoised.
//!
//! Drawn as 2D line strips rather than scalars on a time-series view: a time-series view
//! plots against the viewer's active timeline, and an inspection opens on the denoising
//! timeline, where the 16 steps of a chunk are one instant. As strips the chunk shows on any
//! timeline, and logged at every Euler step of the action stream it shows the chunk converge
//! from noise to the prediction beside the demonstration's.

use modar_core::Wam;
use modar_core::model::Moments;

use modar_core::data::episode::joint_name;

/// Width of a cell (the horizon spans it) in plot units.
pub const CELL_W: f32 = 30.0;
/// Height of a cell in plot units.
pub const CELL_H: f32 = 8.0;
/// Space between columns of cells.
pub const GAP_X: f32 = 8.0;
/// Space above each cell: room for its label, which the viewer hangs below its anchor
/// point in screen pixels, so the anchor is the top of the space.
pub const GAP_Y: f32 = 10.0;
/// Half a cell's height in standard deviations of the joint.
pub const SPAN_STD: f32 = 2.0;

/// The geometry of one chunk plot: `joints` cells in a grid filled column by column, each
/// scaled by its joint's mean and standard deviation.
#[derive(Debug, Clone, PartialEq)]
pub struct ChunkPlot {
    pub horizon: usize,
    pub cols: usize,
    pub rows: usize,
    scale: Vec<(f32, f32)>,
}

impl ChunkPlot {
    /// A plot of `joints` joints over `horizon` steps, scaled by `moments` (the model's
    /// action statistics; without them, or where a standard deviation is not positive, mean
    /// 0 and standard deviation 1). An even number of joints (two arms, in action order)
    /// gets one column per arm, so the joints of an arm read top to bottom.
    pub fn new(horizon: usize, joints: usize, moments: Option<&Moments>) -> Self {
        let scale = (0..joints)
            .map(|j| {
                let m = moments.and_then(|m| Some((*m.mean.get(j)?, *m.std.get(j)?)));
                match m {
                    Some((mean, std)) if std.is_finite() && std > 0.0 && mean.is_finite() => (mean as f32, std as f32),
                    _ => (0.0, 1.0),
                }
            })
            .collect();
        let cols =
            if joints >= 4 && joints.is_multiple_of(2) { 2 } else { (joints as f64).sqrt().ceil().max(1.0) as usize };
        let rows = joints.div_ceil(cols).max(1);
        Self { horizon, cols, rows, scale }
    }

    /// The plot of `model`'s action chunk: its horizon and joints, scaled by its action
    /// statistics (see [`Self::new`]).
    pub fn of_model(model: &Wam) -> Self {
        let m = &model.config().model;
        Self::new(m.horizon, m.action_dim, Self::action_moments(model))
    }

    /// `model`'s action statistics, when it has them.
    pub fn action_moments(model: &Wam) -> Option<&Moments> {
        model.normalizer().stats().and_then(|s| s.actions.as_ref())
    }

    /// Number of joints (cells).
    pub fn joints(&self) -> usize {
        self.scale.len()
    }

    /// The value range joint `j`'s cell spans: its mean +- [`SPAN_STD`] standard
    /// deviations (the workbench's per-joint plots include it, so their scales agree).
    pub fn span(&self, j: usize) -> (f32, f32) {
        let (mean, std) = self.scale[j];
        (mean - SPAN_STD * std, mean + SPAN_STD * std)
    }

    /// Top-left corner of joint `j`'s cell.
    pub fn origin(&self, j: usize) -> [f32; 2] {
        let (col, row) = (j / self.rows, j % self.rows);
        [col as f32 * (CELL_W + GAP_X), GAP_Y + row as f32 * (CELL_H + GAP_Y)]
    }

    /// Plot position of joint `j` at chunk step `h` with value `v` (y grows downwards, as in
    /// an image; values beyond the span are pinned to the cell's edge).
    pub fn point(&self, j: usize, h: usize, v: f32) -> [f32; 2] {
        let [x0, y0] = self.origin(j);
        let (mean, std) = self.scale[j];
        let z = if v.is_finite() { ((v - mean) / std).clamp(-SPAN_STD, SPAN_STD) } else { 0.0 };
        let x = x0 + CELL_W * h as f32 / (self.horizon.max(2) - 1) as f32;
        [x, y0 + CELL_H * 0.5 * (1.0 - z / SPAN_STD)]
    }

    /// One strip per joint for `chunk` (rows are steps, `[horizon][joints]`), over its first
    /// `valid` steps (all of them when `valid` is larger).
    pub fn strips(&self, chunk: &[Vec<f32>], valid: usize) -> Vec<Vec<[f32; 2]>> {
        let steps = chunk.len().min(valid).min(self.horizon);
        (0..self.joints())
            .map(|j| (0..steps).filter_map(|h| Some(self.point(j, h, *chunk[h].get(j)?))).collect())
            .collect()
    }

    /// Each cell's frame (a closed rectangle) and its mean line, as strips.
    pub fn frames(&self) -> Vec<Vec<[f32; 2]>> {
        (0..self.joints())
            .flat_map(|j| {
                let [x0, y0] = self.origin(j);
                let (x1, y1) = (x0 + CELL_W, y0 + CELL_H);
                let mid = y0 + CELL_H * 0.5;
                [vec![[x0, y0], [x1, y0], [x1, y1], [x0, y1], [x0, y0]], vec![[x0, mid], [x1, mid]]]
            })
            .collect()
    }

    /// Where joint `j`'s label is anchored: centred at the top of the space above its cell.
    pub fn label_at(&self, j: usize) -> [f32; 2] {
        let [x0, y0] = self.origin(j);
        [x0 + CELL_W * 0.5, y0 - GAP_Y]
    }

    /// The labels and where they go, for joints named `names` (the `j`-th name, or
    /// [`joint_name`]'s fallback): where the joints of a column share a prefix up to an underscore
    /// (`left_`), that prefix heads the column and the cells are named by the rest, which
    /// keeps the labels short enough to leave the curves visible.
    pub fn labels(&self, names: &[String]) -> Vec<([f32; 2], String)> {
        let name = |j: usize| joint_name(names, j);
        let mut out = Vec::new();
        for col in 0..self.cols {
            let js: Vec<usize> = (col * self.rows..((col + 1) * self.rows).min(self.joints())).collect();
            let Some(&first) = js.first() else { continue };
            let head = name(first);
            let prefix = head
                .find('_')
                .map(|i| &head[..=i])
                .filter(|p| js.len() > 1 && js.iter().all(|&j| name(j).starts_with(p) && name(j).len() > p.len()));
            if let Some(p) = prefix {
                let [x, y] = self.label_at(first);
                out.push(([x, y - GAP_Y * 0.9], p.trim_end_matches('_').to_string()));
            }
            let skip = prefix.map_or(0, str::len);
            out.extend(js.iter().map(|&j| (self.label_at(j), name(j)[skip..].to_string())));
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn moments(mean: Vec<f64>, std: Vec<f64>) -> Moments {
        Moments { count: 1, mean, std }
    }

    #[test]
    fn fourteen_joints_are_one_column_of_seven_per_arm_and_cells_do_not_overlap() {
        let p = ChunkPlot::new(16, 14, None);
        assert_eq!((p.cols, p.rows), (2, 7));
        assert_eq!(p.origin(0), [0.0, GAP_Y]);
        assert_eq!(p.origin(1), [0.0, GAP_Y + CELL_H + GAP_Y]);
        assert_eq!(p.origin(7), [CELL_W + GAP_X, GAP_Y]);
        assert_eq!(p.origin(8)[1], p.origin(1)[1]);
        for j in 0..14 {
            for k in j + 1..14 {
                let (a, b) = (p.origin(j), p.origin(k));
                let apart = (a[0] - b[0]).abs() >= CELL_W + GAP_X || (a[1] - b[1]).abs() >= CELL_H + GAP_Y;
                assert!(apart, "cells {j} and {k} overlap");
            }
        }
        let odd = ChunkPlot::new(16, 3, None);
        assert_eq!((odd.cols, odd.rows), (2, 2));
    }

    #[test]
    fn values_map_by_the_joints_own_mean_and_std_and_are_pinned_at_the_edges() {
        let p = ChunkPlot::new(16, 2, Some(&moments(vec![1.0, 0.02], vec![0.5, 0.01])));
        let [x0, y0] = p.origin(0);
        // the mean sits on the middle line, +SPAN_STD std at the top, -SPAN_STD at the bottom
        let (top, bottom) = (1.0 + 0.5 * SPAN_STD, 1.0 - 0.5 * SPAN_STD);
        assert_eq!(p.point(0, 0, 1.0), [x0, y0 + CELL_H * 0.5]);
        assert_eq!(p.point(0, 15, top), [x0 + CELL_W, y0]);
        assert_eq!(p.point(0, 15, bottom), [x0 + CELL_W, y0 + CELL_H]);
        assert_eq!(p.point(0, 15, 100.0), p.point(0, 15, top));
        // the gripper (metres) uses its own scale: one std up is 1 / (2 SPAN_STD) of the cell up
        let [_, y] = p.point(1, 0, 0.03);
        let [_, y1] = p.origin(1);
        assert!((y - (y1 + CELL_H * 0.5 - CELL_H / (2.0 * SPAN_STD))).abs() < 1e-4, "{y}");
        // a non-finite value or statistic falls back to the middle / to (0, 1)
        assert_eq!(p.point(0, 0, f32::NAN)[1], y0 + CELL_H * 0.5);
        let q = ChunkPlot::new(16, 1, Some(&moments(vec![f64::NAN], vec![0.0])));
        assert_eq!(q.point(0, 0, 1.0)[1], q.origin(0)[1] + CELL_H * 0.5 * (1.0 - 1.0 / SPAN_STD));
        // the span is what the cell shows: its ends map to the cell's edges
        assert_eq!(p.span(0), (bottom, top));
        let (lo, hi) = p.span(1);
        assert_eq!(p.point(1, 0, hi)[1], p.origin(1)[1]);
        assert_eq!(p.point(1, 0, lo)[1], p.origin(1)[1] + CELL_H);
        assert_eq!(q.span(0), (-SPAN_STD, SPAN_STD));
    }

    #[test]
    fn strips_follow_the_chunk_over_its_valid_steps() {
        let p = ChunkPlot::new(4, 2, None);
        let chunk = vec![vec![-1.5, 1.0], vec![-0.5, 1.0], vec![0.5, 1.0], vec![1.5, 1.0]];
        let s = p.strips(&chunk, 16);
        assert_eq!(s.len(), 2);
        assert_eq!(s[0].len(), 4);
        // joint 0 rises step by step: y falls; joint 1 is flat
        assert!(s[0].windows(2).all(|w| w[1][1] < w[0][1] && w[1][0] > w[0][0]));
        assert!(s[1].windows(2).all(|w| w[1][1] == w[0][1]));
        assert_eq!(p.strips(&chunk, 2)[0].len(), 2);
        // every point stays inside its cell
        for (j, strip) in s.iter().enumerate() {
            let [x0, y0] = p.origin(j);
            assert!(strip.iter().all(|q| q[0] >= x0 && q[0] <= x0 + CELL_W && q[1] >= y0 && q[1] <= y0 + CELL_H));
        }
        assert_eq!(p.frames().len(), 4);
    }

    #[test]
    fn an_arms_prefix_heads_its_column_and_other_names_stay_whole() {
        let names: Vec<String> = ["left_pan", "left_lift", "right_pan", "right_lift"].map(String::from).to_vec();
        let p = ChunkPlot::new(16, 4, None);
        let labels = p.labels(&names);
        let texts: Vec<&str> = labels.iter().map(|(_, t)| t.as_str()).collect();
        assert_eq!(texts, ["left", "pan", "lift", "right", "pan", "lift"]);
        // the heading sits above the column's first label, each name above its cell
        assert!(labels[0].0[1] < labels[1].0[1] && labels[0].0[0] == labels[1].0[0]);
        assert_eq!(labels[5].0, p.label_at(3));
        // no shared prefix, or names missing: whole names, the project's `joint_j`
        let mixed: Vec<String> = ["pan", "lift"].map(String::from).to_vec();
        let q = ChunkPlot::new(16, 3, None);
        let texts: Vec<String> = q.labels(&mixed).into_iter().map(|(_, t)| t).collect();
        assert_eq!(texts, ["pan", "lift", "joint_2"]);
    }
}
