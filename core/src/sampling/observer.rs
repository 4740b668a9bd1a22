//! The observer seam of the sampler: every Euler step, every finished stream and (when
//! asked) every trunk layer's attention is handed to a [`DenoiseObserver`], so views log
//! intermediate predictions without the model knowing which view listens.

use candle_core::Tensor;

use crate::formulation::Role;
use crate::stream::Stream;

/// One Euler step of one stream, in modality space: rgb `[B,J,3,H,W]`, depth `[B,J,1,H,W]`,
/// dino `[B,J,C,rows,cols]`, tracks `[B,J,Q,3]`, actions `[B,H,A]`.
#[derive(Debug)]
pub struct DenoiseStep<'a> {
    pub stream: Stream,
    /// Index of the phase in the formulation's plan.
    pub phase: usize,
    /// Step within the stream, 0..steps.
    pub step: usize,
    pub steps: usize,
    /// Step on the inference's `denoise_step` timeline (phases run one after another).
    pub global_step: usize,
    /// Flow time of `x_tau` (0 = noise, 1 = clean).
    pub tau: f64,
    /// The noisy state the network saw.
    pub x_tau: &'a Tensor,
    /// The network's clean prediction from it.
    pub x_hat: &'a Tensor,
}

/// Receives sampling events; views implement it, the model never knows which view listens.
pub trait DenoiseObserver {
    /// False for an observer that ignores every event: the sampler then builds none
    /// (no un-tokenising, no copies), so observing costs nothing when nobody listens.
    fn enabled(&self) -> bool {
        true
    }
    /// True to receive attention weights at Euler step `step` (of `steps`) of phase
    /// `phase` (an extra pass over the probabilities per layer, so views ask sparingly).
    fn wants_attention(&self, _phase: usize, _step: usize, _steps: usize) -> bool {
        false
    }
    fn on_step(&mut self, _step: &DenoiseStep) {}
    /// A stream finished; `clean` is its final sample in modality space.
    fn on_stream_done(&mut self, _stream: Stream, _clean: &Tensor) {}
    /// Trunk layer `layer`'s head-averaged attention probabilities while denoising phase
    /// `phase` at `global_step`: `[B, phase tokens, keys]`, keys = the prefix (observation
    /// and finished context blocks, see `keys`) followed by the phase's own tokens.
    fn on_attention(&mut self, _attention: &AttentionEvent) {}
    /// True to stop the inference: the sampler asks before every Euler step and returns
    /// [`crate::ModarError::Cancelled`] (a workbench's Cancel button, a closing window).
    fn cancelled(&self) -> bool {
        false
    }
}

/// Attention weights of one trunk layer at one denoising step.
#[derive(Debug)]
pub struct AttentionEvent<'a> {
    pub phase: usize,
    pub global_step: usize,
    pub layer: usize,
    /// The key segments (role, tokens) in order; the query segments are the phase's.
    pub keys: &'a [(Role, usize)],
    /// `[B, phase tokens, key tokens]`
    pub weights: &'a Tensor,
}

/// An observer that ignores everything.
#[derive(Debug, Default, Clone, Copy)]
pub struct NoObserver;
impl DenoiseObserver for NoObserver {
    fn enabled(&self) -> bool {
        false
    }
}
