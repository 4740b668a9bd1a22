//! `modar sim`: list tasks, record demonstrations, evaluate policies in closed loop.

mod aloha;
mod eval_json;
mod policy;

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result};
use clap::Subcommand;
use modar_sim::World;
use modar_sim::record::{RecordOptions, RolloutRecorder, record_episode, record_takeover};
use modar_sim::robot::default_urdf;
use modar_sim::rollout::{ExpertPolicy, Policy, RolloutObserver, rollout_observed};
use modar_sim::scene::HeadCamera;
use modar_sim::tasks::{TASKS, describe};
use modar_views::rollout_log::{RolloutLog, rollout_blueprint, rollout_root};

use self::eval_json::{EvalRow, episode_json};
use self::policy::{PolicyOverrides, live_dino, model_policy, parse_handovers};
use super::{bar, parse_grids};
use crate::session::dino::DinoSetup;
use crate::session::rerun::recording;
use crate::session::rollout::RolloutRerun;
use crate::session::video::RolloutVideo;

/// First seed of `modar sim eval` by default: far from the recording seeds, so evaluation
/// runs on held-out initial conditions.
pub const EVAL_SEED: u64 = 1_000_000;

#[derive(Debug, Subcommand)]
pub enum SimCommand {
    /// List the tasks.
    Tasks,
    /// Record scripted-expert demonstrations as episode files (failed attempts are
    /// skipped and the next seed is tried).
    Record {
        /// A task name (see `modar sim tasks`) or `all`; `aloha_transfer_cube` and
        /// `aloha_insertion` record ALOHA's scene with its scripted expert (RGB and depth
        /// from the `top` camera, the 14-D joint state and actions; seeds are gym-aloha's).
        #[arg(long)]
        task: String,
        /// Image size HEIGHTxWIDTH of ALOHA recordings (the `top` camera rendered at it).
        #[arg(long, default_value = "240x320")]
        aloha_size: String,
        /// Episodes to write per task.
        #[arg(long)]
        episodes: usize,
        /// Output folder.
        #[arg(long)]
        out: PathBuf,
        /// First seed (episode k uses seed + k, skipping failures).
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Record without actions and proprio (video-only demonstrations).
        #[arg(long)]
        actionless: bool,
        /// Keep the episodes already in --out (one file per seed, written whole) and record
        /// only the seeds missing: an interrupted recording continues where it stopped.
        #[arg(long)]
        resume: bool,
        /// The scene camera: head (the whole table, the default) or workspace (framing the
        /// objects, several times larger in a downscaled frame). Episodes record it, a
        /// checkpoint keeps its training episodes', and `sim eval` renders through that one.
        #[arg(long, default_value = "head")]
        camera: String,
        /// Track query grids, e.g. 12x16,4x4 (the paper's and the tiny preset's).
        #[arg(long, default_value = DEFAULT_GRIDS)]
        grids: String,
        /// The robot description (default: assets/urdf/bimanual.urdf).
        #[arg(long)]
        urdf: Option<PathBuf>,
        /// Also compute DINOv2 features of every frame (12x16 patches) with these weights
        /// (model.safetensors in the Hugging Face layout), as `modar data dino` does.
        #[arg(long)]
        dino_weights: Option<PathBuf>,
        /// Reduce the DINO features with this PCA basis (the dino_pca.safetensors that
        /// `modar data dino --pca` fit on a folder, so new episodes match it).
        #[arg(long, requires = "dino_weights")]
        dino_pca: Option<PathBuf>,
        /// Record the scripted expert taking over from this checkpoint part-way: the policy
        /// drives each episode's first --handover steps, then the expert replans from the
        /// state it left and only the expert's part is written (demonstrations of recovering
        /// from the policy's own mistakes; the metadata names the policy and handover step).
        #[arg(long)]
        takeover: Option<PathBuf>,
        /// Control steps the --takeover policy drives before the expert, cycled over the
        /// attempts (default: 16,32,48,64).
        #[arg(long, requires = "takeover")]
        handover: Option<String>,
        /// Context noise of the --takeover policy at inference (default: the checkpoint's
        /// sampling.context_tau).
        #[arg(long, requires = "takeover", value_parser = super::context_tau)]
        context_tau: Option<f64>,
    },
    /// A contact sheet (PNG) of the scripted expert's episode: frames from start to end.
    Snapshot {
        #[arg(long)]
        task: String,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Frames on the sheet.
        #[arg(long, default_value_t = 4)]
        panels: usize,
        /// The scene camera (head or workspace).
        #[arg(long, default_value = "head")]
        camera: String,
        /// Output PNG.
        #[arg(long)]
        out: PathBuf,
    },
    /// Closed-loop success rates with 95 % Wilson intervals: the policy replans every
    /// 16 steps (or --replan-every).
    Eval {
        /// A checkpoint from `modar train`; repeat to evaluate several on the same seeds
        /// (omit to evaluate the scripted expert).
        #[arg(long)]
        checkpoint: Vec<PathBuf>,
        /// Control steps executed from each predicted chunk before the policy replans
        /// (1 to 16; checkpoints only; default: the checkpoint's sampling.replan_every, else
        /// the whole chunk).
        #[arg(long)]
        replan_every: Option<usize>,
        #[command(flatten)]
        sampling: super::SamplingArgs,
        /// Also write the results as JSON lines (one per checkpoint and task) to this file:
        /// successes, Wilson interval, closest approach, the context tau sampled with and
        /// the seeds of the failed episodes.
        #[arg(long)]
        json: Option<PathBuf>,
        /// A task name or `all` (the project's three), or `aloha_transfer_cube` /
        /// `aloha_insertion`: ALOHA's scene, 400 steps per episode, success at gym-aloha's
        /// reward 4, seeds drawn as gym-aloha draws them.
        #[arg(long, default_value = "all")]
        task: String,
        /// Episodes per task.
        #[arg(long, default_value_t = 20)]
        episodes: usize,
        /// First seed (default: held-out seeds from 1,000,000).
        #[arg(long, default_value_t = EVAL_SEED)]
        seed: u64,
        /// The scene camera for the scripted expert (head or workspace). A checkpoint is
        /// evaluated through the camera its training episodes were recorded with; naming
        /// another one is an error.
        #[arg(long)]
        camera: Option<String>,
        #[arg(long)]
        urdf: Option<PathBuf>,
        /// Write every rollout as an episode file into this folder (the camera, joints,
        /// executed commands, the policy's chunks and ground-truth tracks), for `modar
        /// inspect` and the workbench; one subfolder per checkpoint when there are several.
        #[arg(long)]
        record: Option<PathBuf>,
        /// Write every rollout as an MP4 into this folder (`{task}_{seed}.mp4`, one
        /// subfolder per checkpoint when there are several), at the control rate: the
        /// camera, the rgb futures the policy predicted at its last replanning beside it,
        /// the outcome over the last frames. Encoded by FFmpeg (H.264).
        #[arg(long)]
        video: Option<PathBuf>,
        /// DINOv2 weights for checkpoints that observe DINO (the encoder their training
        /// episodes were annotated with, `modar data dino`): features of every live frame.
        #[arg(long)]
        dino_weights: Option<PathBuf>,
        /// The PCA basis those episodes were reduced with (their folder's dino_pca.safetensors).
        #[arg(long, requires = "dino_weights")]
        dino_pca: Option<PathBuf>,
        /// Also log every rollout to Rerun (camera, robot, objects, predicted tool paths and
        /// joint curves, outcome) on a `sim_step` timeline.
        #[command(flatten)]
        sink: super::inspect::SinkArgs,
    },
}

/// Track grids of recorded episodes: the paper preset's and the tiny preset's.
const DEFAULT_GRIDS: &str = "12x16,4x4";

fn tasks_of(name: &str) -> Result<Vec<&'static str>> {
    if name == "all" {
        return Ok(TASKS.to_vec());
    }
    let t = modar_sim::tasks::Task::by_name(name)?;
    Ok(vec![t.name])
}

pub fn run(cmd: SimCommand) -> Result<()> {
    match cmd {
        SimCommand::Tasks => {
            for t in TASKS {
                let task = modar_sim::tasks::Task::by_name(t)?;
                println!("{t:<14} up to {:>3} steps  {}", task.max_steps(), describe(t));
            }
            Ok(())
        }
        SimCommand::Record { task, episodes, out, seed, resume, aloha_size, .. } if task.starts_with("aloha_") => {
            aloha::record(&task, episodes, &out, seed, resume, &aloha_size)
        }
        SimCommand::Record {
            task,
            aloha_size: _,
            episodes,
            out,
            seed,
            actionless,
            resume,
            camera,
            grids,
            urdf,
            dino_weights,
            dino_pca,
            takeover,
            handover,
            context_tau,
        } => {
            let camera = HeadCamera::by_name(&camera)?;
            anyhow::ensure!(episodes > 0, "--episodes must be at least 1");
            // One recorder per folder: a second `sim record --out` on it is refused.
            let _lock = super::lock_episode_folder(&out, &format!("modar sim record --out {}", out.display()))?;
            let handovers = parse_handovers(handover.as_deref().unwrap_or("16,32,48,64"))?;
            let live = match &takeover {
                Some(_) => live_dino(dino_weights.as_deref(), dino_pca.as_deref())?,
                None => None,
            };
            let opts = RecordOptions { grids: parse_grids(&grids).context("--grids")?, actionless };
            let urdf = urdf.unwrap_or_else(default_urdf);
            let dino = dino_weights
                .as_deref()
                .map(|w| DinoSetup::for_live(w, dino_pca.as_deref(), "DINO features"))
                .transpose()?;
            let mut dino_secs = 0.0;
            for name in tasks_of(&task)? {
                let mut world = World::with_camera(name, &urdf, true, &camera)?;
                let mut policy = takeover
                    .as_deref()
                    .map(|p| {
                        model_policy(
                            p,
                            name,
                            Some(camera),
                            live.as_ref(),
                            &PolicyOverrides { context_tau, ..Default::default() },
                        )
                    })
                    .transpose()?;
                let pb = bar(episodes as u64);
                pb.set_message(name);
                let (mut written, mut tried, mut s) = (0, 0, seed);
                let (mut sim_ms, mut post_ms, mut frames) = (0.0, 0.0, 0usize);
                let (t, mut kept) = (Instant::now(), 0usize);
                while written < episodes {
                    // Episodes are renamed into place whole, so one that exists is complete.
                    if resume && out.join(format!("{name}_{s:05}.mcap")).exists() {
                        (written, kept, s) = (written + 1, kept + 1, s + 1);
                        pb.inc(1);
                        continue;
                    }
                    anyhow::ensure!(
                        tried < 3 * episodes + 10,
                        "{name}: the expert failed too often ({tried} attempts for {written} episodes)"
                    );
                    let r = match policy.as_mut() {
                        None => record_episode(&mut world, s, &out, &opts, false)?,
                        Some(p) => {
                            let h = handovers[tried % handovers.len()];
                            record_takeover(&mut world, p, s, h, &out, &opts, false)?
                        }
                    };
                    tried += 1;
                    s += 1;
                    if r.success {
                        if let (Some(setup), Some(path)) = (&dino, &r.path)
                            && let modar_core::dino::annotate::Annotated::Written { encode_secs, .. } =
                                setup.annotate(path, true)?
                        {
                            dino_secs += encode_secs;
                        }
                        written += 1;
                        sim_ms += r.sim_ms_per_frame * r.frames as f64;
                        post_ms += r.post_ms_per_frame * r.frames as f64;
                        frames += r.frames;
                        pb.inc(1);
                    }
                }
                pb.finish_and_clear();
                if kept > 0 {
                    println!("{name}: kept {kept} episodes already in {} (--resume)", out.display());
                }
                println!(
                    "{name}: wrote {} episodes ({frames} frames, {} failed attempts skipped) to {} in {:.1} s; per frame {:.1} ms simulate+render+rays, {:.1} ms tracks+write",
                    written - kept,
                    tried - (written - kept),
                    out.display(),
                    t.elapsed().as_secs_f64(),
                    sim_ms / frames.max(1) as f64,
                    post_ms / frames.max(1) as f64
                );
                if dino.is_some() {
                    println!("  DINO features: {:.1} frames/s", frames as f64 / f64::max(dino_secs, 1e-9));
                    dino_secs = 0.0;
                }
            }
            Ok(())
        }
        SimCommand::Snapshot { task, seed, panels, camera, out } => {
            let name = modar_sim::tasks::Task::by_name(&task)?.name;
            let mut world = World::with_camera(name, &default_urdf(), true, &HeadCamera::by_name(&camera)?)?;
            let (w, h, rgb, success) = modar_sim::record::contact_sheet(&mut world, seed, panels)?;
            image::save_buffer(&out, &rgb, w as u32, h as u32, image::ExtendedColorType::Rgb8)
                .with_context(|| format!("writing {}", out.display()))?;
            println!(
                "{name} seed {seed}: expert {}; wrote {}",
                if success { "succeeded" } else { "failed" },
                out.display()
            );
            Ok(())
        }
        SimCommand::Eval {
            checkpoint,
            replan_every,
            sampling,
            json,
            task,
            episodes,
            seed,
            camera,
            urdf,
            record,
            video,
            dino_weights,
            dino_pca,
            sink,
        } => {
            let asked = camera.as_deref().map(HeadCamera::by_name).transpose()?;
            anyhow::ensure!(episodes > 0, "--episodes must be at least 1");
            anyhow::ensure!(
                replan_every.is_none_or(|n| (1..=modar_sim::rollout::CHUNK).contains(&n)),
                "--replan-every must be 1 to {}",
                modar_sim::rollout::CHUNK
            );
            let overrides = PolicyOverrides {
                context_tau: sampling.context_tau,
                action_samples: sampling.action_samples.map(|k| k as usize),
                action_consensus: sampling.action_consensus,
                replan_every,
                // before the first tensor op (`cpu_ranks::prepare_sampling`); policies run on the CPU
                ranks: super::cpu_ranks::prepare_sampling(sampling.cpu_ranks, &candle_core::Device::Cpu)?,
            };
            if task.starts_with("aloha_") {
                let unsupported = [
                    ("--camera", camera.is_some()),
                    ("--urdf", urdf.is_some()),
                    ("--record", record.is_some()),
                    ("--dino-weights", dino_weights.is_some()),
                    ("--save/--connect/--spawn", sink.optional().is_some()),
                ];
                if let Some((flag, _)) = unsupported.iter().find(|(_, given)| *given) {
                    anyhow::bail!(
                        "{flag} is for the project's own scene tasks; ALOHA's evaluation takes --json and --video"
                    );
                }
                return aloha::eval(&aloha::AlohaEval {
                    task: &task,
                    checkpoints: &checkpoint,
                    episodes,
                    seed,
                    overrides,
                    json: json.as_deref(),
                    video: video.as_deref(),
                });
            }
            let urdf = urdf.unwrap_or_else(default_urdf);
            let policies: Vec<Option<PathBuf>> =
                if checkpoint.is_empty() { vec![None] } else { checkpoint.into_iter().map(Some).collect() };
            let tasks = tasks_of(&task)?;
            // Several checkpoints: each gets its own prefix (entity roots, record subfolder).
            let prefix = |k: usize, path: &Option<PathBuf>| -> String {
                if policies.len() == 1 {
                    return String::new();
                }
                let stem = path.as_ref().and_then(|p| p.file_stem()).map(|s| s.to_string_lossy().to_string());
                format!("{k}_{}/", stem.unwrap_or_else(|| "expert".into()))
            };
            let sink = sink.optional();
            let rec = sink.as_ref().map(|s| recording(s, "modar_sim_eval")).transpose()?;
            let robot = rec.as_ref().map(|_| crate::session::rerun::robot(Some(&urdf))).transpose()?;
            if let Some(rec) = &rec {
                let mut roots = Vec::new();
                for (k, path) in policies.iter().enumerate() {
                    for name in &tasks {
                        roots.extend((0..episodes as u64).map(|i| rollout_root(&prefix(k, path), name, seed + i)));
                    }
                }
                rollout_blueprint(&roots)
                    .send(rec, rerun::blueprint::BlueprintActivation::default())
                    .context("sending the rollout blueprint")?;
            }
            let live_dino = live_dino(dino_weights.as_deref(), dino_pca.as_deref())?;
            let grids = parse_grids(DEFAULT_GRIDS)?;
            let mut rows = Vec::new();
            let (mut written, mut filmed) = (0usize, 0usize);
            for (k, path) in policies.iter().enumerate() {
                let prefix = prefix(k, path);
                for &name in &tasks {
                    let mut view = asked.unwrap_or(modar_sim::scene::HEAD_CAMERA);
                    let (mut used_tau, mut used_samples) = (None, None);
                    let mut used_replan = modar_sim::rollout::CHUNK;
                    let mut policy: Box<dyn Policy> = match path {
                        None => Box::new(ExpertPolicy::default()),
                        Some(path) => {
                            let p = model_policy(path, name, asked, live_dino.as_ref(), &overrides)?;
                            view = p.camera().unwrap_or(view);
                            used_tau = Some(p.context_tau());
                            used_samples = Some((p.action_samples(), p.action_consensus().name()));
                            used_replan = p.replan_every();
                            Box::new(p)
                        }
                    };
                    let mut world = World::with_camera(name, &urdf, true, &view)?;
                    let mut recorder =
                        record.as_ref().map(|d| RolloutRecorder::new(&d.join(&prefix), &grids, used_replan));
                    let mut filmer =
                        video.as_ref().map(|d| RolloutVideo::new(d, &prefix, modar_sim::scene::CONTROL_HZ));
                    let mut logger = match (&rec, &robot) {
                        (Some(rec), Some(robot)) => Some(RolloutRerun { log: RolloutLog::new(rec, robot, &prefix) }),
                        _ => None,
                    };
                    let pb = bar(episodes as u64);
                    pb.set_message(name);
                    let t = Instant::now();
                    let (mut ok, mut closest, mut failed_seeds) = (0, Vec::with_capacity(episodes), Vec::new());
                    let (mut grasp_xy, mut per_episode) = (Vec::new(), Vec::with_capacity(episodes));
                    for i in 0..episodes as u64 {
                        let mut observers: Vec<&mut dyn RolloutObserver> = Vec::new();
                        if let Some(r) = recorder.as_mut() {
                            observers.push(r);
                        }
                        if let Some(l) = logger.as_mut() {
                            observers.push(l);
                        }
                        if let Some(v) = filmer.as_mut() {
                            observers.push(v);
                        }
                        let o = rollout_observed(&mut world, policy.as_mut(), seed + i, &mut observers)?;
                        ok += usize::from(o.success);
                        if !o.success {
                            failed_seeds.push(o.seed);
                        }
                        closest.push(o.closest_m);
                        if let Some(g) = &o.grasp {
                            grasp_xy.push(100.0 * g.offset_m[0].hypot(g.offset_m[1]));
                        }
                        per_episode.push(episode_json(&o));
                        pb.inc(1);
                    }
                    pb.finish_and_clear();
                    written += recorder.map_or(0, |r| r.written.len());
                    filmed += filmer.map_or(0, |v| v.written.len());
                    closest.sort_by(f64::total_cmp);
                    let median_cm = 100.0 * closest[closest.len() / 2];
                    grasp_xy.sort_by(f64::total_cmp);
                    let grasp_xy_cm = grasp_xy.get(grasp_xy.len() / 2).copied();
                    rows.push(EvalRow {
                        task: name,
                        ok,
                        median_cm,
                        secs: t.elapsed().as_secs_f64(),
                        policy: policy.name(),
                        checkpoint: path.clone(),
                        context_tau: used_tau,
                        action_samples: used_samples,
                        replan_every: used_replan,
                        failed_seeds,
                        grasp_xy_cm,
                        per_episode,
                        interval: modar_sim::rollout::wilson_interval(ok, episodes),
                    });
                }
            }
            println!(
                "{:<14} {:>9} {:>6} {:>13} {:>11} {:>8} {:>8}  policy",
                "task", "success", "rate", "95% interval", "closest cm", "grasp cm", "wall s"
            );
            for r in &rows {
                let (lo, hi) = r.interval;
                println!(
                    "{:<14} {:>9} {:>5.0}% {:>13} {:>11.1} {:>8} {:>8.1}  {}",
                    r.task,
                    format!("{}/{episodes}", r.ok),
                    100.0 * r.ok as f64 / episodes as f64,
                    format!("{:.0}-{:.0}%", 100.0 * lo, 100.0 * hi),
                    r.median_cm,
                    r.grasp_xy_cm.map_or_else(|| "-".to_string(), |c| format!("{c:.1}")),
                    r.secs,
                    r.policy
                );
            }
            println!("closest cm: median over episodes of the closest approach of the tool centre to the object");
            println!(
                "grasp cm: median over episodes of how far the tool centre was from the cube, horizontally, when the gripper was first commanded closed (--json has each episode's layout and offset)"
            );
            if let Some(out) = &json {
                let mut text = String::new();
                for r in &rows {
                    let (lo, hi) = r.interval;
                    let line = serde_json::json!({
                        "checkpoint": r.checkpoint.as_ref().map(|p| p.display().to_string()),
                        "policy": r.policy,
                        "task": r.task,
                        "episodes": episodes,
                        "first_seed": seed,
                        "replan_every": r.replan_every,
                        "action_samples": r.action_samples.map(|a| a.0),
                        "action_consensus": r.action_samples.map(|a| a.1),
                        "context_tau": r.context_tau,
                        "successes": r.ok,
                        "rate": r.ok as f64 / episodes as f64,
                        "wilson95": [lo, hi],
                        "closest_cm_median": r.median_cm,
                        "failed_seeds": r.failed_seeds,
                        "grasp_xy_cm_median": r.grasp_xy_cm,
                        "wall_secs": r.secs,
                        "per_episode": r.per_episode,
                    });
                    text.push_str(&line.to_string());
                    text.push('\n');
                }
                std::fs::write(out, text).with_context(|| format!("writing {}", out.display()))?;
                println!("wrote {}", out.display());
            }
            if let Some(dir) = &video {
                println!("wrote {filmed} rollout videos (MP4) in {}", dir.display());
            }
            if let Some(dir) = &record {
                println!(
                    "recorded {written} rollouts in {}; open one with `modar inspect --episode FILE --frame N`",
                    dir.display()
                );
            }
            if let (Some(rec), Some(sink)) = (rec, &sink) {
                super::inspect::close(rec, sink)?;
            }
            Ok(())
        }
    }
}
