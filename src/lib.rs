//! dmc — controllable trajectory generation with diffusion modal coupling.
//!
//!
//! The method, the samplers and the determinism contract are explained in `docs/method.md`,
//! the files dmc reads and writes in `docs/formats.md`, the modules in `docs/architecture.md`.
//! [`options`] holds the sampling and evaluation options the command line and the Python
//! package share; [`sampler::Sampler`] runs a [`sampler::Request`] on a [`backend::Backend`].
pub mod analytic;
pub mod backend;
pub mod bench;
pub mod data;
pub mod error;
pub mod eval;
pub mod gpu;
pub mod guidance;
pub mod limits;
pub mod merge;
pub mod model;
pub mod nn;
pub mod options;
pub mod output;
pub mod prior;
pub mod process;
pub mod rng;
pub mod sampler;
pub mod schedule;
pub mod shard;
pub mod signals;
pub mod stats;
pub mod task;
pub mod tensor;
#[doc(hidden)]
pub mod testing;
pub mod train;

pub use error::{Error, Result};
