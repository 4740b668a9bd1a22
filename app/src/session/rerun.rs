//! Rerun: recordings into a file, a spawned viewer or a running one; one inspection (an
//! episode frame through the sampler, every denoising step logged); the workbench's
//! hand-over of a run.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::str::FromStr as _;
use std::time::Instant;

use anyhow::{Context, Result, bail};
use candle_core::Device;
use modar_core::data::episode_batch;
use modar_core::eval::stream_errors;
use modar_core::sampling::{SampleOptions, sample};
use modar_core::{Stream, Wam};
use modar_views::rerun_log::{AttentionSteps, RerunObserver, blueprint, log_action_chunk, log_robot_chunk};
use modar_views::robot::RobotModel;

use super::{ModelSpec, load_model};

/// Where a log goes; any combination.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Sink {
    /// A `.rrd` file (headless: no display or viewer needed).
    pub save: Option<PathBuf>,
    /// Start a Rerun viewer and stream to it.
    pub spawn: bool,
    /// A running viewer's URL, e.g. rerun+http://127.0.0.1:9876/proxy.
    pub connect: Option<String>,
}

/// The observation to sample and what to log of it.
#[derive(Debug, Clone, PartialEq)]
pub struct ObservationSpec {
    /// An episode file (`.mcap`) giving the observation and ground truth.
    pub episode: PathBuf,
    pub frame: usize,
    /// Log the noisy states x_tau beside the predictions (about half the file).
    pub x_tau: bool,
    /// Denoising steps whose attention weights are logged.
    pub attention: AttentionSteps,
    /// The robot drawn in 3D (`None`: the bundled bimanual URDF).
    pub urdf: Option<PathBuf>,
}

/// One inference: which model, which observation, how many Euler steps, which seed.
#[derive(Debug, Clone, PartialEq)]
pub struct RunSpec {
    pub model: ModelSpec,
    pub observation: ObservationSpec,
    /// Euler steps per stream (`None`: the config's).
    pub steps: Option<usize>,
    /// Seed of the initial noise.
    pub seed: u64,
}

/// A recording named `app` that logs to every destination of `sink`.
pub fn recording(sink: &Sink, app: &'static str) -> Result<::rerun::RecordingStream> {
    use ::rerun::sink::{FileSink, GrpcSink, LogSink};
    if sink.save.is_none() && !sink.spawn && sink.connect.is_none() {
        bail!("nowhere to log to: give a .rrd file, a viewer to spawn or a viewer URL");
    }
    let rec = ::rerun::RecordingStreamBuilder::new(app).buffered().context("creating the Rerun recording")?;
    let mut sinks: Vec<Box<dyn LogSink>> = Vec::new();
    if let Some(path) = &sink.save {
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        }
        sinks.push(Box::new(FileSink::new(path).with_context(|| format!("opening {} for writing", path.display()))?));
    }
    if sink.spawn {
        ::rerun::spawn(&::rerun::SpawnOptions::default())
            .context("starting the Rerun viewer (install it with `pip install rerun-sdk==0.36.3`)")?;
        sinks.push(Box::new(GrpcSink::default()));
    }
    if let Some(url) = &sink.connect {
        let uri = ::rerun::external::re_uri::ProxyUri::from_str(url).with_context(|| format!("--connect {url}"))?;
        sinks.push(Box::new(GrpcSink::new(uri)));
    }
    rec.set_sinks(sinks);
    Ok(rec)
}

/// Flushes and closes `rec`; the size of the file written, if any.
pub fn finish(rec: ::rerun::RecordingStream, sink: &Sink) -> Result<Option<u64>> {
    rec.flush_blocking().context("flushing the Rerun log")?;
    drop(rec);
    Ok(sink.save.as_ref().map(|path| std::fs::metadata(path).map(|m| m.len()).unwrap_or(0)))
}

/// The robot drawn in 3D: `urdf`, or the bundled bimanual one.
pub fn robot(urdf: Option<&std::path::Path>) -> Result<RobotModel> {
    let path = urdf.map(PathBuf::from).unwrap_or_else(modar_sim::robot::default_urdf);
    Ok(RobotModel::load(&path)?)
}

/// What one logged inference measured.
#[derive(Debug, Clone)]
pub struct Logged {
    /// Error of every stream against the episode's ground truth (modality space).
    pub errors: BTreeMap<Stream, f64>,
    /// Wall time of sampling with the logging.
    pub secs: f64,
}

/// Samples `obs` with `model` into `rec` under `root`: every denoising step, attention,
/// the action chunk on the robot beside the demonstration's.
#[allow(clippy::too_many_arguments)]
pub fn log_inference(
    rec: &::rerun::RecordingStream,
    root: &str,
    model: &Wam,
    tasks: &[String],
    obs: &ObservationSpec,
    steps: Option<usize>,
    seed: u64,
    robot: &RobotModel,
) -> Result<Logged> {
    let cfg = model.config();
    let batch = episode_batch(&obs.episode, obs.frame, &cfg.model, tasks, &Device::Cpu)?;
    let mut opts = SampleOptions::from_config(model, seed);
    if let Some(s) = steps {
        opts.steps_per_stream = s;
    }
    let mut observer = RerunObserver::new(rec, root, model, &batch)?;
    observer.log_x_tau = obs.x_tau;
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
    Ok(Logged { errors, secs })
}

/// A recording for one inspection of `model`, its default blueprint sent.
pub fn inspection(sink: &Sink, model: &Wam) -> Result<::rerun::RecordingStream> {
    let cfg = model.config();
    let rec = recording(sink, "modar_inspect")?;
    blueprint(&[String::new()], &cfg.modalities(), &cfg.model.future_times)
        .send(&rec, ::rerun::blueprint::BlueprintActivation::default())
        .context("sending the blueprint")?;
    Ok(rec)
}

/// One inspection logged to `sink` (what `modar inspect` does, without printing): the
/// workbench's hand-over of a run, same settings and seed, so the same numbers.
pub fn hand_over(sink: &Sink, run: &RunSpec) -> Result<BTreeMap<Stream, f64>> {
    let (model, tasks) = load_model(&run.model)?;
    let robot = robot(run.observation.urdf.as_deref())?;
    let rec = inspection(sink, &model)?;
    let logged = log_inference(&rec, "", &model, &tasks, &run.observation, run.steps, run.seed, &robot)?;
    rec.flush_blocking().context("flushing the Rerun log")?;
    Ok(logged.errors)
}
