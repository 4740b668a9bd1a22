//! `modar export`: an inference-only copy of a training checkpoint (EMA weights, config,
//! statistics and tasks; no optimizer state), a quarter of the size, for shipping. It can
//! also set the sampling defaults the copy ships with (a model trained with context noise
//! is sampled best with its finished streams re-noised, `sampling.context_tau < 1`).

use anyhow::{Context, Result};
use modar_core::checkpoint::Checkpoint;

/// Sampling defaults to write into the exported config; `None` keeps the checkpoint's.
#[derive(Debug, Default, Clone, Copy)]
pub struct Sampling {
    pub context_tau: Option<f64>,
    pub steps_per_stream: Option<usize>,
    pub action_samples: Option<usize>,
    pub action_consensus: Option<modar_core::config::ActionConsensus>,
    pub replan_every: Option<usize>,
}

pub fn run(checkpoint: &std::path::Path, out: &std::path::Path, sampling: Sampling) -> Result<()> {
    let ckpt = Checkpoint::load(checkpoint)?;
    let mut slim = ckpt.for_inference();
    if let Some(tau) = sampling.context_tau {
        slim.config.sampling.context_tau = tau;
    }
    if let Some(steps) = sampling.steps_per_stream {
        slim.config.sampling.steps_per_stream = steps;
    }
    if let Some(k) = sampling.action_samples {
        slim.config.sampling.action_samples = k;
    }
    if let Some(how) = sampling.action_consensus {
        slim.config.sampling.action_consensus = how;
    }
    if let Some(n) = sampling.replan_every {
        slim.config.sampling.replan_every = Some(n);
    }
    slim.config.validate().context("the exported sampling defaults")?;
    slim.save(out)?;
    let size = std::fs::metadata(out).map(|m| m.len()).unwrap_or(0);
    println!(
        "wrote {} ({:.1} MB): step {}, {} weights, tasks {}; sampling: {} steps per stream, context tau {}, {} action sample(s) per chunk ({}), replan every {} steps",
        out.display(),
        size as f64 / 1e6,
        slim.state.step,
        if ckpt.ema.is_some() { "EMA" } else { "raw" },
        slim.tasks.join(", "),
        slim.config.sampling.steps_per_stream,
        slim.config.sampling.context_tau,
        slim.config.sampling.action_samples,
        slim.config.sampling.action_consensus.name(),
        slim.config.sampling.replan_every.unwrap_or(slim.config.model.horizon)
    );
    Ok(())
}
