//! The world-action model (WAM): embeddings, shared DiT trunk, per-stream experts and heads
//! (the paper's §3.2 "Shared world-action backbone": shared blocks attend across every
//! causally available token, a small expert stack per stream attends within its stream,
//! then a linear head; proprio, task and each stream's flow time condition through adaLN).
//!
//! The model knows nothing about formulations: callers hand it embedded segments, the
//! per-segment condition, RoPE tables and a mask (see [`crate::train::objective`] for
//! training and [`crate::sampling`] for inference).

pub mod cache;
pub mod sequence;
pub mod tokens;

mod batch;
mod normalize;
mod stats;

pub use batch::Batch;
pub use normalize::{MIN_STD, Normalizer};
pub use stats::{Moments, NormStats, STATS_VERSION};

use std::collections::BTreeMap;

use candle_core::{DType, Device, Tensor};
use candle_nn::Init;

use self::cache::KvCache;
use crate::config::{Config, ModelConfig};
use crate::error::{ModarError, Result};
use crate::nn::layers::{Block, FinalLayer, Linear, SegmentCond, TimestepEmbedder, linear};
use crate::nn::params::Params;
use crate::nn::rope::{Position, RopeTables};
use crate::stream::{Modality, Stream};

/// The current observation of a batch, in modality space.
#[derive(Debug, Clone)]
pub struct Observation {
    /// Current frames of the configured observation modalities:
    /// rgb `[B,3,H,W]`, depth `[B,1,H,W]`, dino `[B,C,rows,cols]`.
    pub frames: BTreeMap<Modality, Tensor>,
    /// Proprioception `[B, proprio_dim]` (ignored where `has_proprio` is 0).
    pub proprio: Tensor,
    /// 1.0 where the sample has proprio, 0.0 where the learned null embedding is used. `[B]`
    pub has_proprio: Tensor,
    /// Task labels `[B]` (u32).
    pub task: Tensor,
}

impl Observation {
    pub fn batch_size(&self) -> Result<usize> {
        Ok(self.proprio.dim(0)?)
    }

    /// The same observation on `device` (a no-op where it already is).
    pub fn to_device(&self, device: &candle_core::Device) -> Result<Self> {
        self.map(|t| t.to_device(device))
    }

    /// Every sample of the batch repeated `k` times in a row (sample 0 k times, then
    /// sample 1, ...): one observation sampled with `k` independent noises in one pass.
    pub fn repeat_each(&self, k: usize) -> Result<Self> {
        if k == 0 {
            return Err(crate::ModarError::config("sampling.action_samples", "must be at least 1"));
        }
        self.map(|t| {
            let mut times = vec![1; t.rank() + 1];
            times[1] = k;
            let mut shape = t.dims().to_vec();
            shape[0] *= k;
            t.unsqueeze(1)?.repeat(times)?.reshape(shape)
        })
    }

    /// Rows `start..start + len` of the batch (as [`crate::Batch::shard`]).
    pub fn shard(&self, start: usize, len: usize) -> Result<Self> {
        self.map(|t| t.narrow(0, start, len))
    }

    /// `f` applied to every tensor of the observation.
    pub(crate) fn map(&self, f: impl Fn(&Tensor) -> candle_core::Result<Tensor>) -> Result<Self> {
        let mut frames = BTreeMap::new();
        for (m, t) in &self.frames {
            frames.insert(*m, f(t)?);
        }
        Ok(Self { frames, proprio: f(&self.proprio)?, has_proprio: f(&self.has_proprio)?, task: f(&self.task)? })
    }
}

/// A per-stream expert stack and its output head.
#[derive(Debug, Clone)]
struct Expert {
    in_proj: Option<Linear>,
    blocks: Vec<Block>,
    head: FinalLayer,
}

/// The ModAR network. Build with [`Wam::new`]; trainable variables live in [`Wam::params`].
#[derive(Debug, Clone)]
pub struct Wam {
    cfg: Config,
    params: Params,
    device: Device,
    input: BTreeMap<Stream, Linear>,
    modality_emb: BTreeMap<Stream, Tensor>,
    track_query: Option<(Linear, Tensor)>,
    timestep: TimestepEmbedder,
    proprio: Linear,
    null_proprio: Tensor,
    task: Tensor,
    trunk: Vec<Block>,
    experts: BTreeMap<Stream, Expert>,
    rope_obs: RopeTables,
    rope_stream: BTreeMap<Stream, RopeTables>,
    norm: Normalizer,
    /// The dtype of the trunk's and experts' activations (F32, or BF16 for mixed
    /// precision); weights, inputs and predictions stay f32.
    compute: DType,
}

fn grid_positions(cfg: &ModelConfig, time: f32) -> Vec<Position> {
    let mut out = Vec::with_capacity(cfg.patches());
    for r in 0..cfg.grid_rows() {
        for c in 0..cfg.grid_cols() {
            out.push([time, r as f32, c as f32]);
        }
    }
    out
}

impl Wam {
    /// Builds the network for `cfg` with weights drawn deterministically from `seed`.
    pub fn new(cfg: &Config, seed: u64, device: &Device) -> Result<Self> {
        let norm = Normalizer::new(&cfg.model, None, device)?;
        Self::build(cfg, Params::new(seed), norm, device)
    }

    /// Uses normalisation statistics of the training data (see [`crate::model::normalize`]).
    pub fn set_stats(&mut self, stats: Option<&NormStats>) -> Result<()> {
        self.norm = Normalizer::new(&self.cfg.model, stats, &self.device)?;
        Ok(())
    }

    /// The map between modality space and the network's token space.
    pub fn normalizer(&self) -> &Normalizer {
        &self.norm
    }

    /// The same network over detached weights, for sampling: no autograd graph is
    /// recorded and layers use candle's fused (forward-only) kernels.
    pub fn inference(&self) -> Result<Self> {
        Ok(Self::build(&self.cfg, self.params.frozen(), self.norm.clone(), &self.device)?
            .with_compute_dtype(self.compute))
    }

    /// Mixed precision: activations in `dtype` (BF16 puts the GEMMs and attention in bf16
    /// on a GPU's tensor cores) over the same f32 weights, f32 layer-norm statistics, and
    /// predictions returned in f32, so the loss and the Euler state stay f32.
    pub fn with_compute_dtype(mut self, dtype: DType) -> Self {
        self.compute = dtype;
        self
    }

    pub fn set_compute_dtype(&mut self, dtype: DType) {
        self.compute = dtype;
    }

    pub fn compute_dtype(&self) -> DType {
        self.compute
    }

    fn build(cfg: &Config, params: Params, norm: Normalizer, device: &Device) -> Result<Self> {
        cfg.validate()?;
        let vb = params.var_builder(device);
        let m = &cfg.model;
        let width = m.width;
        let streams = cfg.streams();
        let mut embedded: Vec<Stream> = m.observation.iter().map(|&o| Stream::Modality(o)).collect();
        for s in &streams {
            if !embedded.contains(s) {
                embedded.push(*s);
            }
        }
        let mut input = BTreeMap::new();
        let mut modality_emb = BTreeMap::new();
        for s in &embedded {
            input.insert(*s, linear(m.token_dim(*s), width, vb.pp("embed.input").pp(s.name()))?);
            modality_emb.insert(
                *s,
                vb.pp("embed.modality").get_with_hints(width, s.name(), Init::Randn { mean: 0.0, stdev: 0.02 })?,
            );
        }
        let track_query = if streams.contains(&Stream::Modality(Modality::Tracks)) {
            let grid: Vec<f32> = tokens::track_query_grid(m).into_iter().flatten().collect();
            let grid = Tensor::from_vec(grid, (m.patches(), 2), device)?;
            Some((linear(2, width, vb.pp("embed.track_query"))?, grid))
        } else {
            None
        };
        let emb_init = Init::Randn { mean: 0.0, stdev: 0.02 };
        let cond = vb.pp("cond");
        let timestep = TimestepEmbedder::new(width, cond.pp("timestep"))?;
        let proprio = linear(m.proprio_dim, width, cond.pp("proprio"))?;
        let null_proprio = cond.get_with_hints(width, "null_proprio", emb_init)?;
        let task = cond.get_with_hints((m.n_tasks, width), "task", emb_init)?;
        let trunk = (0..m.depth)
            .map(|i| Block::new(width, m.heads, width, m.mlp_ratio, vb.pp("trunk").pp(i)))
            .collect::<Result<Vec<_>>>()?;
        let mut experts = BTreeMap::new();
        let head_dim = m.head_dim();
        for s in &streams {
            let e = m.experts.get(*s);
            let evb = vb.pp("experts").pp(s.name());
            let in_proj = if e.width == width { None } else { Some(linear(width, e.width, evb.pp("in"))?) };
            let blocks = (0..e.blocks)
                .map(|i| Block::new(e.width, e.width / head_dim, width, m.mlp_ratio, evb.pp("blocks").pp(i)))
                .collect::<Result<Vec<_>>>()?;
            let head = FinalLayer::new(e.width, width, m.token_dim(*s), vb.pp("heads").pp(s.name()))?;
            experts.insert(*s, Expert { in_proj, blocks, head });
        }
        let rope = |pos: &[Position]| RopeTables::new(pos, m.rope_split, m.rope_theta, device);
        let mut obs_pos = Vec::new();
        for _ in 0..m.observation.len() + usize::from(track_query.is_some()) {
            obs_pos.extend(grid_positions(m, 0.0));
        }
        let rope_obs = rope(&obs_pos)?;
        let mut rope_stream = BTreeMap::new();
        for s in &streams {
            let pos: Vec<Position> = match s {
                Stream::Actions => (0..m.horizon).map(|h| [h as f32, 0.0, 0.0]).collect(),
                Stream::Modality(_) => m.future_times.iter().flat_map(|&t| grid_positions(m, t as f32)).collect(),
            };
            rope_stream.insert(*s, rope(&pos)?);
        }
        Ok(Self {
            cfg: cfg.clone(),
            params,
            device: device.clone(),
            input,
            modality_emb,
            track_query,
            timestep,
            proprio,
            null_proprio,
            task,
            trunk,
            experts,
            rope_obs,
            rope_stream,
            norm,
            compute: DType::F32,
        })
    }

    pub fn config(&self) -> &Config {
        &self.cfg
    }
    pub fn params(&self) -> &Params {
        &self.params
    }
    pub fn device(&self) -> &Device {
        &self.device
    }
    /// RoPE tables of the observation tokens.
    pub fn rope_observation(&self) -> &RopeTables {
        &self.rope_obs
    }
    /// RoPE tables of one copy of `stream`.
    pub fn rope_stream(&self, stream: Stream) -> Result<&RopeTables> {
        self.rope_stream.get(&stream).ok_or_else(|| self.no_stream(stream))
    }

    fn no_stream(&self, stream: Stream) -> ModarError {
        ModarError::Batch(format!("this model has no `{stream}` stream (streams: {})", self.stream_names()))
    }

    fn stream_names(&self) -> String {
        self.cfg.streams().iter().map(|s| s.name()).collect::<Vec<_>>().join(", ")
    }

    /// Number of observation tokens.
    pub fn observation_tokens(&self) -> usize {
        self.rope_obs.cos.dims()[0]
    }

    /// Condition shared by all segments of a sample: proprio (or the null embedding) + task. `[B, D]`
    pub fn base_condition(&self, obs: &Observation) -> Result<Tensor> {
        self.base_condition_noised(obs, None)
    }

    /// [`Wam::base_condition`] with `noise` `[B, proprio_dim]` added to the normalized
    /// proprio (the training augmentation `train.proprio_noise`).
    pub fn base_condition_noised(&self, obs: &Observation, noise: Option<&Tensor>) -> Result<Tensor> {
        let b = obs.batch_size()?;
        let m = &self.cfg.model;
        if obs.proprio.dims() != [b, m.proprio_dim] {
            return Err(ModarError::Shape {
                name: "proprio".into(),
                got: obs.proprio.dims().to_vec(),
                expected: format!("[batch, {}]", m.proprio_dim),
            });
        }
        let has = obs.has_proprio.to_dtype(DType::F32)?.reshape((b, 1))?;
        let mut normalized = self.norm.normalize_proprio(&obs.proprio)?;
        if let Some(n) = noise {
            normalized = (normalized + n)?;
        }
        let q = self.proprio.forward(&normalized)?;
        let null = self.null_proprio.unsqueeze(0)?;
        let proprio = (q.broadcast_mul(&has)? + null.broadcast_mul(&(1.0 - &has)?)?)?;
        let task = obs.task.to_dtype(DType::U32)?;
        let max = task.max_all()?.to_scalar::<u32>()?;
        if max as usize >= m.n_tasks {
            return Err(ModarError::Batch(format!("task id {max} but the model has {} tasks", m.n_tasks)));
        }
        Ok((proprio + self.task.index_select(&task, 0)?)?)
    }

    /// SiLU(base + t_emb(tau)) for each segment: base `[B, D]`, taus `[B, S]` -> `[B, S, D]`.
    pub fn condition(&self, base: &Tensor, taus: &Tensor) -> Result<Tensor> {
        Ok(base.unsqueeze(1)?.broadcast_add(&self.timestep.forward(taus)?)?.silu()?.to_dtype(self.compute)?)
    }

    /// Input projection + modality embedding: `[B, L, token_dim]` -> `[B, L, D]`.
    pub fn embed(&self, stream: Stream, tokens: &Tensor) -> Result<Tensor> {
        let lin = self.input.get(&stream).ok_or_else(|| self.no_stream(stream))?;
        let want = self.cfg.model.token_dim(stream);
        if tokens.rank() != 3 || tokens.dim(2)? != want {
            return Err(ModarError::Shape {
                name: format!("{stream} tokens"),
                got: tokens.dims().to_vec(),
                expected: format!("[batch, tokens, {want}]"),
            });
        }
        let x = lin.forward(&tokens.to_dtype(self.compute)?)?;
        Ok(x.broadcast_add(&self.modality_emb[&stream].to_dtype(self.compute)?)?)
    }

    /// Embeds the current observation: `[B, observation_tokens, D]`.
    pub fn embed_observation(&self, obs: &Observation) -> Result<Tensor> {
        let b = obs.batch_size()?;
        let m = &self.cfg.model;
        let mut parts = Vec::new();
        for &modality in &m.observation {
            let frame = obs.frames.get(&modality).ok_or_else(|| {
                ModarError::Batch(format!(
                    "observation `{modality}` is missing (the model observes {:?})",
                    m.observation
                ))
            })?;
            let frames = frame.unsqueeze(1)?;
            tokens::check_frames(m, modality, &format!("observation.{modality}"), &frames, 1)?;
            if frames.dim(0)? != b {
                return Err(ModarError::Batch(format!(
                    "observation.{modality} has batch {} but proprio has {b}",
                    frames.dim(0)?
                )));
            }
            let s = Stream::Modality(modality);
            parts.push(self.embed(s, &self.norm.normalize(s, &tokens::to_tokens(m, modality, &frames)?)?)?);
        }
        if let Some((lin, grid)) = &self.track_query {
            let emb = self.modality_emb[&Stream::Modality(Modality::Tracks)].to_dtype(self.compute)?;
            let q = lin.forward(&grid.to_dtype(self.compute)?)?.broadcast_add(&emb)?;
            parts.push(q.unsqueeze(0)?.repeat((b, 1, 1))?);
        }
        Ok(Tensor::cat(&parts, 1)?)
    }

    /// Runs the shared trunk over `x` `[B, N, D]`.
    pub fn run_trunk(
        &self,
        x: &Tensor,
        cond: &SegmentCond,
        rope: &RopeTables,
        mask: Option<&Tensor>,
    ) -> Result<Tensor> {
        let mut h = x.clone();
        for block in &self.trunk {
            h = block.forward(&h, cond, rope, mask)?;
        }
        Ok(h)
    }

    /// Runs the trunk over new tokens `x` `[B, N, D]` that attend to the cached prefix
    /// as well as to themselves (`mask` is `[N, cache.len() + N]`). Returns the trunk
    /// output and each layer's post-RoPE keys/values of `x` (to extend the cache with).
    /// With `weights`, pushes each layer's head-averaged attention probabilities.
    pub fn run_trunk_cached(
        &self,
        x: &Tensor,
        cond: &SegmentCond,
        rope: &RopeTables,
        mask: Option<&Tensor>,
        cache: &KvCache,
        mut weights: Option<&mut Vec<Tensor>>,
    ) -> Result<(Tensor, Vec<(Tensor, Tensor)>)> {
        let mut h = x.clone();
        let mut kv = Vec::with_capacity(self.trunk.len());
        for (i, block) in self.trunk.iter().enumerate() {
            let prefix = cache.layer(i);
            let (out, k, v) = block.forward_with_prefix(&h, cond, rope, mask, prefix, weights.as_deref_mut())?;
            h = out;
            kv.push((k, v));
        }
        Ok((h, kv))
    }

    /// Runs `stream`'s expert stack and head on its trunk output `h` `[B, L, D]`;
    /// `silu_c` `[B, 1, D]` is the stream's condition. Returns the clean prediction
    /// in token space `[B, L, token_dim]`.
    pub fn run_expert(&self, stream: Stream, h: &Tensor, silu_c: &Tensor) -> Result<Tensor> {
        let e = self.experts.get(&stream).ok_or_else(|| self.no_stream(stream))?;
        let rope = self.rope_stream(stream)?;
        let cond = SegmentCond { silu_c: silu_c.clone(), segments: None };
        let mut x = match &e.in_proj {
            Some(p) => p.forward(h)?,
            None => h.clone(),
        };
        for block in &e.blocks {
            x = block.forward(&x, &cond, rope, None)?;
        }
        Ok(e.head.forward(&x, &cond)?.to_dtype(DType::F32)?)
    }

    /// Trainable parameters grouped by part (for `modar info` and the docs).
    pub fn parameter_breakdown(&self) -> Vec<(String, usize)> {
        let p = &self.params;
        let mut out = vec![("trunk".to_string(), p.count_prefix("trunk."))];
        for s in self.cfg.streams() {
            out.push((format!("expert {s}"), p.count_prefix(&format!("experts.{s}."))));
            out.push((format!("head {s}"), p.count_prefix(&format!("heads.{s}."))));
        }
        out.push(("input projections".into(), p.count_prefix("embed.input.") + p.count_prefix("embed.track_query.")));
        out.push((
            "modality/timestep/proprio/task embeddings".into(),
            p.count_prefix("embed.modality.") + p.count_prefix("cond."),
        ));
        out
    }
}
