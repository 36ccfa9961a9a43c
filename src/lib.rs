//! dmc — controllable trajectory generation with diffusion modal coupling.
//!
//! See `SPEC.md` in the shared folder for the contract each module cites.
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
