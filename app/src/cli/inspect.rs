//! `modar inspect` and `modar compare`: one observation through the sampler with every
//! denoising step streamed to Rerun (a `.rrd` file, a spawned viewer, or a running one).

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result};
use clap::Args;
use modar_core::data::episode_batch;
use modar_core::eval::metric;
use modar_core::sampling::{NoObserver, sample, sample_given};
use modar_core::{Formulation, Stream};
use modar_views::record::StepRecorder;
use modar_views::rerun_log::{AttentionSteps, compare_blueprint};
use modar_views::video::denoising_video;

use super::ModelArgs;
use crate::session::rerun::{finish, inspection, log_inference, recording, robot};
use crate::session::{ModelSpec, ObservationSpec, SamplingSpec, Sink, load_model};

/// Where the log goes.
#[derive(Debug, Args)]
pub struct SinkArgs {
    /// Write a .rrd file (headless: no display or viewer needed).
    #[arg(long)]
    save: Option<PathBuf>,
    /// Start a Rerun viewer (`pip install rerun-sdk==0.36.3`) and stream to it.
    #[arg(long)]
    spawn: bool,
    /// Stream to a running viewer, e.g. rerun+http://127.0.0.1:9876/proxy.
    #[arg(long)]
    connect: Option<String>,
    /// Serve Rerun's web viewer from this process on PORT (default 9090; the log itself on
    /// PORT + 1) and print its URL: for a run on a machine without a display, opened in a
    /// browser elsewhere. It stays up after the run until Enter (or --serve-web-hold).
    #[arg(long, value_name = "PORT", num_args = 0..=1, default_missing_value = "9090")]
    serve_web: Option<u16>,
    /// Keep the web viewer up this many seconds after the log is complete, then exit.
    #[arg(long, value_name = "SECS", requires = "serve_web")]
    serve_web_hold: Option<f64>,
}

/// What to sample and how.
#[derive(Debug, Args)]
pub struct ObservationArgs {
    /// An episode file (`.mcap`) giving the observation and ground truth.
    #[arg(long)]
    episode: PathBuf,
    /// Frame of the episode.
    #[arg(long, default_value_t = 0)]
    frame: usize,
    /// Skip x_tau images (halves the file).
    #[arg(long)]
    no_x_tau: bool,
    /// Denoising steps whose attention weights are logged.
    #[arg(long, value_enum, default_value = "last")]
    attention: AttentionSteps,
    /// The robot drawn in 3D (default: assets/urdf/bimanual.urdf).
    #[arg(long)]
    urdf: Option<PathBuf>,
    /// Sample the actions with the episode's ground-truth futures as context (ModAR
    /// checkpoints): the futures are not generated, the action chunk shows what the action
    /// expert does with correct ones.
    #[arg(long)]
    given_futures: bool,
}

#[derive(Debug, Args)]
pub struct InspectArgs {
    #[command(flatten)]
    model: ModelArgs,
    #[command(flatten)]
    obs: ObservationArgs,
    /// Euler steps per stream (default: the config's).
    #[arg(long)]
    steps: Option<usize>,
    /// Seed of the initial noise.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Context noise at inference: re-embed each finished stream at this flow time, mixed
    /// with fresh noise as in training (1 = clean; default: the config's).
    #[arg(long, value_parser = super::context_tau)]
    context_tau: Option<f64>,
    /// Also time plain sampling (no observer) to report the logging overhead.
    #[arg(long)]
    time_baseline: bool,
    #[command(flatten)]
    sink: SinkArgs,
    /// Also write the inference as an MP4 (FFmpeg, H.264): one frame per denoising step,
    /// every stream's prediction beside its ground truth, the flow time and error.
    /// Without --save/--spawn/--connect only the video is written.
    #[arg(long)]
    video: Option<PathBuf>,
    /// Also show the run in the 3D browser view (viser, in a subprocess; installed into
    /// .viser-venv on first use): robot, depth point clouds, 3D tracks, gripper paths, a
    /// denoising-step slider. Serves until Enter (or --viser-hold seconds).
    #[arg(long)]
    viser: bool,
    /// Port of the viser server (0: any free port).
    #[arg(long, default_value_t = 8080, requires = "viser")]
    viser_port: u16,
    /// Serve the viser view this many seconds, then stop (default: until Enter or EOF).
    #[arg(long, requires = "viser")]
    viser_hold: Option<f64>,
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
    /// Comma-separated context levels at inference, one run each (e.g. 1,0.5): finished
    /// streams re-embedded at that flow time, mixed with fresh noise as in training.
    #[arg(long, value_delimiter = ',', value_parser = super::context_tau)]
    context_taus: Vec<f64>,
    /// Comma-separated formulations, one run each (weights must fit).
    #[arg(long)]
    formulations: Option<String>,
    /// Comma-separated futures the actions are conditioned on, one run each: `generated`
    /// (sampled, as in a rollout) and `ground-truth` (the episode's, ModAR checkpoints).
    #[arg(long, conflicts_with = "given_futures")]
    futures: Option<String>,
    /// auto, cpu, cuda or cuda:N (auto: the first GPU of a CUDA build, else the CPU).
    #[arg(long, default_value = "auto")]
    device: modar_core::device::DeviceChoice,
    #[command(flatten)]
    obs: ObservationArgs,
    #[command(flatten)]
    sink: SinkArgs,
}

impl SinkArgs {
    /// The service layer's sink, or `None` when no destination is given.
    pub(super) fn optional(&self) -> Option<Sink> {
        let sink = Sink {
            save: self.save.clone(),
            spawn: self.spawn,
            connect: self.connect.clone(),
            serve_web: self.serve_web,
            serve_web_hold: self.serve_web_hold,
        };
        sink.any().then_some(sink)
    }

    /// The service layer's sink; at least one destination must be given.
    fn sink(&self) -> Result<Sink> {
        self.optional().context(
            "choose where the log goes: --save FILE.rrd (headless), --spawn, --connect URL or --serve-web [PORT]",
        )
    }
}

impl InspectArgs {
    fn sampling(&self) -> SamplingSpec {
        SamplingSpec { steps: self.steps, seed: self.seed, context_tau: self.context_tau }
    }
}

impl ObservationArgs {
    fn spec(&self) -> ObservationSpec {
        ObservationSpec {
            episode: self.episode.clone(),
            frame: self.frame,
            x_tau: !self.no_x_tau,
            attention: self.attention,
            urdf: self.urdf.clone(),
            given_futures: self.given_futures,
        }
    }
}

/// Closes the recording and says where the file went.
pub(super) fn close(rec: rerun::RecordingStream, sink: &Sink) -> Result<()> {
    if let (Some(size), Some(path)) = (finish(rec, sink)?, &sink.save) {
        println!(
            "wrote {} ({:.1} MB); open it with `rerun {}` (pip install rerun-sdk==0.36.3)",
            path.display(),
            size as f64 / 1e6,
            path.display()
        );
    }
    Ok(())
}

pub fn inspect(args: &InspectArgs) -> Result<()> {
    let (model, tasks) = load_model(&args.model.spec()?)?;
    let obs = args.obs.spec();
    let robot = robot(obs.urdf.as_deref())?;
    let cfg = model.config().clone();
    if args.viser {
        let mut v = crate::session::viser::start(args.viser_port)?;
        println!("viser: {} (pid {})", v.url(), v.pid());
        let urdf = obs.urdf.clone().unwrap_or_else(modar_sim::robot::default_urdf);
        let n = crate::session::viser::stream_inspection(&mut v, &model, &tasks, &obs, args.sampling(), &urdf)
            .context("streaming to viser")?;
        println!("viser: {n} scene updates acknowledged; the view is at {}", v.url());
        if args.sink.optional().is_some() {
            inspect_rerun(args, &model, &tasks, &obs, &robot, &cfg)?;
        }
        match args.viser_hold {
            Some(secs) => std::thread::sleep(std::time::Duration::from_secs_f64(secs.max(0.0))),
            None => {
                println!("serving until Enter (or end of input)");
                let mut line = String::new();
                let _ = std::io::stdin().read_line(&mut line);
            }
        }
        anyhow::ensure!(v.alive(), "the viser subprocess exited while serving");
        return Ok(v.shutdown()?);
    }
    if let Some(path) = &args.video {
        let frames = inspect_video(&model, &tasks, &obs, args.sampling(), &robot, path)?;
        println!("wrote {} ({frames} frames, one per denoising step)", path.display());
        if args.sink.optional().is_none() {
            return Ok(());
        }
    }
    inspect_rerun(args, &model, &tasks, &obs, &robot, &cfg)
}

/// The inference recorded step by step as pictures (the workbench's recorder), written
/// out as a video.
fn inspect_video(
    model: &modar_core::Wam,
    tasks: &[String],
    obs: &ObservationSpec,
    sampling: SamplingSpec,
    robot: &modar_views::robot::RobotModel,
    path: &std::path::Path,
) -> Result<usize> {
    let episode = modar_core::data::episode::read_episode(&obs.episode)?;
    let m = &model.config().model;
    let batch = modar_core::data::frame_batch(&episode, &obs.episode, obs.frame, m, tasks, model.device())?;
    let opts = sampling.options(model);
    let mut rec = StepRecorder::new(model, &batch, opts.steps_per_stream, Default::default())?;
    rec.set_action_names(crate::session::rerun::action_joint_names(
        Some(&episode.meta.joint_names),
        robot,
        m.action_dim,
    ));
    rec.keep_x_tau = false;
    let given =
        if obs.given_futures { modar_core::eval::ground_truth_futures(model, &batch)? } else { Default::default() };
    sample_given(model, &batch.obs, &given, opts, &mut rec)?;
    anyhow::ensure!(rec.failures() == 0, "{} denoising events could not be drawn", rec.failures());
    Ok(denoising_video(&rec.finish(), path)?)
}

fn inspect_rerun(
    args: &InspectArgs,
    model: &modar_core::Wam,
    tasks: &[String],
    obs: &ObservationSpec,
    robot: &modar_views::robot::RobotModel,
    cfg: &modar_core::Config,
) -> Result<()> {
    let sink = args.sink.sink()?;
    let rec = inspection(&sink, model, robot)?;
    // With --time-baseline: a warm-up inference, then plain sampling timed, then the
    // logged one, so both see the same warm caches.
    let baseline = if args.time_baseline {
        let batch = episode_batch(&args.obs.episode, args.obs.frame, &cfg.model, tasks, model.device())?;
        let opts = args.sampling().options(model);
        sample(model, &batch.obs, opts, &mut NoObserver)?;
        let t = Instant::now();
        sample(model, &batch.obs, opts, &mut NoObserver)?;
        Some(t.elapsed().as_secs_f64())
    } else {
        None
    };
    let logged = log_inference(&rec, "", model, tasks, obs, args.sampling(), robot)?;
    let (errors, secs) = (logged.errors, logged.secs);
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
    close(rec, &sink)
}

/// Each label with the words every label shares left out (what tells the runs apart, for
/// the views' titles); a label left empty keeps all its words.
fn distinct_words(labels: &[String]) -> Vec<String> {
    let words: Vec<Vec<&str>> = labels.iter().map(|l| l.split_whitespace().collect()).collect();
    let shared = |w: &str| words.iter().all(|ws| ws.contains(&w));
    labels
        .iter()
        .zip(&words)
        .map(|(label, ws)| {
            let kept: Vec<&str> = ws.iter().copied().filter(|w| !shared(w)).collect();
            if kept.is_empty() { label.clone() } else { kept.join(" ") }
        })
        .collect()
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
    let obs = args.obs.spec();
    let robot = robot(obs.urdf.as_deref())?;
    let steps: Vec<Option<usize>> = list(&args.steps, "--steps")?;
    let seeds: Vec<Option<u64>> = list(&args.seeds, "--seeds")?;
    let context_taus: Vec<Option<f64>> =
        if args.context_taus.is_empty() { vec![None] } else { args.context_taus.iter().copied().map(Some).collect() };
    let formulations: Vec<Option<Formulation>> = match &args.formulations {
        None => vec![None],
        Some(t) => t.split(',').map(|f| Formulation::parse(f.trim()).map(Some)).collect::<modar_core::Result<_>>()?,
    };
    let futures: Vec<bool> = match &args.futures {
        None => vec![obs.given_futures],
        Some(t) => t
            .split(',')
            .map(|v| match v.trim() {
                "generated" => Ok(false),
                "ground-truth" => Ok(true),
                other => Err(anyhow::anyhow!("--futures: `{other}` is neither `generated` nor `ground-truth`")),
            })
            .collect::<Result<_>>()?,
    };
    let sources: Vec<Option<PathBuf>> =
        if args.checkpoints.is_empty() { vec![None] } else { args.checkpoints.iter().cloned().map(Some).collect() };
    let mut runs = Vec::new();
    for src in &sources {
        for f in &formulations {
            for &steps in &steps {
                for seed in &seeds {
                    for &context_tau in &context_taus {
                        for &given in &futures {
                            let sampling = SamplingSpec { steps, seed: seed.unwrap_or(0), context_tau };
                            runs.push((src.clone(), *f, sampling, given));
                        }
                    }
                }
            }
        }
    }
    anyhow::ensure!(
        runs.len() >= 2,
        "nothing to compare: give two or more --checkpoint, or lists in --steps/--seeds/--context-taus/--formulations/--futures"
    );
    let sink = args.sink.sink()?;
    let rec = recording(&sink, "modar_compare")?;
    let mut rows = Vec::new();
    let mut roots = Vec::new();
    let mut shape = None;
    for (i, (src, f, sampling, given)) in runs.iter().enumerate() {
        let (model, tasks) =
            load_model(&ModelSpec::new(src.clone(), &args.preset).with_formulation(*f).with_device(args.device))?;
        let cfg = model.config();
        shape.get_or_insert((
            cfg.modalities(),
            cfg.model.future_times.clone(),
            modar_views::rerun_log::Shown::for_model(&cfg.model, robot.actuated.len()),
        ));
        let mut label = match src {
            Some(p) => p.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default(),
            None => cfg.preset.clone(),
        };
        let opts = sampling.options(&model);
        label.push_str(&format!(
            " {} beta={} steps={} seed={} ctx={}",
            cfg.objective.formulation.name(),
            cfg.objective.context_noise_beta,
            opts.steps_per_stream,
            opts.seed,
            opts.context_tau
        ));
        if *given {
            label.push_str(" futures=ground-truth");
        }
        let root = format!("run_{i}");
        let obs = ObservationSpec { given_futures: *given, ..obs.clone() };
        let logged = log_inference(&rec, &root, &model, &tasks, &obs, *sampling, &robot)?;
        // The run and its errors against ground truth (the units are in the console table).
        let mut summary = format!("**{label}**\n\n");
        for (s, e) in &logged.errors {
            summary.push_str(&format!("- {} error {e:.4}\n", s.name()));
        }
        rec.log_static(format!("{root}/summary"), &rerun::TextDocument::from_markdown(summary))
            .context("logging the run's summary")?;
        rows.push((root.clone(), label, logged.errors, logged.secs));
        roots.push(root);
    }
    if let Some((modalities, futures, shown)) = shape {
        let labels: Vec<String> = rows.iter().map(|r| r.1.clone()).collect();
        let runs: Vec<(String, String)> = roots.iter().cloned().zip(distinct_words(&labels)).collect();
        compare_blueprint(&runs, &modalities, &futures, shown)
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
    close(rec, &sink)
}

#[cfg(test)]
mod tests {
    use super::distinct_words;

    #[test]
    fn run_titles_keep_only_the_words_that_differ() {
        let labels = ["tiny-sim modar beta=0.5 steps=8 seed=0", "tiny-sim-beta0 modar beta=0 steps=8 seed=0"];
        let labels: Vec<String> = labels.iter().map(|s| s.to_string()).collect();
        assert_eq!(distinct_words(&labels), ["tiny-sim beta=0.5", "tiny-sim-beta0 beta=0"]);
        let same = vec!["a b".to_string(), "a b".to_string()];
        assert_eq!(distinct_words(&same), same);
    }
}
