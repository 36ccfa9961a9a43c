//! Consistency distillation (Song et al. 2023, "Consistency Models", Algorithm 2) in y-space
//! (docs/method.md, "Consistency distillation"): the student `f(x_t, t)`, its clean prediction,
//! learns to give the same answer at adjacent points of one teacher trajectory. For a row at
//! `tau_n` of the teacher's N-step grid, one deterministic DDIM move of the teacher brings it to
//! `tau_{n-1}`; the target is the student's own clean prediction there, with its current weights
//! held fixed (the target network with EMA decay 0, as Song & Dhariwal 2023 recommend), or, at
//! `tau_{n-1} = 0`, the teacher's move itself (the boundary `f(x, 0) = x`). A student so trained
//! maps any point of a trajectory to its end, so it samples in one step or a few
//! ([`crate::process::SamplerKind::Consistency`]).

use crate::error::{Error, Result};
use crate::process::Prediction;
use crate::schedule::{Schedule, Spacing};

/// The pairs `(tau_n, tau_{n-1})` of the teacher's `n`-step grid (descending, ending at 0), after
/// checking that the student's `to`-step sampling grid lies on it (the student is sampled only
/// at steps it was trained at).
pub fn pairs(sched: &Schedule, n: usize, to: usize, spacing: Spacing) -> Result<Vec<(usize, usize)>> {
    let mut grid = sched.timesteps(n, spacing)?;
    grid.push(0);
    let student = sched.timesteps(to, spacing)?;
    if let Some(t) = student.iter().find(|t| !grid.contains(t)) {
        let name = crate::options::eval::flag_name(&spacing);
        return Err(Error::invalid(format!(
            "--to {to}: the student's step {t} ({name} spacing) is not on the teacher's {n}-step grid; \
             use an --from that --to divides, with --spacing trailing"
        )));
    }
    Ok(grid.windows(2).map(|w| (w[0], w[1])).collect())
}

/// The weight on the student's own squared error that makes every step's loss the squared error
/// of its `yhat_0` (consistency distillation weighs every step alike): `x0`'s error is
/// `sigma^2 |dy_0|^2`, `v`'s `(snr_t + 1) |dy_0|^2`.
pub fn weight(prediction: Prediction, sched: &Schedule, t: usize, sigma: f64) -> f64 {
    let abar = sched.abar(t);
    match prediction {
        Prediction::V => 1.0 - abar,
        _ => 1.0 / (sigma * sigma),
    }
}
