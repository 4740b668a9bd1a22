//! Step-by-step sampling, the paper's §3.2 "Inference": each formulation's plan of phases
//! (ModAR: one modality at a time in the generation order, then actions), Euler
//! integration of the flow from tau = 0 to 1 with v = (x_hat - x_tau) / (1 - tau), each
//! finished stream re-embedded as context (clean, or re-noised to `context_tau` as the
//! training's context copies are), and the observer seam.
//!
//! With the KV cache (the default) the observation and every finished stream run through
//! the trunk once and each step computes only the phase's own tokens; without it the
//! whole prefix is recomputed at every step (the reference the cache is tested against).

use std::collections::BTreeMap;

use candle_core::Tensor;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

use crate::error::{ModarError, Result};
use crate::formulation::Role;
use crate::model::cache::KvCache;
use crate::model::sequence::{Segment, Sequence, attention_mask};
use crate::model::tokens;
use crate::model::{Observation, Wam};
use crate::nn::rope::RopeTables;
use crate::stream::{Modality, Stream};

mod observer;

pub use observer::{AttentionEvent, DenoiseObserver, DenoiseStep, KeyGroup, NoObserver, StreamAttention};

/// Sampling settings.
#[derive(Debug, Clone, Copy)]
pub struct SampleOptions {
    pub steps_per_stream: usize,
    /// Seed of the initial noise.
    pub seed: u64,
    /// Flow time a finished stream is re-embedded at as context: 1 = clean; below 1 its
    /// tokens are mixed with fresh Gaussian noise, `tau * x + (1 - tau) * eps`, the
    /// interpolation the training's context copies use (context noise at inference). The
    /// noise comes from its own generator (seeded from `seed`), so the initial noise of
    /// every stream is the same whatever `context_tau` is.
    pub context_tau: f64,
    /// Cache the trunk's keys and values of the observation and finished streams
    /// (false recomputes the whole prefix at every step; same result, slower).
    pub kv_cache: bool,
}

impl SampleOptions {
    /// The model config's sampling defaults with `seed`, KV cache on.
    pub fn from_config(model: &Wam, seed: u64) -> Self {
        let s = &model.config().sampling;
        Self { steps_per_stream: s.steps_per_stream, seed, context_tau: s.context_tau, kv_cache: true }
    }
}

/// Reduces `k` sampled action chunks `[k, T, D]` to the one executed, `[T, D]`: their
/// elementwise mean, or the medoid (the chunk whose summed Euclidean distance to the
/// others is least; the first of equals). `k` = 1 gives that chunk back unchanged.
pub fn action_consensus(chunks: &Tensor, how: crate::config::ActionConsensus) -> Result<Tensor> {
    let k = chunks.dim(0)?;
    if k == 0 {
        return Err(ModarError::config("sampling.action_samples", "must be at least 1"));
    }
    Ok(match how {
        crate::config::ActionConsensus::Mean => chunks.mean(0)?,
        crate::config::ActionConsensus::Medoid => {
            let flat = chunks.flatten_from(1)?.to_dtype(candle_core::DType::F64)?;
            // [k, k] pairwise distances, summed per chunk
            let diff = flat.unsqueeze(1)?.broadcast_sub(&flat.unsqueeze(0)?)?;
            let total: Vec<f64> = diff.sqr()?.sum(2)?.sqrt()?.sum(1)?.to_vec1()?;
            let best = (0..k).fold(0, |b, i| if total[i] < total[b] { i } else { b });
            chunks.get(best)?
        }
    })
}

/// The result of one inference.
#[derive(Debug, Clone)]
pub struct Sample {
    /// Final sample of every stream, modality space.
    pub streams: BTreeMap<Stream, Tensor>,
    /// Network evaluations (trunk passes over a phase's tokens).
    pub evaluations: usize,
}

/// Mixed into the seed of the context-noise generator, so it is not the initial noise's.
const CONTEXT_NOISE_STREAM: u64 = 0x6374_785f_6e6f_6973;

fn names(modalities: &[Modality]) -> String {
    modalities.iter().map(|m| m.to_string()).collect::<Vec<_>>().join(", ")
}

/// The random draws of one inference, for a batch of `full` rows of which this call
/// computes `rows`: the initial noise of every phase (`noise`) and the context noise
/// (`context`). Each draw is made for all `full` rows and narrowed to `rows`, so a batch
/// split across ranks ([`SampleRanks`]) draws, row for row, what the whole batch would.
struct Draws {
    noise: ChaCha8Rng,
    context: ChaCha8Rng,
    full: usize,
    rows: std::ops::Range<usize>,
}

impl Draws {
    fn new(seed: u64, full: usize, rows: std::ops::Range<usize>) -> Self {
        Self {
            noise: ChaCha8Rng::seed_from_u64(seed),
            context: ChaCha8Rng::seed_from_u64(seed ^ CONTEXT_NOISE_STREAM),
            full,
            rows,
        }
    }

    /// `per_row` standard normals for each of the batch's `full` rows from `rng`, of which
    /// those of `rows`.
    fn gaussian(rng: &mut ChaCha8Rng, full: usize, rows: &std::ops::Range<usize>, per_row: usize) -> Vec<f32> {
        let all: Vec<f32> = (0..full * per_row).map(|_| StandardNormal.sample(rng)).collect();
        if rows.len() == full {
            return all;
        }
        all[rows.start * per_row..rows.end * per_row].to_vec()
    }

    /// A phase's initial noise for one stream, `[rows, tokens, dim]`.
    fn initial(&mut self, tokens: usize, dim: usize, device: &candle_core::Device) -> Result<Tensor> {
        let v = Self::gaussian(&mut self.noise, self.full, &self.rows, tokens * dim);
        Ok(Tensor::from_vec(v, (self.rows.len(), tokens, dim), device)?)
    }

    /// A finished stream's tokens `x` (`[rows, ..]`) as context at flow time `tau`:
    /// unchanged at 1, else interpolated towards fresh noise (the training's context copies).
    fn context(&mut self, x: &Tensor, tau: f64) -> Result<Tensor> {
        if tau >= 1.0 {
            return Ok(x.clone());
        }
        let per_row = x.elem_count() / self.rows.len().max(1);
        let eps = Self::gaussian(&mut self.context, self.full, &self.rows, per_row);
        let eps = Tensor::from_vec(eps, x.shape(), x.device())?;
        Ok(((x * tau)? + (eps * (1.0 - tau))?)?)
    }
}

/// CPU ranks for inference: one single-threaded (or `threads_per_rank`) pool per rank; a
/// batch of `b` rows runs as up to `ranks` shards of about `b / ranks` rows side by side
/// ([`sample_split`]), each with its own KV cache, against the one model. Why: at the
/// tiny-sim shape an op lasts tens of microseconds and splitting each across the cores
/// costs a hand-off and a barrier per op, while the shards need none until the end (the
/// training step's CPU ranks, docs/architecture.md). The process must run candle's
/// elementwise ops on the calling thread (`CANDLE_NUM_THREADS=1`), or the shards wait on
/// each other in its one pool.
pub struct SampleRanks {
    pools: Vec<rayon::ThreadPool>,
}

impl std::fmt::Debug for SampleRanks {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "SampleRanks({})", self.pools.len())
    }
}

impl SampleRanks {
    pub fn new(ranks: usize, threads_per_rank: usize) -> Result<Self> {
        if ranks == 0 {
            return Err(ModarError::config("--cpu-ranks", "must be at least 1"));
        }
        Ok(Self { pools: crate::device::cpu_rank_pools(ranks, threads_per_rank, "sample")? })
    }

    pub fn len(&self) -> usize {
        self.pools.len()
    }

    pub fn is_empty(&self) -> bool {
        self.pools.is_empty()
    }
}

/// Converts a stream's network-space tokens to modality space (physical units).
pub fn untokenize(model: &Wam, stream: Stream, x: &Tensor) -> Result<Tensor> {
    let x = model.normalizer().denormalize(stream, x)?;
    match stream {
        Stream::Modality(m) => tokens::from_tokens(&model.config().model, m, &x),
        Stream::Actions => Ok(x),
    }
}

/// A segment kept before the phase being denoised.
struct PrefixSegment {
    role: Role,
    tokens: Tensor,
    tau: Tensor,
    stream: Option<Stream>,
}

/// What earlier tokens the phase attends to: cached keys/values, or segments recomputed
/// at every step.
struct Prefix {
    cache: Option<KvCache>,
    segments: Vec<PrefixSegment>,
}

fn rope_of(model: &Wam, stream: Option<Stream>) -> Result<&RopeTables> {
    match stream {
        Some(s) => model.rope_stream(s),
        None => Ok(model.rope_observation()),
    }
}

impl Prefix {
    fn new(kv_cache: bool) -> Self {
        Self { cache: kv_cache.then(KvCache::new), segments: Vec::new() }
    }

    /// Adds a finished segment: cached models run it through the trunk once now.
    fn push(&mut self, model: &Wam, base: &Tensor, seg: PrefixSegment) -> Result<()> {
        if let Some(cache) = &mut self.cache {
            let cfg = model.config();
            let (f, order) = (cfg.objective.formulation, cfg.modalities());
            let rope = rope_of(model, seg.stream)?;
            let one = [Segment { role: seg.role, tokens: seg.tokens.clone(), tau: seg.tau.clone(), rope }];
            let seq = Sequence::assemble(model, base, &one, f, &order)?;
            let q = [(seg.role, seg.tokens.dim(1)?)];
            let keys: Vec<(Role, usize)> = cache.segments().iter().copied().chain(q).collect();
            let mask = attention_mask(model, f, &order, &q, &keys)?;
            let (_, kv) = model.run_trunk_cached(&seq.x, &seq.cond, &seq.rope, mask.as_ref(), cache, None)?;
            cache.append(seg.role, kv.into_iter().map(|(k, v)| (k.detach(), v.detach())).collect())?;
        }
        self.segments.push(seg);
        Ok(())
    }

    fn key_segments(&self) -> Result<Vec<(Role, usize)>> {
        self.segments.iter().map(|s| Ok((s.role, s.tokens.dim(1)?))).collect()
    }
}

/// Draws one inference for `obs` following the model's formulation.
pub fn sample(
    model: &Wam,
    obs: &Observation,
    opts: SampleOptions,
    observer: &mut dyn DenoiseObserver,
) -> Result<Sample> {
    sample_given(model, obs, &BTreeMap::new(), opts, observer)
}

/// One closed-loop policy inference: the whole pipeline for `samples` independent
/// initial noises of the one observation `obs` in one batch, then their action chunks'
/// consensus `[horizon, action_dim]` (`samples` = 1: that draw), with the batch's whole
/// [`Sample`] beside it: every draw's predicted futures (draw 0 first), for views of what a
/// policy foresaw. With `ranks` (and an observer that wants no events) the draws run
/// split across them ([`sample_split`]), which does not poll the observer's `cancelled`:
/// an observer that cancels must be `enabled` to get the unsplit, cancellable path.
pub fn sample_policy(
    model: &Wam,
    obs: &Observation,
    samples: usize,
    consensus: crate::config::ActionConsensus,
    opts: SampleOptions,
    observer: &mut dyn DenoiseObserver,
    ranks: Option<&SampleRanks>,
) -> Result<(Tensor, Sample)> {
    let batch = if samples > 1 { obs.repeat_each(samples)? } else { obs.clone() };
    let out = match ranks {
        // The observer sees one inference's events in order: it gets the unsplit batch.
        Some(ranks) if !observer.enabled() => sample_split(model, &batch, opts, ranks)?,
        _ => sample(model, &batch, opts, observer)?,
    };
    let chunks = out
        .streams
        .get(&Stream::Actions)
        .ok_or_else(|| ModarError::Batch("the model sampled no action chunk".into()))?;
    Ok((action_consensus(chunks, consensus)?, out))
}

/// [`sample`] with some modalities given instead of generated: each given modality
/// (modality space, shaped like a batch's targets) enters as clean context where its
/// phase would have generated it, and the later phases condition on it. With ground
/// truth given, the actions show what the action expert does with correct futures, the
/// split between world-model and action errors. The random draws are those of [`sample`]
/// (a given phase still draws its noise), so giving a sample's own generated futures
/// back reproduces its actions. A given modality must have a phase of its own (ModAR);
/// it is left out of the result.
pub fn sample_given(
    model: &Wam,
    obs: &Observation,
    given: &BTreeMap<Modality, Tensor>,
    opts: SampleOptions,
    observer: &mut dyn DenoiseObserver,
) -> Result<Sample> {
    let b = obs.batch_size()?;
    sample_rows(model, obs, given, opts, observer, Draws::new(opts.seed, b, 0..b))
}

/// [`sample`] with the batch's rows split across `ranks` (a CPU model; no observer): each
/// rank samples its shard on its own pool with its own KV cache, drawing the noise of its
/// rows as the whole batch's draw would have it, so the result is [`sample`]'s up to float
/// rounding. One rank, or one row, runs [`sample`].
pub fn sample_split(model: &Wam, obs: &Observation, opts: SampleOptions, ranks: &SampleRanks) -> Result<Sample> {
    let b = obs.batch_size()?;
    let n = ranks.len().min(b);
    if n < 2 {
        return sample(model, obs, opts, &mut NoObserver);
    }
    if !matches!(model.device(), candle_core::Device::Cpu) {
        return Err(ModarError::Device {
            device: crate::device::describe(model.device()),
            reason: "CPU ranks sample on the CPU".into(),
        });
    }
    // Rows as even as they go: the first `b % n` shards take one more.
    let shards: Vec<std::ops::Range<usize>> = (0..n)
        .scan(0, |start, r| {
            let len = b / n + usize::from(r < b % n);
            let range = *start..*start + len;
            *start += len;
            Some(range)
        })
        .collect();
    let none = BTreeMap::new();
    let parts = crate::device::on_rank_pools(&ranks.pools[..n], "sampling", |rank| {
        let rows = &shards[rank];
        let part = obs.shard(rows.start, rows.len())?;
        sample_rows(model, &part, &none, opts, &mut NoObserver, Draws::new(opts.seed, b, rows.clone()))
    })?;
    let mut streams = BTreeMap::new();
    for s in parts[0].streams.keys() {
        let pieces: Vec<&Tensor> = parts.iter().map(|p| &p.streams[s]).collect();
        streams.insert(*s, Tensor::cat(&pieces, 0)?);
    }
    Ok(Sample { streams, evaluations: parts[0].evaluations })
}

fn sample_rows(
    model: &Wam,
    obs: &Observation,
    given: &BTreeMap<Modality, Tensor>,
    opts: SampleOptions,
    observer: &mut dyn DenoiseObserver,
    mut draws: Draws,
) -> Result<Sample> {
    if opts.steps_per_stream == 0 {
        return Err(ModarError::config("sampling.steps_per_stream", "must be at least 1"));
    }
    let model = &model.inference()?;
    let cfg = model.config();
    let m = &cfg.model;
    let formulation = cfg.objective.formulation;
    let order = cfg.modalities();
    let b = obs.batch_size()?;
    let device = model.device();
    let base = model.base_condition(obs)?;
    let n = opts.steps_per_stream;
    let events = observer.enabled();
    if !(0.0..=1.0).contains(&opts.context_tau) {
        return Err(ModarError::config("sampling.context_tau", "must be in [0, 1]"));
    }
    if draws.rows.len() != b {
        return Err(ModarError::Batch(format!("sampling {} rows of a batch of {b}", draws.rows.len())));
    }
    let full = |v: f64| Tensor::full(v as f32, b, device);
    let mut prefix = Prefix::new(opts.kv_cache);
    let obs_tokens = model.embed_observation(obs)?.detach();
    prefix.push(
        model,
        &base,
        PrefixSegment { role: Role::Observation, tokens: obs_tokens, tau: full(1.0)?, stream: None },
    )?;
    let mut streams = BTreeMap::new();
    let mut evaluations = 0;
    let mut global_step = 0;
    for modality in given.keys() {
        if !order.contains(modality) {
            return Err(ModarError::Given(format!(
                "{modality} is not one of the model's generated modalities ({})",
                names(&order)
            )));
        }
    }
    for (phase, members) in formulation.sampling_phases(&order).into_iter().enumerate() {
        let mut x: BTreeMap<Stream, Tensor> = BTreeMap::new();
        for &s in &members {
            x.insert(s, draws.initial(m.stream_tokens(s), m.token_dim(s), device)?);
        }
        let given_here: Vec<Modality> =
            members.iter().filter_map(|s| s.modality()).filter(|m| given.contains_key(m)).collect();
        if !given_here.is_empty() {
            if given_here.len() != members.len() {
                return Err(ModarError::Given(format!(
                    "the {} formulation generates {} together with {} in one phase; only a modality \
                         generated in a phase of its own (ModAR) can be given",
                    formulation.name(),
                    names(&given_here),
                    members.iter().map(|s| s.name()).collect::<Vec<_>>().join(", ")
                )));
            }
            for modality in given_here {
                let s = Stream::Modality(modality);
                let frames = tokens::check_frames(
                    m,
                    modality,
                    &format!("given {modality}"),
                    &given[&modality],
                    m.future_times.len(),
                )?;
                if frames != b {
                    return Err(ModarError::Given(format!("{modality} has batch {frames}, the observation {b}")));
                }
                let clean = model.normalizer().normalize(s, &tokens::to_tokens(m, modality, &given[&modality])?)?;
                let ctx = draws.context(&clean, opts.context_tau)?;
                let seg = PrefixSegment {
                    role: Role::Context(modality),
                    tokens: model.embed(s, &ctx)?.detach(),
                    tau: full(opts.context_tau)?,
                    stream: Some(s),
                };
                prefix.push(model, &base, seg)?;
            }
            continue;
        }
        for i in 0..n {
            if observer.cancelled() {
                return Err(ModarError::Cancelled { global_step });
            }
            let tau = i as f64 / n as f64;
            let mut segments = Vec::new();
            if prefix.cache.is_none() {
                for p in &prefix.segments {
                    let rope = rope_of(model, p.stream)?;
                    segments.push(Segment { role: p.role, tokens: p.tokens.clone(), tau: p.tau.clone(), rope });
                }
            }
            let first_member = segments.len();
            for &s in &members {
                segments.push(Segment {
                    role: Role::Prediction(s),
                    tokens: model.embed(s, &x[&s])?,
                    tau: full(tau)?,
                    rope: model.rope_stream(s)?,
                });
            }
            let seq = Sequence::assemble(model, &base, &segments, formulation, &order)?;
            let mut weights = (events && observer.wants_attention(phase, i, n)).then(Vec::new);
            let h = match &prefix.cache {
                Some(cache) => {
                    let queries: Vec<(Role, usize)> = seq.spans.iter().map(|s| (s.0, s.2)).collect();
                    let keys: Vec<(Role, usize)> =
                        cache.segments().iter().copied().chain(queries.iter().copied()).collect();
                    let mask = attention_mask(model, formulation, &order, &queries, &keys)?;
                    model.run_trunk_cached(&seq.x, &seq.cond, &seq.rope, mask.as_ref(), cache, weights.as_mut())?.0
                }
                None => {
                    model
                        .run_trunk_cached(
                            &seq.x,
                            &seq.cond,
                            &seq.rope,
                            seq.mask.as_ref(),
                            &KvCache::new(),
                            weights.as_mut(),
                        )?
                        .0
                }
            };
            evaluations += 1;
            if let Some(weights) = weights {
                let phase_start = seq.spans[first_member].1;
                let keys: Vec<(Role, usize)> = prefix
                    .key_segments()?
                    .into_iter()
                    .chain(seq.spans[first_member..].iter().map(|s| (s.0, s.2)))
                    .collect();
                for (layer, w) in weights.iter().enumerate() {
                    let rows = w.dim(1)? - phase_start;
                    let w = if prefix.cache.is_none() { w.narrow(1, phase_start, rows)? } else { w.clone() };
                    observer.on_attention(&AttentionEvent { phase, global_step, layer, keys: &keys, weights: &w });
                }
            }
            for (idx, &(role, start, len)) in seq.spans.iter().enumerate().skip(first_member) {
                let Role::Prediction(s) = role else { continue };
                let x_hat = model.run_expert(s, &h.narrow(1, start, len)?, &seq.cond.silu_c.narrow(1, idx, 1)?)?;
                let x_tau = &x[&s];
                if events {
                    observer.on_step(&DenoiseStep {
                        stream: s,
                        phase,
                        step: i,
                        steps: n,
                        global_step,
                        tau,
                        x_tau: &untokenize(model, s, x_tau)?,
                        x_hat: &untokenize(model, s, &x_hat)?,
                    });
                }
                // §3.2 "Inference": the velocity implied by the clean prediction, one Euler step.
                let v = ((&x_hat - x_tau)? / (1.0 - tau))?;
                // Detached: otherwise every step's state keeps the autograd graph of all
                // earlier steps alive (11.5 GB for one paper-preset inference).
                let next = (x_tau + (v / n as f64)?)?.detach();
                x.insert(s, next);
            }
            global_step += 1;
        }
        for &s in &members {
            let clean = untokenize(model, s, &x[&s])?;
            if events {
                observer.on_stream_done(s, &clean);
            }
            streams.insert(s, clean);
            if let Stream::Modality(modality) = s {
                let ctx = draws.context(&x[&s], opts.context_tau)?;
                let seg = PrefixSegment {
                    role: Role::Context(modality),
                    tokens: model.embed(s, &ctx)?.detach(),
                    tau: full(opts.context_tau)?,
                    stream: Some(s),
                };
                prefix.push(model, &base, seg)?;
            }
        }
    }
    Ok(Sample { streams, evaluations })
}
