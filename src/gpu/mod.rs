//! The GPU engine (SPEC §3): wgpu 30 with hand-written WGSL kernels from `kernels/`.
//!
//! [`context`] opens an adapter and caches pipelines, [`shaders`] embeds and preprocesses the
//! WGSL, [`kernels`] holds each kernel's uniform struct and launcher, and [`engine`] runs the
//! whole reverse chain of a chunk on the device as a [`crate::backend::Backend`].
pub mod context;
pub mod engine;
pub mod kernels;
pub mod shaders;

pub use context::{list_adapters, print_devices, AdapterChoice, AdapterSummary, GpuContext, NO_ADAPTER};
pub use engine::{GpuBackend, Precision};
pub use kernels::{Act, GBuf, GemmParams, Profile, Recorder, Resid};
