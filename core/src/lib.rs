//! modar-core: the ModAR world-action model in pure Rust on candle.
//!
//! The paper is A. Hung, B. P. Duisterhof, D. Ramanan, J. Ichnowski, "Modality-Autoregressive
//! World-Action Models" (Carnegie Mellon University). Its method is section 3.2; module and
//! function docs below cite it as "§3.2 <paragraph>" and the equations as (1)-(4):
//! (1) the factorisation p(Y, A | c) = p(A | c, Y) prod_k p(Y^{m_k} | c, Y^{<k}),
//! (2) the interpolant Y~ = tau Y + (1 - tau) eps, (3) the per-stream loss
//! E[ ||Y^ - Y||^2 / max(1 - tau, delta)^2 ] and (4) the total loss, their sum.
//!
//! The modules are layers; each depends only on the ones above it in this list:
//!
//! - foundation: [`error`], [`device`] (`--device auto|cpu|cuda[:N]`), [`stream`] (modalities and output streams), [`formulation`]
//!   (ModAR, Unified, Independent-noise, Disjoint and Action-only as data: the paper's
//!   "Comparison formulations" and the block-causal rule), [`config`] (TOML configs with the
//!   `paper` and `tiny` presets), [`geometry`].
//! - [`nn`]: layers on candle: linear, adaLN DiT blocks, attention, RoPE, GELU, parameters.
//! - [`model`]: the trunk with per-stream experts and heads ([`Wam`]), tokenisers, the
//!   sequence layout and attention mask, the KV cache, normalisation, [`Batch`].
//! - [`sampling`]: step-by-step Euler sampling with the [`sampling::DenoiseObserver`] seam.
//! - [`data`]: episodes as MCAP files, training windows, datasets with prefetching,
//!   normalisation statistics of a folder, synthetic batches.
//! - [`train`]: the flow-matching objective ([`train::objective`]) and the training recipe.
//! - [`checkpoint`] (weights and training state on disk) and [`eval`] (per-stream errors).
//! - [`dino`]: the DINOv2 encoder (Hugging Face checkpoints) that adds DINO features to
//!   episodes, and the PCA basis (saved like a checkpoint) that reduces them to a model's
//!   `dino_dim`.
//!
//! `cargo modules dependencies --package modar-core --lib` draws the graph (see
//! docs/architecture.md).

pub mod checkpoint;
pub mod config;
pub mod data;
pub mod device;
pub mod dino;
pub mod error;
pub mod eval;
pub mod formulation;
pub mod geometry;
pub mod lock;
pub mod model;
pub mod nn;
pub mod sampling;
pub mod stream;
pub mod train;
pub mod video;

pub use checkpoint::Checkpoint;
pub use config::Config;
pub use error::{ModarError, Result};
pub use formulation::Formulation;
pub use model::{Batch, Observation, Wam};
pub use stream::{Modality, Stream};
