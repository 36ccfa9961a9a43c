//! Denoiser architectures (docs/formats.md, "Model files") and the CPU reference engine
//! (docs/architecture.md, "Engines"): the forward pass, its backward (weight gradients for training, the
//! input VJP for guidance) and named parameters.
pub mod attention;
pub mod backward;
pub mod call;
pub mod config;
pub mod cpu_ops;
pub mod denoiser;
pub mod grad;
#[cfg(test)]
mod gradcheck;
pub mod init;
pub mod kernels;
pub mod layers;
pub mod mlp;
pub mod ops;
#[cfg(test)]
mod pins;
mod record;
pub mod reduced;
#[cfg(test)]
mod reference;
pub mod scalar;
pub mod tape;
mod tf_blocks;
pub mod transformer;
mod transformer_cpu;
pub mod unet1d;

pub use call::SceneContext;
pub use call::{Extra, StepTable, Workspace};
pub use config::{ArchConfig, MlpConfig, TransformerConfig, Unet1dConfig};
pub use denoiser::Denoiser;
pub use grad::Grads;
pub use init::init_weights;
pub use reduced::{CpuFeatures, CpuKernel, Reduced, ReducedGemm};
pub use scalar::Scalar;
pub use tape::{RowScenes, Tape, TrainExtra};
