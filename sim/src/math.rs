//! Small rigid-body helpers on `[f64; 3]` vectors and row-major `[f64; 9]` rotation
//! matrices (MuJoCo's `xmat` layout). Hand-written: a dozen one-line functions are
//! clearer here than converting to and from a linear-algebra crate's types.

pub type V3 = [f64; 3];
/// Row-major 3x3 rotation.
pub type M3 = [f64; 9];

pub fn add(a: V3, b: V3) -> V3 {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}
pub fn sub(a: V3, b: V3) -> V3 {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}
pub fn scale(a: V3, s: f64) -> V3 {
    [a[0] * s, a[1] * s, a[2] * s]
}
pub fn dot(a: V3, b: V3) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}
pub fn cross(a: V3, b: V3) -> V3 {
    [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
}
pub fn norm(a: V3) -> f64 {
    dot(a, a).sqrt()
}
pub fn normalize(a: V3) -> V3 {
    let n = norm(a);
    if n > 0.0 { scale(a, 1.0 / n) } else { a }
}
/// `m * v`
pub fn mat_vec(m: &M3, v: V3) -> V3 {
    [
        m[0] * v[0] + m[1] * v[1] + m[2] * v[2],
        m[3] * v[0] + m[4] * v[1] + m[5] * v[2],
        m[6] * v[0] + m[7] * v[1] + m[8] * v[2],
    ]
}
/// `m^T * v`
pub fn mat_t_vec(m: &M3, v: V3) -> V3 {
    [
        m[0] * v[0] + m[3] * v[1] + m[6] * v[2],
        m[1] * v[0] + m[4] * v[1] + m[7] * v[2],
        m[2] * v[0] + m[5] * v[1] + m[8] * v[2],
    ]
}
/// Column `i` of `m`.
pub fn col(m: &M3, i: usize) -> V3 {
    [m[i], m[3 + i], m[6 + i]]
}
/// The rotation whose columns are `x`, `y`, `z`.
pub fn from_cols(x: V3, y: V3, z: V3) -> M3 {
    [x[0], y[0], z[0], x[1], y[1], z[1], x[2], y[2], z[2]]
}
/// Rotation about world z by `yaw_rad`.
pub fn rot_z(yaw_rad: f64) -> M3 {
    let (s, c) = yaw_rad.sin_cos();
    [c, -s, 0.0, s, c, 0.0, 0.0, 0.0, 1.0]
}

/// URDF roll-pitch-yaw (fixed axes x, y, z) as a MuJoCo quaternion (w, x, y, z).
pub fn rpy_to_quat(rpy: V3) -> [f64; 4] {
    let (sr, cr) = (rpy[0] / 2.0).sin_cos();
    let (sp, cp) = (rpy[1] / 2.0).sin_cos();
    let (sy, cy) = (rpy[2] / 2.0).sin_cos();
    [cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy, cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy]
}

/// URDF roll-pitch-yaw as a rotation (shared with the views).
pub use modar_core::geometry::rpy_to_mat;

/// Rotation error `e` with `exp([e]x) * current ~= target`, for small errors (the sum of
/// column cross products / 2).
pub fn orientation_error(current: &M3, target: &M3) -> V3 {
    let mut e = [0.0; 3];
    for i in 0..3 {
        e = add(e, cross(col(current, i), col(target, i)));
    }
    scale(e, 0.5)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rpy_quaternion_matches_a_rotation_about_y() {
        let q = rpy_to_quat([0.0, std::f64::consts::FRAC_PI_2, 0.0]);
        let h = std::f64::consts::FRAC_1_SQRT_2;
        assert!((q[0] - h).abs() < 1e-12 && q[1].abs() < 1e-12 && (q[2] - h).abs() < 1e-12 && q[3].abs() < 1e-12);
    }

    #[test]
    fn orientation_error_is_zero_at_the_target_and_points_along_the_axis() {
        let r = rot_z(0.0);
        assert_eq!(orientation_error(&r, &r), [0.0, 0.0, 0.0]);
        let e = orientation_error(&r, &rot_z(0.1));
        assert!(e[0].abs() < 1e-12 && e[1].abs() < 1e-12 && (e[2] - 0.1f64.sin()).abs() < 1e-12);
    }
}
