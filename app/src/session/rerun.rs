//! Rerun: recordings into a file, a spawned viewer or a running one; one inspection (an
//! episode frame through the sampler, every denoising step logged); the workbench's
//! hand-over of a run.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::str::FromStr as _;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use modar_core::data::episode::read_episode;
use modar_core::data::frame_batch;
use modar_core::eval::{ground_truth_futures, stream_errors};
use modar_core::sampling::{SampleOptions, sample_given};
use modar_core::{Stream, Wam};
use modar_views::rerun_log::{
    AttentionSteps, DENOISE_STEP, FRAME, RerunObserver, blueprint, log_action_chunk, log_robot_chunk, log_tool_paths,
};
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
    /// Serve Rerun's web viewer over HTTP on this port (and the log over gRPC on the next
    /// one), for a browser on another machine.
    pub serve_web: Option<u16>,
    /// How long the web viewer stays up after the log is complete (`None`: until Enter or
    /// end of input).
    pub serve_web_hold: Option<f64>,
}

impl Sink {
    /// Whether the log goes anywhere.
    pub fn any(&self) -> bool {
        self.save.is_some() || self.spawn || self.connect.is_some() || self.serve_web.is_some()
    }
}

/// The browser's address of the web viewer on `port`, connected to the gRPC server on
/// `port + 1` (the log's history is kept there for viewers that open the page later).
pub fn web_viewer_url(port: u16) -> String {
    format!("http://localhost:{port}/?url=rerun%2Bhttp://localhost:{}/proxy", port.saturating_add(1))
}

/// The web viewer and gRPC server of `--serve-web`, as one sink of the recording.
#[cfg(feature = "web")]
fn web_sink(port: u16) -> Result<Box<dyn ::rerun::sink::LogSink>> {
    let grpc =
        port.checked_add(1).context("--serve-web: the port must be below 65535 (the log is served on the next one)")?;
    // the history a late browser replays: the default's 1 GiB, the oldest dropped first
    let sink =
        ::rerun::web_viewer::new_sink(false, "0.0.0.0", port.into(), None, grpc, ::rerun::ServerOptions::default())
            .with_context(|| format!("--serve-web: serving the web viewer on port {port} and the log on {grpc}"))?;
    println!("web viewer: {} (open it in a browser; from another machine, use its address)", web_viewer_url(port));
    Ok(sink)
}

#[cfg(not(feature = "web"))]
fn web_sink(_port: u16) -> Result<Box<dyn ::rerun::sink::LogSink>> {
    bail!("--serve-web: this build has no web viewer (build the app with its default `web` feature)")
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
    /// Sample the actions with the episode's ground-truth futures as context instead of
    /// generated ones (ModAR checkpoints): what the action expert does with correct futures.
    pub given_futures: bool,
}

/// How one inference samples; what is `None` comes from the model's config.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct SamplingSpec {
    /// Euler steps per stream.
    pub steps: Option<usize>,
    /// Seed of the initial noise.
    pub seed: u64,
    /// Flow time finished streams are re-embedded at as context (1 = clean; below 1
    /// mixed with fresh noise: context noise at inference).
    pub context_tau: Option<f64>,
}

impl SamplingSpec {
    /// The sampler's options for `model`: its config's, with what this spec sets.
    pub fn options(&self, model: &Wam) -> SampleOptions {
        let mut opts = SampleOptions::from_config(model, self.seed);
        if let Some(s) = self.steps {
            opts.steps_per_stream = s;
        }
        if let Some(t) = self.context_tau {
            opts.context_tau = t;
        }
        opts
    }
}

/// One inference: which model, which observation, how it samples.
#[derive(Debug, Clone, PartialEq)]
pub struct RunSpec {
    pub model: ModelSpec,
    pub observation: ObservationSpec,
    pub sampling: SamplingSpec,
}

/// Messages a viewer may fall behind by before new ones are dropped.
const VIEWER_BACKLOG: usize = 256;
/// How long closing a recording waits for a viewer to take the rest of the log.
const VIEWER_FLUSH: Duration = Duration::from_secs(20);
/// The longest any flush waits for a viewer.
const VIEWER_FLUSH_MAX: Duration = Duration::from_secs(60);

enum ViewerCmd {
    Log(::rerun::log::LogMsg),
    Flush(Duration, mpsc::SyncSender<Result<(), ::rerun::sink::SinkFlushError>>),
}

/// A viewer connection that never blocks the logging thread: messages go through a
/// bounded queue to a thread that feeds Rerun's gRPC sink. Rerun's own sink blocks once
/// about 100 messages wait for a viewer that is gone (or never came), which would stall a
/// training run; here a full queue drops the message instead (counted, warned about once),
/// and the run goes on. Files (`--save`) are separate sinks and always get everything.
struct ViewerSink {
    tx: mpsc::SyncSender<ViewerCmd>,
    dropped: AtomicU64,
    /// Set once a flush timed out: the viewer is taken to be gone, and later flushes
    /// (Rerun's own at shutdown has no deadline) return at once.
    gone: AtomicBool,
    what: String,
}

impl ViewerSink {
    fn new(grpc: ::rerun::sink::GrpcSink, what: String) -> Self {
        let (tx, rx) = mpsc::sync_channel::<ViewerCmd>(VIEWER_BACKLOG);
        std::thread::spawn(move || {
            use ::rerun::sink::LogSink as _;
            for cmd in rx {
                match cmd {
                    ViewerCmd::Log(msg) => grpc.send(msg),
                    ViewerCmd::Flush(timeout, done) => {
                        let _ = done.send(grpc.flush_blocking(timeout));
                    }
                }
            }
        });
        Self { tx, dropped: AtomicU64::new(0), gone: AtomicBool::new(false), what }
    }
}

impl ::rerun::sink::LogSink for ViewerSink {
    fn send(&self, msg: ::rerun::log::LogMsg) {
        if let Err(mpsc::TrySendError::Full(_) | mpsc::TrySendError::Disconnected(_)) =
            self.tx.try_send(ViewerCmd::Log(msg))
            && self.dropped.fetch_add(1, Ordering::Relaxed) == 0
        {
            eprintln!(
                "warning: the Rerun viewer ({}) is not taking the log (gone, or slower than the log); \
                 dropping what it cannot take and carrying on",
                self.what
            );
        }
    }

    fn flush_blocking(&self, timeout: Duration) -> Result<(), ::rerun::sink::SinkFlushError> {
        if self.gone.load(Ordering::Relaxed) {
            return Err(::rerun::sink::SinkFlushError::Timeout);
        }
        let timeout = timeout.min(VIEWER_FLUSH_MAX);
        let start = Instant::now();
        let (done_tx, done_rx) = mpsc::sync_channel(1);
        let mut cmd = ViewerCmd::Flush(timeout, done_tx);
        // The queue may be full behind a stalled viewer: keep trying until the deadline.
        loop {
            match self.tx.try_send(cmd) {
                Ok(()) => break,
                Err(mpsc::TrySendError::Full(c)) if start.elapsed() < timeout => {
                    cmd = c;
                    std::thread::sleep(Duration::from_millis(20));
                }
                Err(_) => {
                    self.gone.store(true, Ordering::Relaxed);
                    return Err(::rerun::sink::SinkFlushError::Timeout);
                }
            }
        }
        let left = timeout.saturating_sub(start.elapsed());
        let result = done_rx.recv_timeout(left).unwrap_or(Err(::rerun::sink::SinkFlushError::Timeout));
        if result.is_err() {
            self.gone.store(true, Ordering::Relaxed);
        }
        result
    }

    fn default_batcher_config(&self) -> ::rerun::log::ChunkBatcherConfig {
        ::rerun::log::ChunkBatcherConfig::LOW_LATENCY
    }
}

/// A recording named `app` that logs to every destination of `sink`.
pub fn recording(sink: &Sink, app: &'static str) -> Result<::rerun::RecordingStream> {
    use ::rerun::sink::{FileSink, GrpcSink, LogSink};
    if !sink.any() {
        bail!(
            "nowhere to log to: give a .rrd file, a viewer to spawn, a viewer URL or a port to serve the web viewer on"
        );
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
        sinks.push(Box::new(ViewerSink::new(GrpcSink::default(), "spawned".into())));
    }
    if let Some(url) = &sink.connect {
        let uri = ::rerun::external::re_uri::ProxyUri::from_str(url).with_context(|| format!("--connect {url}"))?;
        sinks.push(Box::new(ViewerSink::new(GrpcSink::new(uri), url.clone())));
    }
    if let Some(port) = sink.serve_web {
        sinks.push(web_sink(port)?);
    }
    rec.set_sinks(sinks);
    Ok(rec)
}

/// Flushes and closes `rec`; the size of the file written, if any. A viewer that does not
/// take the rest of the log within a while is given up (the file is complete regardless).
pub fn finish(rec: ::rerun::RecordingStream, sink: &Sink) -> Result<Option<u64>> {
    let viewer = sink.spawn || sink.connect.is_some();
    match rec.flush_with_timeout(if viewer { VIEWER_FLUSH } else { Duration::MAX }) {
        Ok(()) => {}
        Err(::rerun::sink::SinkFlushError::Timeout) if viewer => eprintln!(
            "warning: the Rerun viewer did not take the whole log within {} s; gave up on it{}",
            VIEWER_FLUSH.as_secs(),
            if sink.save.is_some() { " (the .rrd file is complete)" } else { "" }
        ),
        Err(e) => {
            return Err(match &sink.save {
                // Rerun's file writer stops at the first failed write (a full disk, a
                // removed folder) and only says that it stopped: name the file.
                Some(path) => anyhow::anyhow!(
                    "{}: writing the recording failed ({e}): is the disk full or the folder gone? The \
                     file holds only what was written before ({} bytes)",
                    path.display(),
                    std::fs::metadata(path).map(|m| m.len()).unwrap_or(0)
                ),
                None => anyhow::Error::new(e).context("flushing the Rerun log"),
            });
        }
    }
    if let Some(port) = sink.serve_web {
        // the servers stop with the recording: keep them up for the browser
        let url = web_viewer_url(port);
        match sink.serve_web_hold {
            Some(secs) => {
                println!("the log is complete; serving it at {url} for {secs} s");
                std::thread::sleep(Duration::from_secs_f64(secs.max(0.0)));
            }
            None => {
                println!("the log is complete; serving it at {url} until Enter (or end of input)");
                let mut line = String::new();
                let _ = std::io::stdin().read_line(&mut line);
            }
        }
    }
    drop(rec);
    Ok(sink.save.as_ref().map(|path| std::fs::metadata(path).map(|m| m.len()).unwrap_or(0)))
}

/// The robot drawn in 3D: `urdf`, or the bundled bimanual one.
pub fn robot(urdf: Option<&std::path::Path>) -> Result<RobotModel> {
    let path = urdf.map(PathBuf::from).unwrap_or_else(modar_sim::robot::default_urdf);
    Ok(RobotModel::load(&path)?)
}

/// Names of a model's `action_dim` action dimensions: `names` (an episode's or a
/// checkpoint's) when they are as many and say more than `joint_{j}`, else the robot's
/// actuated joints when they are as many, else `joint_{j}`.
pub fn action_joint_names(names: Option<&[String]>, robot: &RobotModel, action_dim: usize) -> Vec<String> {
    let generic = |n: &[String]| n.iter().enumerate().all(|(j, s)| *s == modar_core::data::episode::joint_name(&[], j));
    match names {
        Some(n) if n.len() == action_dim && !generic(n) => n.to_vec(),
        _ if robot.actuated.len() == action_dim => robot.actuated.clone(),
        _ => (0..action_dim).map(|j| modar_core::data::episode::joint_name(&[], j)).collect(),
    }
}

/// `robot` when its actuated joints are the model's action dimensions (a model of another
/// robot's data, e.g. a 6-joint arm imported from LeRobot, draws no bimanual robot).
pub fn robot_for(robot: &RobotModel, action_dim: usize) -> Option<&RobotModel> {
    (robot.actuated.len() == action_dim).then_some(robot)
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
    sampling: SamplingSpec,
    robot: &RobotModel,
) -> Result<Logged> {
    let cfg = model.config();
    let episode = read_episode(&obs.episode)?;
    let batch = frame_batch(&episode, &obs.episode, obs.frame, &cfg.model, tasks, model.device())?;
    let joints = action_joint_names(Some(&episode.meta.joint_names), robot, cfg.model.action_dim);
    drop(episode);
    let robot = robot_for(robot, cfg.model.action_dim);
    let opts = sampling.options(model);
    let mut observer = RerunObserver::new(rec, root, model, &batch, &joints)?;
    if let Some(robot) = robot {
        observer = observer.with_robot(robot);
    }
    observer.log_x_tau = obs.x_tau;
    observer.attention = obs.attention;
    let given = if obs.given_futures { ground_truth_futures(model, &batch)? } else { BTreeMap::new() };
    let t = Instant::now();
    let out = sample_given(model, &batch.obs, &given, opts, &mut observer)?;
    let secs = t.elapsed().as_secs_f64();
    anyhow::ensure!(observer.failures() == 0, "{} events could not be logged", observer.failures());
    let pred = out.streams.get(&Stream::Actions).context("no action chunk sampled")?.get(0)?;
    log_action_chunk(rec, root, "pred", &pred, &joints, obs.frame)?;
    if let Some(robot) = robot {
        log_robot_chunk(rec, root, "pred", robot, &pred, obs.frame, None)?;
    }
    if batch.is_labeled(0)? {
        let gt = batch.actions.get(0)?;
        log_action_chunk(rec, root, "gt", &gt, &joints, obs.frame)?;
        if let Some(robot) = robot {
            log_robot_chunk(rec, root, "actual", robot, &gt, obs.frame, Some([120, 200, 255, 110]))?;
            // The demonstration's tool paths from the first denoising step on, beside the
            // prediction's as it denoises.
            rec.set_time_sequence(DENOISE_STEP, 0);
            rec.set_time_sequence(FRAME, obs.frame as i64);
            log_tool_paths(rec, root, "gt", robot, &gt, [120, 200, 255])?;
        }
    }
    let errors = stream_errors(&out.streams, &batch)?.into_iter().map(|(s, e)| (s, e.value)).collect();
    Ok(Logged { errors, secs })
}

/// A recording for one inspection of `model` (drawn on `robot`), its default blueprint sent.
pub fn inspection(sink: &Sink, model: &Wam, robot: &RobotModel) -> Result<::rerun::RecordingStream> {
    let cfg = model.config();
    let rec = recording(sink, "modar_inspect")?;
    let shown = modar_views::rerun_log::Shown::for_model(&cfg.model, robot.actuated.len());
    blueprint(&[String::new()], &cfg.modalities(), &cfg.model.future_times, shown)
        .send(&rec, ::rerun::blueprint::BlueprintActivation::default())
        .context("sending the blueprint")?;
    Ok(rec)
}

/// One inspection logged to `sink` (what `modar inspect` does, without printing): the
/// workbench's hand-over of a run, same settings and seed, so the same numbers.
pub fn hand_over(sink: &Sink, run: &RunSpec) -> Result<BTreeMap<Stream, f64>> {
    let (model, tasks) = load_model(&run.model)?;
    let robot = robot(run.observation.urdf.as_deref())?;
    let rec = inspection(sink, &model, &robot)?;
    let logged = log_inference(&rec, "", &model, &tasks, &run.observation, run.sampling, &robot)?;
    rec.flush_with_timeout(VIEWER_FLUSH).context("flushing the Rerun log to the viewer")?;
    Ok(logged.errors)
}
