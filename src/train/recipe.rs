//! The documented default recipes of the built-in tasks (`dmc train --task NAME` with no other
//! flags uses these).

use crate::nn::{ArchConfig, MlpConfig};
use crate::schedule::ScheduleKind;

use super::optim::OptimConfig;

/// A task's default training recipe.
#[derive(Clone, Debug)]
pub struct Recipe {
    pub arch: ArchConfig,
    /// Prior radius and scale in normalised space.
    pub delta: f64,
    pub sigma: f64,
    pub schedule: ScheduleKind,
    pub train_steps: usize,
    /// Training data size generated from the task.
    pub data: usize,
    pub steps: usize,
    pub batch: usize,
    pub optim: OptimConfig,
}

/// The recipe of a built-in task, if it has one.
pub fn recipe(task: &str) -> Option<Recipe> {
    match task {
        // 4 modes in 2-D: the prior is the square on the circle of radius 3 (sphere embedding),
        // one corner per data quadrant; sigma 0.5 keeps the worst-pair Bayes error at 1e-5.
        "toy2d" => Some(Recipe {
            arch: ArchConfig::Mlp(MlpConfig {
                dim: 2,
                hidden: 128,
                blocks: 3,
                ratio: 2,
                time_dim: 64,
                cond_dim: None,
                labels: None,
            }),
            delta: 3.0,
            sigma: 0.5,
            schedule: ScheduleKind::Linear,
            train_steps: 1000,
            data: 20_000,
            steps: 3000,
            batch: 512,
            optim: OptimConfig { lr: 4e-3, warmup: 200, ..Default::default() },
        }),
        _ => None,
    }
}
