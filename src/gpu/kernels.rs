//! The launchers by their older path (`dmc::gpu::kernels::...`): every kernel's parameter struct
//! and launcher lives in [`super::ops`], buffers in [`super::buffer`], the recorder in
//! [`super::recorder`].

pub use super::buffer::GBuf;
pub use super::ops::{
    gemm_tile, Act, AttentionParams, AttnBwdParams, EwParams, GemmParams, LayerNormParams, LnBwdParams,
    Resid, ReverseParams, RowsParams, ATTENTION_MAX_HEAD,
};
pub use super::recorder::{grid, BindCache, Profile, Recorder};
