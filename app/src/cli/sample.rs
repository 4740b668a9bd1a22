//! `modar sample`: one inference on an episode frame or a generated observation, each
//! sampling phase's wall time, and the errors against ground truth beside the data-mean
//! predictor's.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::Result;
use clap::Args;
use modar_core::Stream;
use modar_core::data::synthetic;

use super::ModelArgs;
use crate::session::load_model_on;

#[derive(Debug, Args)]
pub struct SampleArgs {
    #[command(flatten)]
    model: ModelArgs,
    /// Euler steps per stream (default: the config's, 8).
    #[arg(long)]
    steps: Option<usize>,
    /// Seed of the initial noise (weights and observation use seed 0).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Observations sampled together (generated observations only).
    #[arg(long, default_value_t = 1)]
    batch: usize,
    /// Sample for a frame of this episode (`.mcap`) instead of a generated observation,
    /// and report each stream's error against its ground truth.
    #[arg(long)]
    episode: Option<PathBuf>,
    /// Frame of --episode.
    #[arg(long, default_value_t = 0, requires = "episode")]
    frame: usize,
    /// Recompute the observation and finished streams at every step instead of caching
    /// their keys and values (same result, slower; for checking and benchmarking).
    #[arg(long)]
    no_kv_cache: bool,
    /// On the CPU, split the batch's rows across this many single-threaded ranks (`auto`:
    /// one per thread; 1: one batch whose ops use every core, and the per-phase times).
    #[arg(long, default_value = "auto")]
    cpu_ranks: super::cpu_ranks::CpuRanks,
    /// Time this many inferences after a warm-up one and print their median (without it:
    /// one inference, cold, as a first request is).
    #[arg(long, value_parser = clap::value_parser!(u32).range(1..=1000))]
    reps: Option<u32>,
}

/// Wall time per sampling phase (streams denoised together share their phase's time).
struct PhaseTimer {
    last: Instant,
    /// phase -> (streams, seconds, steps)
    phases: std::collections::BTreeMap<usize, (Vec<Stream>, f64, usize)>,
}

impl PhaseTimer {
    fn new() -> Self {
        Self { last: Instant::now(), phases: Default::default() }
    }
}

impl modar_core::sampling::DenoiseObserver for PhaseTimer {
    fn on_step(&mut self, step: &modar_core::sampling::DenoiseStep) {
        let now = Instant::now();
        let e = self.phases.entry(step.phase).or_insert((Vec::new(), 0.0, 0));
        if !e.0.contains(&step.stream) {
            e.0.push(step.stream);
        }
        if e.0[0] == step.stream {
            e.2 += 1;
        }
        e.1 += (now - self.last).as_secs_f64();
        self.last = now;
    }
}

pub fn run(args: &SampleArgs) -> Result<()> {
    anyhow::ensure!(args.batch > 0, "--batch must be at least 1");
    // before the first tensor op (`cpu_ranks::prepare_sampling`); one row does not split
    let dev = args.model.device.open()?;
    let ranks = match args.batch {
        1 => None,
        _ => super::cpu_ranks::prepare_sampling(args.cpu_ranks, &dev)?,
    };
    let (model, tasks) = load_model_on(&args.model.spec()?, &dev)?;
    let cfg = model.config().clone();
    let dev = model.device().clone();
    let batch = match &args.episode {
        Some(path) => {
            anyhow::ensure!(args.batch == 1, "--batch applies to generated observations, not --episode");
            modar_core::data::episode_batch(path, args.frame, &cfg.model, &tasks, &dev)?
        }
        None => synthetic::batch(&cfg, args.batch, 1, &dev)?,
    };
    let obs = batch.obs.clone();
    let mut opts = modar_core::sampling::SampleOptions::from_config(&model, args.seed);
    if let Some(steps) = args.steps {
        opts.steps_per_stream = steps;
    }
    opts.kv_cache = !args.no_kv_cache;
    let once = |timer: &mut PhaseTimer| match &ranks {
        Some(ranks) => modar_core::sampling::sample_split(&model, &obs, opts, ranks),
        None => modar_core::sampling::sample(&model, &obs, opts, timer),
    };
    let mut timer = PhaseTimer::new();
    if args.reps.is_some() {
        once(&mut timer)?;
    }
    // the phases of the last inference timed
    let timed = |timer: &mut PhaseTimer| {
        *timer = PhaseTimer::new();
        let t = Instant::now();
        once(timer).map(|out| (out, t.elapsed().as_secs_f64()))
    };
    let (mut out, first) = timed(&mut timer)?;
    let mut times = vec![first];
    for _ in 1..args.reps.unwrap_or(1) {
        let (o, secs) = timed(&mut timer)?;
        out = o;
        times.push(secs);
    }
    let total = super::bench::median(&mut times);
    println!(
        "{} preset, {} formulation, batch {}, {} steps per stream, KV cache {}{}",
        cfg.preset,
        cfg.objective.formulation.name(),
        args.batch,
        opts.steps_per_stream,
        if opts.kv_cache { "on" } else { "off" },
        match &ranks {
            Some(r) =>
                format!(", rows split across {} CPU ranks (--cpu-ranks 1 times each phase)", r.len().min(args.batch)),
            None => String::new(),
        }
    );
    for (streams, secs, steps) in timer.phases.values() {
        let names: Vec<&str> = streams.iter().map(|s| s.name()).collect();
        println!("  {:<36} {:>3} steps  {:>8.3} s", names.join(" + "), steps, secs);
    }
    println!("network evaluations: {}", out.evaluations);
    match args.reps {
        None => println!("total: {total:.3} s"),
        Some(n) => println!(
            "total: {total:.3} s (median of {n} after a warm-up; {:.3}-{:.3} s)",
            times[0],
            times[times.len() - 1]
        ),
    }
    if args.episode.is_some() {
        // Beside each error, that of predicting the training data's mean (with the
        // checkpoint's statistics), the baseline a trained model must beat, and that of
        // predicting no change (the observation copied forward, tracks still), the one a
        // world model must beat to show it predicts motion.
        let mean = match model.normalizer().stats() {
            Some(_) => {
                let mean = modar_core::eval::data_mean_prediction(&model, batch.batch_size()?)?;
                Some(modar_core::eval::stream_errors(&mean, &batch)?)
            }
            None => None,
        };
        let still = modar_core::eval::stream_errors(&modar_core::eval::no_change_prediction(&batch)?, &batch)?;
        println!(
            "error against the episode's ground truth (model{}, no-change predictor):",
            if mean.is_some() { ", data-mean predictor" } else { "" }
        );
        let cell = |e: Option<&modar_core::eval::StreamError>| match e {
            Some(e) => format!("{:>10.4}", e.value),
            None => format!("{:>10}", "-"),
        };
        for (s, e) in modar_core::eval::stream_errors(&out.streams, &batch)? {
            let mean = mean.as_ref().map(|m| cell(m.get(&s))).unwrap_or_default();
            println!("  {:<8} {:>10.4} {mean} {}  {}", s.name(), e.value, cell(still.get(&s)), e.metric);
        }
    }
    Ok(())
}
