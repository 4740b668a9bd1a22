//! Rotation conventions shared by the simulator and the views: URDF roll-pitch-yaw as a
//! row-major rotation matrix (the layout of MuJoCo's `xmat`).

/// `Rz(yaw) * Ry(pitch) * Rx(roll)` of URDF's `rpy` (fixed axes x, y, z), row-major.
pub fn rpy_to_mat(rpy: [f64; 3]) -> [f64; 9] {
    let (sr, cr) = rpy[0].sin_cos();
    let (sp, cp) = rpy[1].sin_cos();
    let (sy, cy) = rpy[2].sin_cos();
    [
        cy * cp,
        cy * sp * sr - sy * cr,
        cy * sp * cr + sy * sr,
        sy * cp,
        sy * sp * sr + cy * cr,
        sy * sp * cr - cy * sr,
        -sp,
        cp * sr,
        cp * cr,
    ]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn yaw_turns_x_into_y() {
        let m = rpy_to_mat([0.0, 0.0, std::f64::consts::FRAC_PI_2]);
        // first column = image of x
        assert!(m[0].abs() < 1e-12 && (m[3] - 1.0).abs() < 1e-12 && m[6].abs() < 1e-12);
    }
}
