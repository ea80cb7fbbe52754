//! fp32 neural-network kernels for AlignDrive-RT (faer matmul on x86_64, a portable packed GEMM
//! elsewhere; bf16 convolutions on request, [`precision`]) and the strict safetensors checkpoint
//! loader with a seeded weight generator.
//!
//! # Conventions
//! - Data are plain row-major `&[f32]` slices with dims passed explicitly. Tokens are rows: an
//!   `[N, C]` activation is `N` rows of `C` floats. Images / feature maps are `[C, H, W]` per
//!   camera (CHW, contiguous).
//! - Every module has `new(..tensors)` and `load(&Vb, ..)` (which requests its tensors with
//!   torch-like [`Init`]s for the generator), and a `forward` that writes into a caller-provided
//!   output slice. Forwards never allocate, except by growing an explicit scratch struct the
//!   caller owns and reuses (so the steady state allocates nothing).
//! - Residual adds and positional-encoding adds are the caller's job unless stated.
//! - Semantics follow PyTorch (parity checked to 1e-4 relative). Each fast kernel has a plain
//!   reference twin (`*_reference`) and tests comparing them.
//! - Dimension mismatches in `forward` are programming errors and panic with both sizes;
//!   checkpoint problems never panic (see [`weights`]).
#![deny(missing_docs)]

pub mod activation;
mod amx;
pub mod attention;
pub mod conv;
mod conv_amx3x3;
mod conv_bf16;
mod conv_gemm;
#[cfg(target_arch = "x86_64")]
mod conv_gemm_avx2;
pub mod distance_attention;
pub mod ffn;
pub mod gemm_portable;
pub mod linear;
mod linear_bf16;
pub mod matmul;
pub mod norm;
pub mod parallel;
pub mod peak;
pub mod pool;
pub mod posenc;
pub mod precision;
pub mod sampling;
mod sdpa;
pub mod seq;
mod simd;
mod transpose;
pub mod weights;
mod winograd;

#[cfg(test)]
mod testutil;

pub use activation::{
    Activation, argmax, gelu_inplace, gelu_reference, relu_inplace, sigmoid, sigmoid_inplace,
    softmax_inplace, softmax_rows_inplace, topk_indices, topk_indices_into,
};
pub use attention::{AttnMask, AttnScratch, MultiheadAttention};
pub use conv::{BatchNorm, Conv2d, ConvScratch};
pub use distance_attention::{DistanceAttention, DistanceAttnScratch};
pub use ffn::{AsymmetricFfn, FfnScratch};
pub use linear::Linear;
pub use matmul::{matmul_atwt, matmul_nn, matmul_xwt};
pub use norm::{LayerNorm, NORM_EPS};
pub use pool::{max_pool2d, pool_out_size, upsample_nearest_add, upsample_nearest2x_add};
pub use posenc::{
    gen_sineembed_for_position, nerf_positional_encoding, pos2posemb1d, sincos_1d_table,
    sincos_1d_table_vec,
};
pub use precision::Precision;
pub use sampling::{
    FeatureGeometry, FeatureMaps, deformable_aggregation, deformable_aggregation_reference,
};
pub use seq::{Layer, Seq, SeqBuilder, SeqScratch};
pub use weights::{
    Checkpoint, CheckpointError, Init, LoadProblem, LoadReport, Tensor, Vb, WeightSource,
};
pub use winograd::WinogradTile;
