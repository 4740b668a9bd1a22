//! `modar loss`: the training objective on a generated batch, per-stream losses and
//! timings; with --train-steps, steps of the training recipe (`modar train`'s: clipping,
//! AdamW, EMA) on that fixed batch and noise (the loss must fall).

use std::time::Instant;

use anyhow::Result;
use clap::Args;
use modar_core::Stream;
use modar_core::data::synthetic;
use modar_core::train::Trainer;
use modar_core::train::objective::{TrainingNoise, training_loss};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use super::ModelArgs;
use super::cpu_ranks::{self, CpuRanks};

#[derive(Debug, Args)]
pub struct LossArgs {
    #[command(flatten)]
    model: ModelArgs,
    /// Samples in the generated batch (half labeled, half actionless).
    #[arg(long, default_value_t = 4)]
    batch: usize,
    /// Seed for weights, batch and noise.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// AdamW steps on the fixed batch, timed one by one after one more, untimed, as a
    /// warm-up; the median is printed (0 = one forward/backward pass only).
    #[arg(long, default_value_t = 0)]
    train_steps: usize,
    /// Learning rate for --train-steps (constant: no warmup); the rest of the recipe is
    /// the config's [train] table.
    #[arg(long, default_value_t = 1e-3)]
    lr: f64,
    /// Data-parallel CPU ranks for --train-steps, as `modar train --cpu-ranks` (auto: one
    /// per core when they split the batch; 1: one rank using every core).
    #[arg(long, default_value = "auto")]
    cpu_ranks: CpuRanks,
}

pub fn run(args: &LossArgs) -> Result<()> {
    anyhow::ensure!(args.batch > 0, "--batch must be at least 1");
    let mut cfg = args.model.spec()?.config()?;
    cfg.train.seed = args.seed;
    cfg.train.lr = args.lr;
    cfg.train.warmup_samples = 0;
    cfg.train.batch_size = args.batch;
    let dev = args.model.device.open()?;
    // Only the training steps use ranks; the initial pass below is one rank's.
    let requested = if args.train_steps > 0 { args.cpu_ranks } else { CpuRanks::Count(1) };
    let ranks = cpu_ranks::prepare(requested, &dev, args.batch)?;
    let mut trainer = Trainer::new(&cfg, None, Vec::new(), &dev)?;
    trainer.set_compute_dtype(args.model.precision.dtype());
    let batch = synthetic::batch(&cfg, args.batch, args.seed.wrapping_add(1), &dev)?;
    let mut rng = ChaCha8Rng::seed_from_u64(args.seed.wrapping_add(2));
    let noise = TrainingNoise::sample(&cfg, args.batch, &mut rng, &dev)?;
    println!(
        "{} preset, {} formulation, batch {} (generated), {} parameters, on {} in {}",
        cfg.preset,
        cfg.objective.formulation.name(),
        args.batch,
        trainer.model().params().count(),
        modar_core::device::describe(&dev),
        args.model.precision,
    );
    let t0 = Instant::now();
    let loss = training_loss(trainer.model(), &batch, &noise)?;
    let forward_secs = t0.elapsed().as_secs_f64();
    let t1 = Instant::now();
    let grads = loss.total.backward()?;
    let backward_secs = t1.elapsed().as_secs_f64();
    drop(grads);
    print_loss("initial", loss.total.to_scalar::<f32>()?, &loss.per_stream);
    drop(loss);
    println!("forward {forward_secs:.3} s, backward {backward_secs:.3} s");
    if args.train_steps == 0 {
        return Ok(());
    }
    cpu_ranks::replicate(&mut trainer, ranks)?;
    // One untimed warm-up step (first-touch allocations), then each step timed: the median,
    // as the PyTorch peer reports (a mean on a VM that drifts is one slow step's hostage).
    trainer.step_with_noise(&batch, &noise)?;
    // The peak memory of the steps alone, not of the single-rank initial pass above.
    let peak_known = reset_peak_rss();
    let (mut secs, mut optimizer_secs) = (Vec::with_capacity(args.train_steps), 0.0);
    for step in 1..=args.train_steps {
        let t = Instant::now();
        let report = trainer.step_with_noise(&batch, &noise)?;
        secs.push(t.elapsed().as_secs_f64());
        optimizer_secs += report.optimizer_secs;
        if step % 50 == 0 || step == args.train_steps {
            print_loss(&format!("step {step}"), report.loss, &report.per_stream);
        }
    }
    let n = args.train_steps as f64;
    let mean = secs.iter().sum::<f64>() / n;
    let median = super::bench::median(&mut secs);
    let on = match ranks {
        (1, _) => String::new(),
        (r, t) => format!(" on {r} CPU ranks of {t} thread(s)"),
    };
    let peak = match peak_rss_bytes() {
        Some(b) if peak_known => format!(", peak RSS {:.2} GB", b as f64 / 1e9),
        _ => String::new(),
    };
    println!(
        "train step (forward + backward + clip, AdamW, EMA): {median:.3} s at batch {}{on} (optimizer {:.3} s){peak}; \
         median of {} after a warm-up, mean {mean:.3} s",
        args.batch,
        optimizer_secs / n,
        secs.len()
    );
    Ok(())
}

/// Resets the process's peak resident set size (Linux: `5` into /proc/self/clear_refs);
/// false where that is not possible.
fn reset_peak_rss() -> bool {
    std::fs::write("/proc/self/clear_refs", "5").is_ok()
}

/// The peak resident set size since the last reset (VmHWM of /proc/self/status).
fn peak_rss_bytes() -> Option<u64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb * 1024)
}

fn print_loss(label: &str, total: f32, per_stream: &std::collections::BTreeMap<Stream, f32>) {
    let parts: Vec<String> = per_stream.iter().map(|(s, v)| format!("{s} {v:.4}")).collect();
    println!("{label}: loss {total:.4} ({})", parts.join(", "));
}
