//! `modar bench`: inference latency, the median over repetitions after one warm-up, with
//! and without the KV cache (and feeding the workbench's recorder), at batch 1.

use std::time::Instant;

use anyhow::Result;
use clap::Args;
use modar_core::Stream;
use modar_core::data::synthetic;

use super::ModelArgs;
use crate::session::load_model;

#[derive(Debug, Args)]
pub struct BenchArgs {
    #[command(flatten)]
    model: ModelArgs,
    /// Timed repetitions per setting.
    #[arg(long, default_value_t = 3)]
    reps: usize,
    /// Time only the cached sampler.
    #[arg(long)]
    cached_only: bool,
    /// Also time the cached sampler feeding the workbench's recorder (pictures of every
    /// step's x_hat and x_tau, per-step errors, attention at each phase's last step).
    #[arg(long)]
    workbench: bool,
}

pub fn run(args: &BenchArgs) -> Result<()> {
    anyhow::ensure!(args.reps > 0, "--reps must be at least 1");
    let (model, _) = load_model(&args.model.spec()?)?;
    let cfg = model.config().clone();
    let dev = model.device().clone();
    let batch = synthetic::batch(&cfg, 1, 1, &dev)?;
    let obs = batch.obs.clone();
    println!(
        "{} preset, {} formulation, streams {}, {} steps per stream, batch 1, on {} in {}, {} threads, mkl {}, fused kernels {}",
        cfg.preset,
        cfg.objective.formulation.name(),
        cfg.streams().iter().map(|s| s.name()).collect::<Vec<_>>().join(","),
        cfg.sampling.steps_per_stream,
        modar_core::device::describe(&dev),
        args.model.precision,
        candle_core::utils::get_num_threads(),
        if candle_core::utils::has_mkl() { "on" } else { "off" },
        modar_core::nn::simd::level(),
    );
    let settings: &[bool] = if args.cached_only { &[true] } else { &[true, false] };
    let mut runs: Vec<(&str, bool)> =
        settings.iter().map(|&kv| (if kv { "kv cache on " } else { "kv cache off" }, false)).collect();
    if args.workbench {
        runs.push(("workbench   ", true));
    }
    for (name, record) in runs {
        let mut opts = modar_core::sampling::SampleOptions::from_config(&model, 0);
        opts.kv_cache = name != "kv cache off";
        let mut secs = Vec::with_capacity(args.reps);
        for rep in 0..=args.reps {
            let t = Instant::now();
            let out = if record {
                let steps = opts.steps_per_stream;
                let mut rec = modar_views::record::StepRecorder::new(&model, &batch, steps, Default::default())?;
                let out = modar_core::sampling::sample(&model, &obs, opts, &mut rec)?;
                anyhow::ensure!(rec.failures() == 0, "{} events could not be drawn", rec.failures());
                out
            } else {
                modar_core::sampling::sample(&model, &obs, opts, &mut modar_core::sampling::NoObserver)?
            };
            // GPU kernels run asynchronously: the time is taken once they are done.
            dev.synchronize()?;
            if rep > 0 {
                secs.push(t.elapsed().as_secs_f64());
            }
            anyhow::ensure!(out.streams.contains_key(&Stream::Actions), "no action chunk sampled");
        }
        secs.sort_by(f64::total_cmp);
        println!(
            "{name}  median {:>8.3} s  min {:>8.3} s  max {:>8.3} s  ({} reps)",
            secs[secs.len() / 2],
            secs[0],
            secs[secs.len() - 1],
            secs.len()
        );
    }
    Ok(())
}
