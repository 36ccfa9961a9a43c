//! The GPU engine (docs/architecture.md, "Engines"): wgpu 30 with hand-written WGSL kernels from `kernels/`.
//!
//! [`context`] opens an adapter and caches pipelines, [`shaders`] embeds and preprocesses the
//! WGSL, [`buffer`] holds device buffers and read-backs, [`recorder`] records dispatches and
//! submits them, [`tune`] chooses the tile shapes per adapter, [`ops`] holds one launcher per kernel with its
//! parameter struct and binding table, and [`engine`] runs the whole reverse chain of a chunk on the device
//! as a [`crate::backend::Backend`] over one forward per architecture ([`forward`]) and its
//! vector-Jacobian product ([`vjp`]).
pub mod buffer;
pub mod context;
pub mod engine;
pub mod forward;
mod net_attention;
mod net_ops;
pub mod ops;
pub mod ops_rig;
pub mod recorder;
pub mod shaders;
mod tape;
pub mod tune;
pub mod vjp;
mod weights;

pub use buffer::GBuf;
pub use context::{list_adapters, print_devices, AdapterChoice, AdapterSummary, GpuContext, NO_ADAPTER};
pub use engine::{GpuBackend, Precision};
pub use ops::{Act, GemmParams, Resid};
pub use recorder::{Profile, Recorder};
