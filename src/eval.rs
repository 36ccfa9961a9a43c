//! Evaluating a model on a task: sample every mode, score the samples with the task's labeller
//! and metrics against held-out data (issue #4, `dmc eval`).

use serde::Serialize;

use crate::backend::Backend;
use crate::data::Dataset;
use crate::error::Result;
use crate::model::ModelFile;
use crate::process::SamplerKind;
use crate::sampler::{Method, ModelSpec, Modes, Request, Sampler, Summary};
use crate::schedule::Spacing;
use crate::task::{Metrics, Samples, Task};

/// Seed of the held-out data `dmc eval` generates (training defaults to data seed 0).
pub const HELD_OUT_SEED: u64 = 0x00e7_a15e_ed00;

/// What to sample for an evaluation.
#[derive(Clone, Debug, Serialize)]
pub struct EvalOptions {
    pub method: Method,
    pub sampler: SamplerKind,
    pub steps: Option<usize>,
    pub spacing: Spacing,
    pub eta_ddim: f64,
    /// Samples per mode.
    pub per_mode: usize,
    pub seed: u64,
    /// Held-out data set size and seed.
    pub held_out: usize,
    pub held_out_seed: u64,
}

impl Default for EvalOptions {
    fn default() -> Self {
        Self {
            method: Method::Coupled,
            sampler: SamplerKind::Ddpm,
            steps: None,
            spacing: Spacing::Trailing,
            eta_ddim: 0.0,
            per_mode: 1000,
            seed: 0,
            held_out: 4000,
            held_out_seed: HELD_OUT_SEED,
        }
    }
}

/// The result of an evaluation.
pub struct EvalReport {
    pub metrics: Metrics,
    pub held_out: Dataset,
    /// `[N, D]` samples in data units and the mode each was requested as.
    pub samples: Vec<f32>,
    pub requested: Vec<u32>,
    pub summary: Summary,
}

/// Sample `per_mode` trajectories of every mode of `model` and score them on `task`.
pub fn evaluate(model: &ModelFile, task: &dyn Task, backend: &mut dyn Backend, o: &EvalOptions) -> Result<EvalReport> {
    let spec = ModelSpec::from_model(model)?;
    let k = spec.prior.k;
    if k != task.modes() || spec.dim != task.dim() {
        return Err(crate::Error::invalid(format!(
            "the model (k = {k}, D = {}) does not fit task {} (k = {}, D = {})",
            spec.dim,
            task.name(),
            task.modes(),
            task.dim()
        )));
    }
    let mut req = Request::new(Modes::Counts(vec![o.per_mode; k]));
    req.method = o.method;
    req.sampler = o.sampler;
    req.steps = o.steps;
    req.spacing = o.spacing;
    req.eta_ddim = o.eta_ddim;
    req.seed = o.seed;
    let (mut x, mut requested) = (Vec::new(), Vec::new());
    let summary = Sampler::new(&spec, backend).run(
        &req,
        &mut |b| {
            x.extend_from_slice(b.samples);
            requested.extend(b.modes.iter().map(|&m| m as u32));
            Ok(())
        },
        &mut |_| {},
    )?;
    let held_out = task.generate(o.held_out, o.held_out_seed)?;
    let metrics = task.evaluate(&Samples::new(&x, &requested), &held_out)?;
    Ok(EvalReport { metrics, held_out, samples: x, requested, summary })
}
