//! A valid model with pseudo-random weights, for tests and file-format checks (not a trained
//! model, and not the initialisation training uses).

use super::{ModelFile, ModelMeta, Normalizer, PriorTensors, ScheduleMeta, FORMAT_VERSION};
use crate::nn::ArchConfig;
use crate::schedule::ScheduleKind;
use crate::tensor::{Tensor, Weights};

/// SplitMix64: a tiny deterministic generator, enough for fixture values.
struct SplitMix(u64);

impl SplitMix {
    fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }
    /// Uniform in [-1, 1).
    fn symmetric(&mut self) -> f32 {
        ((self.next_u64() >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
    }
}

/// A model that passes [`ModelFile::validate`]: every tensor of `arch` filled with values in
/// `[-1/sqrt(fan_in), 1/sqrt(fan_in))` from `seed`, a `k`-mode prior (random means, sigmas in
/// [0.5, 1.5), weights positive summing to 1) and a `standard` normaliser with random entries.
/// A conditional `arch` must have `labels == k`. Panics if `arch` itself is invalid.
pub fn random_model(arch: ArchConfig, k: usize, seed: u64) -> ModelFile {
    arch.validate().expect("random_model needs a valid architecture");
    let mut rng = SplitMix(seed);
    let mut weights = Weights::new();
    for (name, shape) in arch.expected_tensors() {
        let fan_in = shape.last().copied().unwrap_or(1).max(1);
        let a = 1.0 / (fan_in as f32).sqrt();
        let n: usize = shape.iter().product();
        let data = (0..n).map(|_| a * rng.symmetric()).collect();
        weights.insert(name, Tensor::new(shape, data));
    }
    let d = arch.dim();
    let means = (0..k * d).map(|_| 2.0 * rng.symmetric()).collect();
    let sigmas = (0..k).map(|_| 1.0 + 0.5 * rng.symmetric()).collect();
    let raw: Vec<f32> = (0..k).map(|_| 1.0 + 0.5 * rng.symmetric()).collect();
    let total: f32 = raw.iter().sum();
    let prior_weights = raw.iter().map(|w| w / total).collect();
    let normalizer = Normalizer {
        shift: (0..d).map(|_| rng.symmetric()).collect(),
        scale: (0..d).map(|_| 1.0 + 0.5 * rng.symmetric()).collect(),
    };
    let meta = ModelMeta {
        format_version: FORMAT_VERSION,
        arch,
        schedule: ScheduleMeta { kind: ScheduleKind::Linear, train_steps: 1000, shift: Default::default() },
        prior: serde_json::json!({ "kind": "simplex", "embedding": "pad", "delta": 2.0, "sigma": 1.0 }),
        label_names: (0..k).map(|i| format!("mode{i}")).collect(),
        task: None,
        training: None,
        normalizer: "standard".into(),
        prediction: Default::default(),
        sigma_data: None,
        sampling: None,
        distilled_steps: None,
    };
    ModelFile { meta, weights, prior: PriorTensors { means, k, sigmas, weights: prior_weights }, normalizer }
}
