//! Ground-truth point tracks: the patch-centre query points of frame t, unprojected
//! through the rendered depth, attached to the body the camera ray hits, moved with that
//! body and re-projected at t + offset; visible when in the image and not occluded in the
//! depth rendered then.

use modar_core::data::episode::CameraInfo;

use crate::math::{M3, V3, add, mat_t_vec, mat_vec, sub};

/// Query pixels (patch centres) of a `rows x cols` grid over a `width x height` image.
pub fn query_pixels(grid: [usize; 2], width: usize, height: usize) -> Vec<[f64; 2]> {
    let (rows, cols) = (grid[0], grid[1]);
    let mut out = Vec::with_capacity(rows * cols);
    for r in 0..rows {
        for c in 0..cols {
            out.push([(c as f64 + 0.5) * width as f64 / cols as f64, (r as f64 + 0.5) * height as f64 / rows as f64]);
        }
    }
    out
}

/// What the recorder keeps of one frame for tracking.
#[derive(Debug, Clone)]
pub struct TrackFrame {
    /// `[H, W]` planar depth in metres.
    pub depth: Vec<f32>,
    /// World pose of every body.
    pub poses: Vec<(V3, M3)>,
    /// Per query of every grid: the body hit by the camera ray (None: nothing hit).
    pub hit_bodies: Vec<Vec<Option<usize>>>,
}

/// Camera-space point (x right, y down, z forward) of a pixel at planar depth `z`.
pub fn unproject(cam: &CameraInfo, xy: [f64; 2], z: f64) -> V3 {
    let p_cam = [(xy[0] - cam.cx) / cam.fx * z, (xy[1] - cam.cy) / cam.fy * z, z];
    let w = &cam.world_from_camera;
    let rot: M3 = [w[0], w[1], w[2], w[4], w[5], w[6], w[8], w[9], w[10]];
    add(mat_vec(&rot, p_cam), [w[3], w[7], w[11]])
}

/// Pixel and planar depth of a world point.
pub fn project(cam: &CameraInfo, p: V3) -> ([f64; 2], f64) {
    let w = &cam.world_from_camera;
    let rot: M3 = [w[0], w[1], w[2], w[4], w[5], w[6], w[8], w[9], w[10]];
    let c = mat_t_vec(&rot, sub(p, [w[3], w[7], w[11]]));
    ([cam.fx * c[0] / c[2] + cam.cx, cam.fy * c[1] / c[2] + cam.cy], c[2])
}

/// Depth slack of the visibility test (metres): rendered depth is quantised.
const OCCLUSION_SLACK_M: f64 = 0.01;

/// Tracks of grid `g` for the queries of frame `t` at each of `offsets` (clamped to the
/// last frame): `[offsets, rows * cols, 3]` as (dx, dy, visibility), pixels.
pub fn tracks_for(
    frames: &[TrackFrame],
    cam: &CameraInfo,
    grid: [usize; 2],
    g: usize,
    t: usize,
    offsets: &[usize],
) -> Vec<f32> {
    let queries = query_pixels(grid, cam.width, cam.height);
    let now = &frames[t];
    let mut out = Vec::with_capacity(offsets.len() * queries.len() * 3);
    for &k in offsets {
        let later = &frames[(t + k).min(frames.len() - 1)];
        for (qi, xy) in queries.iter().enumerate() {
            let Some(body) = now.hit_bodies[g][qi] else {
                out.extend([0.0, 0.0, 0.0]);
                continue;
            };
            let (px, py) = (xy[0] as usize, xy[1] as usize);
            let z = now.depth[py.min(cam.height - 1) * cam.width + px.min(cam.width - 1)] as f64;
            let p = unproject(cam, *xy, z);
            let (x0, r0) = now.poses[body];
            let local = mat_t_vec(&r0, sub(p, x0));
            let (x1, r1) = later.poses[body];
            let moved = add(x1, mat_vec(&r1, local));
            let (uv, depth) = project(cam, moved);
            let inside =
                depth > 0.0 && uv[0] >= 0.0 && uv[1] >= 0.0 && uv[0] < cam.width as f64 && uv[1] < cam.height as f64;
            let visible = inside && {
                let (u, v) = (uv[0] as usize, uv[1] as usize);
                let seen = later.depth[v * cam.width + u] as f64;
                depth <= seen + OCCLUSION_SLACK_M
            };
            out.extend([(uv[0] - xy[0]) as f32, (uv[1] - xy[1]) as f32, if visible { 1.0 } else { 0.0 }]);
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn project_inverts_unproject() {
        let mut cam = CameraInfo::centred(224, 168, 160.0);
        cam.world_from_camera[3] = 0.5;
        let p = unproject(&cam, [30.5, 100.25], 1.3);
        let (uv, z) = project(&cam, p);
        assert!((uv[0] - 30.5).abs() < 1e-9 && (uv[1] - 100.25).abs() < 1e-9 && (z - 1.3).abs() < 1e-9);
        assert_eq!(query_pixels([2, 2], 224, 168)[3], [168.0, 126.0]);
    }
}
