//! Model files (docs/formats.md, "Model files"): weights, prior and normaliser tensors, `dmc` metadata.
//!
//! A model is one `.safetensors` file: the denoiser's tensors (f32, f16 or bf16), the prior
//! (`prior.means [k,D]`, `prior.sigmas [k]`, `prior.weights [k]`) and the normaliser
//! (`normalizer.shift [D]`, `normalizer.scale [D]`) in f32, and the JSON [`ModelMeta`] under the
//! safetensors metadata key `dmc`. Loading validates everything and names what is wrong.

mod fixture;
mod io;
mod normalizer;
mod sampling;
mod validate;

use serde::{Deserialize, Serialize};

use crate::nn::ArchConfig;
use crate::process::Prediction;
use crate::schedule::{ScheduleKind, ShiftKind};
use crate::tensor::Weights;

pub use fixture::random_model;
pub use io::file_hash;
pub use normalizer::Normalizer;
pub use sampling::{with_sampling, ResolvedChain, SamplingMeta, SAMPLING_KEYS};

/// The model file format version this crate writes and reads.
pub const FORMAT_VERSION: u32 = 1;
/// The safetensors metadata key that holds the [`ModelMeta`] JSON.
pub const META_KEY: &str = "dmc";
/// Name of the prior means `[k, D]`; the prior and normaliser tensors (docs/formats.md, "Model
/// files") are stored beside the weights.
pub const PRIOR_MEANS: &str = "prior.means";
/// Name of the prior sigmas `[k]`.
pub const PRIOR_SIGMAS: &str = "prior.sigmas";
/// Name of the prior weights `[k]`.
pub const PRIOR_WEIGHTS: &str = "prior.weights";
/// Name of the normaliser's shift `[D]`.
pub const NORMALIZER_SHIFT: &str = "normalizer.shift";
/// Name of the normaliser's scale `[D]`.
pub const NORMALIZER_SCALE: &str = "normalizer.scale";
/// Tolerance on `sum(prior.weights) == 1`.
pub const WEIGHT_SUM_TOL: f64 = 1e-4;
/// The normaliser kinds `ModelMeta::normalizer` may name (docs/method.md, "Training").
pub const NORMALIZER_KINDS: [&str; 3] = ["identity", "standard", "minmax"];

/// The schedule the model was trained with (docs/method.md, "The schedule").
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ScheduleMeta {
    /// The beta schedule (`linear` or `cosine`).
    pub kind: ScheduleKind,
    /// Number of training steps T.
    pub train_steps: usize,
    /// How the mode shift grows (`dmc train --shift-schedule`); left out of the file for the
    /// paper's `eta`, so files written before it existed read as before.
    #[serde(default, skip_serializing_if = "ShiftKind::is_eta")]
    pub shift: ShiftKind,
}

impl ScheduleMeta {
    /// The schedule these fields describe.
    pub fn build(&self) -> crate::error::Result<crate::schedule::Schedule> {
        Ok(crate::schedule::Schedule::new(self.kind, self.train_steps)?.with_shift(self.shift))
    }
}

/// The JSON stored under the safetensors metadata key `dmc` (docs/formats.md, "Model files").
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ModelMeta {
    /// Always [`FORMAT_VERSION`] for files this crate writes.
    pub format_version: u32,
    /// The denoiser architecture and its sizes.
    pub arch: ArchConfig,
    /// The noise schedule.
    pub schedule: ScheduleMeta,
    /// Prior kind and parameters (`{"kind": "simplex", "delta": ..., ...}`), a JSON object.
    pub prior: serde_json::Value,
    /// One name per mode, or empty.
    #[serde(default)]
    pub label_names: Vec<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    /// The built-in task the model was trained on, if any.
    pub task: Option<String>,
    /// Free-form training summary (data, steps, loss, ...).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub training: Option<serde_json::Value>,
    /// `identity`, `standard` or `minmax` (docs/method.md, "Training").
    pub normalizer: String,
    /// What the network's output means (docs/method.md, "Prediction types"): `x0`, `eps` or `v`. Absent in a
    /// file means `x0`, and an `x0` model is written without the key (files stay as they were).
    #[serde(default, skip_serializing_if = "Prediction::is_x0")]
    pub prediction: Prediction,
    /// The y-space spread an `edm` network is preconditioned for (its conversion's
    /// `sigma_data`); present exactly when `prediction` is `edm`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sigma_data: Option<f64>,
    /// The sampler the model recommends (docs/formats.md, "Recorded sampler"): taken by
    /// `dmc sample`, `dmc eval` and `dmc bench` where no flag is given. Absent: none recorded.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sampling: Option<SamplingMeta>,
    /// The step count a distilled student was trained for (`dmc distill`); absent otherwise.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub distilled_steps: Option<usize>,
}

impl ModelMeta {
    /// The `sigma_data` the conversion reads (1 where the prediction type reads none).
    pub fn sigma_data(&self) -> f64 {
        self.sigma_data.unwrap_or(1.0)
    }
}

/// The prior's tables in normalised space (docs/method.md, "The prior"): `k` modes of dimension `D`.
#[derive(Clone, Debug, PartialEq)]
pub struct PriorTensors {
    /// `[k, D]` row-major.
    pub means: Vec<f32>,
    /// Number of modes k.
    pub k: usize,
    /// `[k]`, each > 0.
    pub sigmas: Vec<f32>,
    /// `[k]`, each >= 0, summing to 1.
    pub weights: Vec<f32>,
}

impl PriorTensors {
    /// The dimension D of each mean (0 when `k` is 0).
    pub fn dim(&self) -> usize {
        self.means.len().checked_div(self.k).unwrap_or(0)
    }
    /// The mean `mu_i` of mode `i`.
    pub fn mean(&self, i: usize) -> &[f32] {
        let d = self.dim();
        &self.means[i * d..(i + 1) * d]
    }
}

/// Storage dtype of the denoiser weights when saving (prior and normaliser are always f32).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum WeightDtype {
    /// IEEE single precision.
    F32,
    /// IEEE half precision.
    F16,
}

/// A complete model: metadata, denoiser weights, prior and normaliser.
#[derive(Clone, Debug, PartialEq)]
pub struct ModelFile {
    /// The `dmc` metadata.
    pub meta: ModelMeta,
    /// The denoiser's tensors only (no `prior.*` / `normalizer.*`), as f32.
    pub weights: Weights,
    /// The prior's tables.
    pub prior: PriorTensors,
    /// The data normaliser.
    pub normalizer: Normalizer,
}

/// A model read from a file, with the hash of the exact bytes (reported with every output).
#[derive(Clone, Debug, PartialEq)]
pub struct LoadedModel {
    /// The model.
    pub model: ModelFile,
    /// `"sha256:"` followed by the lowercase hex digest of the file's bytes.
    pub hash: String,
}
