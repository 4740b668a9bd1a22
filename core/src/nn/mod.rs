//! Neural-network layers on candle, with the fused kernels the profile asked for: linear
//! layers, the adaLN-modulated DiT block and final layer ("Architecture" in the paper),
//! attention with an additive mask, rotary position embeddings, GELU, the parameter store.

pub mod adaln;
pub mod attention;
pub mod bias;
pub mod composed;
pub(crate) mod cpu;
pub mod fastmath;
pub mod gelu;
pub(crate) mod gemm;
pub mod layers;
mod packed;
pub mod params;
pub mod rope;
pub mod simd;
mod softmax;
pub mod tiled;
