//! One optimiser step of a run, shared by `dmc train` ([`super::trainer`]) and `dmc distill`
//! ([`super::distill`]): the divergence check, AdamW at the schedule's rate, the EMA, the loss
//! and learning-rate curves, progress, and the checkpoint when one is due.

use std::collections::BTreeMap;
use std::path::Path;

use super::checkpoint::{Checkpoint, CheckpointMeta};
use super::optim::{ema_update, learning_rate, AdamW, OptimConfig};
use crate::error::{Error, Result};
use crate::nn::{Denoiser, Grads};
use crate::tensor::Weights;

/// A finished (or checkpointed) run.
pub struct TrainOutcome {
    /// The EMA weights (what the model file stores).
    pub ema: Weights,
    /// The raw weights.
    pub params: Weights,
    /// Mean loss of every step.
    pub losses: Vec<f64>,
    /// Learning rate of every step.
    pub lrs: Vec<f64>,
}

/// Where and how often to checkpoint.
pub struct Checkpointing<'a> {
    /// The checkpoint file.
    pub path: &'a Path,
    /// Checkpoint every this many steps.
    pub every: usize,
}

/// What every optimiser step of a run shares (`dmc train` and `dmc distill` alike).
pub(crate) struct StepPlan<'a> {
    /// Names the run in a divergence error: "training", "distillation".
    pub what: &'a str,
    pub optim: &'a OptimConfig,
    /// The run's length in steps (the learning-rate schedule's and the last checkpoint's).
    pub steps: usize,
    pub checkpoint: Option<&'a Checkpointing<'a>>,
    /// The run's configuration, as its checkpoints record it.
    pub config: &'a serde_json::Value,
}

/// The optimiser's side of a run: the parameters, their EMA, AdamW's moments and the loss and
/// learning-rate curves.
pub(crate) struct OptimState {
    pub params: Weights,
    pub ema: Weights,
    pub adam: AdamW,
    pub losses: Vec<f64>,
    pub lrs: Vec<f64>,
}

impl OptimState {
    /// Step `s` after its `loss` and summed `grads`: a non-finite loss is refused; AdamW at the
    /// schedule's rate, the parameters loaded into `net`, the EMA, the curves, `progress`, and a
    /// checkpoint when one is due.
    pub(crate) fn step(
        &mut self,
        plan: &StepPlan,
        s: usize,
        loss: f64,
        grads: &Grads<f32>,
        net: &mut Denoiser<f32>,
        progress: &mut dyn FnMut(usize, f64),
    ) -> Result<()> {
        if !loss.is_finite() {
            return Err(Error::data(format!("{} diverged at step {s} (loss {loss}); lower --lr", plan.what)));
        }
        let gmap: BTreeMap<String, Vec<f32>> =
            grads.to_weights().into_iter().map(|(k, t)| (k, t.data)).collect();
        let lr = learning_rate(plan.optim, s, plan.steps);
        self.adam.update(&mut self.params, &gmap, lr);
        net.load_from(&self.params)?;
        ema_update(&mut self.ema, &self.params, plan.optim.ema, s);
        self.losses.push(loss);
        self.lrs.push(lr);
        progress(s + 1, loss);
        if let Some(c) = plan.checkpoint {
            if c.every > 0 && (s + 1) % c.every == 0 && s + 1 < plan.steps {
                let meta = CheckpointMeta {
                    step: s + 1,
                    config: plan.config.clone(),
                    losses: self.losses.clone(),
                    lrs: self.lrs.clone(),
                };
                let (params, ema, adam) = (self.params.clone(), self.ema.clone(), self.adam.clone());
                Checkpoint { meta, params, ema, adam }.save(c.path)?;
            }
        }
        Ok(())
    }

    /// The finished run.
    pub(crate) fn outcome(self) -> TrainOutcome {
        TrainOutcome { ema: self.ema, params: self.params, losses: self.losses, lrs: self.lrs }
    }
}
