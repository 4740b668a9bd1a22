//! `modar heldout`: each stream's prediction error over held-out frames of a data folder,
//! for one or several checkpoints on the same frames and seeds, beside the data-mean
//! predictor and the no-change one (futures copied from the observation, tracks still);
//! optionally the actions again with ground-truth futures as context, which splits a
//! policy's action error into what the generated futures cause and what the action
//! expert does with correct ones.

use std::collections::BTreeMap;
use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Args;
use modar_core::eval::{ErrorTable, Frames, HeldoutReport, heldout, metric};
use modar_core::train::split_validation;
use modar_core::{Modality, Stream};

use super::bar;
use crate::session::{ModelSpec, SamplingSpec, model_from_checkpoint};

#[derive(Debug, Args)]
pub struct HeldoutArgs {
    /// A checkpoint from `modar train`; repeat to measure several on the same frames.
    #[arg(long, required = true)]
    checkpoint: Vec<PathBuf>,
    /// Folder of episodes (`.mcap`), e.g. the one the checkpoints were trained on.
    #[arg(long)]
    data: PathBuf,
    /// Measure every episode of --data instead of the validation split (the episodes the
    /// checkpoint's train.val_fraction held out of training).
    #[arg(long)]
    all_episodes: bool,
    /// Frames per episode, spread evenly over it.
    #[arg(long, default_value_t = 4)]
    frames: usize,
    /// Sample these frames of every episode instead (e.g. `0` for the first chunk a
    /// closed-loop rollout executes, decided from the initial scene alone).
    #[arg(long, value_delimiter = ',', conflicts_with = "frames")]
    at: Vec<usize>,
    /// Also sample each frame's actions with the ground-truth futures as context (ModAR
    /// checkpoints): the action error a perfect world model would leave.
    #[arg(long)]
    given_futures: bool,
    /// Like --given-futures for only these modalities (e.g. `tracks`): the others are
    /// generated after them as usual, so the actions' error shows what one modality's
    /// mistakes cost.
    #[arg(long, conflicts_with = "given_futures")]
    given: Option<String>,
    /// Euler steps per stream (default: each checkpoint's config).
    #[arg(long)]
    steps: Option<usize>,
    /// Context noise at inference: re-embed each finished stream (and given future) at
    /// this flow time, mixed with fresh noise as in training (1 = clean; default: each
    /// checkpoint's sampling.context_tau).
    #[arg(long, value_parser = super::context_tau)]
    context_tau: Option<f64>,
    /// Noise seed of the first frame (the k-th frame uses seed + k).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Also write the results as JSON lines (one per checkpoint) to this file.
    #[arg(long)]
    json: Option<PathBuf>,
}

pub fn run(args: &HeldoutArgs) -> Result<()> {
    anyhow::ensure!(args.frames > 0, "--frames must be at least 1");
    let frames = if args.at.is_empty() { Frames::Spread(args.frames) } else { Frames::At(args.at.clone()) };
    let frames_text = match &frames {
        Frames::Spread(k) => format!("{k} frames"),
        Frames::At(list) => format!("frames {}", list.iter().map(|t| t.to_string()).collect::<Vec<_>>().join(",")),
    };
    let listed = args.given.as_deref().map(Modality::parse_list).transpose().context("--given")?;
    let entries = modar_core::data::index_dir(&args.data)?;
    let mut lines = String::new();
    for path in &args.checkpoint {
        let ckpt = modar_core::checkpoint::Checkpoint::load(path)?;
        let (model, tasks) = model_from_checkpoint(&ckpt, path, &ModelSpec::new(Some(path.clone()), "paper"))?;
        let step = ckpt.state.step;
        drop(ckpt);
        let cfg = model.config();
        let episodes = if args.all_episodes {
            entries.clone()
        } else {
            let (_, val) = split_validation(entries.clone(), cfg.train.val_fraction);
            anyhow::ensure!(
                !val.is_empty(),
                "{}: the checkpoint's train.val_fraction {} holds out no episode of {}; pass --all-episodes",
                path.display(),
                cfg.train.val_fraction,
                args.data.display()
            );
            val
        };
        let opts = SamplingSpec { steps: args.steps, seed: args.seed, context_tau: args.context_tau }.options(&model);
        println!(
            "{} (step {step}, {} formulation): {} {}episodes x {frames_text}, {} steps per stream, context tau {}",
            path.display(),
            cfg.objective.formulation.name(),
            episodes.len(),
            if args.all_episodes { "" } else { "held-out " },
            opts.steps_per_stream,
            opts.context_tau
        );
        let pb = bar(0);
        let given: Vec<Modality> = match &listed {
            Some(list) => {
                let order = cfg.modalities();
                for m in list {
                    anyhow::ensure!(
                        order.contains(m),
                        "--given {m}: {} generates {}",
                        path.display(),
                        order.iter().map(|o| o.to_string()).collect::<Vec<_>>().join(", ")
                    );
                }
                list.clone()
            }
            None if args.given_futures => cfg.modalities(),
            None => Vec::new(),
        };
        let given_text = if given == cfg.modalities() {
            "ground-truth futures".to_string()
        } else {
            format!("ground-truth {}", given.iter().map(|m| m.to_string()).collect::<Vec<_>>().join(", "))
        };
        let report = heldout(&model, &tasks, &episodes, &frames, opts, &given, &mut |done, total| {
            pb.set_length(total as u64);
            pb.set_position(done as u64);
        })
        .with_context(|| format!("measuring {} on {}", path.display(), args.data.display()))?;
        pb.finish_and_clear();
        print_report(&report, &given_text);
        let json = serde_json::json!({
            "checkpoint": path.display().to_string(),
            "step": step,
            "formulation": cfg.objective.formulation.name(),
            "context_noise_beta": cfg.objective.context_noise_beta,
            "data": args.data.display().to_string(),
            "episodes": episodes.len(),
            "frames": match &frames { Frames::Spread(k) => serde_json::json!({ "spread": k }), Frames::At(l) => serde_json::json!({ "at": l }) },
            "steps_per_stream": opts.steps_per_stream,
            "context_tau": opts.context_tau,
            "given": given.iter().map(|m| m.to_string()).collect::<Vec<_>>(),
            "seed": args.seed,
            "overall": table_json(&report.overall),
            "by_task": report.by_task.iter().map(|(t, e)| (t.clone(), table_json(e))).collect::<BTreeMap<_, _>>(),
        });
        lines.push_str(&json.to_string());
        lines.push('\n');
    }
    if let Some(out) = &args.json {
        std::fs::write(out, lines).with_context(|| format!("writing {}", out.display()))?;
        println!("wrote {}", out.display());
    }
    Ok(())
}

fn print_report(r: &HeldoutReport, given_text: &str) {
    let e = &r.overall;
    println!(
        "  {:<8} {:>7} {:>10} {:>10} {:>6} {:>10} {:>6}  metric",
        "stream", "frames", "model", "data mean", "ratio", "no change", "ratio"
    );
    let against = |base: Option<f64>, v: f64| match base {
        Some(b) => (format!("{b:.4}"), if b > 0.0 { format!("{:.2}", v / b) } else { "-".into() }),
        None => ("-".into(), "-".into()),
    };
    for (&s, &v) in &e.model {
        let (mean, mean_ratio) = against(e.data_mean.get(&s).copied(), v);
        let (still, still_ratio) = against(e.no_change.get(&s).copied(), v);
        println!(
            "  {:<8} {:>7} {:>10.4} {:>10} {:>6} {:>10} {:>6}  {}",
            s.name(),
            e.frames[&s],
            v,
            mean,
            mean_ratio,
            still,
            still_ratio,
            metric(s)
        );
    }
    if let Some(g) = e.actions_given_futures {
        println!("  {:<8} {:>7} {:>10.4}  actions with the {given_text} as context", "actions*", "", g);
    }
    if !e.joints.is_empty() {
        let given = e.joints.iter().any(|j| j.given_futures.is_some());
        println!(
            "  actions per joint, RMSE over valid steps: model{}, data mean",
            if given { format!(", with {given_text}") } else { String::new() }
        );
        for j in &e.joints {
            let g = j.given_futures.map(|g| format!(" {g:>8.4}")).unwrap_or_default();
            let m = j.data_mean.map(|m| format!("{m:>8.4}")).unwrap_or_else(|| "       -".into());
            println!("    {:<22} {:>8.4}{g} {m}", j.name, j.model);
        }
    }
    let act = Stream::Actions;
    if r.by_task.len() > 1 && r.by_task.values().any(|t| t.model.contains_key(&act)) {
        for (task, t) in &r.by_task {
            let Some(v) = t.model.get(&act) else { continue };
            let given = t.actions_given_futures.map(|g| format!(", {g:.4} with {given_text}")).unwrap_or_default();
            let mean = t.data_mean.get(&act).map(|m| format!(" (data mean {m:.4})")).unwrap_or_default();
            println!("  actions on {task}: {v:.4}{mean}{given}");
        }
    }
}

fn table_json(e: &ErrorTable) -> serde_json::Value {
    let streams: BTreeMap<&str, serde_json::Value> = e
        .model
        .iter()
        .map(|(&s, &v)| {
            let j = serde_json::json!({
                "frames": e.frames[&s],
                "model": v,
                "data_mean": e.data_mean.get(&s),
                "no_change": e.no_change.get(&s),
                "metric": metric(s),
            });
            (s.name(), j)
        })
        .collect();
    let joints: Vec<serde_json::Value> = e
        .joints
        .iter()
        .map(|j| {
            serde_json::json!({
                "name": j.name, "model": j.model, "given_futures": j.given_futures, "data_mean": j.data_mean,
            })
        })
        .collect();
    serde_json::json!({
        "streams": streams,
        "actions_given_futures": e.actions_given_futures,
        "actions_by_joint": joints,
    })
}
