//! The key/value cache of the shared trunk: the observation and every finished stream,
//! so a sampling phase runs only its own tokens through the network.

use candle_core::Tensor;

use crate::error::{ModarError, Result};
use crate::formulation::Role;

/// Post-RoPE keys and values per trunk layer, `[B, heads, P, head_dim]`, and the segments
/// (role, tokens) they hold, in order.
#[derive(Debug, Clone, Default)]
pub struct KvCache {
    layers: Vec<(Tensor, Tensor)>,
    segments: Vec<(Role, usize)>,
}

impl KvCache {
    pub fn new() -> Self {
        Self::default()
    }

    /// Cached tokens.
    pub fn len(&self) -> usize {
        self.segments.iter().map(|s| s.1).sum()
    }

    pub fn is_empty(&self) -> bool {
        self.segments.is_empty()
    }

    /// The segments held, in order.
    pub fn segments(&self) -> &[(Role, usize)] {
        &self.segments
    }

    /// Layer `i`'s cached (k, v), or None while empty.
    pub fn layer(&self, i: usize) -> Option<(&Tensor, &Tensor)> {
        self.layers.get(i).map(|(k, v)| (k, v))
    }

    /// Appends one segment's keys and values (one (k, v) per layer, as returned by
    /// `Wam::run_trunk_cached`).
    pub fn append(&mut self, role: Role, kv: Vec<(Tensor, Tensor)>) -> Result<()> {
        let len = kv.first().map(|(k, _)| k.dim(2)).transpose()?.unwrap_or(0);
        if !self.layers.is_empty() && kv.len() != self.layers.len() {
            return Err(ModarError::Batch(format!("cache has {} layers, got {}", self.layers.len(), kv.len())));
        }
        self.layers = if self.layers.is_empty() {
            kv
        } else {
            self.layers
                .iter()
                .zip(kv)
                .map(|((k, v), (nk, nv))| Ok((Tensor::cat(&[k, &nk], 2)?, Tensor::cat(&[v, &nv], 2)?)))
                .collect::<Result<Vec<_>>>()?
        };
        self.segments.push((role, len));
        Ok(())
    }
}
