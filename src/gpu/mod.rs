//! The GPU engine (docs/architecture.md, "Engines"): wgpu 30 with hand-written WGSL kernels from `kernels/`.
//!
//! [`context`] opens an adapter and caches pipelines, [`shaders`] embeds and preprocesses the
//! WGSL, [`buffer`] holds device buffers and read-backs, [`recorder`] records dispatches and
//! submits them, [`tune`] chooses the tile shapes per adapter, [`ops`] holds one launcher per kernel with its
//! parameter struct and binding table, and [`engine`] runs the whole reverse chain of a chunk on the device
//! as a [`crate::backend::Backend`], calling the networks (each written once over the op interface, on
//! the device through `net_ops::GpuOps`) forward and, for classifier guidance, backward through
//! `walks`.
pub mod buffer;
pub mod context;
pub mod devices;
pub mod engine;
mod net_attention;
mod net_ops;
pub mod ops;
pub mod ops_rig;
pub mod recorder;
pub mod shaders;
mod tape;
pub mod tiles;
pub mod tune;
mod walks;
mod weights;

pub use buffer::GBuf;
pub use context::{list_adapters, AdapterChoice, AdapterSummary, GpuContext, NO_ADAPTER};
pub use devices::print_devices;
pub use engine::{GpuBackend, Precision};
pub use ops::{Act, GemmParams, Resid};
pub use recorder::{Profile, Recorder};
