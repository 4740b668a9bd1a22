//! The `modar` command line: one module per command. Each converts its clap arguments
//! into the service layer's plain types ([`crate::session`]) and prints the result.

mod bench;
mod cpu_ranks;
mod data;
mod export;
mod gui;
mod heldout;
mod info;
mod inspect;
mod loss;
mod sample;
mod serve;
mod sim;
mod train;

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::{Args, Parser, Subcommand};
use indicatif::{ProgressBar, ProgressStyle};
use modar_core::{Formulation, Modality};

use crate::session::ModelSpec;
use modar_core::device::{DeviceChoice, Precision};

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
    Info(info::InfoArgs),
    /// Run the training objective on a generated batch: per-stream losses and timings;
    /// with --train-steps, AdamW steps on that fixed batch (the loss must fall).
    Loss(loss::LossArgs),
    /// One inference (a checkpoint's EMA weights, or random init for a preset) on an
    /// episode frame or a generated observation: each stream's wall time and evaluations.
    Sample(sample::SampleArgs),
    /// Each stream's prediction error over held-out frames of a data folder, for one or
    /// several checkpoints on the same frames, beside the data-mean predictor; with
    /// --given-futures also the actions conditioned on the ground-truth futures.
    Heldout(heldout::HeldoutArgs),
    /// Inference latency: median over repetitions (after one warm-up) with and without
    /// the KV cache, on a generated observation at batch 1.
    Bench(bench::BenchArgs),
    /// Stream one inference on an episode frame to Rerun: every denoising step of every
    /// stream, attention, errors against ground truth, the action chunk on the robot.
    Inspect(inspect::InspectArgs),
    /// The same observation through several checkpoints or settings, side by side in
    /// Rerun, with a table of per-stream errors.
    Compare(inspect::CompareArgs),
    /// The workbench window: pick checkpoints and an episode frame, run an inference
    /// off the UI thread, step through every stream's denoising with ground truth,
    /// tracks, attention and the action chunk; compare runs; hand a run to Rerun.
    Gui(gui::GuiArgs),
    /// Train a model on a folder of episodes with the paper's recipe (the config's
    /// [train] table): checkpoints, JSONL metrics, validation, exact --resume.
    Train(train::TrainArgs),
    /// Write an inference-only copy of a training checkpoint (EMA weights, config,
    /// statistics and tasks; no optimizer state): a quarter of the size, for shipping.
    Export {
        /// A checkpoint from `modar train`.
        #[arg(long)]
        checkpoint: PathBuf,
        /// Output file.
        #[arg(long)]
        out: PathBuf,
        /// Sampling default to ship with it (`sampling.context_tau`: the flow time finished
        /// streams are re-noised to as context; 1 = clean). Kept from the checkpoint if absent.
        #[arg(long, value_parser = context_tau)]
        context_tau: Option<f64>,
        /// Sampling default to ship with it (`sampling.steps_per_stream`).
        #[arg(long)]
        steps_per_stream: Option<usize>,
        /// Sampling default to ship with it (`sampling.action_samples`: action chunks a
        /// closed-loop policy samples per inference and executes the consensus of; 1 to 64).
        #[arg(long)]
        action_samples: Option<usize>,
        /// Sampling default to ship with it (`sampling.action_consensus`: medoid or mean).
        #[arg(long, value_parser = action_consensus)]
        action_consensus: Option<modar_core::config::ActionConsensus>,
        /// Sampling default to ship with it (`sampling.replan_every`: control steps a
        /// closed-loop policy executes from each chunk before it replans).
        #[arg(long)]
        replan_every: Option<usize>,
    },
    /// The MuJoCo bimanual tasks: list them, record demonstrations, evaluate policies.
    #[command(subcommand)]
    Sim(sim::SimCommand),
    /// Serve a checkpoint as a policy over openpi's websocket protocol (openpi-client's
    /// WebsocketClientPolicy): observations in, action chunks out, one request at a time.
    Serve(serve::ServeArgs),
    /// Demonstration episodes (MCAP files, see docs/data-format.md).
    #[command(subcommand)]
    Data(data::DataCommand),
}

/// Which model: a checkpoint, a preset or a TOML config, optionally overriding
/// formulation and modalities.
#[derive(Debug, Args)]
pub struct ModelArgs {
    /// A checkpoint from `modar train` (its config, EMA weights and statistics).
    #[arg(long, conflicts_with_all = ["preset", "config"])]
    pub checkpoint: Option<PathBuf>,
    /// Built-in preset (random-init weights): paper or tiny.
    #[arg(long, default_value = "paper", conflicts_with = "config")]
    pub preset: String,
    /// A TOML config file (keys not given take the file's `preset`, default paper).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Predicted modalities in generation order, e.g. tracks,dino,depth.
    #[arg(long)]
    pub modalities: Option<String>,
    /// modar, unified, independent-noise, disjoint or action-only.
    #[arg(long)]
    pub formulation: Option<String>,
    /// auto, cpu, cuda or cuda:N (auto: the first GPU of a CUDA build, else the CPU).
    #[arg(long, default_value = "auto")]
    pub device: DeviceChoice,
    /// f32, or bf16 mixed precision (bf16 activations into the GEMMs and attention, f32
    /// weights, norms and sampler state); meant for GPUs, slow on this project's CPU kernels.
    #[arg(long, default_value = "f32")]
    pub precision: Precision,
}

impl ModelArgs {
    /// The service layer's model spec: the lists parsed, nothing loaded yet.
    pub fn spec(&self) -> Result<ModelSpec> {
        let modalities = self.modalities.as_deref().map(Modality::parse_list).transpose()?;
        let formulation = self.formulation.as_deref().map(Formulation::parse).transpose()?;
        let mut spec = ModelSpec::new(self.checkpoint.clone(), &self.preset)
            .with_modalities(modalities)
            .with_formulation(formulation)
            .with_device(self.device)
            .with_precision(self.precision);
        spec.config = self.config.clone();
        Ok(spec)
    }
}

/// Overrides of a checkpoint's closed-loop sampling defaults (`sim eval`, `serve`).
#[derive(Debug, Clone, Args)]
pub struct SamplingArgs {
    /// Context noise at inference: re-embed each finished stream at this flow time, mixed
    /// with fresh noise as in training (1 = clean; default: the checkpoint's
    /// sampling.context_tau).
    #[arg(long, value_parser = context_tau)]
    pub context_tau: Option<f64>,
    /// Action chunks sampled per inference, each from its own initial noise (one batch,
    /// every stream); the policy executes their consensus instead of one draw (1 to 64;
    /// default: the checkpoint's sampling.action_samples; inference costs about this many
    /// times more).
    #[arg(long, value_parser = clap::value_parser!(u64).range(1..=modar_core::config::MAX_ACTION_SAMPLES as u64))]
    pub action_samples: Option<u64>,
    /// How those chunks become the executed one: `medoid` (the most typical draw) or
    /// `mean` (default: the checkpoint's sampling.action_consensus, medoid).
    #[arg(long, value_parser = action_consensus)]
    pub action_consensus: Option<modar_core::config::ActionConsensus>,
    /// On the CPU, split each inference's action samples across this many single-threaded
    /// ranks (`auto`: one per thread); 1 runs them as one batch whose ops use every core.
    /// The same draws either way, up to float rounding; on small models ranks are faster.
    #[arg(long, default_value = "auto")]
    pub cpu_ranks: cpu_ranks::CpuRanks,
}

/// Parses a `--context-tau` value: a flow time in [0, 1] (clap reports the flag).
pub(crate) fn context_tau(text: &str) -> std::result::Result<f64, String> {
    let tau: f64 = text.trim().parse().map_err(|e| format!("{e}"))?;
    if (0.0..=1.0).contains(&tau) { Ok(tau) } else { Err(format!("{tau} is not in [0, 1]")) }
}

/// Parses an `--action-consensus` value: `medoid` or `mean`.
pub(crate) fn action_consensus(text: &str) -> std::result::Result<modar_core::config::ActionConsensus, String> {
    modar_core::config::ActionConsensus::by_name(text.trim()).map_err(|_| format!("`{text}` is not medoid or mean"))
}

pub fn run() -> Result<()> {
    match Cli::parse().command {
        Command::Info(args) => info::run(&args),
        Command::Loss(args) => loss::run(&args),
        Command::Sample(args) => sample::run(&args),
        Command::Bench(args) => bench::run(&args),
        Command::Heldout(args) => heldout::run(&args),
        Command::Train(args) => train::train(&args),
        Command::Inspect(args) => inspect::inspect(&args),
        Command::Compare(args) => inspect::compare(&args),
        Command::Gui(args) => gui::run(&args),
        Command::Sim(cmd) => sim::run(cmd),
        Command::Export {
            checkpoint,
            out,
            context_tau,
            steps_per_stream,
            action_samples,
            action_consensus,
            replan_every,
        } => export::run(
            &checkpoint,
            &out,
            export::Sampling { context_tau, steps_per_stream, action_samples, action_consensus, replan_every },
        ),
        Command::Data(cmd) => data::run(cmd),
        Command::Serve(args) => serve::run(&args),
    }
}

/// Locks `dir` for this command (`what` names it to a second writer), saying so when it
/// takes over a lock a killed process left.
pub(crate) fn lock_folder(dir: &std::path::Path, what: &str) -> Result<modar_core::lock::DirLock> {
    let lock = modar_core::lock::DirLock::acquire(dir, what)?;
    if let Some(stale) = &lock.took_over {
        eprintln!("note: {}: took over a lock left by a process that is gone ({stale})", dir.display());
    }
    Ok(lock)
}

/// [`lock_folder`] for a folder of episodes, then removes the `*.partial` files a killed
/// writer of it left (an episode is only ever whole under its own name).
pub(crate) fn lock_episode_folder(dir: &std::path::Path, what: &str) -> Result<modar_core::lock::DirLock> {
    let lock = lock_folder(dir, what)?;
    let n = lock.remove_partials()?;
    if n > 0 {
        eprintln!("note: {}: removed {n} partial file(s) left by an interrupted writer", dir.display());
    }
    Ok(lock)
}

/// `12x16,4x4` as grids `[rows, cols]`.
pub(crate) fn parse_grids(text: &str) -> Result<Vec<[usize; 2]>> {
    text.split(',')
        .map(|g| {
            let (r, c) = g.trim().split_once('x').with_context(|| format!("`{g}` is not ROWSxCOLS"))?;
            let (r, c): (usize, usize) = (r.parse()?, c.parse()?);
            anyhow::ensure!(r > 0 && c > 0, "`{g}` has an empty side");
            Ok([r, c])
        })
        .collect()
}

/// A progress bar with elapsed time and ETA.
pub(crate) fn bar(len: u64) -> ProgressBar {
    let b = ProgressBar::new(len);
    b.set_style(
        ProgressStyle::with_template("{bar:30} {pos}/{len} [{elapsed_precise} < {eta_precise}] {msg}")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    b
}
