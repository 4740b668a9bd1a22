//! `modar bench`: inference latency, the median over repetitions after one warm-up, with
//! and without the KV cache (and feeding the workbench's recorder or `modar inspect`'s
//! Rerun logging), at batch 1. Each repetition runs every setting once, in turn, so a
//! drifting machine shifts all of them alike.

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
    /// Also time the cached sampler logging to a Rerun .rrd file as `modar inspect --save`
    /// does (pictures of every step's x_hat and x_tau, per-step errors), once with
    /// attention weights at each phase's last step (the default) and once without.
    #[arg(long)]
    rerun: bool,
}

/// What a timed sampling run feeds its events to.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Feed {
    Nothing,
    Workbench,
    Rerun(modar_views::rerun_log::AttentionSteps),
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
    let mut runs: Vec<(&str, bool, Feed)> =
        settings.iter().map(|&kv| (if kv { "kv cache on " } else { "kv cache off" }, kv, Feed::Nothing)).collect();
    if args.workbench {
        runs.push(("workbench   ", true, Feed::Workbench));
    }
    if args.rerun {
        use modar_views::rerun_log::AttentionSteps;
        runs.push(("rerun       ", true, Feed::Rerun(AttentionSteps::Last)));
        runs.push(("rerun, no attention", true, Feed::Rerun(AttentionSteps::Off)));
    }
    let rrd = std::env::temp_dir().join(format!("modar-bench-{}.rrd", std::process::id()));
    let mut secs = vec![Vec::with_capacity(args.reps); runs.len()];
    for rep in 0..=args.reps {
        for (i, &(_, kv, feed)) in runs.iter().enumerate() {
            let mut opts = modar_core::sampling::SampleOptions::from_config(&model, 0);
            opts.kv_cache = kv;
            let t = Instant::now();
            let out = match feed {
                Feed::Nothing => {
                    modar_core::sampling::sample(&model, &obs, opts, &mut modar_core::sampling::NoObserver)?
                }
                Feed::Workbench => {
                    let steps = opts.steps_per_stream;
                    let mut rec = modar_views::record::StepRecorder::new(&model, &batch, steps, Default::default())?;
                    let out = modar_core::sampling::sample(&model, &obs, opts, &mut rec)?;
                    anyhow::ensure!(rec.failures() == 0, "{} events could not be drawn", rec.failures());
                    out
                }
                Feed::Rerun(attention) => {
                    let sink = crate::session::Sink { save: Some(rrd.clone()), ..Default::default() };
                    let rec = crate::session::rerun::recording(&sink, "modar_bench")?;
                    let mut observer = modar_views::rerun_log::RerunObserver::new(&rec, "", &model, &batch, &[])?;
                    observer.attention = attention;
                    let out = modar_core::sampling::sample(&model, &obs, opts, &mut observer)?;
                    anyhow::ensure!(observer.failures() == 0, "{} events could not be logged", observer.failures());
                    drop(observer);
                    // The time includes writing the file out, as `modar inspect --save` does.
                    rec.flush_blocking().map_err(|e| anyhow::anyhow!("writing {}: {e}", rrd.display()))?;
                    out
                }
            };
            // GPU kernels run asynchronously: the time is taken once they are done.
            dev.synchronize()?;
            if rep > 0 {
                secs[i].push(t.elapsed().as_secs_f64());
            }
            anyhow::ensure!(out.streams.contains_key(&Stream::Actions), "no action chunk sampled");
        }
    }
    let _ = std::fs::remove_file(&rrd);
    let plain = median(&mut secs[0].clone());
    for ((name, _, feed), secs) in runs.iter().zip(&mut secs) {
        let m = median(secs);
        let extra = if *feed == Feed::Nothing {
            String::new()
        } else {
            format!("  ({:+.0} % on kv cache on)", 100.0 * (m - plain) / plain)
        };
        println!(
            "{name:<19}  median {m:>8.3} s  min {:>8.3} s  max {:>8.3} s  ({} reps){extra}",
            secs[0],
            secs[secs.len() - 1],
            secs.len()
        );
    }
    Ok(())
}

/// Sorts `secs` and returns the middle value (the upper one of an even count).
pub(super) fn median(secs: &mut [f64]) -> f64 {
    secs.sort_by(f64::total_cmp);
    secs[secs.len() / 2]
}
