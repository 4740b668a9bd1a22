//! `modar export`: an inference-only copy of a training checkpoint (EMA weights, config,
//! statistics and tasks; no optimizer state), a quarter of the size, for shipping.

use anyhow::Result;
use modar_core::checkpoint::Checkpoint;

pub fn run(checkpoint: &std::path::Path, out: &std::path::Path) -> Result<()> {
    let ckpt = Checkpoint::load(checkpoint)?;
    let slim = ckpt.for_inference();
    slim.save(out)?;
    let size = std::fs::metadata(out).map(|m| m.len()).unwrap_or(0);
    println!(
        "wrote {} ({:.1} MB): step {}, {} weights, tasks {}",
        out.display(),
        size as f64 / 1e6,
        slim.state.step,
        if ckpt.ema.is_some() { "EMA" } else { "raw" },
        slim.tasks.join(", ")
    );
    Ok(())
}
