//! The temporal U-Net's ops for the CPU reference engine (docs/formats.md, "unet1d"): Conv1d,
//! ConvTranspose1d, GroupNorm, Mish, the per-channel add of the time projection and the
//! time-major / channel-major transpose, each with its backward, and the time embedding (the input gradient, and the
//! weight gradients of the ops that have weights).
//!
//! Every activation is channel-major per row, `[rows, C, L]` (diffusers' `[batch, channels,
//! horizon]`): row r's channel c at position l is `x[r * ld + c * L + l]`. Each op takes its
//! tensors as slices starting at their first element and a row stride `ld` of at least `C * L`,
//! so that a skip concatenation is a write into a channel slice of a wider buffer (the second
//! part of `cat((h, skip))` starts `C_h * L` into each row). Plain functions, no allocation, no
//! threads; the convolutions go through [`crate::nn::Scalar::gemm`] one kernel tap at a time.

pub mod channels;
pub mod conv;
pub mod group_norm;
pub mod time;
#[cfg(test)]
pub(crate) mod unet_reference;

pub use channels::{
    add_channels, add_channels_backward, mish, mish_backward, mish_grad, mish_slice, transpose,
};
pub use conv::{
    conv1d, conv1d_backward_input, conv1d_backward_weight, conv_transpose1d, conv_transpose1d_backward_input,
    conv_transpose1d_backward_weight, ConvShape,
};
pub use group_norm::{group_norm, group_norm_backward_input, group_norm_backward_weight, NormShape, GN_EPS};
pub use time::unet_time_embedding;
