//! Denoiser architectures (SPEC §2) and the CPU reference engine's forward pass (SPEC §3).
pub mod attention;
pub mod config;
pub mod denoiser;
pub mod init;
pub mod layers;
pub mod mlp;
#[cfg(test)]
mod reference;
pub mod scalar;
pub mod transformer;

pub use config::{ArchConfig, MlpConfig, TransformerConfig};
pub use denoiser::{Denoiser, Extra, StepTable, Workspace};
pub use init::init_weights;
pub use scalar::Scalar;
pub use transformer::SceneContext;
