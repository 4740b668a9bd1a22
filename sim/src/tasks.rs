//! Bimanual tabletop tasks (analogues of the paper's RoboTwin set): seeded randomised
//! initial conditions, a success check, and a scripted expert for each.
//!
//! - `lift`: the right arm picks up a cube and lifts it 10 cm.
//! - `place_in_bin`: the left arm puts a cube into a bin.
//! - `press_buttons`: both arms press their spring-loaded button at the same time.

use std::fmt::Write as _;

use rand::Rng;
use rand_chacha::ChaCha8Rng;

use crate::env::{Action, SimEnv};
use crate::error::{Result, SimError};
use crate::ik::{Arm, Ik};
use crate::math::{M3, V3, cross, from_cols, norm, sub};

/// Gripper targets (finger opening in metres).
pub const GRIPPER_OPEN: f64 = 0.04;
pub const GRIPPER_CLOSED: f64 = 0.0;

/// Names of the built-in tasks.
pub const TASKS: [&str; 3] = ["lift", "place_in_bin", "press_buttons"];

/// One line per task for `modar sim tasks`.
pub fn describe(name: &str) -> &'static str {
    match name {
        "lift" => "the right arm picks up a cube and lifts it above 10 cm",
        "place_in_bin" => "the left arm picks up a cube and drops it into a bin",
        "press_buttons" => "both arms press their spring-loaded button at the same time",
        _ => "",
    }
}

/// Where things start in one episode.
#[derive(Debug, Clone, PartialEq)]
pub struct Layout {
    /// Cube centre and yaw (lift, place_in_bin).
    pub cube: Option<(V3, f64)>,
    /// Bin centre (place_in_bin).
    pub bin: Option<V3>,
    /// Left and right button centres (press_buttons).
    pub buttons: Option<[V3; 2]>,
}

const CUBE_HALF: f64 = 0.02;
const BIN_INNER_HALF: f64 = 0.065;
const BIN_WALL: f64 = 0.06;
const BUTTON_TRAVEL: f64 = 0.015;

/// A task: its objects, randomisation and success check.
#[derive(Debug, Clone)]
pub struct Task {
    pub name: &'static str,
    layout: Option<Layout>,
    /// Latched success (press_buttons: both pressed at once at some step).
    latched: bool,
}

impl Task {
    pub fn by_name(name: &str) -> Result<Self> {
        let known = TASKS
            .iter()
            .find(|t| **t == name)
            .ok_or_else(|| SimError::UnknownTask { name: name.to_string(), known: TASKS.join(", ") })?;
        Ok(Self { name: known, layout: None, latched: false })
    }

    /// Control steps an episode may last.
    pub fn max_steps(&self) -> usize {
        match self.name {
            "lift" => 64,
            "place_in_bin" => 96,
            _ => 64,
        }
    }

    /// MJCF bodies of the task's objects.
    pub fn objects_xml(&self) -> String {
        let mut x = String::new();
        match self.name {
            "lift" | "place_in_bin" => {
                let rgba = if self.name == "lift" { "0.85 0.15 0.12 1" } else { "0.15 0.65 0.25 1" };
                let _ = writeln!(
                    x,
                    "    <body name=\"cube\" pos=\"0.3 0 {CUBE_HALF}\"><freejoint name=\"cube\"/>\
                     <geom name=\"cube\" type=\"box\" size=\"{CUBE_HALF} {CUBE_HALF} {CUBE_HALF}\" mass=\"0.08\" \
                     rgba=\"{rgba}\" friction=\"1.5 0.05 0.001\" condim=\"4\"/></body>"
                );
                if self.name == "place_in_bin" {
                    let (h, t, w) = (BIN_INNER_HALF, 0.006, BIN_WALL / 2.0);
                    let o = h + t;
                    let _ = writeln!(
                        x,
                        "    <body name=\"bin\" mocap=\"true\" pos=\"0.3 -0.05 0\">\
                         <geom type=\"box\" size=\"{o} {o} 0.004\" pos=\"0 0 0.004\" rgba=\"0.2 0.35 0.75 1\"/>\
                         <geom type=\"box\" size=\"{t} {o} {w}\" pos=\"{o} 0 {w}\" rgba=\"0.2 0.35 0.75 1\"/>\
                         <geom type=\"box\" size=\"{t} {o} {w}\" pos=\"-{o} 0 {w}\" rgba=\"0.2 0.35 0.75 1\"/>\
                         <geom type=\"box\" size=\"{o} {t} {w}\" pos=\"0 {o} {w}\" rgba=\"0.2 0.35 0.75 1\"/>\
                         <geom type=\"box\" size=\"{o} {t} {w}\" pos=\"0 -{o} {w}\" rgba=\"0.2 0.35 0.75 1\"/></body>"
                    );
                }
            }
            _ => {
                for side in ["left", "right"] {
                    let _ = writeln!(
                        x,
                        "    <body name=\"{side}_button_base\" mocap=\"true\" pos=\"0.3 0 0\">\
                         <geom type=\"cylinder\" size=\"0.04 0.012\" pos=\"0 0 0.012\" rgba=\"0.25 0.25 0.28 1\"/>\
                         <body name=\"{side}_button\" pos=\"0 0 0.03\">\
                         <joint name=\"{side}_button\" type=\"slide\" axis=\"0 0 1\" range=\"-{BUTTON_TRAVEL} 0\" \
                         stiffness=\"150\" springref=\"0\" damping=\"3\"/>\
                         <geom type=\"cylinder\" size=\"0.026 0.008\" mass=\"0.02\" rgba=\"0.9 0.8 0.1 1\"/></body></body>"
                    );
                }
            }
        }
        x
    }

    /// Draws a layout from `rng`.
    pub fn sample_layout(&self, rng: &mut ChaCha8Rng) -> Layout {
        let mut u = |a: f64, b: f64| rng.random_range(a..b);
        match self.name {
            "lift" => Layout {
                cube: Some(([u(0.28, 0.40), u(-0.24, -0.10), CUBE_HALF], u(-0.5, 0.5))),
                bin: None,
                buttons: None,
            },
            "place_in_bin" => Layout {
                cube: Some(([u(0.28, 0.38), u(0.12, 0.24), CUBE_HALF], u(-0.5, 0.5))),
                bin: Some([u(0.27, 0.37), u(-0.10, -0.02), 0.0]),
                buttons: None,
            },
            _ => Layout {
                cube: None,
                bin: None,
                buttons: Some([[u(0.28, 0.40), u(0.12, 0.26), 0.0], [u(0.28, 0.40), u(-0.26, -0.12), 0.0]]),
            },
        }
    }

    /// Places the objects of `layout` (after [`SimEnv::reset_to`]).
    pub fn apply(&mut self, env: &mut SimEnv, layout: Layout) -> Result<()> {
        if let Some((p, yaw)) = layout.cube {
            let adr = env.joint_qpos("cube")?;
            let q = env.data.qpos_mut();
            q[adr..adr + 3].copy_from_slice(&p);
            q[adr + 3..adr + 7].copy_from_slice(&[(yaw / 2.0).cos(), 0.0, 0.0, (yaw / 2.0).sin()]);
        }
        let mocap = |env: &mut SimEnv, body: &str, p: V3| -> Result<()> {
            let id = env.body_id(body)?;
            let m = env.model.body_mocapid()[id];
            if m >= 0 {
                env.data.mocap_pos_mut()[m as usize] = p;
            }
            Ok(())
        };
        if let Some(p) = layout.bin {
            mocap(env, "bin", p)?;
        }
        if let Some([l, r]) = layout.buttons {
            mocap(env, "left_button_base", l)?;
            mocap(env, "right_button_base", r)?;
        }
        env.data.forward();
        self.layout = Some(layout);
        self.latched = false;
        Ok(())
    }

    fn cube_pos(env: &SimEnv) -> Option<V3> {
        env.body_id("cube").ok().map(|id| env.body_pose(id).0)
    }

    fn button_depth(env: &SimEnv, side: &str) -> Option<f64> {
        env.joint_qpos(&format!("{side}_button")).ok().map(|a| -env.data.qpos()[a])
    }

    /// Called after every control step.
    pub fn update(&mut self, env: &SimEnv) {
        if self.name == "press_buttons" {
            let pressed = |s| Self::button_depth(env, s).is_some_and(|d| d > 0.6 * BUTTON_TRAVEL);
            if pressed("left") && pressed("right") {
                self.latched = true;
            }
        }
    }

    /// How far the working tool centre(s) are from the task's object right now, in metres:
    /// lift and place_in_bin the acting arm's tool centre to the cube, press_buttons the
    /// larger of the two tool-to-button-top distances. A graded measure for policies that
    /// do not succeed yet (rollouts report its minimum over the episode).
    pub fn gap_m(&self, env: &SimEnv) -> Option<f64> {
        let tcp = |arm: Arm| tool_centre(env, arm).ok();
        let dist = |a: V3, b: V3| norm(sub(a, b));
        match self.name {
            "lift" => Some(dist(tcp(Arm::Right)?, Self::cube_pos(env)?)),
            "place_in_bin" => Some(dist(tcp(Arm::Left)?, Self::cube_pos(env)?)),
            _ => {
                let top = |side: &str| env.body_id(&format!("{side}_button")).ok().map(|id| env.body_pose(id).0);
                let l = dist(tcp(Arm::Left)?, top("left")?);
                let r = dist(tcp(Arm::Right)?, top("right")?);
                Some(l.max(r))
            }
        }
    }

    /// The layout this episode started from (after [`Task::apply`]).
    pub fn layout(&self) -> Option<&Layout> {
        self.layout.as_ref()
    }

    /// The arm that grasps the cube (lift: right, place_in_bin: left; press_buttons none).
    pub fn grasping_arm(&self) -> Option<Arm> {
        match self.name {
            "lift" => Some(Arm::Right),
            "place_in_bin" => Some(Arm::Left),
            _ => None,
        }
    }

    /// Where the grasping arm's tool centre is relative to the cube right now (tool centre
    /// minus cube centre, world frame, metres); `None` for tasks without a cube.
    pub fn grasp_offset(&self, env: &SimEnv) -> Option<V3> {
        let arm = self.grasping_arm()?;
        Some(sub(tool_centre(env, arm).ok()?, Self::cube_pos(env)?))
    }

    /// Whether `action` commands the grasping arm's gripper closed.
    pub fn commands_grasp(&self, action: &Action) -> bool {
        self.grasping_arm().is_some_and(|arm| commanded_closed(action, arm))
    }

    /// Whether the episode succeeded (checked at its end).
    pub fn success(&self, env: &SimEnv) -> bool {
        match self.name {
            "lift" => Self::cube_pos(env).is_some_and(|p| p[2] > 0.10),
            "place_in_bin" => {
                let (Some(p), Some(bin)) = (Self::cube_pos(env), self.layout.as_ref().and_then(|l| l.bin)) else {
                    return false;
                };
                (p[0] - bin[0]).abs() < BIN_INNER_HALF && (p[1] - bin[1]).abs() < BIN_INNER_HALF && p[2] < BIN_WALL
            }
            _ => self.latched,
        }
    }

    /// The scripted expert's plan for the current layout, starting from joint positions `q0`.
    pub fn expert(&self, q0: Action) -> Result<Plan> {
        let layout = self.layout.clone().ok_or_else(|| SimError::Policy("the task has no layout yet".into()))?;
        let down = |yaw: f64| tool_down(yaw);
        let mut plan = Plan::new(q0);
        match self.name {
            "lift" | "place_in_bin" => {
                let arm = if self.name == "lift" { Arm::Right } else { Arm::Left };
                let (c, yaw) = layout.cube.unwrap_or(([0.3, 0.0, CUBE_HALF], 0.0));
                let r = down(grasp_yaw(yaw));
                let mut s = grasp_and_lift(c, r).to_vec();
                if let Some(bin) = layout.bin {
                    s.extend(carry_to_bin(bin));
                } else {
                    s.push(Segment::hold(GRIPPER_CLOSED, 8));
                }
                plan.arms[arm as usize] = s;
            }
            _ => {
                let [l, rgt] = layout.buttons.unwrap_or([[0.3, 0.2, 0.0], [0.3, -0.2, 0.0]]);
                for (arm, b) in [(Arm::Left, l), (Arm::Right, rgt)] {
                    let mut s = vec![Segment::hold(GRIPPER_CLOSED, 4)];
                    s.extend(approach_button(b));
                    s.extend(press_button(b));
                    plan.arms[arm as usize] = s;
                }
            }
        }
        Ok(plan)
    }
}

impl Task {
    /// The scripted expert's plan from wherever the episode is now (`q0`: the current joint
    /// targets): the privileged state of the objects decides the phase, so the plan can take
    /// over from another policy part-way (`modar sim record --takeover`). A cube in the gripper
    /// is carried on (lifted, or put into the bin); a cube anywhere else is approached again
    /// from above at its current pose and yaw, the gripper opening while the tool first rises
    /// clear of it (a falling one where it will land); a cube already in the bin is let go,
    /// one already lifted is held on. On press_buttons an arm already over its button goes
    /// on down from where it is.
    pub fn replan(&self, env: &SimEnv, q0: Action) -> Result<Plan> {
        let layout = self.layout.clone().ok_or_else(|| SimError::Policy("the task has no layout yet".into()))?;
        if let Some(buttons) = layout.buttons {
            return press_from(env, q0, buttons);
        }
        let arm = if self.name == "lift" { Arm::Right } else { Arm::Left };
        let id = env.body_id("cube")?;
        let (c, rot) = env.body_pose(id);
        let tcp = tool_centre(env, arm)?;
        let gap = norm(sub(tcp, c));
        let closed = commanded_closed(&q0, arm);
        let held = closed && c[2] > CUBE_HALF + 0.01 && gap < HELD_GAP;
        let above = |p: V3, z: f64| [p[0], p[1], z];
        let mut plan = Plan::new(q0);
        let s = &mut plan.arms[arm as usize];
        if layout.bin.is_some() && self.success(env) {
            // Already in the bin: let go and rise clear.
            s.push(Segment::hold(GRIPPER_OPEN, 6));
            s.push(Segment::to(above(tcp, 0.22), tool_down(0.0), GRIPPER_OPEN, 10));
        } else if held {
            match layout.bin {
                Some(bin) => s.extend(carry_to_bin(bin)),
                None => {
                    s.push(Segment::to(above(c, 0.20), tool_down(grasp_yaw(cube_yaw(&rot))), GRIPPER_CLOSED, 12));
                    s.push(Segment::hold(GRIPPER_CLOSED, 8));
                }
            }
        } else {
            let r = tool_down(grasp_yaw(cube_yaw(&rot)));
            // A cube in the air that nothing holds is falling: it lands where it is.
            let c = if c[2] > 2.0 * CUBE_HALF { [c[0], c[1], CUBE_HALF] } else { c };
            // Rise clear of the cube first (opening), so a missed grasp is not dragged along.
            let clear = tcp[2].max(c[2] + 0.08);
            s.push(Segment::to(above(tcp, clear), r, GRIPPER_OPEN, 6));
            s.extend(grasp_and_lift(c, r));
            match layout.bin {
                Some(bin) => s.extend(carry_to_bin(bin)),
                None => s.push(Segment::hold(GRIPPER_CLOSED, 8)),
            }
        }
        Ok(plan)
    }
}

/// Whether `arm`'s gripper is commanded closed in `q`. The command, not the fingers:
/// closed on a 4 cm cube they stay about half open.
fn commanded_closed(q: &Action, arm: Arm) -> bool {
    q[arm.gripper()] < 0.5 * GRIPPER_OPEN
}

/// Control steps of a sequence of segments.
fn total_steps(s: &[Segment]) -> usize {
    s.iter().map(|x| x.steps).sum()
}

/// Where `arm`'s tool centre (its `{arm}_tcp` site) is now.
fn tool_centre(env: &SimEnv, arm: Arm) -> Result<V3> {
    Ok(env.data.site_xpos()[env.site_id(&format!("{}_tcp", arm.name()))?])
}

/// Height of a button's cap top above its base (cap centre + half height).
const BUTTON_TOP: f64 = 0.03 + 0.008;
/// The height above a button's cap the approach ends at, before pressing.
const BUTTON_ABOVE: f64 = BUTTON_TOP + 0.03;
/// Approach height over a button.
const BUTTON_APPROACH: f64 = 0.14;

/// Over the button at `b`, then down to just above its cap.
fn approach_button(b: V3) -> [Segment; 2] {
    let r = tool_down(0.0);
    [
        Segment::to([b[0], b[1], BUTTON_APPROACH], r, GRIPPER_CLOSED, 14),
        Segment::to([b[0], b[1], BUTTON_ABOVE], r, GRIPPER_CLOSED, 8),
    ]
}

/// Press the button at `b` through most of its travel, hold, rise.
fn press_button(b: V3) -> [Segment; 3] {
    let r = tool_down(0.0);
    [
        Segment::to([b[0], b[1], BUTTON_TOP - 0.004], r, GRIPPER_CLOSED, 8),
        Segment::hold(GRIPPER_CLOSED, 6),
        Segment::to([b[0], b[1], 0.16], r, GRIPPER_CLOSED, 10),
    ]
}

/// press_buttons from the current state: an arm whose tool is over its button (within 2 cm
/// across, at most at the approach height) goes on down from where it is rather than
/// rising to the approach again; a gripper not yet closed closes first; the arm with less
/// to do first waits, so both reach the bottom together as in the expert's plan (success
/// needs both pressed at once).
fn press_from(env: &SimEnv, q0: Action, buttons: [V3; 2]) -> Result<Plan> {
    let mut before: [Vec<Segment>; 2] = [Vec::new(), Vec::new()];
    for (arm, b) in Arm::BOTH.into_iter().zip(buttons) {
        let tcp = tool_centre(env, arm)?;
        let over = (tcp[0] - b[0]).hypot(tcp[1] - b[1]) < 0.02 && tcp[2] <= BUTTON_APPROACH + 0.005;
        let s = &mut before[arm as usize];
        if !commanded_closed(&q0, arm) {
            s.push(Segment::hold(GRIPPER_CLOSED, 4));
        }
        if !over {
            s.extend(approach_button(b));
        } else if tcp[2] > BUTTON_ABOVE + 0.005 {
            s.push(approach_button(b)[1].clone());
        }
    }
    let longest = before.iter().map(|s| total_steps(s)).max().unwrap_or(0);
    let mut plan = Plan::new(q0);
    for (a, pre) in before.into_iter().enumerate() {
        let wait = longest - total_steps(&pre);
        let s = &mut plan.arms[a];
        if wait > 0 {
            s.push(Segment::hold(GRIPPER_CLOSED, wait));
        }
        s.extend(pre);
        s.extend(press_button(buttons[a]));
    }
    Ok(plan)
}

/// Largest tool-centre-to-cube distance at which a closed gripper above the table counts as
/// holding the cube (the cube's half diagonal plus slack).
const HELD_GAP: f64 = 0.035;

/// Approach the cube at `c` from above with the tool at `r`, close on it and lift it.
fn grasp_and_lift(c: V3, r: M3) -> [Segment; 4] {
    [
        Segment::to([c[0], c[1], 0.14], r, GRIPPER_OPEN, 12),
        Segment::to([c[0], c[1], c[2] + 0.005], r, GRIPPER_OPEN, 10),
        Segment::hold(GRIPPER_CLOSED, 6),
        Segment::to([c[0], c[1], 0.20], r, GRIPPER_CLOSED, 12),
    ]
}

/// Carry a held cube above `bin`, lower it, let go and rise.
fn carry_to_bin(bin: V3) -> [Segment; 4] {
    let rb = tool_down(0.0);
    [
        Segment::to([bin[0], bin[1], 0.20], rb, GRIPPER_CLOSED, 16),
        Segment::to([bin[0], bin[1], 0.13], rb, GRIPPER_CLOSED, 8),
        Segment::hold(GRIPPER_OPEN, 6),
        Segment::to([bin[0], bin[1], 0.22], rb, GRIPPER_OPEN, 10),
    ]
}

/// The yaw of a cube's faces about world z from its rotation (row-major): of its x and y
/// axes, the one closer to horizontal (a cube knocked onto its side still has one).
fn cube_yaw(m: &M3) -> f64 {
    let (x, y) = ([m[0], m[3], m[6]], [m[1], m[4], m[7]]);
    let a = if x[2].abs() <= y[2].abs() { x } else { y };
    a[1].atan2(a[0])
}

/// The cube yaw the fingers close across, folded into (-pi/4, pi/4] so the wrist turns the
/// least.
fn grasp_yaw(yaw: f64) -> f64 {
    let q = std::f64::consts::FRAC_PI_2;
    let mut y = yaw % q;
    if y > q / 2.0 {
        y -= q;
    }
    if y <= -q / 2.0 {
        y += q;
    }
    y
}

/// Tool pointing straight down (approach axis x = -z), fingers closing along the
/// horizontal direction at `yaw` from world y.
pub fn tool_down(yaw: f64) -> M3 {
    let x = [0.0, 0.0, -1.0];
    let y = [-yaw.sin(), yaw.cos(), 0.0];
    from_cols(x, y, cross(x, y))
}

/// A piece of one arm's plan: move the tool centre in a straight line to a pose (or stay)
/// while the gripper target moves to `gripper`, over `steps` control steps.
#[derive(Debug, Clone)]
pub struct Segment {
    pub target: Option<(V3, M3)>,
    pub gripper: f64,
    pub steps: usize,
}

impl Segment {
    pub fn to(pos: V3, rot: M3, gripper: f64, steps: usize) -> Self {
        Self { target: Some((pos, rot)), gripper, steps }
    }
    pub fn hold(gripper: f64, steps: usize) -> Self {
        Self { target: None, gripper, steps }
    }
}

/// Where one arm is in its plan: segment, step within it, the segment's start pose (set
/// on its first step) and start gripper target.
type Cursor = (usize, usize, Option<(V3, M3)>, f64);

/// A two-arm plan executed step by step through IK.
#[derive(Debug, Clone)]
pub struct Plan {
    pub arms: [Vec<Segment>; 2],
    /// Per arm: (segment index, step in segment, start pose, start gripper).
    cursor: [Cursor; 2],
    q: Action,
}

impl Plan {
    pub fn new(q0: Action) -> Self {
        let g = [q0[Arm::Left.gripper()], q0[Arm::Right.gripper()]];
        Self { arms: [Vec::new(), Vec::new()], cursor: [(0, 0, None, g[0]), (0, 0, None, g[1])], q: q0 }
    }

    /// Control steps until both arms are done.
    pub fn len(&self) -> usize {
        self.arms.iter().map(|a| total_steps(a)).max().unwrap_or(0)
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The next joint-target command.
    pub fn next(&mut self, ik: &mut Ik) -> Action {
        for arm in Arm::BOTH {
            let a = arm as usize;
            let (mut seg, mut k, mut start, mut g0) = self.cursor[a];
            while seg < self.arms[a].len() && k >= self.arms[a][seg].steps {
                seg += 1;
                k = 0;
                start = None;
                g0 = self.q[arm.gripper()];
            }
            let Some(s) = self.arms[a].get(seg).cloned() else {
                self.cursor[a] = (seg, k, start, g0);
                continue;
            };
            let alpha = (k + 1) as f64 / s.steps.max(1) as f64;
            if let Some((pos, rot)) = s.target {
                let (p0, _) = *start.get_or_insert_with(|| ik.fk(&self.q, arm));
                let p = [
                    p0[0] + alpha * (pos[0] - p0[0]),
                    p0[1] + alpha * (pos[1] - p0[1]),
                    p0[2] + alpha * (pos[2] - p0[2]),
                ];
                let (q, _) = ik.solve(&self.q, arm, p, &rot);
                self.q[arm.offset()..arm.offset() + 6].copy_from_slice(&q[arm.offset()..arm.offset() + 6]);
            }
            self.q[arm.gripper()] = g0 + alpha * (s.gripper - g0);
            self.cursor[a] = (seg, k + 1, start, g0);
        }
        self.q
    }
}

/// The tool-down home pose of each arm: tool centre above the table in front of the
/// shoulder.
pub fn home_targets() -> [(V3, M3); 2] {
    [([0.14, 0.22, 0.22], tool_down(0.0)), ([0.14, -0.22, 0.22], tool_down(0.0))]
}
