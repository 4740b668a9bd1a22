//! The simulator: experts solve their tasks (and doing nothing does not), ground-truth
//! tracks agree with the rendered segmentation, the MJCF twin matches the URDF, recorded
//! episodes feed the training windows, and bad inputs are named.
#![allow(clippy::unwrap_used)]

use std::path::Path;

use modar_core::Config;
use modar_core::data::episode::read_episode;
use modar_core::data::window;
use modar_sim::record::{RecordOptions, record_episode};
use modar_sim::robot::{RobotDescription, default_urdf};
use modar_sim::rollout::{ExpertPolicy, Policy, PolicyInput, rollout};
use modar_sim::tracks::{TrackFrame, query_pixels, tracks_for};
use modar_sim::{Action, Result, SimEnv, World, scene};

/// Keeps commanding the current targets.
struct Hold;
impl Policy for Hold {
    fn name(&self) -> String {
        "hold".into()
    }
    fn reset(&mut self, _: &World) -> Result<()> {
        Ok(())
    }
    fn act(&mut self, world: &mut World, _: &PolicyInput) -> Result<Vec<Action>> {
        Ok(vec![world.env.target(); 16])
    }
    fn needs_image(&self) -> bool {
        false
    }
}

#[test]
fn experts_solve_every_task_and_holding_still_solves_none() {
    for task in modar_sim::tasks::TASKS {
        let mut world = World::new(task, &default_urdf(), false).unwrap();
        let ok =
            (0..10).filter(|&s| rollout(&mut world, &mut ExpertPolicy::default(), 500 + s).unwrap().success).count();
        assert!(ok >= 9, "{task}: expert {ok}/10");
        let idle = (0..4).filter(|&s| rollout(&mut world, &mut Hold, 500 + s).unwrap().success).count();
        assert_eq!(idle, 0, "{task}: holding still counted as success");
        // the graded measure separates them too
        let expert = rollout(&mut world, &mut ExpertPolicy::default(), 600).unwrap().closest_m;
        let hold = rollout(&mut world, &mut Hold, 600).unwrap().closest_m;
        eprintln!("{task}: closest approach expert {:.1} cm, holding still {:.1} cm", 100.0 * expert, 100.0 * hold);
        assert!(expert < 0.03 && hold > 0.05 && hold.is_finite(), "{task}: expert {expert} m, hold {hold} m");
    }
}

#[test]
fn visible_track_points_land_on_the_body_they_started_on() {
    let mut world = World::new("lift", &default_urdf(), true).unwrap();
    world.reset(7).unwrap();
    let mut plan = world.expert().unwrap();
    let grid = [12, 16];
    let cam = world.env.camera.clone();
    let queries = query_pixels(grid, cam.width, cam.height);
    let nbody = world.env.model.ffi().nbody as usize;
    let (mut frames, mut segs) = (Vec::new(), Vec::new());
    for _ in 0..plan.len() {
        let img = world.env.render().unwrap();
        let hit = vec![queries.iter().map(|&xy| world.env.ray_through_pixel(xy).map(|h| h.0)).collect()];
        let poses = (0..nbody).map(|b| world.env.body_pose(b)).collect();
        frames.push(TrackFrame { depth: img.depth, poses, hit_bodies: hit });
        segs.push(world.env.segmentation());
        let a = plan.next(&mut world.ik);
        world.env.step(&a).unwrap();
    }
    let (mut checked, mut agree, mut moving) = (0, 0, 0);
    let cube = world.env.body_id("cube").unwrap();
    let mut cube_points = 0;
    for t in 0..frames.len() - 8 {
        let tr = tracks_for(&frames, &cam, grid, 0, t, &[8]);
        for (q, p) in tr.chunks_exact(3).enumerate() {
            if p[2] < 0.5 {
                continue;
            }
            let body = frames[t].hit_bodies[0][q].unwrap();
            let (u, v) = (queries[q][0] + p[0] as f64, queries[q][1] + p[1] as f64);
            let seg = segs[t + 8][v as usize * cam.width + u as usize];
            checked += 1;
            agree += usize::from(seg == body as i32);
            if p[0].hypot(p[1]) > 3.0 {
                moving += 1;
            }
            cube_points += usize::from(body == cube);
        }
    }
    assert!(checked > 1000, "{checked}");
    let rate = agree as f64 / checked as f64;
    eprintln!(
        "track/segmentation agreement: {agree}/{checked} visible points ({:.1}%), {moving} moved > 3 px",
        100.0 * rate
    );
    assert!(rate > 0.9, "{agree}/{checked} visible points land on their body");
    assert!(moving > 50, "only {moving} tracked points moved");
    assert!(cube_points > 0, "no query point hit the cube");
}

#[test]
fn the_mujoco_twin_matches_the_urdf() {
    let robot = RobotDescription::load(&default_urdf()).unwrap();
    let xml = scene::scene_xml("check", &robot, "").unwrap();
    let mut env = SimEnv::new(&xml, "check", robot.clone(), false).unwrap();
    let limits = robot.limits();
    let q: Action = std::array::from_fn(|k| {
        let (lo, hi) = limits[k];
        lo + (hi - lo) * (0.2 + 0.6 * ((k as f64 * 0.37).sin() * 0.5 + 0.5))
    });
    env.reset_to(&q);
    // The views' URDF forward kinematics (written independently of the MJCF generator)
    // must put every link where MuJoCo does.
    let views_robot = modar_views::robot::RobotModel::load(&default_urdf()).unwrap();
    assert_eq!(views_robot.actuated, robot.actuated);
    let q32: Vec<f32> = q.iter().map(|&v| v as f32).collect();
    let mut compared = 0;
    for (link, pose) in views_robot.link_poses(&q32) {
        let p = pose.pos;
        let Ok(id) = env.body_id(&link) else { continue };
        let x = env.body_pose(id).0;
        let d = ((x[0] - p[0]).powi(2) + (x[1] - p[1]).powi(2) + (x[2] - p[2]).powi(2)).sqrt();
        assert!(d < 1e-6, "{link}: MuJoCo {x:?} vs URDF {p:?}");
        compared += 1;
    }
    assert_eq!(compared, robot.urdf.links.len() - 2, "every link but the two tool frames is a body");
    let total_urdf: f64 = robot.urdf.links.iter().map(|l| l.inertial.mass.value).sum();
    let total_mj: f64 = env.model.body_mass().iter().sum();
    assert!((total_urdf - total_mj).abs() < 1e-3, "mass {total_urdf} vs {total_mj}");
}

#[test]
fn a_recorded_episode_is_valid_and_cuts_into_model_windows() {
    let dir = std::env::temp_dir().join(format!("modar-sim-record-{}", std::process::id()));
    let mut world = World::new("press_buttons", &default_urdf(), true).unwrap();
    let r = record_episode(&mut world, 3, &dir, &RecordOptions::default(), false).unwrap();
    assert!(r.success);
    let path = r.path.unwrap();
    let ep = read_episode(&path).unwrap();
    assert_eq!(ep.frames.len(), r.frames);
    assert_eq!(ep.meta.track_grids, vec![[12, 16], [4, 4]]);
    assert_eq!(ep.meta.joint_names.len(), 14);
    let depth = ep.frames[0].depth.as_ref().unwrap();
    let table = depth[depth.len() / 2];
    assert!((0.3..2.0).contains(&table), "depth at the image centre {table} m");
    let mut cfg =
        Config::tiny().with_modalities(vec![modar_core::Modality::Tracks, modar_core::Modality::Depth]).unwrap();
    cfg.model.observation = vec![modar_core::Modality::Rgb, modar_core::Modality::Depth];
    let w = window(&ep, &path, 5, &cfg.model, 0).unwrap();
    assert_eq!(w.actions.len(), 16 * 14);
    assert!(w.targets[&modar_core::Modality::Tracks].chunks_exact(3).any(|p| p[2] == 1.0));
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn bad_robot_scene_and_task_names_are_errors_that_say_what() {
    let e = World::new("lift", Path::new("/nonexistent/robot.urdf"), false).unwrap_err().to_string();
    assert!(e.contains("/nonexistent/robot.urdf") && e.contains("no such file"), "{e}");
    let dir = std::env::temp_dir().join(format!("modar-sim-bad-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let bad = dir.join("broken.urdf");
    std::fs::write(&bad, "<robot name=\"x\"><link name=\"a\"/><joint name=\"j\" type=\"revolute\">").unwrap();
    let e = World::new("lift", &bad, false).unwrap_err().to_string();
    assert!(e.contains("broken.urdf") && e.contains("not a valid URDF"), "{e}");
    let one = dir.join("one_arm.urdf");
    std::fs::write(&one, "<robot name=\"x\"><link name=\"a\"/><link name=\"b\"/><joint name=\"j\" type=\"revolute\"><parent link=\"a\"/><child link=\"b\"/><limit lower=\"-1\" upper=\"1\" effort=\"1\" velocity=\"1\"/></joint></robot>").unwrap();
    let e = World::new("lift", &one, false).unwrap_err().to_string();
    assert!(e.contains("one_arm.urdf") && e.contains("1 actuated joints"), "{e}");
    let e = World::new("juggle", &default_urdf(), false).unwrap_err().to_string();
    assert!(e.contains("juggle") && e.contains("place_in_bin"), "{e}");
    let robot = RobotDescription::load(&default_urdf()).unwrap();
    let e = SimEnv::new("<mujoco><worldbody><geom type=\"box\"/></worldbody>", "broken scene", robot, false)
        .unwrap_err()
        .to_string();
    assert!(e.contains("broken scene"), "{e}");
    std::fs::remove_dir_all(&dir).ok();
}

/// The expert, replanning early: a 16-step "prediction" (its next 4 commands, then the
/// last one held) of which it executes the first 4.
#[derive(Default)]
struct EarlyExpert {
    expert: Option<modar_sim::tasks::Plan>,
    plan: Vec<Action>,
}
impl Policy for EarlyExpert {
    fn name(&self) -> String {
        "expert, replanning every 4".into()
    }
    fn reset(&mut self, world: &World) -> Result<()> {
        self.expert = Some(world.expert()?);
        Ok(())
    }
    fn act(&mut self, world: &mut World, _: &PolicyInput) -> Result<Vec<Action>> {
        let expert = self.expert.as_mut().unwrap();
        let chunk: Vec<Action> = (0..4).map(|_| expert.next(&mut world.ik)).collect();
        self.plan = chunk.clone();
        self.plan.resize(16, chunk[3]);
        Ok(chunk)
    }
    fn needs_image(&self) -> bool {
        false
    }
    fn plan(&self) -> Option<&[Action]> {
        Some(&self.plan)
    }
}

/// Counts what it is shown.
#[derive(Default)]
struct Counter {
    starts: usize,
    steps: Vec<usize>,
    plans: Vec<(usize, usize)>,
    images: usize,
    ends: Vec<bool>,
}
impl modar_sim::rollout::RolloutObserver for Counter {
    fn needs_images(&self) -> bool {
        true
    }
    fn on_start(&mut self, _: &mut World) -> Result<()> {
        self.starts += 1;
        Ok(())
    }
    fn on_plan(&mut self, _: &mut World, step: usize, plan: &[Action]) -> Result<()> {
        self.plans.push((step, plan.len()));
        Ok(())
    }
    fn on_step(&mut self, _: &mut World, s: &modar_sim::rollout::StepView) -> Result<()> {
        self.steps.push(s.step);
        self.images += usize::from(s.image.is_some());
        Ok(())
    }
    fn on_end(&mut self, _: &mut World, _: &str, o: &modar_sim::rollout::Outcome) -> Result<()> {
        self.ends.push(o.success);
        Ok(())
    }
}

#[test]
fn observed_rollouts_are_unchanged_and_a_recorded_one_replays_its_commands() {
    use modar_sim::record::RolloutRecorder;
    use modar_sim::rollout::{RolloutObserver, rollout_observed};
    let dir = std::env::temp_dir().join(format!("modar-sim-rollout-{}", std::process::id()));
    std::fs::remove_dir_all(&dir).ok();
    let mut world = World::new("lift", &default_urdf(), true).unwrap();
    let plain = rollout(&mut world, &mut EarlyExpert::default(), 77).unwrap();
    let (mut counter, mut recorder) = (Counter::default(), RolloutRecorder::new(&dir, &[[4, 4]], 4));
    let mut observers: Vec<&mut dyn RolloutObserver> = vec![&mut counter, &mut recorder];
    let seen = rollout_observed(&mut world, &mut EarlyExpert::default(), 77, &mut observers).unwrap();
    // Watching (and rendering every frame) does not change the rollout.
    assert_eq!((seen.success, seen.steps, seen.closest_m), (plain.success, plain.steps, plain.closest_m));
    assert!(seen.success, "the expert lifts the cube");
    assert_eq!(counter.starts, 1);
    assert_eq!(counter.steps, (0..seen.steps).collect::<Vec<_>>(), "every step once, in order");
    assert_eq!(counter.images, seen.steps, "every step rendered");
    let replans: Vec<(usize, usize)> = (0..seen.steps).step_by(4).map(|s| (s, 16)).collect();
    assert_eq!(counter.plans, replans, "a whole 16-step plan at every 4th step");
    assert_eq!(counter.ends, vec![true]);

    // The recorded rollout: every frame, the executed commands, the plans where made.
    assert_eq!(recorder.written.len(), 1);
    let ep = read_episode(&recorder.written[0]).unwrap();
    let meta = ep.meta.rollout.as_ref().unwrap();
    assert_eq!((meta.seed, meta.success, meta.replan_every), (77, true, 4));
    assert_eq!(meta.policy, "expert, replanning every 4");
    assert_eq!(ep.frames.len(), seen.steps);
    // The folder index (training, the workbench's list) counts frames, not chunk messages.
    assert_eq!(modar_core::data::index_dir(&dir).unwrap()[0].frames, seen.steps);
    let with_plan: Vec<usize> = (0..ep.frames.len()).filter(|&i| ep.frames[i].plan.is_some()).collect();
    assert_eq!(with_plan, replans.iter().map(|r| r.0).collect::<Vec<_>>());
    for &i in &with_plan {
        let plan = ep.frames[i].plan.as_ref().unwrap();
        assert_eq!(plan.len(), 16 * 14);
        for k in 0..4.min(ep.frames.len() - i) {
            assert_eq!(&plan[k * 14..(k + 1) * 14], ep.frames[i + k].action.as_deref().unwrap(), "frame {i} row {k}");
        }
    }
    // Replaying the recorded commands from the same seed ends the same way.
    world.reset(77).unwrap();
    let mut closest = f64::INFINITY;
    for f in &ep.frames {
        let a: Action = std::array::from_fn(|k| f.action.as_ref().unwrap()[k] as f64);
        world.env.step(&a).unwrap();
        world.task.update(&world.env);
        closest = closest.min(world.task.gap_m(&world.env).unwrap());
    }
    assert!(world.task.success(&world.env), "the replay lifts the cube too");
    assert!((closest - meta.closest_m).abs() < 2e-3, "closest approach {closest} vs recorded {}", meta.closest_m);
    // The scene's solids are the table and the cube, not the robot.
    let solids = world.env.solids();
    assert!(
        solids.iter().any(|s| s.name.starts_with("cube/")),
        "{:?}",
        solids.iter().map(|s| &s.name).collect::<Vec<_>>()
    );
    assert!(solids.iter().any(|s| s.name.starts_with("world/")), "the table");
    assert!(!solids.iter().any(|s| s.name.contains("hand") || s.name.contains("finger")));
    std::fs::remove_dir_all(&dir).ok();
}

/// The workspace camera frames the objects: the cube covers several times the pixels it
/// covers through the head camera (same seed, same scene), and the episode metadata and
/// `HeadCamera::matching` tell the two cameras apart.
#[test]
fn the_workspace_camera_shows_the_object_larger_and_is_recorded() {
    use modar_sim::scene::{CAMERAS, HEAD_CAMERA, HeadCamera, WORKSPACE_CAMERA};
    let mut pixels = Vec::new();
    for cam in [HEAD_CAMERA, WORKSPACE_CAMERA] {
        let mut world = World::with_camera("lift", &default_urdf(), true, &cam).unwrap();
        world.reset(3).unwrap();
        let cube = world.env.body_id("cube").unwrap() as i32;
        pixels.push(world.env.segmentation().iter().filter(|&&b| b == cube).count());
        assert_eq!(HeadCamera::matching(&world.env.camera), Some(cam), "{}", cam.name);
    }
    assert!(pixels[0] > 0, "the head camera sees the cube");
    assert!(pixels[1] > 2 * pixels[0], "cube pixels: head {} vs workspace {}", pixels[0], pixels[1]);
    let mut moved = HEAD_CAMERA.info(224, 168);
    moved.world_from_camera[3] += 0.01;
    assert_eq!(HeadCamera::matching(&moved), None);
    let e = HeadCamera::by_name("wrist").unwrap_err().to_string();
    assert!(e.contains("wrist") && CAMERAS.iter().all(|c| e.contains(c.name)), "{e}");
}

/// A checkpoint keeps the camera of its training episodes, and the policy built from it
/// renders through that camera; one from a camera the simulator does not have is refused.
#[test]
fn a_policy_evaluates_through_the_camera_it_was_trained_on() {
    use modar_sim::model_policy::ModelPolicy;
    use modar_sim::scene::{HEAD_CAMERA, WORKSPACE_CAMERA};
    let root = std::path::PathBuf::from(env!("MODAR_ROOT"));
    let default = root.join("assets/default/tiny-sim.safetensors");
    let dir = std::env::temp_dir().join(format!("modar-sim-camera-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    assert_eq!(
        ModelPolicy::load(&default, "lift").unwrap().camera(),
        Some(HEAD_CAMERA),
        "checkpoints without a camera"
    );
    let mut ckpt = modar_core::Checkpoint::load(&default).unwrap();
    ckpt.camera = Some(WORKSPACE_CAMERA.info(224, 168));
    let ws = dir.join("ws.safetensors");
    ckpt.save(&ws).unwrap();
    assert_eq!(modar_core::Checkpoint::load(&ws).unwrap().camera, ckpt.camera, "the camera survives a save");
    assert_eq!(ModelPolicy::load(&ws, "lift").unwrap().camera(), Some(WORKSPACE_CAMERA));
    let mut odd = WORKSPACE_CAMERA.info(224, 168);
    odd.fy *= 2.0;
    ckpt.camera = Some(odd);
    ckpt.save(&ws).unwrap();
    let e = ModelPolicy::load(&ws, "lift").err().unwrap().to_string();
    assert!(e.contains("none of the simulator's") && e.contains("workspace"), "{e}");
    std::fs::remove_dir_all(&dir).ok();
}

/// Closes the left gripper 7 cm beside the place_in_bin cube and lifts: a missed grasp,
/// the mistake learned policies make on that task.
#[derive(Default)]
struct MissedGrasp {
    plan: Option<modar_sim::tasks::Plan>,
}
impl Policy for MissedGrasp {
    fn name(&self) -> String {
        "missed grasp".into()
    }
    fn reset(&mut self, world: &World) -> Result<()> {
        use modar_sim::tasks::{GRIPPER_CLOSED, GRIPPER_OPEN, Plan, Segment, tool_down};
        let (c, _) = world.env.body_pose(world.env.body_id("cube")?);
        let beside = |z: f64| [c[0], c[1] + 0.07, z];
        let r = tool_down(0.0);
        let mut plan = Plan::new(world.env.target());
        plan.arms[modar_sim::ik::Arm::Left as usize] = vec![
            Segment::to(beside(0.14), r, GRIPPER_OPEN, 10),
            Segment::to(beside(c[2] + 0.005), r, GRIPPER_OPEN, 8),
            Segment::hold(GRIPPER_CLOSED, 6),
            Segment::to(beside(0.20), r, GRIPPER_CLOSED, 8),
        ];
        self.plan = Some(plan);
        Ok(())
    }
    fn act(&mut self, world: &mut World, _: &PolicyInput) -> Result<Vec<Action>> {
        let plan = self.plan.as_mut().unwrap();
        Ok((0..16).map(|_| plan.next(&mut world.ik)).collect())
    }
    fn needs_image(&self) -> bool {
        false
    }
}

/// Executes `plan` to its end; whether the task is solved then.
fn run_plan(world: &mut World, mut plan: modar_sim::tasks::Plan) -> bool {
    for _ in 0..plan.len() {
        let a = plan.next(&mut world.ik);
        world.env.step(&a).unwrap();
        world.task.update(&world.env);
    }
    world.task.success(&world.env)
}

/// The expert replans from the state it finds, not from the episode's first layout: it
/// retries after a missed grasp, follows a cube that moved, carries on with a cube already
/// in the gripper, presses on from above the buttons; and `record_takeover` writes only its part, starting where the policy
/// left the robot, with the policy and handover step in the metadata.
#[test]
fn the_expert_replans_after_a_missed_grasp_a_moved_cube_a_held_one_and_a_press_under_way() {
    use modar_sim::record::record_takeover;
    let dir = std::env::temp_dir().join(format!("modar-sim-takeover-{}", std::process::id()));
    std::fs::remove_dir_all(&dir).ok();
    let mut world = World::new("place_in_bin", &default_urdf(), true).unwrap();
    let seed = 900;
    assert!(!rollout(&mut world, &mut MissedGrasp::default(), seed).unwrap().success, "the missed grasp alone fails");

    // A missed grasp, then the expert: it rises, opens, grasps again and puts the cube away.
    let opts = RecordOptions { grids: vec![[4, 4]], actionless: false };
    let r = record_takeover(&mut world, &mut MissedGrasp::default(), seed, 32, &dir, &opts, false).unwrap();
    assert!(r.success, "the expert recovers from the missed grasp");
    let ep = read_episode(r.path.as_ref().unwrap()).unwrap();
    let meta = ep.meta.takeover.as_ref().unwrap();
    assert_eq!(
        (meta.policy.as_str(), meta.seed, meta.handover_step, meta.policy_solved),
        ("missed grasp", seed, 32, false)
    );
    assert!(ep.meta.rollout.is_none(), "a demonstration, not a rollout");
    assert_eq!(ep.frames.len(), r.frames);
    // Its first frame is the state after the policy's 32 steps.
    world.reset(seed).unwrap();
    let mut missed = MissedGrasp::default();
    missed.reset(&world).unwrap();
    let input = PolicyInput { task: "place_in_bin", step: 0, image: None, proprio: world.env.proprio() };
    for chunk in 0..2 {
        for a in missed.act(&mut world, &PolicyInput { step: 16 * chunk, ..input }).unwrap() {
            world.env.step(&a).unwrap();
        }
    }
    let q: Vec<f32> = world.env.proprio().iter().map(|&v| v as f32).collect();
    assert_eq!(ep.frames[0].proprio.as_deref(), Some(q.as_slice()));
    // The gripper was closed on air at the handover; the expert's first commands open it.
    let gripper = modar_sim::ik::Arm::Left.gripper();
    assert!(q[gripper] < 0.01, "closed at the handover: {}", q[gripper]);
    let opened = ep.frames[..6].iter().map(|f| f.action.as_ref().unwrap()[gripper]).fold(0.0, f32::max);
    assert!(opened > 0.03, "the expert opens before grasping again: {opened}");

    // A cube pushed 6 cm: the open-loop plan of the first layout misses it, the replan does not.
    let push = |world: &mut World| {
        world.reset(seed).unwrap();
        let adr = world.env.joint_qpos("cube").unwrap();
        world.env.data.qpos_mut()[adr + 1] -= 0.06;
        world.env.data.forward();
    };
    push(&mut world);
    let open_loop = world.expert().unwrap();
    assert!(!run_plan(&mut world, open_loop), "the first layout's plan grasps where the cube was");
    push(&mut world);
    let replanned = world.task.replan(&world.env, world.env.target()).unwrap();
    assert!(run_plan(&mut world, replanned), "the replan follows the cube");

    // A cube already lifted: the replan only carries it to the bin (no second grasp).
    world.reset(seed).unwrap();
    let mut expert = world.expert().unwrap();
    let full = expert.len();
    for _ in 0..40 {
        let a = expert.next(&mut world.ik);
        world.env.step(&a).unwrap();
        world.task.update(&world.env);
    }
    let carry = world.task.replan(&world.env, world.env.target()).unwrap();
    assert_eq!(carry.len(), full - 40, "carry, lower, open, rise: the rest of the expert's plan");
    assert!(run_plan(&mut world, carry));

    // lift, with the cube already up: the replan holds on to it rather than letting go.
    let mut world = World::new("lift", &default_urdf(), false).unwrap();
    world.reset(seed).unwrap();
    let mut expert = world.expert().unwrap();
    for _ in 0..40 {
        let a = expert.next(&mut world.ik);
        world.env.step(&a).unwrap();
        world.task.update(&world.env);
    }
    assert!(world.task.success(&world.env), "lifted after 40 expert steps");
    let mut hold = world.task.replan(&world.env, world.env.target()).unwrap();
    let right = modar_sim::ik::Arm::Right.gripper();
    for _ in 0..hold.len() {
        let a = hold.next(&mut world.ik);
        assert!(a[right] < 0.005, "the gripper stays closed: {}", a[right]);
        world.env.step(&a).unwrap();
        world.task.update(&world.env);
    }
    assert!(world.task.success(&world.env), "still lifted");

    // press_buttons: from the start the replan is the expert's plan; with both tools already
    // above their caps it only presses (no second approach from above) and still succeeds.
    let mut world = World::new("press_buttons", &default_urdf(), false).unwrap();
    world.reset(seed).unwrap();
    let mut expert = world.expert().unwrap();
    assert_eq!(world.task.replan(&world.env, world.env.target()).unwrap().len(), expert.len());
    for _ in 0..26 {
        let a = expert.next(&mut world.ik);
        world.env.step(&a).unwrap();
        world.task.update(&world.env);
    }
    let press = world.task.replan(&world.env, world.env.target()).unwrap();
    assert_eq!(press.len(), 24, "press, hold, rise");
    assert!(!world.task.success(&world.env) && run_plan(&mut world, press), "both pressed at once");
    std::fs::remove_dir_all(&dir).ok();
}

/// The scripted expert, with the cube moved `dx` metres away from the robot after it planned.
struct MovedCube {
    expert: ExpertPolicy,
    dx: f64,
}
impl Policy for MovedCube {
    fn name(&self) -> String {
        "expert, cube moved".into()
    }
    fn reset(&mut self, world: &World) -> Result<()> {
        self.expert.reset(world)
    }
    fn act(&mut self, world: &mut World, input: &PolicyInput) -> Result<Vec<Action>> {
        if input.step == 0 {
            let adr = world.env.joint_qpos("cube")?;
            world.env.data.qpos_mut()[adr] += self.dx;
            world.env.data.forward();
        }
        self.expert.act(world, input)
    }
    fn needs_image(&self) -> bool {
        false
    }
}

#[test]
fn rollouts_report_their_layout_and_where_the_grasp_was_aimed() {
    for task in ["lift", "place_in_bin"] {
        let mut world = World::new(task, &default_urdf(), false).unwrap();
        let o = rollout(&mut world, &mut ExpertPolicy::default(), 700).unwrap();
        world.reset(700).unwrap();
        assert_eq!(o.layout.as_ref(), world.task.layout(), "{task}: the outcome's layout is the episode's");
        let g = o.grasp.unwrap_or_else(|| panic!("{task}: the expert closes its gripper"));
        let [dx, dy, dz] = g.offset_m;
        assert!(dx.hypot(dy) < 0.01 && dz.abs() < 0.02, "{task}: the expert aims at the cube: {:?}", g.offset_m);
        assert!(g.step > 8 && g.step < o.steps, "{task}: grasp at step {}", g.step);
        // the same plan with the cube 10 cm further out (clear of the fingers): the offset says so
        let moved = rollout(&mut world, &mut MovedCube { expert: ExpertPolicy::default(), dx: 0.10 }, 700).unwrap();
        let m = moved.grasp.unwrap();
        assert!((m.offset_m[0] - (dx - 0.10)).abs() < 0.003, "{task}: moved 10 cm, offset {:?}", m.offset_m);
        assert!((m.offset_m[1] - dy).abs() < 0.003, "{task}: moved along x only, offset {:?}", m.offset_m);
        assert!(!moved.success, "{task}: a grasp 10 cm off does not succeed");
        assert_eq!(m.step, g.step, "{task}: the plan closes at the same step");
        // never closing on anything, and a task without a cube, report no grasp
        assert_eq!(rollout(&mut world, &mut Hold, 700).unwrap().grasp, None, "{task}: holding still");
    }
    let mut world = World::new("press_buttons", &default_urdf(), false).unwrap();
    let o = rollout(&mut world, &mut ExpertPolicy::default(), 700).unwrap();
    assert!(o.grasp.is_none() && o.layout.as_ref().is_some_and(|l| l.buttons.is_some() && l.cube.is_none()));
}

#[test]
fn several_action_samples_execute_their_mean_or_their_medoid() {
    use modar_core::config::ActionConsensus;
    use modar_core::data::{LiveFrame, live_observation};
    use modar_core::sampling::{NoObserver, SampleOptions, sample};
    use modar_sim::model_policy::ModelPolicy;
    use modar_sim::rollout::Policy as _;
    let default = std::path::PathBuf::from(env!("MODAR_ROOT")).join("assets/default/tiny-sim.safetensors");
    let mut world = World::new("place_in_bin", &default_urdf(), true).unwrap();
    world.reset(1_000_021).unwrap();
    let image = world.env.render().unwrap();
    let input = PolicyInput { task: "place_in_bin", step: 0, image: Some(&image), proprio: world.env.proprio() };
    // the first chunk of `k` samples for episode seeds 0..6, flattened
    let chunks = |k: usize, how: ActionConsensus, world: &mut World| -> Vec<Vec<f64>> {
        let mut p = ModelPolicy::load(&default, "place_in_bin").unwrap().with_action_samples(k).unwrap();
        p = p.with_action_consensus(how);
        (0..6)
            .map(|s| {
                world.seed = s;
                p.reset(world).unwrap();
                p.act(world, &input).unwrap().concat()
            })
            .collect()
    };
    let spread = |c: &[Vec<f64>]| -> f64 {
        let n = c.len() as f64;
        (0..c[0].len())
            .map(|i| {
                let m = c.iter().map(|r| r[i]).sum::<f64>() / n;
                c.iter().map(|r| (r[i] - m).powi(2)).sum::<f64>() / n
            })
            .sum::<f64>()
            .sqrt()
    };
    let (one, eight) = (chunks(1, ActionConsensus::Mean, &mut world), chunks(8, ActionConsensus::Mean, &mut world));
    let (one_m, medoid) =
        (chunks(1, ActionConsensus::Medoid, &mut world), chunks(8, ActionConsensus::Medoid, &mut world));
    assert_eq!(one, one_m, "one sample is that sample, whatever the consensus");
    let (s1, s8) = (spread(&one), spread(&eight));
    eprintln!("first-chunk spread over 6 seeds: one draw {s1:.4}, mean of 8 {s8:.4}");
    // independent draws average out: 1/sqrt(8) = 0.35 of the spread in expectation
    assert!(s8 < 0.6 * s1, "one draw {s1}, mean of 8 {s8}");
    assert!(one.iter().zip(&eight).all(|(a, b)| a != b), "averaging changes every chunk");

    // the mean is over the 8 draws of one batch: the model sampled on the repeated observation
    let ckpt = modar_core::Checkpoint::load(&default).unwrap();
    let model = ckpt.model(modar_core::checkpoint::WeightSet::Ema, &default, &candle_core::Device::Cpu).unwrap();
    let q: Vec<f32> = input.proprio.iter().map(|&v| v as f32).collect();
    let size = (modar_sim::scene::IMAGE_HEIGHT, modar_sim::scene::IMAGE_WIDTH);
    let live = LiveFrame { rgb: &image.rgb, depth: &image.depth, size, depth_size: size, dino: None };
    let task = ckpt.tasks.iter().position(|t| t == "place_in_bin").unwrap() as u32;
    let obs = live_observation(&model.config().model, &live, Some(&q), task, &candle_core::Device::Cpu).unwrap();
    let obs8 = obs.repeat_each(8).unwrap();
    assert_eq!(obs8.batch_size().unwrap(), 8);
    let opts = SampleOptions { context_tau: ckpt.config.sampling.context_tau, ..SampleOptions::from_config(&model, 3) };
    let out = sample(&model, &obs8, opts, &mut NoObserver).unwrap();
    let a = out.streams[&modar_core::stream::Stream::Actions].to_dtype(candle_core::DType::F64).unwrap();
    let mean: Vec<f64> = a.mean(0).unwrap().flatten_all().unwrap().to_vec1().unwrap();
    let executed = &eight[3];
    let worst = mean.iter().zip(executed).map(|(a, b)| (a - b).abs()).fold(0.0, f64::max);
    assert!(worst < 1e-5, "the executed chunk is the batch mean: {worst}");
    let rows: Vec<Vec<f32>> =
        a.to_dtype(candle_core::DType::F32).unwrap().narrow(1, 0, 1).unwrap().squeeze(1).unwrap().to_vec2().unwrap();
    assert!(rows.windows(2).all(|w| w[0] != w[1]), "each of the 8 draws has its own noise");
    // the medoid is one of the 8 draws, the one with the least summed distance to the rest
    let draws: Vec<Vec<f64>> = (0..8).map(|i| a.get(i).unwrap().flatten_all().unwrap().to_vec1().unwrap()).collect();
    let dist = |x: &[f64], y: &[f64]| x.iter().zip(y).map(|(p, q)| (p - q).powi(2)).sum::<f64>().sqrt();
    let total: Vec<f64> = draws.iter().map(|d| draws.iter().map(|o| dist(d, o)).sum()).collect();
    let best = (0..8).min_by(|&i, &j| total[i].total_cmp(&total[j])).unwrap();
    assert!(dist(&draws[best], &medoid[3]) < 1e-5, "the executed chunk is draw {best}");
    assert!(ModelPolicy::load(&default, "lift").unwrap().with_action_samples(0).is_err());
    assert!(ModelPolicy::load(&default, "lift").unwrap().with_action_samples(65).is_err());
}
