//! Denoiser architectures (SPEC §2) and the CPU reference engine's forward pass (SPEC §3).
pub mod config;

pub use config::{ArchConfig, MlpConfig, TransformerConfig};
