//! The training recipe: AdamW with decoupled weight decay on matrices, global-norm
//! gradient clipping, linear warmup then a constant rate, and an EMA of the weights.
//!
//! AdamW is written here rather than taken from candle-nn because candle-nn's `AdamW`
//! keeps its moments private: a checkpoint could not save them and a resumed run would
//! restart the moments from zero. The update is the same as candle-nn's (bias-corrected
//! moments, `theta -= lr * (m_hat / (sqrt(v_hat) + eps) + wd * theta)`), except that
//! decay skips vectors (biases, gains, embeddings of one row).
//!
//! Every random draw of step `n` (flow times, noise) comes from a ChaCha stream fixed by
//! (seed, n), and the data order is fixed by (seed, n) too, so training from a checkpoint
//! at step n continues exactly as the uninterrupted run.

mod adamw;
pub mod cluster;
pub mod objective;
pub mod parallel;
pub mod resample;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use candle_core::{Device, Tensor, Var};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use self::objective::{TrainingNoise, training_loss};
use crate::checkpoint::{Checkpoint, InitSource, TensorSet, TrainState, load_params};
use crate::config::{Config, TrainConfig};
use crate::data::EpisodeEntry;
use crate::error::{ModarError, Result};
use crate::model::Batch;
use crate::model::NormStats;
use crate::model::Wam;
use crate::stream::Stream;

/// Salt of the per-step noise stream (kept apart from the data order's).
const NOISE_SALT: u64 = 0x6e6f_6973_6500_0001;

/// The seed of node `rank` of a multi-node run, for its data order and its training noise
/// alike: node 0's is `seed` itself (what a single-machine run draws), every other node's
/// its own stream.
pub fn node_seed(seed: u64, rank: usize) -> u64 {
    seed ^ (rank as u64).wrapping_mul(0xd1b5_4a32_d192_ed03)
}

/// What one optimizer step did.
#[derive(Debug, Clone)]
pub struct StepReport {
    /// The step just taken (1-based).
    pub step: u64,
    pub loss: f32,
    pub per_stream: BTreeMap<Stream, f32>,
    /// Global gradient norm before clipping.
    pub grad_norm: f64,
    pub lr: f64,
    /// Seconds this rank spent in clipping, AdamW and the EMA (the rest of the step is the
    /// forward and backward pass).
    pub optimizer_secs: f64,
}

/// A model being trained, with its EMA copy and optimizer state.
#[derive(Debug)]
pub struct Trainer {
    model: Wam,
    ema: Wam,
    names: Vec<String>,
    vars: Vec<Var>,
    ema_vars: Vec<Var>,
    m: Vec<Tensor>,
    v: Vec<Tensor>,
    decay: Vec<bool>,
    /// false on data-parallel replicas (rank 0 keeps the one EMA).
    keeps_ema: bool,
    /// Data-parallel ranks 1.. (see [`Trainer::replicate`]).
    replicas: Vec<Trainer>,
    reduce: Option<Box<dyn parallel::GradReduce>>,
    /// This process's node in a multi-node run and the node count ([`Trainer::join_nodes`]).
    node_rank: usize,
    nodes: usize,
    /// The average across nodes after each node's own step (CPU nodes; NCCL spans the
    /// nodes' GPUs in `reduce` instead).
    node_reduce: Option<Box<dyn parallel::GradReduce>>,
    /// One thread pool per rank when the ranks share this CPU ([`Trainer::replicate_on_cpu`]).
    rank_pools: Vec<rayon::ThreadPool>,
    tasks: Vec<String>,
    /// The training episodes' camera, written into checkpoints ([`Trainer::set_camera`]).
    camera: Option<crate::data::episode::CameraInfo>,
    /// The training episodes' joint names, written into checkpoints.
    joint_names: Option<Vec<String>>,
    state: TrainState,
}

/// The joint names all of `entries` carry, if they agree.
pub fn common_joint_names(entries: &[EpisodeEntry]) -> Option<Vec<String>> {
    let first = &entries.first()?.joint_names;
    (!first.is_empty() && entries.iter().all(|e| &e.joint_names == first)).then(|| first.clone())
}

/// The camera all of `entries` were recorded with, if they agree.
pub fn common_camera(entries: &[EpisodeEntry]) -> Option<crate::data::episode::CameraInfo> {
    let first = entries.first()?.camera.clone()?;
    entries.iter().all(|e| e.camera.as_ref() == Some(&first)).then_some(first)
}

/// A model of `cfg` holding `set` (read from `ckpt` at `path`; `what` names the set in
/// errors) and `ckpt`'s normalization statistics.
fn loaded(
    cfg: &Config,
    seed: u64,
    set: &TensorSet,
    ckpt: &Checkpoint,
    path: &Path,
    what: &str,
    device: &Device,
) -> Result<Wam> {
    let mut model = Wam::new(cfg, seed, device)?;
    load_params(model.params(), set, path, what)?;
    model.set_stats(ckpt.stats.as_ref())?;
    Ok(model)
}

/// How a data-parallel step splits its batch across `world` ranks.
struct Split {
    /// The whole batch's samples.
    b: usize,
    /// Samples per rank.
    shard: usize,
    /// What each rank's action term divides its sum by: the whole batch's labeled samples
    /// over the ranks, not its shard's own, so the mean over ranks is one rank's loss on
    /// the whole batch even when the shards hold different counts.
    action_norm: f32,
}

impl Split {
    fn of(batch: &Batch, world: usize) -> Result<Self> {
        let b = batch.batch_size()?;
        if b % world != 0 {
            return Err(ModarError::Batch(format!("batch {b} does not split evenly across {world} ranks")));
        }
        let labeled: f32 = batch.labeled.to_device(&Device::Cpu)?.sum_all()?.to_scalar()?;
        Ok(Self { b, shard: b / world, action_norm: labeled.max(1.0) / world as f32 })
    }
}

/// The mean over `reduce`'s ranks of rank `rank`'s gradients `g` (of `vars`), loss and
/// per-stream losses. A variable no rank's loss reaches stays without a gradient (as on one
/// device): the reduction carries a 0/1 flag per variable beside the dense gradients.
#[allow(clippy::type_complexity)]
fn dense_mean(
    reduce: &dyn parallel::GradReduce,
    rank: usize,
    vars: &[Var],
    g: Vec<Option<Tensor>>,
    loss: f32,
    per_stream: BTreeMap<Stream, f32>,
) -> Result<(Vec<Option<Tensor>>, f32, BTreeMap<Stream, f32>)> {
    let mut sums: Vec<f32> = g.iter().map(|gi| if gi.is_some() { 1.0 } else { 0.0 }).collect();
    sums.extend(per_stream.values().copied());
    sums.push(loss);
    let dense = vars
        .iter()
        .zip(g)
        .map(|(var, gi)| match gi {
            Some(gi) => Ok(gi),
            None => Ok(var.zeros_like()?),
        })
        .collect::<Result<Vec<_>>>()?;
    let (g, means) = reduce.mean(rank, dense, &sums)?;
    let (flags, rest) = means.split_at(g.len());
    let g = g.into_iter().zip(flags).map(|(gi, &f)| (f > 0.0).then_some(gi)).collect();
    let loss = rest[rest.len() - 1];
    let per_stream = per_stream.keys().copied().zip(rest.iter().copied()).collect();
    Ok((g, loss, per_stream))
}

/// Learning rate after `samples` training samples: linear warmup, then constant, then
/// (with `decay_samples`) linear decay to zero from `decay_start_samples`, zero after it.
pub fn learning_rate(t: &TrainConfig, samples: u64) -> f64 {
    let warm = if t.warmup_samples == 0 { 1.0 } else { (samples as f64 / t.warmup_samples as f64).min(1.0) };
    let decay = if t.decay_samples == 0 || samples <= t.decay_start_samples {
        1.0
    } else {
        (1.0 - (samples - t.decay_start_samples) as f64 / t.decay_samples as f64).max(0.0)
    };
    t.lr * warm * decay
}

/// EMA decay at update `n` (0-based).
pub fn ema_decay(t: &TrainConfig, n: u64) -> f64 {
    if t.ema_warmup { t.ema_decay.min((1.0 + n as f64) / (10.0 + n as f64)) } else { t.ema_decay }
}

/// The noise RNG of step `step` of a run seeded `seed`.
pub fn step_rng(seed: u64, step: u64) -> ChaCha8Rng {
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ NOISE_SALT);
    rng.set_stream(step);
    rng
}

impl Trainer {
    /// A fresh run of `cfg` (weights from `cfg.train.seed`).
    pub fn new(cfg: &Config, stats: Option<NormStats>, tasks: Vec<String>, device: &Device) -> Result<Self> {
        let seed = cfg.train.seed;
        let mut model = Wam::new(cfg, seed, device)?;
        model.set_stats(stats.as_ref())?;
        let mut ema = Wam::new(cfg, seed, device)?;
        ema.set_stats(stats.as_ref())?;
        Self::assemble(model, ema, None, tasks, TrainState::start(seed, Vec::new()))
    }

    /// A fresh run that starts from a checkpoint's weights (fine-tuning): its EMA weights
    /// where it has them (an export holds only those, as its weights), its normalization
    /// statistics, tasks and camera; a new optimizer, step count and EMA (started at those
    /// weights). `cfg` must have the checkpoint's shapes, except that its observation may
    /// be another size on the same patch grid (the patch weights are then resampled) or
    /// another grid with the same patch side ([`resample::resample_patches`]); its `train`
    /// table is the recipe. The run's state records the checkpoint it started from (and
    /// that one's sources).
    pub fn fine_tune(ckpt: &Checkpoint, cfg: &Config, path: &Path, device: &Device) -> Result<Self> {
        let seed = cfg.train.seed;
        let start = ckpt.ema.as_ref().unwrap_or(&ckpt.weights);
        let (from, to) = (&ckpt.config.model, &cfg.model);
        let resized = resample::ObservationChange::between(from, to) != resample::ObservationChange::None;
        let start = resample::resample_patches(start, from, to)
            .map_err(|reason| ModarError::Checkpoint { path: path.to_path_buf(), reason })?;
        let start = &start;
        let model = loaded(cfg, seed, start, ckpt, path, "weights", device)?;
        let ema = loaded(cfg, seed, start, ckpt, path, "weights", device)?;
        let s = &ckpt.state;
        let source = InitSource {
            path: path.display().to_string(),
            step: s.step,
            samples_seen: s.samples_seen,
            train_secs: s.train_secs,
            observation: resized.then_some([from.image_height, from.image_width, from.patch]),
        };
        let init_from = std::iter::once(source).chain(s.init_from.iter().cloned()).collect();
        let mut t = Self::assemble(model, ema, None, ckpt.tasks.clone(), TrainState::start(seed, init_from))?;
        t.camera = ckpt.camera.clone();
        t.joint_names = ckpt.joint_names.clone();
        Ok(t)
    }

    /// Continues a run from a training checkpoint; `config` replaces the checkpoint's
    /// (e.g. a different learning rate) where given and must have the same shapes.
    pub fn resume(ckpt: &Checkpoint, config: Option<&Config>, path: &Path, device: &Device) -> Result<Self> {
        let bad = |reason: &str| ModarError::Checkpoint { path: path.to_path_buf(), reason: reason.into() };
        let cfg = config.unwrap_or(&ckpt.config);
        let seed = ckpt.state.seed;
        let ema_set = ckpt.ema.as_ref().ok_or_else(|| bad("has no EMA weights (an inference-only export?)"))?;
        let adam = ckpt.adam.as_ref().ok_or_else(|| bad("has no optimizer state (an inference-only export?)"))?;
        let model = loaded(cfg, seed, &ckpt.weights, ckpt, path, "weights", device)?;
        let ema = loaded(cfg, seed, ema_set, ckpt, path, "ema", device)?;
        let mut state = ckpt.state.clone();
        state.seed = seed;
        let mut t = Self::assemble(model, ema, Some((adam, path)), ckpt.tasks.clone(), state)?;
        t.camera = ckpt.camera.clone();
        t.joint_names = ckpt.joint_names.clone();
        Ok(t)
    }

    /// The camera the training episodes were seen through, kept in every checkpoint so a
    /// closed-loop evaluation can render through the same one.
    pub fn set_camera(&mut self, camera: Option<crate::data::episode::CameraInfo>) {
        self.camera = camera;
    }

    /// The training episodes' joint names, kept in every checkpoint (plots and the policy
    /// server name the action dimensions by them); ignored unless one per action dimension.
    pub fn set_joint_names(&mut self, names: Option<Vec<String>>) {
        self.joint_names = names.filter(|n| n.len() == self.model.config().model.action_dim);
    }

    fn assemble(
        model: Wam,
        ema: Wam,
        adam: Option<(&(TensorSet, TensorSet), &Path)>,
        tasks: Vec<String>,
        state: TrainState,
    ) -> Result<Self> {
        let (names, vars): (Vec<String>, Vec<Var>) = model.params().vars().into_iter().unzip();
        let ema_vars: Vec<Var> = ema.params().vars().into_iter().map(|(_, v)| v).collect();
        let decay = vars.iter().map(|v| v.rank() >= 2).collect();
        let (mut m, mut v) = (Vec::with_capacity(vars.len()), Vec::with_capacity(vars.len()));
        for (name, var) in names.iter().zip(&vars) {
            match adam {
                Some(((ms, vs), path)) => {
                    for (set, what, out) in [(ms, "adam_m", &mut m), (vs, "adam_v", &mut v)] {
                        let t = set.get(name).ok_or_else(|| ModarError::Checkpoint {
                            path: path.to_path_buf(),
                            reason: format!("has no tensor `{what}/{name}`"),
                        })?;
                        if t.dims() != var.dims() {
                            return Err(ModarError::Checkpoint {
                                path: path.to_path_buf(),
                                reason: format!(
                                    "tensor `{what}/{name}` has shape {:?} in the file but {:?} in the model",
                                    t.dims(),
                                    var.dims()
                                ),
                            });
                        }
                        // A copy: the optimizer updates the moments in place, and
                        // replicas resumed from one checkpoint must not share them.
                        out.push(t.to_device(var.device())?.copy()?);
                    }
                }
                None => {
                    m.push(var.zeros_like()?);
                    v.push(var.zeros_like()?);
                }
            }
        }
        Ok(Self {
            model,
            ema,
            names,
            vars,
            ema_vars,
            m,
            v,
            decay,
            tasks,
            camera: None,
            joint_names: None,
            state,
            keeps_ema: true,
            replicas: Vec::new(),
            reduce: None,
            node_rank: 0,
            nodes: 1,
            node_reduce: None,
            rank_pools: Vec::new(),
        })
    }

    pub fn config(&self) -> &Config {
        self.model.config()
    }
    /// The model being trained (raw weights).
    pub fn model(&self) -> &Wam {
        &self.model
    }
    /// Mixed-precision training in `dtype` (BF16): the forward and backward compute in it,
    /// the weights, their gradients, AdamW's moments and the EMA stay f32.
    pub fn set_compute_dtype(&mut self, dtype: candle_core::DType) {
        self.model.set_compute_dtype(dtype);
        self.ema.set_compute_dtype(dtype);
    }
    /// The EMA model (what sampling uses by default).
    pub fn ema_model(&self) -> &Wam {
        &self.ema
    }
    pub fn state(&self) -> &TrainState {
        &self.state
    }
    pub fn state_mut(&mut self) -> &mut TrainState {
        &mut self.state
    }
    pub fn tasks(&self) -> &[String] {
        &self.tasks
    }

    /// One optimizer step on `batch`. A non-finite loss or gradient returns
    /// [`ModarError::NonFinite`] and leaves weights, EMA and moments untouched. With
    /// replicas ([`Trainer::replicate`]) or CPU ranks ([`Trainer::replicate_on_cpu`]) the
    /// batch is split across them (data parallel).
    pub fn step(&mut self, batch: &Batch) -> Result<StepReport> {
        let b = batch.batch_size()?;
        let mut rng = step_rng(node_seed(self.state.seed, self.node_rank), self.state.step);
        // Data-parallel ranks shard one draw for the whole batch, made on the CPU.
        let on = if self.world() == 1 { self.model.device().clone() } else { Device::Cpu };
        let noise = TrainingNoise::sample(self.config(), b, &mut rng, &on)?;
        self.step_with_noise(batch, &noise)
    }

    /// [`Trainer::step`] with the flow times and noise given instead of drawn from the
    /// step's stream (a benchmark repeats one batch and its noise).
    pub fn step_with_noise(&mut self, batch: &Batch, noise: &TrainingNoise) -> Result<StepReport> {
        if !self.rank_pools.is_empty() {
            return self.step_cpu_ranks(batch, noise);
        }
        // With a reduction (`replicate`), also one of a single rank: `--gpus 1` steps
        // through NCCL as a larger run would.
        if self.reduce.is_some() {
            return self.step_parallel(batch, noise);
        }
        let batch = &batch.to_device(self.model.device())?;
        let (value, per_stream, g) = self.gradients(batch, noise, None)?;
        self.apply(g, batch.batch_size()?, value, per_stream)
    }

    /// The loss of `batch` under `noise` (both on the model's device) and the gradient of
    /// every variable (`None` for one the loss does not reach: AdamW leaves it alone).
    #[allow(clippy::type_complexity)]
    fn gradients(
        &self,
        batch: &Batch,
        noise: &TrainingNoise,
        action_norm: Option<f32>,
    ) -> Result<(f32, BTreeMap<Stream, f32>, Vec<Option<Tensor>>)> {
        let step = self.state.step + 1;
        let loss = objective::training_loss_of_shard(&self.model, batch, noise, action_norm)?;
        let value = loss.total.to_scalar::<f32>()?;
        if !value.is_finite() {
            return Err(ModarError::NonFinite { step, what: "the loss".into(), value: value as f64 });
        }
        let grads = loss.total.backward()?;
        let g = self.vars.iter().map(|var| grads.get(var.as_tensor()).cloned()).collect();
        Ok((value, loss.per_stream, g))
    }

    /// Clips `g` to the global norm, takes the AdamW step and updates the EMA; `b` samples
    /// (the global batch) count towards warmup.
    fn apply(
        &mut self,
        g: Vec<Option<Tensor>>,
        b: usize,
        loss: f32,
        per_stream: BTreeMap<Stream, f32>,
    ) -> Result<StepReport> {
        let started = std::time::Instant::now();
        let (g, loss, per_stream) = match &self.node_reduce {
            Some(r) => dense_mean(&**r, 0, &self.vars, g, loss, per_stream)?,
            None => (g, loss, per_stream),
        };
        // Every node's batch counts towards warmup.
        let b = b * self.nodes;
        let t = self.config().train.clone();
        let step = self.state.step + 1;
        let mut sq = 0f64;
        for gi in g.iter().flatten() {
            sq += adamw::sum_squares(gi)?;
        }
        let grad_norm = sq.sqrt();
        if !grad_norm.is_finite() {
            return Err(ModarError::NonFinite { step, what: "the gradient norm".into(), value: grad_norm });
        }
        let clip = if t.grad_clip > 0.0 && grad_norm > t.grad_clip { t.grad_clip / grad_norm } else { 1.0 };
        let lr = learning_rate(&t, self.state.samples_seen + b as u64);
        self.state.adam_step += 1;
        let n = self.state.adam_step as i32;
        let h = adamw::Hyper {
            beta1: t.beta1,
            beta2: t.beta2,
            eps: t.eps,
            lr,
            scale_m: 1.0 / (1.0 - t.beta1.powi(n)),
            scale_v: 1.0 / (1.0 - t.beta2.powi(n)),
            clip,
        };
        let d = ema_decay(&t, self.state.adam_step - 1);
        for (i, gi) in g.iter().enumerate() {
            // AdamW leaves a variable without a gradient alone; the EMA follows every one.
            if let Some(gi) = gi {
                let wd = if self.decay[i] { t.weight_decay } else { 0.0 };
                adamw::step(&self.vars[i], &mut self.m[i], &mut self.v[i], gi, wd, &h)?;
            }
            if self.keeps_ema {
                adamw::ema(&self.ema_vars[i], &self.vars[i], d)?;
            }
        }
        self.state.step = step;
        self.state.samples_seen += b as u64;
        Ok(StepReport { step, loss, per_stream, grad_norm, lr, optimizer_secs: started.elapsed().as_secs_f64() })
    }

    /// Data-parallel training: this trainer (rank 0) and a replica per device in `devices`
    /// (ranks 1..), each with the same weights and optimizer state. Every step splits the
    /// batch evenly across the ranks, `reduce` averages their gradients, and each rank takes
    /// the identical AdamW step; only rank 0 keeps the EMA (and writes checkpoints), so a
    /// checkpoint is the same as a single-device one.
    pub fn replicate(&mut self, devices: &[Device], reduce: Box<dyn parallel::GradReduce>) -> Result<()> {
        if reduce.local() != devices.len() + 1 {
            return Err(ModarError::Device {
                device: format!("{} replicas", devices.len() + 1),
                reason: format!("the gradient reduction has {} ranks in this process", reduce.local()),
            });
        }
        let here = self.checkpoint()?;
        let label = PathBuf::from("<replica>");
        let mut replicas = Vec::with_capacity(devices.len());
        for dev in devices {
            let mut r = Trainer::resume(&here, None, &label, dev)?;
            r.set_compute_dtype(self.model.compute_dtype());
            r.keeps_ema = false;
            (r.node_rank, r.nodes) = (self.node_rank, self.nodes);
            replicas.push(r);
        }
        self.replicas = replicas;
        self.reduce = Some(reduce);
        Ok(())
    }

    /// Data parallel on this CPU: `ranks` ranks, each on its own thread pool of
    /// `threads_per_rank` threads, computing the gradients of its shard of every batch
    /// with the one set of weights (in one process the ranks share them: no replica, no
    /// second optimizer); their mean takes one AdamW step. On a small model this beats
    /// one rank whose every op is split across the cores: the ops are too short for their
    /// split to pay (measured on the tiny-sim step: 0.39 s on one 2-thread rank, 0.25 s
    /// on two 1-thread ranks; docs/benchmarks.md). Steps equal one rank's on the whole batch (the same noise
    /// draws, the action term over the whole batch's labeled samples) up to float rounding.
    pub fn replicate_on_cpu(&mut self, ranks: usize, threads_per_rank: usize) -> Result<()> {
        if !matches!(self.model.device(), Device::Cpu) {
            return Err(ModarError::Device {
                device: crate::device::describe(self.model.device()),
                reason: "CPU ranks need the model on the CPU".into(),
            });
        }
        // A node of a multi-node run ([`Trainer::join_nodes`] first) splits its share.
        let batch = self.config().train.batch_size / self.nodes;
        if ranks < 2 || !batch.is_multiple_of(ranks) {
            let whose = if self.nodes > 1 { " per node" } else { "" };
            return Err(ModarError::Batch(format!(
                "{ranks} CPU ranks: need at least 2, and batch_size {batch}{whose} must divide by them"
            )));
        }
        if !self.replicas.is_empty() {
            return Err(ModarError::Batch("CPU ranks on a trainer that already has replicas".into()));
        }
        let pools = crate::device::cpu_rank_pools(ranks, threads_per_rank, "rank")?;
        self.rank_pools = pools;
        Ok(())
    }

    /// Makes this trainer node `node_rank` of a run on `nodes` machines (or processes), each
    /// stepping on its own batches. With `reduce` (one rank per node, e.g. a
    /// [`cluster::Cluster`], or NCCL over one GPU per node) each node's step (over its own
    /// replicas or CPU ranks first) is averaged across the nodes before the one AdamW step
    /// every node takes alike; without it the replicas' reduction already spans every
    /// node's GPUs (NCCL). Warmup and the schedule count every node's samples; node 0 alone
    /// keeps the EMA (it writes the checkpoints), and its noise draws are a single-node run's.
    pub fn join_nodes(
        &mut self,
        node_rank: usize,
        nodes: usize,
        reduce: Option<Box<dyn parallel::GradReduce>>,
    ) -> Result<()> {
        if let Some(r) = &reduce
            && (r.world() != nodes || r.local() != 1)
        {
            return Err(ModarError::Batch(format!(
                "{nodes} nodes, but the reduction spans {} ranks ({} of them here)",
                r.world(),
                r.local()
            )));
        }
        if node_rank >= nodes {
            return Err(ModarError::Batch(format!("node rank {node_rank} of {nodes} nodes")));
        }
        (self.node_rank, self.nodes) = (node_rank, nodes);
        for r in &mut self.replicas {
            (r.node_rank, r.nodes) = (node_rank, nodes);
        }
        self.keeps_ema = node_rank == 0;
        self.node_reduce = reduce;
        Ok(())
    }

    /// Nodes of the run ([`Trainer::join_nodes`]; 1 on one machine).
    pub fn nodes(&self) -> usize {
        self.nodes
    }

    /// This machine's node of the run (0 on one machine).
    pub fn node_rank(&self) -> usize {
        self.node_rank
    }

    /// Ranks taking part in each step (1 without replicas or CPU ranks).
    pub fn world(&self) -> usize {
        if self.rank_pools.is_empty() { 1 + self.replicas.len() } else { self.rank_pools.len() }
    }

    /// A step on the CPU ranks of [`Trainer::replicate_on_cpu`]: each rank's pool computes
    /// its shard's gradients against the shared weights, concurrently; their mean (the
    /// action term normalised over the whole batch, as in [`Trainer::step_parallel`]) takes
    /// the one optimizer step.
    fn step_cpu_ranks(&mut self, batch: &Batch, noise: &TrainingNoise) -> Result<StepReport> {
        let world = self.world();
        let Split { b, shard, action_norm } = Split::of(batch, world)?;
        let this = &*self;
        // The rank's work runs on its pool: its ops' parallel loops stay on its threads,
        // and its allocator heap lives as long as the pool.
        let results = crate::device::on_rank_pools(&this.rank_pools, "training", |rank| {
            let part = batch.shard(rank * shard, shard)?.to_device(&Device::Cpu)?;
            let noise = noise.shard(rank * shard, shard, &Device::Cpu)?;
            this.gradients(&part, &noise, Some(action_norm))
        })?;
        let mut loss = 0f32;
        let mut per_stream: BTreeMap<Stream, f32> = BTreeMap::new();
        let mut sum: Vec<Option<Tensor>> = vec![None; self.vars.len()];
        for (l, ps, g) in results {
            loss += l;
            for (s, v) in ps {
                *per_stream.entry(s).or_default() += v;
            }
            for (acc, gi) in sum.iter_mut().zip(g) {
                if let Some(gi) = gi {
                    *acc = Some(match acc.take() {
                        Some(a) => (a + gi)?,
                        None => gi,
                    });
                }
            }
        }
        let k = 1.0 / world as f64;
        let mean =
            sum.into_iter().map(|g| g.map(|g| g.affine(k, 0.0)).transpose()).collect::<candle_core::Result<_>>()?;
        per_stream.values_mut().for_each(|v| *v /= world as f32);
        self.apply(mean, b, loss / world as f32, per_stream)
    }

    fn step_parallel(&mut self, batch: &Batch, noise: &TrainingNoise) -> Result<StepReport> {
        let world = self.world();
        let Split { b, shard, action_norm } = Split::of(batch, world)?;
        let reduce = self.reduce.take().ok_or_else(|| ModarError::Batch("data parallel without a reduction".into()))?;
        let mut replicas = std::mem::take(&mut self.replicas);
        let results: Vec<Result<StepReport>> = {
            let mut ranks: Vec<&mut Trainer> = vec![&mut *self];
            ranks.extend(replicas.iter_mut());
            let reduce = &*reduce;
            std::thread::scope(|scope| {
                let handles: Vec<_> = ranks
                    .into_iter()
                    .enumerate()
                    .map(|(rank, trainer)| {
                        scope.spawn(move || -> Result<StepReport> {
                            let dev = trainer.model.device().clone();
                            let part = batch.shard(rank * shard, shard)?.to_device(&dev)?;
                            let noise = noise.shard(rank * shard, shard, &dev)?;
                            let (loss, per_stream, g) = trainer.gradients(&part, &noise, Some(action_norm))?;
                            let (g, loss, per_stream) = dense_mean(reduce, rank, &trainer.vars, g, loss, per_stream)?;
                            trainer.apply(g, b, loss, per_stream)
                        })
                    })
                    .collect();
                handles
                    .into_iter()
                    .map(|h| h.join().unwrap_or_else(|_| Err(ModarError::Batch("a training rank panicked".into()))))
                    .collect()
            })
        };
        self.replicas = replicas;
        self.reduce = Some(reduce);
        let mut results = results.into_iter();
        let report = results.next().ok_or_else(|| ModarError::Batch("no rank 0".into()))??;
        for r in results {
            r?;
        }
        Ok(report)
    }

    /// The full training checkpoint of the current state.
    pub fn checkpoint(&self) -> Result<Checkpoint> {
        let named = |ts: Vec<Tensor>| -> Result<TensorSet> {
            self.names.iter().cloned().zip(ts).map(|(n, t)| Ok((n, t.copy()?))).collect()
        };
        let weights = named(self.vars.iter().map(|v| v.as_tensor().clone()).collect())?;
        let ema = named(self.ema_vars.iter().map(|v| v.as_tensor().clone()).collect())?;
        let m = named(self.m.clone())?;
        let v = named(self.v.clone())?;
        Ok(Checkpoint {
            config: self.config().clone(),
            stats: self.model.normalizer().stats().cloned(),
            tasks: self.tasks.clone(),
            camera: self.camera.clone(),
            joint_names: self.joint_names.clone(),
            state: self.state.clone(),
            weights,
            ema: Some(ema),
            adam: Some((m, v)),
        })
    }
}

/// Mean loss of `model` over `batches` with noise fixed by `seed` (the same draws at every
/// validation, so numbers are comparable across steps).
pub fn evaluate(model: &Wam, batches: &[Batch], seed: u64) -> Result<(f32, BTreeMap<Stream, f32>)> {
    let frozen = model.inference()?;
    let mut total = 0f32;
    let mut per_stream: BTreeMap<Stream, f32> = BTreeMap::new();
    for (k, batch) in batches.iter().enumerate() {
        let mut rng = step_rng(seed ^ 0x7661_6c00, k as u64);
        let mut noise = TrainingNoise::sample(model.config(), batch.batch_size()?, &mut rng, model.device())?;
        // Validation measures the model on clean inputs, as it is used: no proprio
        // augmentation (drawn last, so the other draws are those of a run without it).
        noise.proprio = None;
        let loss = training_loss(&frozen, &batch.to_device(model.device())?, &noise)?;
        total += loss.total.to_scalar::<f32>()?;
        for (s, v) in loss.per_stream {
            *per_stream.entry(s).or_default() += v;
        }
    }
    let n = batches.len().max(1) as f32;
    per_stream.values_mut().for_each(|v| *v /= n);
    Ok((total / n, per_stream))
}

/// Splits episodes into training and validation sets: of each task with two or more
/// episodes, the last `ceil(fraction * n)` (at least 1, at most n - 1) by file name are
/// held out.
pub fn split_validation(entries: Vec<EpisodeEntry>, fraction: f64) -> (Vec<EpisodeEntry>, Vec<EpisodeEntry>) {
    if fraction <= 0.0 {
        return (entries, Vec::new());
    }
    let mut by_task: BTreeMap<String, Vec<EpisodeEntry>> = BTreeMap::new();
    for e in entries {
        by_task.entry(e.task.clone()).or_default().push(e);
    }
    let (mut train, mut val) = (Vec::new(), Vec::new());
    for (_, mut eps) in by_task {
        eps.sort_by(|a, b| a.path.cmp(&b.path));
        let n = eps.len();
        let k = if n < 2 { 0 } else { ((fraction * n as f64).ceil() as usize).clamp(1, n - 1) };
        val.extend(eps.split_off(n - k));
        train.extend(eps);
    }
    train.sort_by(|a, b| a.path.cmp(&b.path));
    val.sort_by(|a, b| a.path.cmp(&b.path));
    (train, val)
}

/// Paths of a run folder.
#[derive(Debug, Clone)]
pub struct RunDir {
    pub root: PathBuf,
}

impl RunDir {
    pub fn new(root: &Path) -> Self {
        Self { root: root.to_path_buf() }
    }
    pub fn checkpoints(&self) -> PathBuf {
        self.root.join("checkpoints")
    }
    pub fn metrics(&self) -> PathBuf {
        self.root.join("metrics.jsonl")
    }
    pub fn best(&self) -> PathBuf {
        self.checkpoints().join("best.safetensors")
    }
    /// The file of the periodic checkpoint at `step`.
    pub fn at_step(&self, step: u64) -> PathBuf {
        self.checkpoints().join(format!("step-{step:08}.safetensors"))
    }

    /// Periodic checkpoints on disk, oldest first, as (step, path); temp files are ignored.
    pub fn periodic(&self) -> Result<Vec<(u64, PathBuf)>> {
        let dir = self.checkpoints();
        let mut out = Vec::new();
        let entries = match std::fs::read_dir(&dir) {
            Ok(e) => e,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(out),
            Err(e) => return Err(ModarError::Checkpoint { path: dir, reason: e.to_string() }),
        };
        for entry in entries {
            let p = entry.map_err(|e| ModarError::Checkpoint { path: dir.clone(), reason: e.to_string() })?.path();
            let name = p.file_name().and_then(|n| n.to_str()).unwrap_or_default();
            let step = name.strip_prefix("step-").and_then(|r| r.strip_suffix(".safetensors"));
            if let Some(Ok(step)) = step.map(str::parse::<u64>) {
                out.push((step, p));
            }
        }
        out.sort();
        Ok(out)
    }

    /// The newest periodic checkpoint.
    pub fn latest(&self) -> Result<Option<PathBuf>> {
        Ok(self.periodic()?.pop().map(|(_, p)| p))
    }

    /// Removes temp files a killed run left behind.
    pub fn remove_partials(&self) -> Result<usize> {
        let dir = self.checkpoints();
        let mut n = 0;
        if let Ok(entries) = std::fs::read_dir(&dir) {
            for entry in entries.flatten() {
                let p = entry.path();
                if p.extension().is_some_and(|e| e == "tmp") {
                    std::fs::remove_file(&p)
                        .map_err(|e| ModarError::Checkpoint { path: p.clone(), reason: e.to_string() })?;
                    n += 1;
                }
            }
        }
        Ok(n)
    }

    /// Deletes periodic checkpoints beyond the newest `keep`, except those at a multiple
    /// of `keep_every` steps (0: no exception).
    pub fn prune(&self, keep: usize, keep_every: u64) -> Result<()> {
        let milestone = |step: u64| keep_every > 0 && step.is_multiple_of(keep_every);
        let all: Vec<_> = self.periodic()?.into_iter().filter(|(s, _)| !milestone(*s)).collect();
        for (_, p) in all.iter().take(all.len().saturating_sub(keep)) {
            std::fs::remove_file(p).map_err(|e| ModarError::Checkpoint { path: p.clone(), reason: e.to_string() })?;
        }
        Ok(())
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn warmup_is_linear_then_constant_and_ema_ramps() {
        let t = TrainConfig { lr: 1e-3, warmup_samples: 100, ..TrainConfig::default() };
        assert_eq!(learning_rate(&t, 0), 0.0);
        assert!((learning_rate(&t, 50) - 5e-4).abs() < 1e-12);
        assert_eq!(learning_rate(&t, 100), 1e-3);
        assert_eq!(learning_rate(&t, 10_000), 1e-3);
        assert!((ema_decay(&t, 0) - 0.1).abs() < 1e-12);
        assert_eq!(ema_decay(&t, 1_000_000), 0.999);
        assert_eq!(ema_decay(&TrainConfig { ema_warmup: false, ..t }, 0), 0.999);
    }

    #[test]
    fn the_decay_anneals_linearly_to_zero_after_its_start() {
        let t = TrainConfig {
            lr: 1e-3,
            warmup_samples: 100,
            decay_start_samples: 1_000,
            decay_samples: 400,
            ..TrainConfig::default()
        };
        assert!((learning_rate(&t, 50) - 5e-4).abs() < 1e-12, "the warmup is unchanged");
        assert_eq!(learning_rate(&t, 1_000), 1e-3);
        assert!((learning_rate(&t, 1_100) - 7.5e-4).abs() < 1e-12);
        assert!((learning_rate(&t, 1_300) - 2.5e-4).abs() < 1e-12);
        assert_eq!(learning_rate(&t, 1_400), 0.0);
        assert_eq!(learning_rate(&t, 5_000), 0.0);
        // Without decay_samples the start does nothing: the paper's constant rate.
        assert_eq!(learning_rate(&TrainConfig { decay_samples: 0, ..t }, 5_000), 1e-3);
    }

    #[test]
    fn pruning_keeps_the_newest_and_every_milestone() {
        let root = std::env::temp_dir().join(format!("modar-prune-{}", std::process::id()));
        let run = RunDir::new(&root);
        std::fs::create_dir_all(run.checkpoints()).unwrap();
        let steps = [500, 1000, 1337, 1800, 2000, 2400, 2900, 3100];
        for s in steps {
            std::fs::write(run.at_step(s), b"x").unwrap();
        }
        std::fs::write(run.best(), b"x").unwrap();
        let left = |run: &RunDir| run.periodic().unwrap().into_iter().map(|(s, _)| s).collect::<Vec<_>>();
        // Milestones every 1,000 steps survive; of the others the newest 2 stay.
        run.prune(2, 1000).unwrap();
        assert_eq!(left(&run), [1000, 2000, 2900, 3100]);
        // Without milestones only the newest 2 stay; best.safetensors is never touched.
        run.prune(2, 0).unwrap();
        assert_eq!(left(&run), [2900, 3100]);
        assert!(run.best().is_file());
        std::fs::remove_dir_all(&root).unwrap();
    }

    #[test]
    fn the_common_camera_is_the_one_every_episode_shares() {
        let cam = |f: f64| Some(crate::data::episode::CameraInfo::centred(56, 56, f));
        let with = |c: Option<crate::data::episode::CameraInfo>| EpisodeEntry { camera: c, ..entry("lift", 0) };
        assert_eq!(common_camera(&[with(cam(50.0)), with(cam(50.0))]), cam(50.0));
        assert_eq!(common_camera(&[with(cam(50.0)), with(cam(60.0))]), None, "mixed cameras");
        assert_eq!(common_camera(&[with(cam(50.0)), with(None)]), None);
        assert_eq!(common_camera(&[]), None);
    }

    fn entry(task: &str, i: usize) -> EpisodeEntry {
        EpisodeEntry {
            path: PathBuf::from(format!("{task}-{i:03}.mcap")),
            task: task.into(),
            labeled: true,
            frames: 10,
            camera: None,
            joint_names: Vec::new(),
        }
    }

    #[test]
    fn validation_split_holds_out_episodes_of_every_task_and_keeps_training_data() {
        let mut entries: Vec<EpisodeEntry> = (0..10).map(|i| entry("lift", i)).collect();
        entries.extend((0..3).map(|i| entry("stack", i)));
        entries.push(entry("press", 0));
        let (train, val) = split_validation(entries, 0.1);
        let names = |v: &[EpisodeEntry]| v.iter().map(|e| e.path.display().to_string()).collect::<Vec<_>>();
        assert_eq!(names(&val), ["lift-009.mcap", "stack-002.mcap"]);
        assert_eq!(train.len(), 12);
        assert!(train.iter().any(|e| e.task == "press"));
        let (train, val) = split_validation(train, 0.0);
        assert_eq!((train.len(), val.len()), (12, 0));
    }
}
