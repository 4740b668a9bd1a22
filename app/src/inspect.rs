//! `modar inspect` and `modar compare`: one observation through the sampler with every
//! denoising step streamed to Rerun (a `.rrd` file, a spawned viewer, or a running one).

use std::path::PathBuf;
use std::str::FromStr as _;
use std::time::Instant;

use anyhow::{Context, Result, bail};
use candle_core::Device;
use clap::Args;
use modar_core::dataset::episode_batch;
use modar_core::eval::{metric, stream_errors};
use modar_core::sample::{NoObserver, SampleOptions, sample};
use modar_core::{Formulation, Stream, Wam};
use modar_views::rerun_log::{AttentionSteps, RerunObserver, blueprint, log_action_chunk, log_robot_chunk};
use modar_views::robot::RobotModel;

/// Where the log goes.
#[derive(Debug, Args)]
pub struct SinkArgs {
    /// Write a .rrd file (headless: no display or viewer needed).
    #[arg(long)]
    pub(crate) save: Option<PathBuf>,
    /// Start a Rerun viewer (`pip install rerun-sdk==0.36.3`) and stream to it.
    #[arg(long)]
    pub(crate) spawn: bool,
    /// Stream to a running viewer, e.g. rerun+http://127.0.0.1:9876/proxy.
    #[arg(long)]
    pub(crate) connect: Option<String>,
}

/// What to sample and how.
#[derive(Debug, Args)]
pub struct ObservationArgs {
    /// An episode file (`.mcap`) giving the observation and ground truth.
    #[arg(long)]
    pub(crate) episode: PathBuf,
    /// Frame of the episode.
    #[arg(long, default_value_t = 0)]
    pub(crate) frame: usize,
    /// Skip x_tau images (halves the file).
    #[arg(long)]
    pub(crate) no_x_tau: bool,
    /// Denoising steps whose attention weights are logged.
    #[arg(long, value_enum, default_value = "last")]
    pub(crate) attention: AttentionSteps,
    /// The robot drawn in 3D (default: assets/urdf/bimanual.urdf).
    #[arg(long)]
    pub(crate) urdf: Option<PathBuf>,
}

#[derive(Debug, Args)]
pub struct InspectArgs {
    #[command(flatten)]
    model: crate::cli::ModelArgs,
    #[command(flatten)]
    obs: ObservationArgs,
    /// Euler steps per stream (default: the config's).
    #[arg(long)]
    steps: Option<usize>,
    /// Seed of the initial noise.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Also time plain sampling (no observer) to report the logging overhead.
    #[arg(long)]
    time_baseline: bool,
    #[command(flatten)]
    sink: SinkArgs,
}

#[derive(Debug, Args)]
pub struct CompareArgs {
    /// Checkpoints to compare (one run each); none: --preset/--config with random init.
    #[arg(long = "checkpoint")]
    checkpoints: Vec<PathBuf>,
    /// Built-in preset for runs without checkpoints.
    #[arg(long, default_value = "tiny")]
    preset: String,
    /// Comma-separated Euler steps per stream, one run each (e.g. 4,8,16).
    #[arg(long)]
    steps: Option<String>,
    /// Comma-separated sampling seeds, one run each.
    #[arg(long)]
    seeds: Option<String>,
    /// Comma-separated formulations, one run each (weights must fit).
    #[arg(long)]
    formulations: Option<String>,
    #[command(flatten)]
    obs: ObservationArgs,
    #[command(flatten)]
    sink: SinkArgs,
}

pub(crate) fn recording(sink: &SinkArgs, app: &'static str) -> Result<rerun::RecordingStream> {
    use rerun::sink::{FileSink, GrpcSink, LogSink};
    if sink.save.is_none() && !sink.spawn && sink.connect.is_none() {
        bail!("choose where the log goes: --save FILE.rrd (headless), --spawn, or --connect URL");
    }
    let rec = rerun::RecordingStreamBuilder::new(app).buffered().context("creating the Rerun recording")?;
    let mut sinks: Vec<Box<dyn LogSink>> = Vec::new();
    if let Some(path) = &sink.save {
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        }
        sinks.push(Box::new(FileSink::new(path).with_context(|| format!("opening {} for writing", path.display()))?));
    }
    if sink.spawn {
        rerun::spawn(&rerun::SpawnOptions::default())
            .context("starting the Rerun viewer (install it with `pip install rerun-sdk==0.36.3`)")?;
        sinks.push(Box::new(GrpcSink::default()));
    }
    if let Some(url) = &sink.connect {
        let uri = rerun::external::re_uri::ProxyUri::from_str(url).with_context(|| format!("--connect {url}"))?;
        sinks.push(Box::new(GrpcSink::new(uri)));
    }
    rec.set_sinks(sinks);
    Ok(rec)
}

pub(crate) fn finish(rec: rerun::RecordingStream, sink: &SinkArgs) -> Result<()> {
    rec.flush_blocking().context("flushing the Rerun log")?;
    drop(rec);
    if let Some(path) = &sink.save {
        let size = std::fs::metadata(path).map(|m| m.len()).unwrap_or(0);
        println!(
            "wrote {} ({:.1} MB); open it with `rerun {}` (pip install rerun-sdk==0.36.3)",
            path.display(),
            size as f64 / 1e6,
            path.display()
        );
    }
    Ok(())
}

pub(crate) fn robot(args: &ObservationArgs) -> Result<RobotModel> {
    let path = args.urdf.clone().unwrap_or_else(modar_sim::robot::default_urdf);
    Ok(RobotModel::load(&path)?)
}

/// Samples one observation into `rec` under `root`; returns per-stream errors and seconds.
#[allow(clippy::too_many_arguments)]
pub(crate) fn run_one(
    rec: &rerun::RecordingStream,
    root: &str,
    model: &Wam,
    tasks: &[String],
    obs: &ObservationArgs,
    steps: Option<usize>,
    seed: u64,
    robot: &RobotModel,
) -> Result<(std::collections::BTreeMap<Stream, f64>, f64)> {
    let cfg = model.config();
    let batch = episode_batch(&obs.episode, obs.frame, &cfg.model, tasks, &Device::Cpu)?;
    let mut opts = SampleOptions::from_config(model, seed);
    if let Some(s) = steps {
        opts.steps_per_stream = s;
    }
    let mut observer = RerunObserver::new(rec, root, model, &batch)?;
    observer.log_x_tau = !obs.no_x_tau;
    observer.attention = obs.attention;
    let t = Instant::now();
    let out = sample(model, &batch.obs, opts, &mut observer)?;
    let secs = t.elapsed().as_secs_f64();
    anyhow::ensure!(observer.failures() == 0, "{} events could not be logged", observer.failures());
    let pred = out.streams.get(&Stream::Actions).context("no action chunk sampled")?.get(0)?;
    log_action_chunk(rec, root, "pred", &pred, &robot.actuated, obs.frame)?;
    log_robot_chunk(rec, root, "pred", robot, &pred, obs.frame, None)?;
    if batch.labeled.to_vec1::<f32>()?.first() == Some(&1.0) {
        let gt = batch.actions.get(0)?;
        log_action_chunk(rec, root, "gt", &gt, &robot.actuated, obs.frame)?;
        log_robot_chunk(rec, root, "actual", robot, &gt, obs.frame, Some([120, 200, 255, 110]))?;
    }
    let errors = stream_errors(&out.streams, &batch)?.into_iter().map(|(s, e)| (s, e.value)).collect();
    Ok((errors, secs))
}

/// A recording for one inspection of `model`, its default blueprint sent.
fn inspection(sink: &SinkArgs, model: &Wam) -> Result<rerun::RecordingStream> {
    let cfg = model.config();
    let rec = recording(sink, "modar_inspect")?;
    blueprint(&[String::new()], &cfg.modalities(), &cfg.model.future_times)
        .send(&rec, rerun::blueprint::BlueprintActivation::default())
        .context("sending the blueprint")?;
    Ok(rec)
}

/// One inspection logged to `sink` (what `modar inspect` does, without printing): the
/// workbench's hand-over. Returns the per-stream errors.
pub(crate) fn log_to(
    sink: &SinkArgs,
    model: &crate::cli::ModelArgs,
    obs: &ObservationArgs,
    steps: Option<usize>,
    seed: u64,
) -> Result<std::collections::BTreeMap<Stream, f64>> {
    let (model, tasks) = crate::cli::load_model(model)?;
    let robot = robot(obs)?;
    let rec = inspection(sink, &model)?;
    let (errors, _) = run_one(&rec, "", &model, &tasks, obs, steps, seed, &robot)?;
    rec.flush_blocking().context("flushing the Rerun log")?;
    Ok(errors)
}

pub fn inspect(args: &InspectArgs) -> Result<()> {
    let (model, tasks) = crate::cli::load_model(&args.model)?;
    let robot = robot(&args.obs)?;
    let cfg = model.config().clone();
    let rec = inspection(&args.sink, &model)?;
    // With --time-baseline: a warm-up inference, then plain sampling timed, then the
    // logged one, so both see the same warm caches.
    let baseline = if args.time_baseline {
        let batch = episode_batch(&args.obs.episode, args.obs.frame, &cfg.model, &tasks, &Device::Cpu)?;
        let mut opts = SampleOptions::from_config(&model, args.seed);
        if let Some(s) = args.steps {
            opts.steps_per_stream = s;
        }
        sample(&model, &batch.obs, opts, &mut NoObserver)?;
        let t = Instant::now();
        sample(&model, &batch.obs, opts, &mut NoObserver)?;
        Some(t.elapsed().as_secs_f64())
    } else {
        None
    };
    let (errors, secs) = run_one(&rec, "", &model, &tasks, &args.obs, args.steps, args.seed, &robot)?;
    println!(
        "{} preset, {} formulation; {} frame {}; sampling with logging {secs:.3} s",
        cfg.preset,
        cfg.objective.formulation.name(),
        args.obs.episode.display(),
        args.obs.frame
    );
    if let Some(plain) = baseline {
        println!("plain sampling {plain:.3} s: logging adds {:.0} %", 100.0 * (secs - plain) / plain);
    }
    println!("error against ground truth:");
    for (s, e) in &errors {
        println!("  {:<8} {e:>10.4}  {}", s.name(), metric(*s));
    }
    finish(rec, &args.sink)
}

fn list<T: std::str::FromStr>(text: &Option<String>, flag: &str) -> Result<Vec<Option<T>>>
where
    T::Err: std::fmt::Display,
{
    match text {
        None => Ok(vec![None]),
        Some(t) => t
            .split(',')
            .map(|v| v.trim().parse::<T>().map(Some).map_err(|e| anyhow::anyhow!("{flag}: `{v}`: {e}")))
            .collect(),
    }
}

pub fn compare(args: &CompareArgs) -> Result<()> {
    let robot = robot(&args.obs)?;
    let steps: Vec<Option<usize>> = list(&args.steps, "--steps")?;
    let seeds: Vec<Option<u64>> = list(&args.seeds, "--seeds")?;
    let formulations: Vec<Option<Formulation>> = match &args.formulations {
        None => vec![None],
        Some(t) => t.split(',').map(|f| Formulation::parse(f.trim()).map(Some)).collect::<modar_core::Result<_>>()?,
    };
    let sources: Vec<Option<PathBuf>> =
        if args.checkpoints.is_empty() { vec![None] } else { args.checkpoints.iter().cloned().map(Some).collect() };
    let mut runs = Vec::new();
    for src in &sources {
        for f in &formulations {
            for s in &steps {
                for seed in &seeds {
                    runs.push((src.clone(), *f, *s, seed.unwrap_or(0)));
                }
            }
        }
    }
    anyhow::ensure!(
        runs.len() >= 2,
        "nothing to compare: give two or more --checkpoint, or lists in --steps/--seeds/--formulations"
    );
    let rec = recording(&args.sink, "modar_compare")?;
    let mut rows = Vec::new();
    let mut roots = Vec::new();
    let mut shape = None;
    for (i, (src, f, steps, seed)) in runs.iter().enumerate() {
        let margs = crate::cli::ModelArgs::new(src.clone(), &args.preset, f.map(|f| f.name().to_string()));
        let (model, tasks) = crate::cli::load_model(&margs)?;
        let cfg = model.config();
        shape.get_or_insert((cfg.modalities(), cfg.model.future_times.clone()));
        let mut label = match src {
            Some(p) => p.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default(),
            None => cfg.preset.clone(),
        };
        label.push_str(&format!(
            " {} steps={} seed={seed}",
            cfg.objective.formulation.name(),
            steps.unwrap_or(cfg.sampling.steps_per_stream)
        ));
        let root = format!("run_{i}");
        let (errors, secs) = run_one(&rec, &root, &model, &tasks, &args.obs, *steps, *seed, &robot)?;
        rows.push((root.clone(), label, errors, secs));
        roots.push(root);
    }
    if let Some((modalities, futures)) = shape {
        blueprint(&roots, &modalities, &futures)
            .send(&rec, rerun::blueprint::BlueprintActivation::default())
            .context("sending the blueprint")?;
    }
    let mut streams: Vec<Stream> = rows.iter().flat_map(|r| r.2.keys().copied()).collect();
    streams.sort();
    streams.dedup();
    print!("{:<7} {:<44}", "root", "run");
    for s in &streams {
        print!(" {:>9}", s.name());
    }
    println!(" {:>8}", "secs");
    for (root, label, errors, secs) in &rows {
        print!("{root:<7} {label:<44}");
        for s in &streams {
            match errors.get(s) {
                Some(e) => print!(" {e:>9.4}"),
                None => print!(" {:>9}", "-"),
            }
        }
        println!(" {secs:>8.2}");
    }
    println!(
        "errors: {}",
        streams.iter().map(|s| format!("{} = {}", s.name(), metric(*s))).collect::<Vec<_>>().join("; ")
    );
    finish(rec, &args.sink)
}
