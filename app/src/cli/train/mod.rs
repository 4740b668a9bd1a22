//! `modar train`: the training loop around `modar_core::train::Trainer` — data, progress,
//! JSONL metrics, validation, checkpoints and resume.

mod data;
mod metrics;
mod nodes;

use std::io::IsTerminal;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Instant;

use anyhow::{Context, Result, bail};
use candle_core::Device;
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};
use modar_core::Batch;
use modar_core::checkpoint::{Checkpoint, write_atomic};
use modar_core::data::{Dataset, task_names};
use modar_core::device::{DeviceChoice, Precision};
use modar_core::model::NormStats;
use modar_core::train::resample::ObservationChange;
use modar_core::train::{RunDir, Trainer, common_camera, evaluate};
use modar_core::{Config, Formulation, Modality, ModarError};
use modar_views::robot::RobotModel;
use modar_views::train_log::{StepScalars, TrainLog, train_blueprint};
use serde_json::json;

use self::data::{episodes, inspected_frames, open_data};
use self::metrics::{Metrics, log_step, streams_json, streams_text};
use super::cpu_ranks::{self, CpuRanks};
use super::inspect::close;

use crate::session::rerun::{ObservationSpec, SamplingSpec, log_inference, recording, robot};

#[derive(Debug, Args)]
pub struct TrainArgs {
    /// auto, cpu, cuda or cuda:N (auto: the first GPU of a CUDA build, else the CPU).
    #[arg(long, default_value = "auto")]
    device: DeviceChoice,
    /// Data-parallel training on GPUs cuda:0..N-1 (NCCL all-reduce of the gradients; the
    /// batch size must divide by N). Needs a CUDA build. `--gpus 1` runs one GPU through a
    /// one-rank NCCL communicator (a check of the NCCL set-up before a larger run);
    /// without the flag one device trains alone.
    #[arg(long)]
    gpus: Option<usize>,
    /// Data-parallel ranks on the CPU, one per core by default (`auto`: as many as
    /// threads that split the batch evenly); 1 runs one rank whose ops use every core.
    /// The same steps either way, up to float rounding; on small models ranks are faster.
    #[arg(long, default_value = "auto")]
    cpu_ranks: CpuRanks,
    /// f32, or bf16 mixed precision (f32 master weights, AdamW moments and EMA).
    #[arg(long, default_value = "f32")]
    precision: Precision,
    /// Built-in preset to start from: paper or tiny.
    #[arg(long, conflicts_with = "config")]
    preset: Option<String>,
    /// A TOML config file (its [train] table holds the recipe).
    #[arg(long)]
    config: Option<PathBuf>,
    /// modar, unified, independent-noise, disjoint or action-only.
    #[arg(long)]
    formulation: Option<String>,
    /// Predicted modalities in generation order, e.g. tracks,dino,depth.
    #[arg(long)]
    modalities: Option<String>,
    /// A folder of `.mcap` episodes.
    #[arg(long)]
    data: PathBuf,
    /// Shape a new run's model to the episodes (e.g. imported from LeRobot): action and
    /// proprio widths from their joints, and only the modalities they carry (no tracks
    /// stream without recorded tracks, no depth without depth frames). Each change is printed.
    #[arg(long, conflicts_with_all = ["resume", "init"])]
    fit_to_data: bool,
    /// A folder of validation episodes, kept apart from --data (which is then all
    /// training data): one validation set for runs on different training folders.
    /// Default: the last train.val_fraction of each task's --data episodes by file name.
    #[arg(long)]
    val_data: Option<PathBuf>,
    /// Run folder: checkpoints/, metrics.jsonl, config.toml, stats.json.
    #[arg(long)]
    out: PathBuf,
    /// Train until this many optimizer steps in total (a resumed run continues to it).
    #[arg(long)]
    steps: u64,
    /// Continue from the newest checkpoint in --out (its config, unless --config is given).
    #[arg(long, conflicts_with_all = ["preset", "seed", "formulation", "modalities"])]
    resume: bool,
    /// Start from this checkpoint's weights (its EMA weights; an export's weights) with a
    /// new optimizer and step count: fine-tuning, e.g. `--init assets/default/tiny-sim.safetensors
    /// --steps 3000 --lr-decay-steps 3000`. Its config and normalization statistics are
    /// kept. A --config must have the same shapes, except for the observation: on the same
    /// patch grid at another size (`--config configs/tiny-sim-112.toml` from a 56x56
    /// checkpoint) the patch weights are resampled so the run starts as the loaded model;
    /// on another grid with the same patch side they are loaded as they are.
    #[arg(long, conflicts_with_all = ["resume", "preset", "formulation", "modalities"])]
    init: Option<PathBuf>,
    /// Samples per step (overrides train.batch_size).
    #[arg(long)]
    batch: Option<usize>,
    /// Share of each batch with actions when --data has actionless episodes too (overrides
    /// train.labeled_fraction; default 0.5)
    #[arg(long)]
    labeled_fraction: Option<f64>,
    /// Peak learning rate (overrides train.lr).
    #[arg(long)]
    lr: Option<f64>,
    /// Anneal the learning rate linearly to zero over the last N steps before --steps
    /// (sets train.decay_start_samples and train.decay_samples; e.g. `--resume --steps
    /// 31000 --lr-decay-steps 3000` ends a constant-rate run with 3,000 annealing steps).
    #[arg(long)]
    lr_decay_steps: Option<u64>,
    /// Gaussian noise of this standard deviation (in each joint's data standard deviations)
    /// added to every training sample's proprio input (overrides train.proprio_noise).
    #[arg(long)]
    proprio_noise: Option<f64>,
    /// Seed of weights, data order and noise (overrides train.seed).
    #[arg(long)]
    seed: Option<u64>,
    /// Context-noise beta: context copies at tau ~ U(1 - beta, 1) (overrides the config).
    #[arg(long)]
    context_noise_beta: Option<f64>,
    /// Checkpoint every N steps (overrides train.checkpoint_every_steps).
    #[arg(long)]
    checkpoint_every_steps: Option<u64>,
    /// Checkpoint every M minutes of wall time (overrides train.checkpoint_every_secs).
    #[arg(long)]
    checkpoint_every_mins: Option<f64>,
    /// Validate every N steps (overrides train.val_every_steps; 0 = at checkpoints only).
    #[arg(long)]
    val_every_steps: Option<u64>,
    /// Every N steps (and at the first), sample a few held-out frames with the EMA
    /// weights and log every denoising step to the Rerun sink, in `modar inspect`'s
    /// layout (needs --save, --spawn or --connect; 0 = never).
    #[arg(long, default_value_t = 0)]
    inspect_every: u64,
    /// Held-out frames inspected: the first validation episode of each task, up to this
    /// many, each at frame 10 (or its last).
    #[arg(long, default_value_t = 3)]
    inspect_frames: usize,
    /// Also stream the losses, learning rate, gradient norm, samples/s and data wait to
    /// Rerun, on a `train_step` timeline (none of these: metrics.jsonl only).
    #[command(flatten)]
    sink: super::inspect::SinkArgs,
    /// One run across machines (or processes).
    #[command(flatten)]
    node: nodes::NodeArgs,
}

fn base_config(args: &TrainArgs) -> Result<Option<Config>> {
    let mut cfg = match (&args.config, &args.preset) {
        (Some(path), _) => Config::from_toml_file(path)?,
        (None, Some(p)) => Config::preset(p)?,
        (None, None) => return Ok(None),
    };
    if let Some(list) = &args.modalities {
        cfg = cfg.with_modalities(Modality::parse_list(list)?).context("--modalities")?;
    }
    if let Some(f) = &args.formulation {
        cfg.objective.formulation = Formulation::parse(f)?;
    }
    Ok(Some(cfg))
}

fn apply_overrides(cfg: &mut Config, args: &TrainArgs) -> Result<()> {
    let t = &mut cfg.train;
    if let Some(b) = args.batch {
        t.batch_size = b;
    }
    if let Some(f) = args.labeled_fraction {
        t.labeled_fraction = f;
    }
    if let Some(lr) = args.lr {
        t.lr = lr;
    }
    if let Some(s) = args.seed {
        t.seed = s;
    }
    if let Some(n) = args.checkpoint_every_steps {
        t.checkpoint_every_steps = n;
    }
    if let Some(m) = args.checkpoint_every_mins {
        t.checkpoint_every_secs = m * 60.0;
    }
    if let Some(n) = args.val_every_steps {
        t.val_every_steps = n;
    }
    if let Some(b) = args.context_noise_beta {
        cfg.objective.context_noise_beta = b;
    }
    if let Some(s) = args.proprio_noise {
        cfg.train.proprio_noise = s;
    }
    if let Some(n) = args.lr_decay_steps {
        anyhow::ensure!(
            n > 0 && n <= args.steps,
            "--lr-decay-steps {n}: must be between 1 and --steps ({})",
            args.steps
        );
        let t = &mut cfg.train;
        t.decay_start_samples = (args.steps - n) * t.batch_size as u64;
        t.decay_samples = n * t.batch_size as u64;
    }
    cfg.validate().context("the training config (after command-line overrides)")?;
    Ok(())
}

/// Held-out frames sampled every `every` steps into the Rerun log.
struct Inspections {
    every: u64,
    /// (entity root, observation)
    frames: Vec<(String, ObservationSpec)>,
    robot: RobotModel,
}

/// Everything a run needs besides the trainer.
struct Run<'a> {
    dir: RunDir,
    train: Arc<Dataset>,
    val: Vec<Batch>,
    /// Where the time series go, if anywhere.
    log: Option<TrainLog<'a>>,
    inspect: Option<Inspections>,
}

/// Replicates `trainer` (on cuda:0) onto cuda:1..gpus-1 with NCCL between them.
#[cfg(feature = "cuda")]
fn data_parallel(trainer: &mut Trainer, gpus: usize) -> Result<()> {
    use modar_core::device::describe;
    anyhow::ensure!(gpus >= 1, "--gpus must be at least 1");
    let lead = trainer.model().device().clone();
    anyhow::ensure!(lead.is_cuda(), "--gpus {gpus}: the run is on {}; use --device cuda", describe(&lead));
    let batch = trainer.config().train.batch_size;
    anyhow::ensure!(batch % gpus == 0, "--gpus {gpus}: batch_size {batch} does not divide by {gpus}");
    let devices = (0..gpus).map(|i| DeviceChoice::Cuda(i).open()).collect::<modar_core::Result<Vec<_>>>()?;
    let reduce = modar_core::train::parallel::nccl::NcclReduce::new(&devices)?;
    trainer.replicate(&devices[1..], Box::new(reduce))?;
    eprintln!("data parallel on {gpus} GPUs (NCCL), {} samples per GPU", batch / gpus);
    Ok(())
}

#[cfg(not(feature = "cuda"))]
fn data_parallel(_: &mut Trainer, gpus: usize) -> Result<()> {
    bail!(
        "--gpus {gpus} needs a CUDA build: eval \"$(./scripts/cuda-env)\" && cargo build --release -p modar --features cuda"
    )
}

pub fn train(args: &TrainArgs) -> Result<()> {
    anyhow::ensure!(args.steps > 0, "--steps must be at least 1");
    let dev = args.device.open()?;
    let node = args.node.spec()?;
    if let Some(spec) = node.as_ref().filter(|s| s.node_rank > 0) {
        return nodes::follow(args, spec.clone(), &dev);
    }
    let dir = RunDir::new(&args.out);
    std::fs::create_dir_all(dir.checkpoints()).with_context(|| format!("creating {}", dir.checkpoints().display()))?;
    // One run per folder: a second `modar train --out` on it is refused, naming this one.
    let _lock = super::lock_folder(&args.out, &format!("modar train --out {}", args.out.display()))?;
    let partials = dir.remove_partials()?;
    if partials > 0 {
        eprintln!("removed {partials} partial checkpoint file(s) left by an interrupted run");
    }
    let latest = dir.latest()?;
    // CPU ranks are planned before the first tensor op (`cpu_ranks::prepare`).
    let per_node = node.as_ref().map_or(1, |s| s.nodes);
    let plan = |cfg: &Config| cpu_ranks::prepare(args.cpu_ranks, &dev, cfg.train.batch_size / per_node);
    let mut ranks = (1, 1);
    let mut trainer = if args.resume {
        let path = latest.with_context(|| format!("--resume: {} holds no checkpoint", dir.checkpoints().display()))?;
        let ckpt = Checkpoint::load(&path)?;
        let mut cfg = base_config(args)?.unwrap_or_else(|| ckpt.config.clone());
        apply_overrides(&mut cfg, args)?;
        ranks = plan(&cfg)?;
        let trainer = Trainer::resume(&ckpt, Some(&cfg), &path, &dev)?;
        eprintln!("resuming {} at step {}", path.display(), trainer.state().step);
        trainer
    } else {
        if let Some(p) = latest {
            bail!(
                "{} already holds a run (newest checkpoint {}); pass --resume to continue it or choose another --out",
                args.out.display(),
                p.display()
            );
        }
        if let Some(path) = &args.init {
            let ckpt = Checkpoint::load(path)?;
            let mut cfg = base_config(args)?.unwrap_or_else(|| ckpt.config.clone());
            apply_overrides(&mut cfg, args)?;
            ranks = plan(&cfg)?;
            if let Some(stats) = &ckpt.stats {
                stats.save(&args.out.join("stats.json"))?;
            }
            write_atomic(&args.out.join("config.toml"), cfg.to_toml_string()?.as_bytes())?;
            let t = Trainer::fine_tune(&ckpt, &cfg, path, &dev)?;
            let (from, to) = (&ckpt.config.model, &cfg.model);
            let change = ObservationChange::between(from, to);
            if change == ObservationChange::Grid {
                eprintln!(
                    "its {}x{} patch grid ({}x{} px) becomes the config's {}x{} ({}x{} px): the same weights over more, smaller patches",
                    from.grid_rows(),
                    from.grid_cols(),
                    from.image_height,
                    from.image_width,
                    to.grid_rows(),
                    to.grid_cols(),
                    to.image_height,
                    to.image_width
                );
            } else if change == ObservationChange::PatchSide {
                eprintln!(
                    "resampled its patch weights from {}x{} px in {} px patches to {}x{} px in {} px patches",
                    from.image_height, from.image_width, from.patch, to.image_height, to.image_width, to.patch
                );
            }
            eprintln!("fine-tuning from {} (a new optimizer, from step 0)", path.display());
            t
        } else {
            fresh(args, &dev, |cfg| {
                ranks = plan(cfg)?;
                Ok(())
            })?
        }
    };
    trainer.set_compute_dtype(args.precision.dtype());
    if let Some(spec) = node {
        let cluster = nodes::lead(spec, &trainer, args.steps)?;
        nodes::link(&mut trainer, cluster, args.gpus.unwrap_or(1))?;
    } else if let Some(gpus) = args.gpus {
        data_parallel(&mut trainer, gpus)?;
    }
    cpu_ranks::replicate(&mut trainer, ranks)?;
    if trainer.state().step >= args.steps {
        println!("already at step {} (--steps {}); nothing to do", trainer.state().step, args.steps);
        return Ok(());
    }
    let cfg = trainer.config().clone();
    let t = &cfg.train;
    if t.decay_samples > 0 {
        let end = (t.decay_start_samples + t.decay_samples).div_ceil(t.batch_size as u64);
        if args.steps > end {
            eprintln!(
                "note: the learning rate anneals to zero at step {end} (train.decay_samples); steps after it only move the EMA"
            );
        }
    }
    let data = open_data(&args.data, args.val_data.as_deref(), &cfg, trainer.tasks(), cfg.train.val_batches)?;
    let (train_ds, val, n_val) = (data.train, data.val_batches, data.val_entries.len());
    let (lab, act) = train_ds.pool_sizes();
    println!(
        "{} preset, {} formulation, {} parameters; {} training episodes ({lab} labeled + {act} actionless windows), {n_val} validation episodes; batch {}; on {} in {}",
        cfg.preset,
        cfg.objective.formulation.name(),
        trainer.model().params().count(),
        train_ds.episodes().len(),
        cfg.train.batch_size,
        modar_core::device::describe(trainer.model().device()),
        args.precision,
    );
    let sink = args.sink.optional();
    if args.inspect_every > 0 && sink.is_none() {
        bail!("--inspect-every logs to Rerun: add --save FILE.rrd, --spawn, --connect URL or --serve-web [PORT]");
    }
    let inspect = if args.inspect_every > 0 {
        let frames = inspected_frames(&data.val_entries, trainer.tasks(), args.inspect_frames);
        anyhow::ensure!(
            !frames.is_empty(),
            "--inspect-every: {} leaves no validation episode to inspect (train.val_fraction)",
            args.data.display()
        );
        Some(Inspections { every: args.inspect_every, frames, robot: robot(None)? })
    } else {
        None
    };
    let rec = sink.as_ref().map(|s| recording(s, "modar_train")).transpose()?;
    if let Some(rec) = &rec {
        let roots: Vec<String> = inspect.iter().flat_map(|i| i.frames.iter().map(|(r, _)| r.clone())).collect();
        let modalities = cfg.modalities();
        let layout = inspect.as_ref().map(|i| {
            let shown = modar_views::rerun_log::Shown::for_model(&cfg.model, i.robot.actuated.len());
            (roots.as_slice(), modalities.as_slice(), cfg.model.future_times.as_slice(), shown)
        });
        train_blueprint(layout)
            .send(rec, rerun::blueprint::BlueprintActivation::default())
            .context("sending the training blueprint")?;
    }
    let run = Run { dir, train: train_ds, val, log: rec.as_ref().map(TrainLog::new), inspect };
    run_loop(&mut trainer, &run, args.steps)?;
    if let (Some(rec), Some(sink)) = (rec, &sink) {
        // The run is saved by now: a viewer that went away costs the log, not the run.
        if let Err(e) = close(rec, sink) {
            eprintln!("warning: {e:#}; the training run finished and is saved in {}", args.out.display());
        }
    }
    Ok(())
}

/// `--fit-to-data`: the model's vector widths and modalities set from the first episode of
/// `data` (all of a folder's episodes are then checked against them as usual).
fn fit_to_data(cfg: &mut Config, data: &std::path::Path) -> Result<()> {
    let first = modar_core::data::index_dir(data)?
        .into_iter()
        .next()
        .with_context(|| format!("{}: no episodes", data.display()))?;
    let meta = modar_core::data::episode::read_episode(&first.path)?.meta;
    let m = &mut cfg.model;
    let mut changes = Vec::new();
    let joints = meta.joint_names.len();
    if joints > 0 {
        for (key, dim) in [("action_dim", &mut m.action_dim), ("proprio_dim", &mut m.proprio_dim)] {
            if *dim != joints {
                changes.push(format!("{key} {dim} -> {joints}"));
                *dim = joints;
            }
        }
    }
    let has = |x: Modality| match x {
        Modality::Tracks => !meta.track_grids.is_empty(),
        Modality::Dino => meta.dino_shape.is_some(),
        Modality::Depth => meta.has_depth,
        Modality::Rgb => meta.has_rgb,
    };
    for (key, list) in [("modalities", &mut m.modalities), ("observation", &mut m.observation)] {
        let kept: Vec<Modality> = list.iter().copied().filter(|&x| has(x)).collect();
        if kept != *list {
            let names = |l: &[Modality]| l.iter().map(|x| x.to_string()).collect::<Vec<_>>().join(",");
            changes.push(format!("{key} [{}] -> [{}]", names(list), names(&kept)));
            *list = kept;
        }
    }
    if let Some([c, _, _]) = meta.dino_shape
        && m.dino_dim != c
        && has(Modality::Dino)
    {
        changes.push(format!("dino_dim {} -> {c}", m.dino_dim));
        m.dino_dim = c;
    }
    if changes.is_empty() {
        eprintln!("--fit-to-data: the model already fits {}", first.path.display());
    } else {
        eprintln!("--fit-to-data ({}): {}", first.path.display(), changes.join(", "));
    }
    Ok(())
}

/// A fresh run of --preset or --config: normalization statistics from the training split.
/// A new run's trainer; `planned` sees the final config before the first tensor op.
fn fresh(args: &TrainArgs, dev: &Device, planned: impl FnOnce(&Config) -> Result<()>) -> Result<Trainer> {
    let mut cfg = base_config(args)?.context("give --preset or --config (or --resume, or --init)")?;
    if args.fit_to_data {
        fit_to_data(&mut cfg, &args.data)?;
    }
    apply_overrides(&mut cfg, args)?;
    planned(&cfg)?;
    let (train_entries, _) = episodes(&args.data, args.val_data.as_deref(), &cfg)?;
    let tasks = task_names(&train_entries);
    let files: Vec<PathBuf> = train_entries.iter().map(|e| e.path.clone()).collect();
    let stats = NormStats::compute(&files)?;
    stats.save(&args.out.join("stats.json"))?;
    write_atomic(&args.out.join("config.toml"), cfg.to_toml_string()?.as_bytes())?;
    let mut t = Trainer::new(&cfg, Some(stats), tasks, dev)?;
    t.set_camera(common_camera(&train_entries));
    t.set_joint_names(modar_core::train::common_joint_names(&train_entries));
    Ok(t)
}

fn run_loop(trainer: &mut Trainer, run: &Run, steps: u64) -> Result<()> {
    let t = trainer.config().train.clone();
    let mut metrics = Metrics::open(&run.dir.metrics(), trainer.state().step)?;
    // On several nodes each draws its share of the batch (node 0's data order is this).
    let prefetch = nodes::prefetcher(run.train.clone(), trainer);
    let interactive = std::io::stderr().is_terminal();
    let bar = ProgressBar::new(steps).with_position(trainer.state().step);
    bar.set_style(
        ProgressStyle::with_template("{bar:30} {pos}/{len} [{elapsed_precise} < {eta_precise}] {msg}")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    if !interactive {
        bar.set_draw_target(indicatif::ProgressDrawTarget::hidden());
    }
    let log_every = (steps / 20).max(1);
    let mut last_ckpt = Instant::now();
    let mut samples_per_sec = 0.0;
    // A log that fails (a full disk, say) is given up with a warning; training goes on.
    let mut log = run.log.as_ref();
    let give_up = |e: &dyn std::fmt::Display| {
        eprintln!("warning: logging to Rerun failed ({e}); training goes on without the Rerun log");
    };
    // The starting point (random weights, or where a resumed run stands).
    if let (Some(l), Some(i)) = (log, &run.inspect)
        && trainer.state().step.is_multiple_of(i.every)
        && let Err(e) = inspect_frames(l, trainer, i)
    {
        give_up(&e);
        log = None;
    }
    while trainer.state().step < steps {
        let t0 = Instant::now();
        let batch = prefetch.next_batch()?;
        let data_wait_secs = t0.elapsed().as_secs_f64();
        let report = match trainer.step(&batch) {
            Ok(r) => r,
            Err(e @ ModarError::NonFinite { .. }) => {
                bar.abandon();
                let last = run.dir.latest()?.map_or("none yet".to_string(), |p| p.display().to_string());
                bail!("{e}. The last good checkpoint ({last}) is untouched; lower --lr or check the data.");
            }
            Err(e) => return Err(e.into()),
        };
        let secs = t0.elapsed().as_secs_f64();
        trainer.state_mut().train_secs += secs;
        let rate = t.batch_size as f64 / secs;
        samples_per_sec = if samples_per_sec == 0.0 { rate } else { 0.9 * samples_per_sec + 0.1 * rate };
        log_step(&mut metrics, &report, samples_per_sec, trainer.state().train_secs, data_wait_secs)?;
        if let Some(l) = log {
            let scalars = StepScalars {
                step: report.step,
                loss: report.loss,
                per_stream: &report.per_stream,
                lr: report.lr,
                grad_norm: report.grad_norm,
                samples_per_sec,
                data_wait_secs,
            };
            if let Err(e) = l.step(&scalars) {
                give_up(&e);
                log = None;
            }
        }
        let msg =
            format!("loss {:.4} ({}) {:.2} samples/s", report.loss, streams_text(&report.per_stream), samples_per_sec);
        bar.set_position(report.step);
        bar.set_message(msg.clone());
        if !interactive && (report.step % log_every == 0 || report.step == steps) {
            println!("step {}/{steps}: {msg}", report.step);
        }
        let step = report.step;
        // A learning curve's milestones (keep_every_steps) are written whatever the cadence.
        let due_ckpt = (t.checkpoint_every_steps > 0 && step.is_multiple_of(t.checkpoint_every_steps))
            || (t.keep_every_steps > 0 && step.is_multiple_of(t.keep_every_steps))
            || (t.checkpoint_every_secs > 0.0 && last_ckpt.elapsed().as_secs_f64() >= t.checkpoint_every_secs)
            || step == steps;
        let due_val =
            !run.val.is_empty() && (due_ckpt || (t.val_every_steps > 0 && step.is_multiple_of(t.val_every_steps)));
        let mut improved = false;
        if due_val {
            let (loss, per_stream) = evaluate(trainer.ema_model(), &run.val, t.seed)?;
            metrics.write(json!({"kind": "val", "step": step, "loss": loss, "streams": streams_json(&per_stream)}))?;
            if let Some(Err(e)) = log.map(|l| l.validation(step, loss, &per_stream)) {
                give_up(&e);
                log = None;
            }
            let line = format!("validation at step {step}: loss {loss:.4} ({})", streams_text(&per_stream));
            if interactive {
                bar.println(&line)
            } else {
                println!("{line}")
            }
            let best = trainer.state().best_val_loss;
            if best.is_none_or(|b| (loss as f64) < b) {
                trainer.state_mut().best_val_loss = Some(loss as f64);
                improved = true;
            }
        }
        if due_ckpt || improved {
            let bytes = trainer.checkpoint()?.to_bytes()?;
            if due_ckpt {
                let path = run.dir.at_step(step);
                write_atomic(&path, &bytes)?;
                run.dir.prune(t.keep_last, t.keep_every_steps)?;
                metrics.write(json!({"kind": "checkpoint", "step": step, "path": path}))?;
                last_ckpt = Instant::now();
            }
            if improved {
                write_atomic(&run.dir.best(), &bytes)?;
            }
        }
        if let (Some(l), Some(i)) = (log, &run.inspect)
            && step.is_multiple_of(i.every)
        {
            let t0 = Instant::now();
            if let Err(e) = inspect_frames(l, trainer, i) {
                give_up(&e);
                log = None;
            }
            let line =
                format!("inspection at step {step}: {} frames in {:.2} s", i.frames.len(), t0.elapsed().as_secs_f64());
            if interactive { bar.println(&line) } else { println!("{line}") }
        }
    }
    bar.finish_and_clear();
    let s = trainer.state();
    println!(
        "done: step {}, {:.0} s of training, best validation loss {}; checkpoints in {}",
        s.step,
        s.train_secs,
        s.best_val_loss.map_or("n/a".to_string(), |b| format!("{b:.4}")),
        run.dir.checkpoints().display()
    );
    Ok(())
}

/// Samples every inspected frame with the EMA weights (fixed noise seed, so the changes
/// from one inspection to the next are the model's) and logs it at the current step.
fn inspect_frames(log: &TrainLog, trainer: &Trainer, i: &Inspections) -> Result<()> {
    let (step, rec) = (trainer.state().step, log.recording());
    let t0 = Instant::now();
    for (root, obs) in &i.frames {
        log.at_step(step);
        let logged =
            log_inference(rec, root, trainer.ema_model(), trainer.tasks(), obs, SamplingSpec::default(), &i.robot)?;
        log.inspection(step, root.trim_start_matches("inspect/"), &logged.errors)?;
    }
    Ok(log.inspect_secs(step, t0.elapsed().as_secs_f64())?)
}
