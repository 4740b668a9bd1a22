//! Inverse kinematics through MuJoCo's Jacobians: damped least squares on one arm's six
//! joints, for a tool-centre-point position and orientation, on a scratch copy of the
//! model's data (the simulation itself is never touched).

use std::sync::Arc;

use mujoco_rs::prelude::*;

use crate::env::Action;
use crate::error::{Result, SimError};
use crate::math::{M3, V3, norm, orientation_error, scale, sub};

/// Which arm.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Arm {
    Left,
    Right,
}

impl Arm {
    pub const BOTH: [Arm; 2] = [Arm::Left, Arm::Right];
    /// First action index of this arm's joints (the gripper follows the six arm joints).
    pub fn offset(self) -> usize {
        match self {
            Arm::Left => 0,
            Arm::Right => 7,
        }
    }
    pub fn gripper(self) -> usize {
        self.offset() + 6
    }
    pub fn name(self) -> &'static str {
        match self {
            Arm::Left => "left",
            Arm::Right => "right",
        }
    }
}

/// An IK solver for the robot of a model.
#[derive(Debug)]
pub struct Ik {
    data: MjData<Arc<MjModel>>,
    /// Per arm: tcp site id, qpos and dof addresses of the six joints, limits.
    arms: [ArmChain; 2],
    /// qpos address of every action dimension.
    qpos_adr: Vec<usize>,
}

#[derive(Debug, Clone)]
struct ArmChain {
    site: usize,
    qpos: [usize; 6],
    dof: [usize; 6],
    limits: [(f64, f64); 6],
}

/// Weight of the orientation error (radians) against the position error (metres).
const ROT_WEIGHT: f64 = 0.25;

impl Ik {
    /// `actuated` lists the action joints (left arm 6, left gripper, right arm 6, right gripper).
    pub fn new(model: Arc<MjModel>, actuated: &[String], limits: &[(f64, f64)]) -> Result<Self> {
        let bad = |r: String| SimError::Scene { scene: "ik".into(), reason: r };
        let joint = |name: &str| {
            model.name_to_id(MjtObjBase::mjOBJ_JOINT, name).ok_or_else(|| bad(format!("no joint `{name}`")))
        };
        let mut qpos_adr = Vec::new();
        for j in actuated {
            qpos_adr.push(model.jnt_qposadr()[joint(j)?] as usize);
        }
        let chain = |arm: Arm| -> Result<ArmChain> {
            let site = model
                .name_to_id(MjtObjBase::mjOBJ_SITE, &format!("{}_tcp", arm.name()))
                .ok_or_else(|| bad(format!("no site `{}_tcp`", arm.name())))?;
            let mut c = ArmChain { site, qpos: [0; 6], dof: [0; 6], limits: [(0.0, 0.0); 6] };
            for k in 0..6 {
                let id = joint(&actuated[arm.offset() + k])?;
                c.qpos[k] = model.jnt_qposadr()[id] as usize;
                c.dof[k] = model.jnt_dofadr()[id] as usize;
                c.limits[k] = limits[arm.offset() + k];
            }
            Ok(c)
        };
        let arms = [chain(Arm::Left)?, chain(Arm::Right)?];
        Ok(Self { data: MjData::new(model), arms, qpos_adr })
    }

    fn set(&mut self, q: &Action) {
        for (k, &adr) in self.qpos_adr.iter().enumerate() {
            self.data.qpos_mut()[adr] = q[k];
        }
        self.data.kinematics();
        self.data.com_pos();
    }

    /// Tool-centre-point pose of `arm` at joint positions `q`.
    pub fn fk(&mut self, q: &Action, arm: Arm) -> (V3, M3) {
        self.set(q);
        let site = self.arms[arm as usize].site;
        (self.data.site_xpos()[site], self.data.site_xmat()[site])
    }

    /// Joint positions near `seed` that put `arm`'s tool centre at `pos` with rotation
    /// `rot`; other joints keep their seed values. Returns the solution and its residual
    /// position error in metres.
    pub fn solve(&mut self, seed: &Action, arm: Arm, pos: V3, rot: &M3) -> (Action, f64) {
        let c = self.arms[arm as usize].clone();
        let mut q = *seed;
        let nv = self.data.model().ffi().nv as usize;
        let mut residual = f64::INFINITY;
        for _ in 0..60 {
            self.set(&q);
            let (x, r) = (self.data.site_xpos()[c.site], self.data.site_xmat()[c.site]);
            let ep = sub(pos, x);
            let er = scale(orientation_error(&r, rot), ROT_WEIGHT);
            residual = norm(ep);
            if residual < 5e-4 && norm(er) < 5e-4 {
                break;
            }
            let (jp, jr) = self.data.jac_site(true, true, c.site);
            let e = [ep[0], ep[1], ep[2], er[0], er[1], er[2]];
            let dq = dls_step(&jp, &jr, nv, &c.dof, &e, ROT_WEIGHT, 0.05, 0.3);
            for (k, d) in dq.iter().enumerate() {
                let i = arm.offset() + k;
                q[i] = (q[i] + d).clamp(c.limits[k].0, c.limits[k].1);
            }
        }
        (q, residual)
    }
}

/// `J^T (J J^T + lambda^2 I)^-1 e` for a 6x6 `J`.
/// One damped-least-squares step (damping `lambda`) of the six joints whose dofs are
/// `dof` toward the task-space error `e` (position, then orientation already weighted by
/// `rot_weight`, which weights the rotational Jacobian `jr` likewise; `jp`, `jr` are 3 x
/// `nv`): the joint change, scaled so that no joint moves more than `max_step` rad.
#[allow(clippy::too_many_arguments)]
pub(crate) fn dls_step(
    jp: &[f64],
    jr: &[f64],
    nv: usize,
    dof: &[usize; 6],
    e: &[f64; 6],
    rot_weight: f64,
    lambda: f64,
    max_step: f64,
) -> [f64; 6] {
    // 6x6 Jacobian of the arm's joints: rows (position, weighted rotation)
    let mut j = [[0.0; 6]; 6];
    for (col, &d) in dof.iter().enumerate() {
        for row in 0..3 {
            j[row][col] = jp[row * nv + d];
            j[row + 3][col] = rot_weight * jr[row * nv + d];
        }
    }
    let dq = damped_least_squares(&j, e, lambda);
    let step = dq.iter().map(|v| v.abs()).fold(0.0, f64::max);
    let s = if step > max_step { max_step / step } else { 1.0 };
    dq.map(|d| s * d)
}

pub(crate) fn damped_least_squares(j: &[[f64; 6]; 6], e: &[f64; 6], lambda: f64) -> [f64; 6] {
    let mut a = [[0.0; 6]; 6];
    for r in 0..6 {
        for c in 0..6 {
            a[r][c] = (0..6).map(|k| j[r][k] * j[c][k]).sum::<f64>() + if r == c { lambda * lambda } else { 0.0 };
        }
    }
    let y = solve6(a, *e);
    let mut out = [0.0; 6];
    for (k, o) in out.iter_mut().enumerate() {
        *o = (0..6).map(|r| j[r][k] * y[r]).sum();
    }
    out
}

/// Gaussian elimination with partial pivoting (the system is symmetric positive definite).
fn solve6(mut a: [[f64; 6]; 6], mut b: [f64; 6]) -> [f64; 6] {
    for col in 0..6 {
        let p = (col..6).max_by(|&x, &y| a[x][col].abs().total_cmp(&a[y][col].abs())).unwrap_or(col);
        a.swap(col, p);
        b.swap(col, p);
        let d = a[col][col];
        if d.abs() < 1e-12 {
            continue;
        }
        let pivot = a[col];
        for r in col + 1..6 {
            let f = a[r][col] / d;
            for (x, p) in a[r].iter_mut().zip(pivot).skip(col) {
                *x -= f * p;
            }
            b[r] -= f * b[col];
        }
    }
    let mut x = [0.0; 6];
    for r in (0..6).rev() {
        let s: f64 = (r + 1..6).map(|c| a[r][c] * x[c]).sum();
        x[r] = if a[r][r].abs() < 1e-12 { 0.0 } else { (b[r] - s) / a[r][r] };
    }
    x
}
