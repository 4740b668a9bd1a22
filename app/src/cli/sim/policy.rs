//! A checkpoint as the policy of `sim eval` and `sim record --takeover`: through the
//! camera its episodes were recorded with, with live DINO features where it observes
//! them, and the command line's sampling overrides.

use anyhow::{Context, Result};
use modar_sim::scene::HeadCamera;

use crate::session::dino::DinoSetup;

/// The DINOv2 encoder (and PCA basis) for checkpoints that observe DINO: features of every
/// live frame.
pub(super) fn live_dino(
    weights: Option<&std::path::Path>,
    pca: Option<&std::path::Path>,
) -> Result<Option<modar_sim::model_policy::LiveDino>> {
    let Some(w) = weights else { return Ok(None) };
    let setup = DinoSetup::for_live(w, pca, "DINO features of live frames")?;
    Ok(Some(modar_sim::model_policy::LiveDino {
        encoder: std::sync::Arc::new(setup.encoder),
        pca: setup.pca.map(std::sync::Arc::new),
        grid: setup.grid,
    }))
}

/// `--handover 16,32,48`: control steps, each at least 1.
pub(super) fn parse_handovers(s: &str) -> Result<Vec<usize>> {
    let steps = s
        .split(',')
        .map(|x| {
            let n: usize = x.trim().parse().with_context(|| format!("--handover: `{x}` is not a number of steps"))?;
            anyhow::ensure!(n > 0, "--handover: steps must be at least 1 (0 is the expert's own demonstration)");
            Ok(n)
        })
        .collect::<Result<Vec<_>>>()?;
    anyhow::ensure!(!steps.is_empty(), "--handover: no steps given");
    Ok(steps)
}

/// Command-line overrides of a checkpoint's closed-loop sampling defaults; `None` keeps
/// the checkpoint's.
#[derive(Debug, Default, Clone)]
pub(super) struct PolicyOverrides {
    pub context_tau: Option<f64>,
    pub action_samples: Option<usize>,
    pub action_consensus: Option<modar_core::config::ActionConsensus>,
    pub replan_every: Option<usize>,
    /// CPU ranks the action samples split across (`--cpu-ranks`).
    pub ranks: Option<std::sync::Arc<modar_core::sampling::SampleRanks>>,
}

/// Loads checkpoint `path` as the policy for task `name`: through the camera its episodes
/// were recorded with (`asked` must be that one), with live DINO features when it observes
/// them, and the sampling `overrides` applied.
pub(super) fn model_policy(
    path: &std::path::Path,
    name: &str,
    asked: Option<HeadCamera>,
    live_dino: Option<&modar_sim::model_policy::LiveDino>,
    overrides: &PolicyOverrides,
) -> Result<modar_sim::model_policy::ModelPolicy> {
    let mut p = modar_sim::model_policy::ModelPolicy::load(path, name)?;
    if let (Some(a), Some(trained)) = (asked, p.camera())
        && a != trained
    {
        anyhow::bail!(
            "{} was trained on `{}` camera episodes; --camera {} would show it another scene",
            path.display(),
            trained.name,
            a.name
        );
    }
    if p.observes_dino() {
        let d = live_dino.cloned().with_context(|| {
            format!(
                "{} observes DINO features: pass the encoder its episodes were annotated with (--dino-weights W [--dino-pca F])",
                path.display()
            )
        })?;
        p = p.with_dino(d);
    }
    if let Some(tau) = overrides.context_tau {
        p = p.with_context_tau(tau)?;
    }
    if let Some(k) = overrides.action_samples {
        p = p.with_action_samples(k)?;
    }
    if let Some(how) = overrides.action_consensus {
        p = p.with_action_consensus(how);
    }
    if let Some(n) = overrides.replan_every {
        p = p.replanning_every(n);
    }
    if let Some(ranks) = &overrides.ranks {
        p = p.with_cpu_ranks(ranks.clone());
    }
    Ok(p)
}
