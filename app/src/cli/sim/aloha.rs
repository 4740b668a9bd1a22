//! `modar sim record|eval --task aloha_*`: ALOHA's scene (gym-aloha's MJCF) with its
//! scripted expert or a checkpoint, scored as ACT's and LeRobot's evaluations score it.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result};
use modar_sim::aloha::{AlohaEnv, MAX_REWARD};
use modar_sim::aloha_eval::{AlohaObserver, AlohaPolicy, env_for, evaluate_episode};

use super::super::bar;
use super::policy::{PolicyOverrides, model_policy};
use crate::session::video::RolloutVideo;

/// gym-aloha's seeds are numpy's 32-bit ones.
fn numpy_seed(seed: u64) -> Result<u32> {
    u32::try_from(seed).context("--seed: ALOHA seeds are numpy's 32-bit seeds")
}

/// `sim record --task aloha_*`: the scripted expert's solved episodes, one file per seed.
pub(super) fn record(task: &str, episodes: usize, out: &Path, seed: u64, resume: bool, size: &str) -> Result<()> {
    use modar_sim::aloha_expert::record_expert_episode;
    anyhow::ensure!(episodes > 0, "--episodes must be at least 1");
    let (h, w) = size.split_once('x').context("--aloha-size: HEIGHTxWIDTH")?;
    let (h, w): (usize, usize) = (h.trim().parse()?, w.trim().parse()?);
    anyhow::ensure!(
        (16..=1080).contains(&h) && (16..=1920).contains(&w),
        "--aloha-size {size}: 16 to 1080 x 16 to 1920"
    );
    let first = numpy_seed(seed)?;
    let _lock = super::super::lock_episode_folder(out, &format!("modar sim record --out {}", out.display()))?;
    let mut env = AlohaEnv::new(task, Some((w, h)))?;
    let pb = bar(episodes as u64);
    pb.set_message(task.to_string());
    let t = Instant::now();
    let (mut written, mut kept, mut failed, mut s) = (0, 0, 0, first);
    while written < episodes {
        if resume && out.join(format!("{task}_{s:05}.mcap")).exists() {
            (written, kept) = (written + 1, kept + 1);
        } else {
            anyhow::ensure!(failed < episodes + 10, "{task}: the expert failed {failed} times for {written} episodes");
            match record_expert_episode(&mut env, s, out)? {
                Some(_) => written += 1,
                None => failed += 1,
            }
        }
        pb.set_position(written as u64);
        s = s.checked_add(1).context("seeds past 2^32")?;
    }
    pb.finish_and_clear();
    println!(
        "{task}: wrote {} episodes ({kept} kept, {failed} failed attempts skipped) of 400 frames at {h}x{w} to {} in {:.1} s",
        written - kept,
        out.display(),
        t.elapsed().as_secs_f64()
    );
    Ok(())
}

/// What `sim eval --task aloha_*` was asked.
#[derive(Debug)]
pub(super) struct AlohaEval<'a> {
    pub task: &'a str,
    /// Checkpoints (empty: the scripted expert).
    pub checkpoints: &'a [PathBuf],
    pub episodes: usize,
    pub seed: u64,
    pub overrides: PolicyOverrides,
    pub json: Option<&'a Path>,
    pub video: Option<&'a Path>,
}

/// One (policy, task) row.
struct Row {
    policy: String,
    checkpoint: Option<PathBuf>,
    /// Episodes whose best reward reached each stage 1-4 (`reached[3]`: solved).
    reached: [usize; 4],
    failed_seeds: Vec<u32>,
    per_episode: Vec<serde_json::Value>,
    inferences: usize,
    secs: f64,
    settings: serde_json::Value,
}

/// The reward stages' meanings, for the table's header.
fn stages(task: &str) -> [&'static str; 4] {
    match task {
        "aloha_insertion" => ["both grasp", "both lifted", "peg@socket", "inserted"],
        _ => ["grasped", "lifted", "left touch", "transferred"],
    }
}

/// `sim eval --task aloha_*`: every checkpoint (or the expert) on the same seeds.
pub(super) fn eval(a: &AlohaEval) -> Result<()> {
    anyhow::ensure!(a.episodes > 0, "--episodes must be at least 1");
    let first = numpy_seed(a.seed)?;
    numpy_seed(a.seed + a.episodes as u64 - 1)?;
    let policies: Vec<Option<&PathBuf>> =
        if a.checkpoints.is_empty() { vec![None] } else { a.checkpoints.iter().map(Some).collect() };
    let mut rows = Vec::new();
    for (k, path) in policies.iter().enumerate() {
        let (mut policy, mut env, settings) = match path {
            None => (AlohaPolicy::Expert, AlohaEnv::new(a.task, Some((160, 120)))?, serde_json::json!({})),
            Some(p) => {
                let m = model_policy(p, a.task, None, None, &a.overrides)?;
                let env = env_for(&m, p, a.task)?;
                let settings = serde_json::json!({
                    "context_tau": m.context_tau(),
                    "action_samples": m.action_samples(),
                    "action_consensus": m.action_consensus().name(),
                    "replan_every": m.replan_every(),
                });
                (AlohaPolicy::Model(Box::new(m)), env, settings)
            }
        };
        let prefix = if policies.len() == 1 {
            String::new()
        } else {
            format!("{k}_{}/", path.and_then(|p| p.file_stem()).map_or("expert".into(), |s| s.to_string_lossy()))
        };
        let mut video = a.video.map(|d| RolloutVideo::new(d, &prefix, 1.0 / modar_sim::aloha::DT));
        let pb = bar(a.episodes as u64);
        pb.set_message(a.task.to_string());
        let t = Instant::now();
        let mut row = Row {
            policy: policy.name(),
            checkpoint: path.cloned(),
            reached: [0; 4],
            failed_seeds: Vec::new(),
            per_episode: Vec::new(),
            inferences: 0,
            secs: 0.0,
            settings,
        };
        for i in 0..a.episodes as u32 {
            let seed = first + i;
            let o = evaluate_episode(&mut env, &mut policy, seed, video.as_mut().map(|v| v as &mut dyn AlohaObserver))?;
            for s in 0..o.best.min(MAX_REWARD) as usize {
                row.reached[s] += 1;
            }
            if !o.success() {
                row.failed_seeds.push(seed);
            }
            row.inferences += o.inferences;
            row.per_episode.push(serde_json::json!({
                "seed": seed, "success": o.success(), "best_reward": o.best, "solved_at": o.solved_at,
                "objects": o.objects,
            }));
            pb.inc(1);
        }
        pb.finish_and_clear();
        row.secs = t.elapsed().as_secs_f64();
        if let Some(v) = &video {
            println!(
                "wrote {} rollout videos (MP4) in {}",
                v.written.len(),
                a.video.map_or(String::new(), |d| d.display().to_string())
            );
        }
        rows.push(row);
    }
    print_rows(a, &rows);
    if let Some(out) = a.json {
        let mut text = String::new();
        for r in &rows {
            let ok = r.reached[3];
            let (lo, hi) = modar_sim::rollout::wilson_interval(ok, a.episodes);
            let mut line = serde_json::json!({
                "checkpoint": r.checkpoint.as_ref().map(|p| p.display().to_string()),
                "policy": r.policy,
                "task": a.task,
                "episodes": a.episodes,
                "first_seed": a.seed,
                "episode_steps": modar_sim::aloha::EPISODE_STEPS,
                "successes": ok,
                "rate": ok as f64 / a.episodes as f64,
                "wilson95": [lo, hi],
                "reached_stage": r.reached,
                "failed_seeds": r.failed_seeds,
                "inferences": r.inferences,
                "wall_secs": r.secs,
                "per_episode": r.per_episode,
            });
            if let (Some(obj), Some(settings)) = (line.as_object_mut(), r.settings.as_object()) {
                obj.extend(settings.clone());
            }
            text.push_str(&line.to_string());
            text.push('\n');
        }
        std::fs::write(out, text).with_context(|| format!("writing {}", out.display()))?;
        println!("wrote {}", out.display());
    }
    Ok(())
}

fn print_rows(a: &AlohaEval, rows: &[Row]) {
    let names = stages(a.task);
    println!(
        "{:<20} {:>9} {:>6} {:>13} {:>11} {:>11} {:>11} {:>8}  policy",
        "task", "success", "rate", "95% interval", names[0], names[1], names[2], "wall s"
    );
    for r in rows {
        let ok = r.reached[3];
        let (lo, hi) = modar_sim::rollout::wilson_interval(ok, a.episodes);
        let pct = |n: usize| format!("{:.0}%", 100.0 * n as f64 / a.episodes as f64);
        println!(
            "{:<20} {:>9} {:>5.0}% {:>13} {:>11} {:>11} {:>11} {:>8.1}  {}",
            a.task,
            format!("{ok}/{}", a.episodes),
            100.0 * ok as f64 / a.episodes as f64,
            format!("{:.0}-{:.0}%", 100.0 * lo, 100.0 * hi),
            pct(r.reached[0]),
            pct(r.reached[1]),
            pct(r.reached[2]),
            r.secs,
            r.policy
        );
    }
    println!(
        "success: gym-aloha's reward reached {MAX_REWARD} ({}) within {} steps; the stage columns: episodes that reached each earlier reward stage",
        names[3],
        modar_sim::aloha::EPISODE_STEPS
    );
}
