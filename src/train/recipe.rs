//! The documented default recipes of the built-in tasks (`dmc train --task NAME` with no other
//! flags uses these).

use crate::nn::{ArchConfig, MlpConfig, TransformerConfig};
use crate::process::Prediction;
use crate::schedule::{ScheduleKind, ShiftKind};
use crate::task::drive;

use super::optim::OptimConfig;

/// A task's default training recipe.
#[derive(Clone, Debug)]
pub struct Recipe {
    /// The architecture.
    pub arch: ArchConfig,
    /// Prior radius and scale in normalised space.
    pub delta: f64,
    /// The prior scale sigma.
    pub sigma: f64,
    /// The beta schedule.
    pub schedule: ScheduleKind,
    /// How the mode shift grows (`--shift-schedule`).
    pub shift: ShiftKind,
    /// Diffusion steps T.
    pub train_steps: usize,
    /// Training data size generated from the task.
    pub data: usize,
    /// Optimisation steps.
    pub steps: usize,
    /// Rows per step.
    pub batch: usize,
    /// Learning rate, warm-up and AdamW settings.
    pub optim: OptimConfig,
    /// What the network predicts (docs/method.md, "Prediction types").
    pub prediction: Prediction,
    /// Weight of the task's state loss (`--state-loss`) for an `x0` network; see
    /// [`Recipe::state_loss_for`].
    pub state_loss: f64,
    /// Draw every mode alike in a batch (`--balance-modes`); by default for the coupled
    /// objective only, see [`Recipe::balance_modes_for`].
    pub balance_modes: bool,
    /// The sampler the coupled model records (`--record-sampler`): the cheapest setting measured
    /// to keep the full chain's fidelity on this recipe's model, or none where that has not
    /// been measured; see [`Recipe::sampler_for`].
    pub sampler: Option<&'static str>,
}

impl Recipe {
    /// Whether a run of `objective` balances the modes by default: the recipe's choice for the
    /// coupled objective, never for the others (unimodal refuses it; a conditional model takes
    /// it when asked, `--balance-modes`, so the stored baselines keep the draw they were
    /// trained with).
    pub fn balance_modes_for(&self, objective: super::Objective) -> bool {
        self.balance_modes && objective == super::Objective::Coupled
    }

    /// The sampler a run records by default: the recipe's for the recipe's own model (the
    /// coupled objective, the recipe's prediction type and T), none for any other, whose
    /// sampler was not measured.
    pub fn sampler_for(
        &self,
        objective: super::Objective,
        p: Prediction,
        train_steps: usize,
    ) -> Option<&'static str> {
        let own =
            objective == super::Objective::Coupled && p == self.prediction && train_steps == self.train_steps;
        self.sampler.filter(|_| own)
    }

    /// The state loss a network predicting `p` trains with by default: the recipe's for `x0`,
    /// else 0. The recipe's weight was measured on `x0` networks only; an `eps` or `v` network
    /// takes one when asked (`--state-loss W`), on the `xhat_0` its output converts to.
    pub fn state_loss_for(&self, p: Prediction) -> f64 {
        if p == Prediction::X0 {
            self.state_loss
        } else {
            0.0
        }
    }
}

/// A drive task's name without its `-yield` and `-routes` suffixes (the task whose recipe it
/// shares).
fn drive_base(task: &str) -> &str {
    let task = task.strip_suffix("-yield").unwrap_or(task);
    task.strip_suffix("-routes").unwrap_or(task)
}

/// The recipe of a built-in task, if it has one.
pub fn recipe(task: &str) -> Option<Recipe> {
    match task {
        // 4 modes in 2-D: the prior is the square on the circle of radius 6 (sphere embedding),
        // one corner per data quadrant, sigma 0.5. The mean-reverting shift (since 2026-12-21;
        // before: the paper's shift at radius 3) takes the spurious rate from 1.30-1.49% to
        // 0.94-1.07% (frequency-weighted, seeds 0-2), the unimodal model's level. 10 000 steps
        // (since 2026-12-22; before: 3000) bring the rare mode's minor axis from 1.20-1.35 to
        // 1.13-1.17 times the data's on those seeds.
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
            delta: 6.0,
            sigma: 0.5,
            schedule: ScheduleKind::Linear,
            shift: ShiftKind::Revert,
            train_steps: 1000,
            data: 20_000,
            steps: 10_000,
            batch: 512,
            optim: OptimConfig { lr: 4e-3, warmup: 200, ..Default::default() },
            prediction: Prediction::V,
            state_loss: 0.0,
            balance_modes: false,
            // DPM-Solver++ 2M over 50 trailing steps keeps every mode's precision, recall and
            // covariance ratios of the 1000-step DDPM chain over seven sampling seeds
            // (docs/results/few-step.md, "The embedded model's recorded sampler")
            sampler: Some("dpm++2m:50:trailing"),
        }),
        // 9 modes in D = 160 (80 x [acceleration, yaw rate]): pad embedding, one axis per mode, so
        // every pair of means is delta * sqrt(2) apart; sigma 0.5 keeps the pairwise Bayes error
        // below 1e-7. Tokens of 8 numbers (4 time steps), scene context of 48 x 28 through one
        // encoder layer and cross-attention. Sized for 2 CPU cores: about 10 minutes (drive-states: 21 to
        // 24). drive-xy, drive-smooth and drive-states: the same network and budget on the path
        // (positions, or their smooth basis) or the rolled-out states; drive-states keeps the
        // state loss, which reads its controls back by differencing. The -routes tasks: the same
        // with the ego's candidate routes among the context tokens (48 x 29). The -yield tasks
        // (scenes whose ego yields to the traffic) share their base's recipe too
        _ if matches!(drive_base(task), "drive" | "drive-xy" | "drive-smooth" | "drive-states") => {
            Some(Recipe {
                arch: ArchConfig::Transformer(TransformerConfig {
                    dim: 160,
                    tokens: 20,
                    width: 64,
                    heads: 4,
                    layers: 2,
                    ratio: 4,
                    time_dim: 64,
                    ctx_dim: Some(if task.contains("-routes") {
                        drive::ROUTE_FEATURES
                    } else {
                        drive::FEATURES
                    }),
                    ctx_layers: 1,
                    cond_dim: None,
                    labels: None,
                }),
                delta: 3.0,
                sigma: 0.5,
                schedule: ScheduleKind::Linear,
                shift: ShiftKind::Eta,
                train_steps: 1000,
                data: 20_000,
                // drive-states: 12 000 (4000 until 2026-12-24), the budget at which it meets the
                // off-road goal of 15% on the mean of three seeds on the drive results page's 32 evaluation scenes,
                // the 96 others and 256 more (12.5% / 14.3% / 14.4%; 4000 steps: 24.8% / 23.4%), in
                // 21 to 24 minutes on 2 threads (drive-states-routes shares it, as every -routes task
                // shares its base's recipe); the rest keep the 10-minute budget
                steps: if drive_base(task) == "drive-states" { 12_000 } else { 4000 },
                batch: 128,
                // 2e-3 (1e-3 until 2026-12-18): off-road 42.6% -> 32.2% on README's 32 evaluation
                // scenes and 45.0% -> 39.5% on 96 others, at the same budget
                optim: OptimConfig { lr: 2e-3, warmup: 200, ..Default::default() },
                prediction: Prediction::X0,
                // 1 (0 until 2026-12-22): collisions 25.5% -> 19.9% on README's 32 evaluation
                // scenes, off-road 39.5% -> 30.6% on 96 others (32.2% -> 32.4% on the 32)
                state_loss: match drive_base(task) {
                    "drive" | "drive-states" => 1.0,
                    _ => 0.0,
                },
                // drive: on (off until 2026-12-22): off-road 32.4% -> 17.7% / 24.3% (two seeds) on
                // the drive results page's 32 evaluation scenes and 30.6% -> 24.2% / 28.4% on 96 others.
                // drive-states: on (off until 2026-12-23): at 4000 steps 28.6% -> 24.8% on the 32 and
                // 29.5% -> 23.4% on the 96, ACC 0.756 -> 0.859; at 12 000 steps (two seeds, mean)
                // 16.0% -> 14.1%, 19.7% -> 14.6% and 18.8% -> 14.9% on 256 more
                balance_modes: matches!(drive_base(task), "drive" | "drive-states"),
                sampler: None,
            })
        }
        // 3 modes (mazes) in D = 6 H (H = 128 steps of [x, y, vx, vy, ux, uy]); the start and goal
        // enter as a global condition of 4 numbers (cond_proj). The mean-reverting shift at
        // delta 6 (since 2026-12-21; before: the paper's at delta 3): wall crossings 7.6% ->
        // 6.8% on the maze results page's 32 scenes and 10.5% -> 7.8% on 96 others.
        "maze" => Some(Recipe {
            arch: ArchConfig::Mlp(MlpConfig {
                dim: 6 * 128,
                hidden: 256,
                blocks: 3,
                ratio: 2,
                time_dim: 64,
                cond_dim: Some(4),
                labels: None,
            }),
            delta: 6.0,
            sigma: 0.5,
            schedule: ScheduleKind::Linear,
            shift: ShiftKind::Revert,
            train_steps: 1000,
            data: 20_000,
            // 9000 (3000 until 2026-12-21): wall crossings 21.3% -> 7.6% on the maze results page's 32
            // evaluation scenes (10.5% on 96 others), success 0.939 -> 0.985
            steps: 9000,
            batch: 256,
            optim: OptimConfig { lr: 2e-3, warmup: 200, ..Default::default() },
            prediction: Prediction::X0,
            state_loss: 0.0,
            balance_modes: false,
            sampler: None,
        }),
        _ => None,
    }
}
