//! `modar serve`: a checkpoint as a policy server in openpi's protocol, so robot code and
//! other simulators reach it with `openpi-client`'s `WebsocketClientPolicy`.
//!
//! The protocol (openpi's `WebsocketPolicyServer`, read from openpi-client 0.1.2): a
//! websocket; on connect the server sends its metadata (one MessagePack map); then each
//! binary message from the client is an observation map and each reply a map holding
//! `actions` `[horizon, action_dim]` and `server_timing`; a failed request is answered
//! with a text message (the client raises it as an error). Unlike openpi's server, which
//! closes the connection after an error, this one keeps serving the client: a robot loop
//! that sent one bad frame goes on with the next. `GET /healthz` answers `OK`, as
//! openpi's does.
//!
//! Threads: one per client reads and decodes its requests and checks them against the
//! model ([`request::parse`]); one model worker owns the model and answers the queued
//! requests one at a time, in arrival order, so no two inferences interleave; the
//! listener accepts until the stop flag is raised (Ctrl-C), then the worker finishes the
//! request it is on, the log is flushed, and [`serve`] returns.

pub mod request;
pub mod wire;

use std::net::{SocketAddr, TcpListener, TcpStream};
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, mpsc};
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use candle_core::Tensor;
use modar_core::checkpoint::Checkpoint;
use modar_core::config::{ActionConsensus, MAX_ACTION_SAMPLES};
use modar_core::data::{LiveFrame, live_observation};
use modar_core::sampling::{DenoiseObserver, NoObserver, SampleOptions, SampleRanks, sample_policy};
use modar_core::{Batch, Modality, Observation, Wam};
use modar_views::rerun_log::{
    DENOISE_STEP, REQUEST, RerunObserver, log_action_chunk, log_robot_chunk, serve_blueprint,
};
use modar_views::robot::RobotModel;
use tungstenite::Message;

use self::request::{Expect, Request};
use self::wire::{NdArray, Wire, map};
use super::{ModelSpec, Sink, lineage, model_from_checkpoint_on};

/// Largest message a client may send (a 4K RGB frame is 25 MB).
pub const MAX_MESSAGE_BYTES: usize = 64 << 20;
/// Clients served at once; more are told so and closed.
pub const MAX_CLIENTS: usize = 64;
/// How long a new connection may take to complete the websocket handshake.
const HANDSHAKE_TIMEOUT: Duration = Duration::from_secs(10);

/// What `modar serve` serves and how.
#[derive(Debug, Clone)]
pub struct ServeSpec {
    pub checkpoint: PathBuf,
    pub host: String,
    /// 0: any free port.
    pub port: u16,
    /// Key of the camera image in a request (`None`: the one image it holds).
    pub camera: Option<String>,
    pub depth_key: String,
    pub state_key: Option<String>,
    /// Request `n` without a `seed` of its own samples with `seed + n`.
    pub seed: u64,
    pub context_tau: Option<f64>,
    pub action_samples: Option<usize>,
    pub action_consensus: Option<ActionConsensus>,
    /// Log every served inference here (all denoising steps, on the `request` timeline).
    pub sink: Option<Sink>,
    /// The robot drawn in the log (`None`: the bundled bimanual URDF).
    pub urdf: Option<PathBuf>,
    /// Where the model runs (opened once: the CPU ranks are planned for it).
    pub device: candle_core::Device,
    /// CPU ranks each request's action samples split across (`None`: one batch).
    pub ranks: Option<std::sync::Arc<SampleRanks>>,
}

/// What a finished [`serve`] did.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Served {
    /// Requests answered with an action chunk.
    pub answered: u64,
    /// Requests answered with an error.
    pub refused: u64,
    pub clients: u64,
}

/// The model and its sampling settings: one observation in, one action chunk out.
#[derive(Debug)]
pub struct ServedPolicy {
    pub model: Wam,
    pub tasks: Vec<String>,
    pub context_tau: f64,
    pub action_samples: usize,
    pub consensus: ActionConsensus,
    pub ranks: Option<std::sync::Arc<SampleRanks>>,
}

impl ServedPolicy {
    /// `ckpt`'s EMA weights with its sampling defaults, the overrides of `spec` applied.
    pub fn load(ckpt: &Checkpoint, spec: &ServeSpec) -> Result<Self> {
        let path = &spec.checkpoint;
        let (model, tasks) =
            model_from_checkpoint_on(ckpt, path, &ModelSpec::new(Some(path.clone()), "tiny"), &spec.device)?;
        let m = &model.config().model;
        anyhow::ensure!(
            !m.observation.contains(&Modality::Dino),
            "{}: the model observes DINO features, which `modar serve` does not compute from camera frames yet",
            path.display()
        );
        anyhow::ensure!(!tasks.is_empty(), "{}: the checkpoint names no tasks", path.display());
        let s = &model.config().sampling;
        let action_samples = spec.action_samples.unwrap_or(s.action_samples);
        anyhow::ensure!(
            (1..=MAX_ACTION_SAMPLES).contains(&action_samples),
            "--action-samples {action_samples} is not in 1..={MAX_ACTION_SAMPLES}"
        );
        Ok(Self {
            context_tau: spec.context_tau.unwrap_or(s.context_tau),
            consensus: spec.action_consensus.unwrap_or(s.action_consensus),
            action_samples,
            model,
            tasks,
            ranks: spec.ranks.clone(),
        })
    }

    /// What a request must hold for this model.
    pub fn expect(&self, spec: &ServeSpec) -> Expect {
        let m = &self.model.config().model;
        Expect {
            camera: spec.camera.clone(),
            depth: spec.depth_key.clone(),
            state: spec.state_key.clone(),
            observes_rgb: m.observation.contains(&Modality::Rgb),
            observes_depth: m.observation.contains(&Modality::Depth),
            proprio_dim: m.proprio_dim,
            tasks: self.tasks.clone(),
        }
    }

    /// The model's observation of `req`, resized to its input size (batch 1).
    pub fn observation(&self, req: &Request) -> Result<Observation> {
        let m = &self.model.config().model;
        let (depth, depth_size) = match &req.depth {
            Some((d, size)) => (d.as_slice(), *size),
            None => (&[][..], (0, 0)),
        };
        let live = LiveFrame { rgb: &req.rgb, depth, size: req.size, depth_size, dino: None };
        Ok(live_observation(m, &live, Some(&req.state), req.task, self.model.device())?)
    }

    /// One inference: every stream of the formulation, then `action_samples` chunks in one
    /// batch and their consensus. `[horizon, action_dim]` in the robot's joint units.
    pub fn act(&self, obs: &Observation, seed: u64, observer: &mut dyn DenoiseObserver) -> Result<Tensor> {
        let opts = SampleOptions { context_tau: self.context_tau, ..SampleOptions::from_config(&self.model, seed) };
        Ok(sample_policy(&self.model, obs, self.action_samples, self.consensus, opts, observer, self.ranks.as_deref())?
            .0)
    }
}

/// The metadata sent to every client on connect: the model, what a request holds, the
/// sampling settings and the checkpoint's lineage.
pub fn metadata(policy: &ServedPolicy, spec: &ServeSpec, ckpt: &Checkpoint, joints: &[String]) -> Wire {
    let cfg = policy.model.config();
    let m = &cfg.model;
    let s = &cfg.sampling;
    let text = |t: &str| Wire::Str(t.to_string());
    let int = |n: usize| Wire::Int(n as i64);
    let mut observation = vec![(
        "state".to_string(),
        map([
            ("key", text(spec.state_key.as_deref().unwrap_or("state (or observation/state, observation.state)"))),
            ("dtype", text("float32")),
            ("shape", Wire::List(vec![int(m.proprio_dim)])),
            ("units", text("the robot's joint positions, as the training episodes' proprio")),
        ]),
    )];
    if m.observation.contains(&Modality::Rgb) {
        observation.push((
            "image".into(),
            map([
                ("key", text(spec.camera.as_deref().unwrap_or("the one image in the request"))),
                ("dtype", text("uint8, or float in [0, 1]")),
                ("layout", text("[H, W, 3] or [3, H, W], any size")),
                ("model_size", Wire::List(vec![int(m.image_height), int(m.image_width)])),
                ("resize", text("server-side, triangle filter")),
            ]),
        ));
    }
    if m.observation.contains(&Modality::Depth) {
        observation.push((
            "depth".into(),
            map([
                ("key", text(&spec.depth_key)),
                ("dtype", text("float32 metres, or uint16 millimetres")),
                ("layout", text("[H, W], any size")),
            ]),
        ));
    }
    observation.push((
        "task".into(),
        map([
            ("key", text("task (a name or an index) or prompt (a name)")),
            ("values", Wire::List(policy.tasks.iter().map(|t| text(t)).collect())),
        ]),
    ));
    observation.push(("seed".into(), text("optional: the request's noise seed (a non-negative integer)")));
    // the camera the training episodes were recorded with: a client rendering a simulator
    // can render at this size
    let camera = ckpt.camera.as_ref().map_or(Wire::Nil, |c| {
        map([
            ("width", int(c.width)),
            ("height", int(c.height)),
            ("fx", Wire::Float(c.fx)),
            ("fy", Wire::Float(c.fy)),
            ("cx", Wire::Float(c.cx)),
            ("cy", Wire::Float(c.cy)),
        ])
    });
    map([
        ("server", text("modar serve")),
        ("version", text(env!("CARGO_PKG_VERSION"))),
        ("checkpoint", Wire::Str(spec.checkpoint.display().to_string())),
        ("formulation", text(cfg.objective.formulation.name())),
        ("modalities", Wire::List(cfg.modalities().iter().map(|x| text(x.name())).collect())),
        ("tasks", Wire::List(policy.tasks.iter().map(|t| text(t)).collect())),
        ("action_horizon", int(m.horizon)),
        ("action_dim", int(m.action_dim)),
        (
            "joint_names",
            Wire::List((0..m.action_dim).map(|j| text(&modar_views::rerun_log::joint_name(joints, j))).collect()),
        ),
        ("observation", Wire::Map(observation.into_iter().collect())),
        (
            "sampling",
            map([
                ("steps_per_stream", int(s.steps_per_stream)),
                ("context_tau", Wire::Float(policy.context_tau)),
                ("action_samples", int(policy.action_samples)),
                ("action_consensus", text(policy.consensus.name())),
                ("replan_every", s.replan_every.map_or(Wire::Nil, int)),
            ]),
        ),
        ("training_camera", camera),
        ("trained_steps", Wire::Int(ckpt.state.step as i64)),
        ("lineage", Wire::List(lineage(ckpt).into_iter().map(Wire::Str).collect())),
    ])
}

/// One queued request.
struct Job {
    id: u64,
    peer: SocketAddr,
    request: Request,
    queued: Instant,
    reply: mpsc::Sender<std::result::Result<Answer, String>>,
}

/// The worker's answer to a job.
struct Answer {
    /// The request's number and the noise seed it was sampled with (echoed, so a client
    /// can tell its replies apart).
    id: u64,
    seed: u64,
    /// `[horizon, action_dim]` row-major.
    actions: Vec<f32>,
    shape: [usize; 2],
    infer_ms: f64,
    queue_ms: f64,
}

/// The model worker: answers jobs one at a time until `stop` is raised (finishing the
/// job it is on) or every sender is gone.
fn work(policy: &ServedPolicy, rx: &mpsc::Receiver<Job>, stop: &AtomicBool, log: Option<&ServeLog>, seed: u64) -> u64 {
    let mut answered = 0;
    while !stop.load(Ordering::Relaxed) {
        let job = match rx.recv_timeout(Duration::from_millis(100)) {
            Ok(job) => job,
            Err(mpsc::RecvTimeoutError::Timeout) => continue,
            Err(mpsc::RecvTimeoutError::Disconnected) => break,
        };
        let queue_ms = job.queued.elapsed().as_secs_f64() * 1e3;
        let t = Instant::now();
        let seed = job.request.seed.unwrap_or(seed.wrapping_add(job.id));
        let result = infer(policy, &job, seed, log);
        let infer_ms = t.elapsed().as_secs_f64() * 1e3;
        let task = policy.tasks.get(job.request.task as usize).map_or("?", |s| s.as_str());
        let reply = match result {
            Ok((actions, shape)) => {
                answered += 1;
                println!(
                    "request {} from {} ({task}, seed {seed}): {infer_ms:.1} ms inference, {queue_ms:.1} ms queued",
                    job.id, job.peer
                );
                Ok(Answer { id: job.id, seed, actions, shape, infer_ms, queue_ms })
            }
            Err(e) => {
                eprintln!("request {} from {} failed: {e:#}", job.id, job.peer);
                Err(format!("inference failed: {e:#}"))
            }
        };
        // The client may have gone while it waited: nothing to answer then.
        let _ = job.reply.send(reply);
    }
    answered
}

/// One job's inference, logged where a log is open.
fn infer(policy: &ServedPolicy, job: &Job, seed: u64, log: Option<&ServeLog>) -> Result<(Vec<f32>, [usize; 2])> {
    let obs = policy.observation(&job.request)?;
    let chunk = match log {
        None => policy.act(&obs, seed, &mut NoObserver)?,
        Some(ServeLog { rec, robot, joints }) => {
            let m = &policy.model.config().model;
            rec.set_time_sequence(REQUEST, job.id as i64);
            rec.set_time_sequence(DENOISE_STEP, 0);
            let batch = Batch::unlabeled(obs.clone(), m.horizon, m.action_dim)?;
            let mut observer = RerunObserver::live(rec, "", &policy.model, &batch, joints)?;
            if let Some(robot) = robot {
                observer = observer.with_robot(robot);
            }
            let chunk = policy.act(&obs, seed, &mut observer)?;
            anyhow::ensure!(observer.failures() == 0, "{} events could not be logged", observer.failures());
            let task = policy.tasks.get(job.request.task as usize).map_or("?", |s| s.as_str());
            let summary = format!(
                "**request {}** from {}: task `{task}`, seed {seed}, {} of {} action samples\n",
                job.id,
                job.peer,
                policy.consensus.name(),
                policy.action_samples
            );
            rec.log("request/summary", &::rerun::TextDocument::from_markdown(summary))?;
            log_action_chunk(rec, "", "served", &chunk, joints, 0)?;
            if let Some(robot) = robot {
                log_robot_chunk(rec, "", "pred", robot, &chunk, 0, None)?;
            }
            chunk
        }
    };
    let shape = [chunk.dim(0)?, chunk.dim(1)?];
    Ok((chunk.flatten_all()?.to_vec1::<f32>()?, shape))
}

/// Where served inferences are logged: the recording, the robot drawn (when its joints are
/// the model's actions) and the names of the action dimensions.
#[derive(Debug)]
struct ServeLog {
    rec: ::rerun::RecordingStream,
    robot: Option<RobotModel>,
    joints: Vec<String>,
}

/// The reply to an answered request, as openpi's server shapes it.
fn reply(answer: &Answer, prev_total_ms: Option<f64>) -> Wire {
    let mut timing = vec![
        ("infer_ms".to_string(), Wire::Float(answer.infer_ms)),
        ("queue_ms".to_string(), Wire::Float(answer.queue_ms)),
    ];
    if let Some(p) = prev_total_ms {
        timing.push(("prev_total_ms".to_string(), Wire::Float(p)));
    }
    map([
        ("actions", Wire::Array(NdArray::f32(&answer.shape, &answer.actions))),
        ("server_timing", Wire::Map(timing.into_iter().collect())),
        ("policy_timing", map([("infer_ms", Wire::Float(answer.infer_ms))])),
        ("request", Wire::Int(answer.id as i64)),
        ("seed", Wire::Int(answer.seed as i64)),
    ])
}

/// Shared by the client threads.
struct Shared {
    expect: Expect,
    metadata: Vec<u8>,
    jobs: mpsc::Sender<Job>,
    next_id: AtomicU64,
    refused: AtomicU64,
    clients: AtomicUsize,
}

/// True when the connection's first bytes are `GET /healthz` (openpi's health check,
/// a plain HTTP request without the websocket upgrade), read without consuming them.
fn is_health_check(stream: &TcpStream) -> bool {
    const PROBE: &[u8] = b"GET /healthz";
    let mut buf = [0u8; PROBE.len()];
    let deadline = Instant::now() + Duration::from_secs(2);
    loop {
        match stream.peek(&mut buf) {
            Ok(n) if n == PROBE.len() => return buf == PROBE,
            Ok(n) if n == 0 || !PROBE.starts_with(&buf[..n]) => return false,
            Ok(_) if Instant::now() < deadline => std::thread::sleep(Duration::from_millis(5)),
            _ => return false,
        }
    }
}

/// One client: metadata, then requests until it goes.
fn client(stream: TcpStream, peer: SocketAddr, shared: &Shared) {
    let config = tungstenite::protocol::WebSocketConfig::default()
        .max_message_size(Some(MAX_MESSAGE_BYTES))
        .max_frame_size(Some(MAX_MESSAGE_BYTES));
    // A client that connects and says nothing is let go after a while; once connected it
    // may wait as long as it likes between requests.
    let _ = stream.set_read_timeout(Some(HANDSHAKE_TIMEOUT));
    if is_health_check(&stream) {
        let mut stream = stream;
        let mut request = [0u8; 1024];
        let _ = std::io::Read::read(&mut stream, &mut request);
        let _ = std::io::Write::write_all(
            &mut stream,
            b"HTTP/1.1 200 OK\r\nContent-Length: 3\r\nConnection: close\r\n\r\nOK\n",
        );
        return;
    }
    let mut ws = match tungstenite::accept_with_config(stream, Some(config)) {
        Ok(ws) => ws,
        // a port scan, a plain HTTP request, a client that gave up during the handshake
        Err(_) => return,
    };
    let _ = ws.get_ref().set_read_timeout(None);
    if shared.clients.load(Ordering::Relaxed) > MAX_CLIENTS {
        let _ = ws.send(Message::text(format!("modar serve: already serving {MAX_CLIENTS} clients; try again later")));
        let _ = ws.close(None);
        return;
    }
    if ws.send(Message::binary(shared.metadata.clone())).is_err() {
        return;
    }
    let mut prev_total_ms = None;
    loop {
        let bytes = match ws.read() {
            Ok(Message::Binary(b)) => b,
            Ok(Message::Text(_)) => {
                shared.refused.fetch_add(1, Ordering::Relaxed);
                let text = "error: a request is a MessagePack map sent as a binary message, not text";
                if ws.send(Message::text(text)).is_err() {
                    return;
                }
                continue;
            }
            Ok(Message::Close(_)) | Err(_) => return,
            Ok(_) => continue, // ping/pong (answered by tungstenite), raw frames
        };
        let start = Instant::now();
        let parsed = wire::decode(&bytes).and_then(|msg| request::parse(&msg, &shared.expect));
        let request = match parsed {
            Ok(r) => r,
            Err(e) => {
                shared.refused.fetch_add(1, Ordering::Relaxed);
                eprintln!("request from {peer} refused: {e}");
                if ws.send(Message::text(format!("error: {e}"))).is_err() {
                    return;
                }
                continue;
            }
        };
        let (tx, rx) = mpsc::channel();
        let id = shared.next_id.fetch_add(1, Ordering::Relaxed);
        if shared.jobs.send(Job { id, peer, request, queued: Instant::now(), reply: tx }).is_err() {
            let _ = ws.send(Message::text("error: the server is shutting down"));
            return;
        }
        let message = match rx.recv() {
            Ok(Ok(answer)) => Message::binary(wire::encode(&reply(&answer, prev_total_ms))),
            Ok(Err(e)) => {
                shared.refused.fetch_add(1, Ordering::Relaxed);
                Message::text(format!("error: {e}"))
            }
            // the worker stopped (shutdown) before this job
            Err(_) => Message::text("error: the server shut down before this request"),
        };
        if ws.send(message).is_err() {
            eprintln!("client {peer} went away before its reply to request {id}");
            return;
        }
        prev_total_ms = Some(start.elapsed().as_secs_f64() * 1e3);
    }
}

/// Serves `spec` until `stop` is raised; `on_listening` gets the bound address (the port
/// the OS chose for port 0) once the model is loaded and the socket accepts.
pub fn serve(spec: &ServeSpec, stop: Arc<AtomicBool>, on_listening: impl FnOnce(SocketAddr, &Wire)) -> Result<Served> {
    let ckpt = Checkpoint::load(&spec.checkpoint)?;
    let policy = ServedPolicy::load(&ckpt, spec)?;
    let robot = super::rerun::robot(spec.urdf.as_deref())?;
    let action_dim = policy.model.config().model.action_dim;
    let joints = super::rerun::action_joint_names(ckpt.joint_names.as_deref(), &robot, action_dim);
    let meta = metadata(&policy, spec, &ckpt, &joints);
    let log = match &spec.sink {
        None => None,
        Some(sink) => {
            let rec = super::rerun::recording(sink, "modar_serve")?;
            let cfg = policy.model.config();
            let shown = modar_views::rerun_log::Shown::for_model(&cfg.model, robot.actuated.len());
            serve_blueprint(&cfg.modalities(), &cfg.model.future_times, shown)
                .send(&rec, ::rerun::blueprint::BlueprintActivation::default())
                .context("sending the blueprint")?;
            let robot = super::rerun::robot_for(&robot, action_dim).cloned();
            Some(ServeLog { rec, robot, joints })
        }
    };
    let listener = TcpListener::bind((spec.host.as_str(), spec.port))
        .with_context(|| format!("binding {}:{} (is another server on that port?)", spec.host, spec.port))?;
    let addr = listener.local_addr()?;
    listener.set_nonblocking(true).context("making the listener non-blocking")?;
    let (jobs, rx) = mpsc::channel::<Job>();
    let shared = Arc::new(Shared {
        expect: policy.expect(spec),
        metadata: wire::encode(&meta),
        jobs,
        next_id: AtomicU64::new(0),
        refused: AtomicU64::new(0),
        clients: AtomicUsize::new(0),
    });
    on_listening(addr, &meta);
    let mut clients = 0u64;
    let answered = std::thread::scope(|scope| -> Result<u64> {
        let (policy, stop_flag, log_ref, seed) = (&policy, &stop, log.as_ref(), spec.seed);
        let worker = scope.spawn(move || work(policy, &rx, stop_flag, log_ref, seed));
        while !stop.load(Ordering::Relaxed) {
            match listener.accept() {
                Ok((stream, peer)) => {
                    clients += 1;
                    if stream.set_nonblocking(false).is_err() {
                        continue;
                    }
                    let _ = stream.set_nodelay(true);
                    let shared = Arc::clone(&shared);
                    // Detached: a client blocked on a read does not hold up the shutdown.
                    std::thread::spawn(move || {
                        shared.clients.fetch_add(1, Ordering::Relaxed);
                        client(stream, peer, &shared);
                        shared.clients.fetch_sub(1, Ordering::Relaxed);
                    });
                }
                Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => {
                    std::thread::sleep(Duration::from_millis(20));
                }
                Err(e) => eprintln!("warning: accepting a connection failed: {e}"),
            }
        }
        worker.join().map_err(|_| anyhow::anyhow!("the model worker panicked"))
    })?;
    if let (Some(ServeLog { rec, .. }), Some(sink)) = (log, &spec.sink)
        && let Some(size) = super::rerun::finish(rec, sink)?
        && let Some(path) = &sink.save
    {
        println!("wrote {} ({:.1} MB) of the served inferences", path.display(), size as f64 / 1e6);
    }
    Ok(Served { answered, refused: shared.refused.load(Ordering::Relaxed), clients })
}

#[cfg(test)]
mod tests;
