//! modar-core: the ModAR world-action model in pure Rust on candle.
//!
//! - [`config`]: TOML configs with the `paper` and `tiny` presets.
//! - [`episode`]: demonstration episodes as MCAP files (writer and reader).
//! - [`stream`]: modalities and output streams.
//! - [`tokens`]: tokenisers between modality space and token space.
//! - [`formulation`]: ModAR, Unified, Independent-noise, Disjoint and Action-only as data.
//! - [`model`]: the DiT trunk, per-stream experts and heads ([`model::Wam`]).
//! - [`objective`]: training sequence, flow interpolants and the x-prediction loss.
//! - [`sample`]: step-by-step sampling with the [`sample::DenoiseObserver`] seam.
//! - [`synthetic`]: generated batches of the right shapes, for smoke runs and tests.

pub mod attention;
pub mod cache;
pub mod checkpoint;
pub mod config;
pub mod dataset;
pub mod episode;
pub mod error;
pub mod eval;
pub mod fastmath;
pub mod formulation;
pub mod gelu;
pub mod geometry;
pub mod layers;
pub mod model;
pub mod normalize;
pub mod objective;
pub mod params;
pub mod rope;
pub mod sample;
pub mod sequence;
pub mod stats;
pub mod stream;
pub mod synthetic;
pub mod tokens;
pub mod train;
pub mod window;

pub use config::Config;
pub use error::{ModarError, Result};
pub use formulation::Formulation;
pub use model::{Observation, Wam};
pub use stream::{Modality, Stream};
