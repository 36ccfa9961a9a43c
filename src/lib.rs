//! dmc — controllable trajectory generation with diffusion modal coupling.
//!
//! See `SPEC.md` in the shared folder for the contract each module cites.
pub mod error;
pub mod nn;
pub mod rng;
pub mod tensor;

pub use error::{Error, Result};
