//! `modar loss`: the training objective on a generated batch, per-stream losses and
//! timings; with --train-steps, AdamW steps on that fixed batch (the loss must fall).

use std::time::Instant;

use anyhow::Result;
use candle_nn::{AdamW, Optimizer, ParamsAdamW};
use clap::Args;
use modar_core::data::synthetic;
use modar_core::train::objective::{TrainingNoise, training_loss};
use modar_core::{Stream, Wam};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use super::ModelArgs;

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
    /// AdamW steps on the fixed batch (0 = one forward/backward pass only).
    #[arg(long, default_value_t = 0)]
    train_steps: usize,
    /// AdamW learning rate for --train-steps.
    #[arg(long, default_value_t = 1e-3)]
    lr: f64,
}

pub fn run(args: &LossArgs) -> Result<()> {
    anyhow::ensure!(args.batch > 0, "--batch must be at least 1");
    let cfg = args.model.spec()?.config()?;
    let dev = args.model.device.open()?;
    let model = Wam::new(&cfg, args.seed, &dev)?.with_compute_dtype(args.model.precision.dtype());
    let batch = synthetic::batch(&cfg, args.batch, args.seed.wrapping_add(1), &dev)?;
    let mut rng = ChaCha8Rng::seed_from_u64(args.seed.wrapping_add(2));
    let noise = TrainingNoise::sample(&cfg, args.batch, &mut rng, &dev)?;
    println!(
        "{} preset, {} formulation, batch {} (generated), {} parameters, on {} in {}",
        cfg.preset,
        cfg.objective.formulation.name(),
        args.batch,
        model.params().count(),
        modar_core::device::describe(&dev),
        args.model.precision,
    );
    let t0 = Instant::now();
    let loss = training_loss(&model, &batch, &noise)?;
    let forward_secs = t0.elapsed().as_secs_f64();
    let t1 = Instant::now();
    let grads = loss.total.backward()?;
    let backward_secs = t1.elapsed().as_secs_f64();
    drop(grads);
    print_loss("initial", loss.total.to_scalar::<f32>()?, &loss.per_stream);
    println!("forward {forward_secs:.3} s, backward {backward_secs:.3} s");
    if args.train_steps == 0 {
        return Ok(());
    }
    let vars = model.params().vars().into_iter().map(|(_, v)| v).collect();
    let params = ParamsAdamW { lr: args.lr, beta1: 0.9, beta2: 0.95, eps: 1e-8, weight_decay: 0.0 };
    let mut opt = AdamW::new(vars, params)?;
    let t = Instant::now();
    for step in 1..=args.train_steps {
        let l = training_loss(&model, &batch, &noise)?;
        opt.backward_step(&l.total)?;
        if step % 50 == 0 || step == args.train_steps {
            print_loss(&format!("step {step}"), l.total.to_scalar::<f32>()?, &l.per_stream);
        }
    }
    let secs = t.elapsed().as_secs_f64() / args.train_steps as f64;
    println!("train step (forward + backward + AdamW): {secs:.3} s at batch {}", args.batch);
    Ok(())
}

fn print_loss(label: &str, total: f32, per_stream: &std::collections::BTreeMap<Stream, f32>) {
    let parts: Vec<String> = per_stream.iter().map(|(s, v)| format!("{s} {v:.4}")).collect();
    println!("{label}: loss {total:.4} ({})", parts.join(", "));
}
