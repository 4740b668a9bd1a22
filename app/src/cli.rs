//! Subcommands of the `modar` binary.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result};
use candle_core::Device;
use candle_nn::{AdamW, Optimizer, ParamsAdamW};
use clap::{Args, Parser, Subcommand};
use modar_core::checkpoint::{Checkpoint, WeightSet};
use modar_core::objective::{TrainingNoise, training_loss};
use modar_core::{Config, Formulation, Modality, Stream, Wam, synthetic};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

#[derive(Debug, Parser)]
#[command(
    name = "modar",
    version,
    about = "ModAR Workbench: train, sample and inspect modality-autoregressive world-action models"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Print a model's streams, token counts and parameter count.
    Info(ModelArgs),
    /// Run the training objective on a generated batch: per-stream losses and timings;
    /// with --train-steps, AdamW steps on that fixed batch (the loss must fall).
    Loss(LossArgs),
    /// One inference (a checkpoint's EMA weights, or random init for a preset) on an
    /// episode frame or a generated observation: each stream's wall time and evaluations.
    Sample(SampleArgs),
    /// Inference latency: median over repetitions (after one warm-up) with and without
    /// the KV cache, on a generated observation at batch 1.
    Bench(BenchArgs),
    /// Stream one inference on an episode frame to Rerun: every denoising step of every
    /// stream, attention, errors against ground truth, the action chunk on the robot.
    Inspect(crate::inspect::InspectArgs),
    /// The same observation through several checkpoints or settings, side by side in
    /// Rerun, with a table of per-stream errors.
    Compare(crate::inspect::CompareArgs),
    /// The workbench window: pick checkpoints and an episode frame, run an inference
    /// off the UI thread, step through every stream's denoising with ground truth,
    /// tracks, attention and the action chunk; compare runs; hand a run to Rerun.
    Gui(crate::gui::GuiArgs),
    /// Train a model on a folder of episodes with the paper's recipe (the config's
    /// [train] table): checkpoints, JSONL metrics, validation, exact --resume.
    Train(crate::train::TrainArgs),
    /// Write an inference-only copy of a training checkpoint (EMA weights, config,
    /// statistics and tasks; no optimizer state): a quarter of the size, for shipping.
    Export {
        /// A checkpoint from `modar train`.
        #[arg(long)]
        checkpoint: PathBuf,
        /// Output file.
        #[arg(long)]
        out: PathBuf,
    },
    /// The MuJoCo bimanual tasks: list them, record demonstrations, evaluate policies.
    #[command(subcommand)]
    Sim(crate::sim::SimCommand),
    /// Demonstration episodes (MCAP files, see docs/data-format.md).
    #[command(subcommand)]
    Data(DataCommand),
}

#[derive(Debug, Subcommand)]
enum DataCommand {
    /// Summarise an episode file or a folder of them: tasks, episodes, frames, channels,
    /// labeled vs actionless. Every file is fully read and validated.
    Inspect {
        /// An `.mcap` episode or a folder holding them.
        path: PathBuf,
    },
    /// Write generated episodes (noise images, smooth joint trajectories) in the episode
    /// format: for exercising pipelines and benchmarks before real recordings exist.
    Synth {
        /// Output folder.
        #[arg(long)]
        out: PathBuf,
        #[arg(long, default_value_t = 4)]
        episodes: usize,
        #[arg(long, default_value_t = 100)]
        frames: usize,
        /// Image size and grids follow this preset's model (tracks for its grid).
        #[arg(long, default_value = "paper")]
        preset: String,
        /// Every other episode actionless (no proprio, no actions).
        #[arg(long)]
        mixed: bool,
    },
    /// Data-loading throughput: windows/s through the prefetching dataset.
    Bench {
        path: PathBuf,
        #[arg(long, default_value = "tiny", conflicts_with = "config")]
        preset: String,
        /// A TOML config (e.g. configs/tiny-sim.toml for simulator episodes, which have no
        /// DINO features) instead of a preset.
        #[arg(long)]
        config: Option<PathBuf>,
        #[arg(long, default_value_t = 32)]
        batch: usize,
        #[arg(long, default_value_t = 20)]
        steps: u64,
    },
    /// Compute normalisation statistics (actions, proprio, depth, DINO) over a folder of
    /// episodes and write them as JSON.
    Stats {
        /// A folder of `.mcap` episodes (or one file).
        path: PathBuf,
        /// Output file (default: PATH/stats.json).
        #[arg(long)]
        out: Option<PathBuf>,
    },
}

#[derive(Debug, Args)]
struct BenchArgs {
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

#[derive(Debug, Args)]
struct SampleArgs {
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
}

/// Which model: a checkpoint, a preset or a TOML config, optionally overriding
/// formulation and modalities.
#[derive(Debug, Args)]
pub(crate) struct ModelArgs {
    /// A checkpoint from `modar train` (its config, EMA weights and statistics).
    #[arg(long, conflicts_with_all = ["preset", "config"])]
    checkpoint: Option<PathBuf>,
    /// Built-in preset (random-init weights): paper or tiny.
    #[arg(long, default_value = "paper", conflicts_with = "config")]
    preset: String,
    /// A TOML config file (keys not given take the file's `preset`, default paper).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Predicted modalities in generation order, e.g. tracks,dino,depth.
    #[arg(long)]
    modalities: Option<String>,
    /// modar, unified, independent-noise, disjoint or action-only.
    #[arg(long)]
    formulation: Option<String>,
}

#[derive(Debug, Args)]
struct LossArgs {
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

pub fn run() -> Result<()> {
    match Cli::parse().command {
        Command::Info(args) => info(&args),
        Command::Loss(args) => loss(&args),
        Command::Sample(args) => sample(&args),
        Command::Bench(args) => bench(&args),
        Command::Train(args) => crate::train::train(&args),
        Command::Inspect(args) => crate::inspect::inspect(&args),
        Command::Compare(args) => crate::inspect::compare(&args),
        Command::Gui(args) => crate::gui::gui(&args),
        Command::Sim(cmd) => crate::sim::run(cmd),
        Command::Export { checkpoint, out } => export(&checkpoint, &out),
        Command::Data(DataCommand::Inspect { path }) => data_inspect(&path),
        Command::Data(DataCommand::Stats { path, out }) => data_stats(&path, out),
        Command::Data(DataCommand::Synth { out, episodes, frames, preset, mixed }) => {
            data_synth(&out, episodes, frames, &preset, mixed)
        }
        Command::Data(DataCommand::Bench { path, preset, config, batch, steps }) => {
            let cfg = match &config {
                Some(file) => Config::from_toml_file(file)?,
                None => Config::preset(&preset)?,
            };
            data_bench(&path, &cfg, batch, steps)
        }
    }
}

impl ModelArgs {
    /// A checkpoint (or, without one, a preset) with an optional formulation override.
    pub(crate) fn new(checkpoint: Option<PathBuf>, preset: &str, formulation: Option<String>) -> Self {
        Self { checkpoint, preset: preset.to_string(), config: None, modalities: None, formulation }
    }

    /// Predicted modalities in generation order (a comma-separated list), e.g. a subset.
    pub(crate) fn with_modalities(mut self, list: Option<String>) -> Self {
        self.modalities = list;
        self
    }
}

/// A model and its task names: from --checkpoint (EMA weights), else random-init (seed 0).
pub(crate) fn load_model(args: &ModelArgs) -> Result<(Wam, Vec<String>)> {
    let dev = Device::Cpu;
    match &args.checkpoint {
        Some(path) => {
            let ckpt = Checkpoint::load(path)?;
            let cfg = overrides(ckpt.config.clone(), args)?;
            Ok((ckpt.model_as(&cfg, WeightSet::Ema, path, &dev)?, ckpt.tasks.clone()))
        }
        None => Ok((Wam::new(&load_config(args)?, 0, &dev)?, Vec::new())),
    }
}

fn load_config(args: &ModelArgs) -> Result<Config> {
    let cfg = match &args.config {
        Some(path) => Config::from_toml_file(path)?,
        None => Config::preset(&args.preset)?,
    };
    overrides(cfg, args)
}

fn overrides(mut cfg: Config, args: &ModelArgs) -> Result<Config> {
    if let Some(list) = &args.modalities {
        cfg = cfg.with_modalities(Modality::parse_list(list)?).context("--modalities")?;
    }
    if let Some(f) = &args.formulation {
        cfg.objective.formulation = Formulation::parse(f)?;
        cfg.validate().context("--formulation")?;
    }
    Ok(cfg)
}

fn info(args: &ModelArgs) -> Result<()> {
    let (model, tasks) = load_model(args)?;
    let cfg = model.config().clone();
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
    let has_context = roles.iter().any(|r| matches!(r, modar_core::formulation::Role::Context(_)));
    let beta = if has_context {
        format!("context noise beta {} (tau_ctx ~ U({}, 1))", o.context_noise_beta, 1.0 - o.context_noise_beta)
    } else {
        "no context copies".to_string()
    };
    println!("objective: x-prediction, loss weight 1 / max(1 - tau, {})^2, {beta}", o.delta);
    let taus: Vec<String> = match o.formulation.tau_sharing() {
        modar_core::formulation::TauSharing::PerStream => cfg
            .streams()
            .into_iter()
            .map(|s| {
                let d = o.tau.get(s);
                format!("{} ({}, {})", s.name(), d.mu, d.sigma)
            })
            .collect(),
        modar_core::formulation::TauSharing::Shared => {
            vec![format!("one shared by every stream ({}, {})", o.tau.shared.mu, o.tau.shared.sigma)]
        }
    };
    println!("training timesteps: logit-normal (mu, sigma): {}", taus.join(", "));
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
            modar_core::formulation::Role::Observation => model.observation_tokens(),
            modar_core::formulation::Role::Context(mm) => m.stream_tokens(Stream::Modality(*mm)),
            modar_core::formulation::Role::Prediction(s) => m.stream_tokens(*s),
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

fn loss(args: &LossArgs) -> Result<()> {
    anyhow::ensure!(args.batch > 0, "--batch must be at least 1");
    let cfg = load_config(&args.model)?;
    let dev = Device::Cpu;
    let model = Wam::new(&cfg, args.seed, &dev)?;
    let batch = synthetic::batch(&cfg, args.batch, args.seed.wrapping_add(1), &dev)?;
    let mut rng = ChaCha8Rng::seed_from_u64(args.seed.wrapping_add(2));
    let noise = TrainingNoise::sample(&cfg, args.batch, &mut rng, &dev)?;
    println!(
        "{} preset, {} formulation, batch {} (generated), {} parameters",
        cfg.preset,
        cfg.objective.formulation.name(),
        args.batch,
        model.params().count()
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

/// Wall time per sampling phase (streams denoised together share their phase's time).
struct PhaseTimer {
    last: Instant,
    /// phase -> (streams, seconds, steps)
    phases: std::collections::BTreeMap<usize, (Vec<Stream>, f64, usize)>,
}

impl modar_core::sample::DenoiseObserver for PhaseTimer {
    fn on_step(&mut self, step: &modar_core::sample::DenoiseStep) {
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

fn sample(args: &SampleArgs) -> Result<()> {
    anyhow::ensure!(args.batch > 0, "--batch must be at least 1");
    let (model, tasks) = load_model(&args.model)?;
    let cfg = model.config().clone();
    let dev = Device::Cpu;
    let batch = match &args.episode {
        Some(path) => {
            anyhow::ensure!(args.batch == 1, "--batch applies to generated observations, not --episode");
            modar_core::dataset::episode_batch(path, args.frame, &cfg.model, &tasks, &dev)?
        }
        None => synthetic::batch(&cfg, args.batch, 1, &dev)?,
    };
    let obs = batch.obs.clone();
    let mut opts = modar_core::sample::SampleOptions::from_config(&model, args.seed);
    if let Some(steps) = args.steps {
        opts.steps_per_stream = steps;
    }
    opts.kv_cache = !args.no_kv_cache;
    let mut timer = PhaseTimer { last: Instant::now(), phases: Default::default() };
    let t = Instant::now();
    let out = modar_core::sample::sample(&model, &obs, opts, &mut timer)?;
    let total = t.elapsed().as_secs_f64();
    println!(
        "{} preset, {} formulation, batch {}, {} steps per stream, KV cache {}",
        cfg.preset,
        cfg.objective.formulation.name(),
        args.batch,
        opts.steps_per_stream,
        if opts.kv_cache { "on" } else { "off" }
    );
    for (streams, secs, steps) in timer.phases.values() {
        let names: Vec<&str> = streams.iter().map(|s| s.name()).collect();
        println!("  {:<36} {:>3} steps  {:>8.3} s", names.join(" + "), steps, secs);
    }
    println!("network evaluations: {}", out.evaluations);
    println!("total: {total:.3} s");
    if args.episode.is_some() {
        // Beside each error, that of predicting the training data's mean (with the
        // checkpoint's statistics): the baseline a trained model must beat.
        let baseline = match model.normalizer().stats() {
            Some(_) => {
                let mean = modar_core::eval::data_mean_prediction(&model, batch.batch_size()?)?;
                Some(modar_core::eval::stream_errors(&mean, &batch)?)
            }
            None => None,
        };
        match baseline {
            Some(_) => println!("error against the episode's ground truth (model, data-mean predictor):"),
            None => println!("error against the episode's ground truth:"),
        }
        for (s, e) in modar_core::eval::stream_errors(&out.streams, &batch)? {
            match baseline.as_ref().and_then(|b| b.get(&s)) {
                Some(mean) => println!("  {:<8} {:>10.4} {:>10.4}  {}", s.name(), e.value, mean.value, e.metric),
                None => println!("  {:<8} {:>10.4}  {}", s.name(), e.value, e.metric),
            }
        }
    }
    Ok(())
}

fn bench(args: &BenchArgs) -> Result<()> {
    anyhow::ensure!(args.reps > 0, "--reps must be at least 1");
    let (model, _) = load_model(&args.model)?;
    let cfg = model.config().clone();
    let dev = Device::Cpu;
    let batch = synthetic::batch(&cfg, 1, 1, &dev)?;
    let obs = batch.obs.clone();
    println!(
        "{} preset, {} formulation, streams {}, {} steps per stream, batch 1, {} threads, mkl {}",
        cfg.preset,
        cfg.objective.formulation.name(),
        cfg.streams().iter().map(|s| s.name()).collect::<Vec<_>>().join(","),
        cfg.sampling.steps_per_stream,
        candle_core::utils::get_num_threads(),
        if candle_core::utils::has_mkl() { "on" } else { "off" },
    );
    let settings: &[bool] = if args.cached_only { &[true] } else { &[true, false] };
    let mut runs: Vec<(&str, bool)> =
        settings.iter().map(|&kv| (if kv { "kv cache on " } else { "kv cache off" }, false)).collect();
    if args.workbench {
        runs.push(("workbench   ", true));
    }
    for (name, record) in runs {
        let mut opts = modar_core::sample::SampleOptions::from_config(&model, 0);
        opts.kv_cache = name != "kv cache off";
        let mut secs = Vec::with_capacity(args.reps);
        for rep in 0..=args.reps {
            let t = Instant::now();
            let out = if record {
                let steps = opts.steps_per_stream;
                let mut rec = modar_views::record::StepRecorder::new(&model, &batch, steps, Default::default())?;
                let out = modar_core::sample::sample(&model, &obs, opts, &mut rec)?;
                anyhow::ensure!(rec.failures() == 0, "{} events could not be drawn", rec.failures());
                out
            } else {
                modar_core::sample::sample(&model, &obs, opts, &mut modar_core::sample::NoObserver)?
            };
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

/// `.mcap` files under `path` (or `path` itself), sorted.
fn episode_files(path: &std::path::Path) -> Result<Vec<PathBuf>> {
    if path.is_file() {
        return Ok(vec![path.to_path_buf()]);
    }
    let entries =
        std::fs::read_dir(path).with_context(|| format!("{}: not a file or readable folder", path.display()))?;
    let mut files = Vec::new();
    for entry in entries {
        let p = entry.with_context(|| format!("reading {}", path.display()))?.path();
        if p.extension().is_some_and(|e| e == "mcap") {
            files.push(p);
        }
    }
    files.sort();
    anyhow::ensure!(!files.is_empty(), "{}: no .mcap episode files", path.display());
    Ok(files)
}

fn data_inspect(path: &std::path::Path) -> Result<()> {
    let files = episode_files(path)?;
    let mut tasks: std::collections::BTreeMap<String, (usize, usize)> = Default::default();
    let (mut labeled, mut actionless, mut frames) = (0, 0, 0);
    for file in &files {
        let ep = modar_core::episode::read_episode(file)?;
        let m = &ep.meta;
        let name = file.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
        println!(
            "{name}: task {}, {}, {} frames at {} Hz, channels: {}",
            m.task,
            if m.labeled { "labeled" } else { "actionless" },
            ep.frames.len(),
            m.control_rate_hz,
            m.topics().join(" ")
        );
        let t = tasks.entry(m.task.clone()).or_default();
        t.0 += 1;
        t.1 += ep.frames.len();
        frames += ep.frames.len();
        if m.labeled {
            labeled += 1;
        } else {
            actionless += 1;
        }
    }
    println!("tasks:");
    for (task, (episodes, n)) in &tasks {
        println!("  {task:<24} {episodes:>5} episodes {n:>8} frames");
    }
    println!("episodes: {} ({labeled} labeled, {actionless} actionless), frames: {frames}", files.len());
    Ok(())
}

fn data_stats(path: &std::path::Path, out: Option<PathBuf>) -> Result<()> {
    let files = episode_files(path)?;
    let stats = modar_core::stats::NormStats::compute(&files)?;
    let out =
        out.unwrap_or_else(|| if path.is_dir() { path.join("stats.json") } else { path.with_extension("stats.json") });
    stats.save(&out)?;
    let dims = |m: &Option<modar_core::stats::Moments>| {
        m.as_ref().map_or("absent".to_string(), |m| format!("{} dims", m.mean.len()))
    };
    println!(
        "{} episodes, {} frames: actions {}, proprio {}, depth {}, dino {}",
        stats.episodes,
        stats.frames,
        dims(&stats.actions),
        dims(&stats.proprio),
        dims(&stats.depth),
        dims(&stats.dino)
    );
    println!("wrote {}", out.display());
    Ok(())
}

pub(crate) fn data_synth(
    out: &std::path::Path,
    episodes: usize,
    frames: usize,
    preset: &str,
    mixed: bool,
) -> Result<()> {
    use modar_core::episode::{CameraInfo, EpisodeMeta, EpisodeWriter, Frame};
    let cfg = Config::preset(preset)?.model;
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let (h, w) = (cfg.image_height, cfg.image_width);
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    use rand::Rng;
    for e in 0..episodes {
        let labeled = !(mixed && e % 2 == 1);
        let camera = CameraInfo::centred(w, h, w as f64);
        let meta = EpisodeMeta::for_model(&format!("synthetic_{}", e % 3), labeled, &cfg, camera);
        let path = out.join(format!("episode_{e:04}.mcap"));
        let mut writer = EpisodeWriter::create(&path, &meta)?;
        for t in 0..frames {
            let q: Vec<f32> = (0..cfg.action_dim).map(|j| ((t as f32) * 0.05 + j as f32).sin()).collect();
            writer.write_frame(&Frame {
                rgb: Some((0..h * w * 3).map(|_| rng.random::<u8>()).collect()),
                depth: Some((0..h * w).map(|_| rng.random_range(0.3f32..2.0)).collect()),
                proprio: labeled.then(|| q.clone()),
                action: labeled.then_some(q),
                dino: Some((0..cfg.dino_dim * cfg.patches()).map(|_| rng.random_range(-1f32..1.0)).collect()),
                tracks: vec![(0..cfg.future_times.len() * cfg.patches()).flat_map(|_| [1.0, -1.0, 1.0]).collect()],
            })?;
        }
        writer.finish()?;
    }
    println!("wrote {episodes} episodes of {frames} frames ({h}x{w}) to {}", out.display());
    Ok(())
}

fn data_bench(path: &std::path::Path, cfg: &Config, batch: usize, steps: u64) -> Result<()> {
    anyhow::ensure!(batch > 0 && steps > 0, "--batch and --steps must be at least 1");
    let cfg = cfg.model.clone();
    let t0 = Instant::now();
    let ds = std::sync::Arc::new(modar_core::dataset::Dataset::open(path, &cfg)?);
    let open_secs = t0.elapsed().as_secs_f64();
    let (lab, act) = ds.pool_sizes();
    let pre = modar_core::dataset::Prefetcher::spawn(ds.clone(), batch, 0, 0, 2);
    let t = Instant::now();
    for _ in 0..steps {
        pre.next_batch()?;
    }
    let secs = t.elapsed().as_secs_f64();
    println!(
        "{} episodes indexed in {open_secs:.3} s ({lab} labeled + {act} actionless windows); {steps} batches of {batch}: {:.1} windows/s",
        ds.episodes().len(),
        (steps as f64 * batch as f64) / secs
    );
    Ok(())
}

fn export(checkpoint: &std::path::Path, out: &std::path::Path) -> Result<()> {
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
