//! `modar info`: a model's objective, streams, token counts and parameters, and what a
//! checkpoint holds.

use anyhow::Result;
use modar_core::Stream;
use modar_core::checkpoint::Checkpoint;
use modar_core::formulation::{Role, TauSharing};

use super::ModelArgs;
use crate::session::load_model;

#[derive(Debug, clap::Args)]
pub struct InfoArgs {
    #[command(flatten)]
    model: ModelArgs,
    /// Print the resolved config (every key, the preset's where a file left one out), the
    /// parameter count and its breakdown as one JSON object instead (for other tools, e.g.
    /// the PyTorch peer of scripts/bench-vs-torch building the same shape).
    #[arg(long)]
    json: bool,
}

pub fn run(info: &InfoArgs) -> Result<()> {
    let args = &info.model;
    let (model, tasks) = load_model(&args.spec()?)?;
    let cfg = model.config().clone();
    if info.json {
        let breakdown: serde_json::Map<String, serde_json::Value> =
            model.parameter_breakdown().into_iter().map(|(part, n)| (part.to_string(), n.into())).collect();
        let out = serde_json::json!({
            "config": cfg,
            "parameters": model.params().count(),
            "parameter_breakdown": breakdown,
            "observation_tokens": model.observation_tokens(),
        });
        println!("{out}");
        return Ok(());
    }
    let m = &cfg.model;
    if let Some(path) = &args.checkpoint {
        let ckpt = Checkpoint::load(path)?;
        let s = &ckpt.state;
        println!("checkpoint: {}", path.display());
        println!(
            "  step {}, {} samples seen, {:.0} s of training, best validation loss {}",
            s.step,
            s.samples_seen,
            s.train_secs,
            s.best_val_loss.map_or("n/a".to_string(), |b| format!("{b:.4}"))
        );
        for line in crate::session::lineage(&ckpt) {
            println!("  {line}");
        }
        println!("  tasks: {}", tasks.join(", "));
        println!(
            "  contents: weights{}{}, statistics {}",
            if ckpt.ema.is_some() { " + EMA" } else { "" },
            if ckpt.adam.is_some() { " + AdamW moments" } else { "" },
            if ckpt.stats.is_some() { "yes" } else { "no" }
        );
    }
    println!("preset: {}", cfg.preset);
    println!("formulation: {}", cfg.objective.formulation.name());
    let o = &cfg.objective;
    let roles = o.formulation.training_segments(&cfg.modalities());
    let has_context = roles.iter().any(|r| matches!(r, Role::Context(_)));
    let beta = if has_context {
        format!("context noise beta {} (tau_ctx ~ U({}, 1))", o.context_noise_beta, 1.0 - o.context_noise_beta)
    } else {
        "no context copies".to_string()
    };
    println!("objective: x-prediction, loss weight 1 / max(1 - tau, {})^2, {beta}", o.delta);
    let taus: Vec<String> = match o.formulation.tau_sharing() {
        TauSharing::PerStream => cfg
            .streams()
            .into_iter()
            .map(|s| {
                let d = o.tau.get(s);
                format!("{} ({}, {})", s.name(), d.mu, d.sigma)
            })
            .collect(),
        TauSharing::Shared => {
            vec![format!("one shared by every stream ({}, {})", o.tau.shared.mu, o.tau.shared.sigma)]
        }
    };
    println!("training timesteps: logit-normal (mu, sigma): {}", taus.join(", "));
    if cfg.train.proprio_noise > 0.0 {
        println!(
            "training augmentation: proprio input + N(0, {}^2) in each joint's data standard deviations (targets clean)",
            cfg.train.proprio_noise
        );
    }
    println!(
        "sampling defaults: {} steps per stream, context tau {}{}",
        cfg.sampling.steps_per_stream,
        cfg.sampling.context_tau,
        if cfg.sampling.context_tau < 1.0 { " (finished streams re-noised as context)" } else { " (clean context)" }
    );
    if cfg.sampling.action_samples > 1 {
        println!(
            "closed-loop policy: samples {} action chunks per inference and executes their {} (sampling.action_samples, action_consensus)",
            cfg.sampling.action_samples,
            cfg.sampling.action_consensus.name()
        );
    }
    if let Some(n) = cfg.sampling.replan_every {
        println!("closed-loop policy: replans every {n} control steps (sampling.replan_every)");
    }
    println!(
        "observation: {}x{} px, patch {} -> {}x{} grid ({} patches); inputs: {}",
        m.image_height,
        m.image_width,
        m.patch,
        m.grid_rows(),
        m.grid_cols(),
        m.patches(),
        m.observation.iter().map(|o| o.name()).collect::<Vec<_>>().join(", ")
    );
    println!("future times: {:?}, action horizon {} x {}", m.future_times, m.horizon, m.action_dim);
    println!("trunk: {} blocks x width {} ({} heads)", m.depth, m.width, m.heads);
    println!("streams:");
    for s in cfg.streams() {
        let e = m.experts.get(s);
        println!(
            "  {:<8} tokens {:>4} x {:>4}  expert {} x width {}",
            s.name(),
            m.stream_tokens(s),
            m.token_dim(s),
            e.blocks,
            e.width
        );
    }
    let train_tokens: usize = roles
        .iter()
        .map(|r| match r {
            Role::Observation => model.observation_tokens(),
            Role::Context(mm) => m.stream_tokens(Stream::Modality(*mm)),
            Role::Prediction(s) => m.stream_tokens(*s),
        })
        .sum();
    println!("observation tokens: {}", model.observation_tokens());
    println!("training sequence: {} segments, {train_tokens} tokens", roles.len());
    println!("parameter breakdown:");
    for (part, n) in model.parameter_breakdown() {
        println!("  {part:<44} {:>10} ({:.2}M)", n, n as f64 / 1e6);
    }
    let n = model.params().count();
    println!("parameters: {n}");
    Ok(())
}
