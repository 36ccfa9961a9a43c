//! Noise schedules and the reverse-process coefficient tables (docs/method.md, "The schedule" and "The
//! reverse move").

use serde::{Deserialize, Serialize};

/// The beta schedule (docs/method.md, "The schedule").
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum ScheduleKind {
    /// DDPM's linear betas, scaled for T != 1000.
    Linear,
    /// Nichol & Dhariwal's cosine alpha-bar.
    Cosine,
}

use crate::error::{Error, Result};

/// How the mode shift `m_t(L) = f_t mu_L` grows with t (`f_0 = 0`, `f_T = 1`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum ShiftKind {
    /// The paper's Lemma 1: every forward step adds `mu_L / eta_T`, so
    /// `f_t = eta_t / eta_T`. On the linear schedule this overshoots: `f_t` peaks at 2.09 (t = 412) in
    /// the middle of the chain and comes back to 1 at t = T.
    #[default]
    Eta,
    /// Mean-reverting: every forward step pulls towards `mu_L / (1 - a_T)` by `1 - sqrt(alpha_t)`,
    /// so `f_t = (1 - a_t) / (1 - a_T)` with `a_t = sqrt(abar_t)`: monotone, and small at the
    /// low-noise steps where a sample's fine shape is decided.
    Revert,
}

impl ShiftKind {
    /// Whether this is the paper's [`ShiftKind::Eta`] (the key is then left out of model files).
    pub fn is_eta(&self) -> bool {
        *self == ShiftKind::Eta
    }
}

/// How a sampling subsequence of S steps is placed in 1..=T (docs/method.md, "Sampling", 1-based).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Spacing {
    /// `tau = j (T div S) + 1`.
    Leading,
    /// `tau = round(T - j T / S)`.
    Trailing,
    /// `tau = round(linspace(0, T-1, S)) + 1`.
    Linspace,
}

/// The noise schedule tables for steps t = 0..=T (index 0 is the clean data: `abar_0 = 1`, `eta_0 = 0`).
#[derive(Clone, Debug)]
pub struct Schedule {
    kind: ScheduleKind,
    /// `beta_t` for t = 0..=T (`beta_0 = 0`).
    betas: Vec<f64>,
    /// `abar_t` for t = 0..=T.
    abar: Vec<f64>,
    /// `eta_t` for t = 0..=T (docs/method.md, "The schedule").
    eta: Vec<f64>,
    /// How the mode shift grows.
    shift: ShiftKind,
}

impl Schedule {
    /// The schedule of `kind` with `t_max = T >= 1` training steps (docs/method.md, "The schedule"). Betas
    /// are capped at 0.999 (cosine by definition; linear only matters for T <= 20, where the scaled
    /// `0.02 * 1000 / T` would reach 1).
    pub fn new(kind: ScheduleKind, t_max: usize) -> Result<Self> {
        if t_max == 0 {
            return Err(Error::invalid("train steps T must be at least 1"));
        }
        if t_max > crate::limits::MAX_TRAIN_STEPS {
            return Err(Error::invalid(format!(
                "train steps T = {t_max} is more than {} (the schedule tables would need {} bytes)",
                crate::limits::MAX_TRAIN_STEPS,
                (t_max as u128 + 1) * 24
            )));
        }
        let tf = t_max as f64;
        let mut betas = vec![0.0; t_max + 1];
        match kind {
            ScheduleKind::Linear => {
                let (lo, hi) = (1e-4 * 1000.0 / tf, 0.02 * 1000.0 / tf);
                // For T <= 20 the scaled upper end reaches 1: cap at 0.999 as the cosine schedule does.
                for (t, b) in betas.iter_mut().enumerate().skip(1) {
                    let v = if t_max == 1 { lo } else { lo + (hi - lo) * (t - 1) as f64 / (tf - 1.0) };
                    *b = v.min(0.999);
                }
            }
            ScheduleKind::Cosine => {
                let f = |t: f64| (((t / tf) + 0.008) / 1.008 * std::f64::consts::FRAC_PI_2).cos().powi(2);
                let f0 = f(0.0);
                for (t, b) in betas.iter_mut().enumerate().skip(1) {
                    let (a, ap) = (f(t as f64) / f0, f(t as f64 - 1.0) / f0);
                    *b = (1.0 - a / ap).min(0.999);
                }
            }
        }
        if betas[1..].iter().any(|&b| !(b > 0.0 && b < 1.0)) {
            return Err(Error::invalid(format!(
                "schedule {kind:?} with T = {t_max} gives betas outside (0,1); use a larger T"
            )));
        }
        let mut abar = vec![1.0; t_max + 1];
        let mut eta = vec![0.0; t_max + 1];
        for t in 1..=t_max {
            let alpha = 1.0 - betas[t];
            abar[t] = abar[t - 1] * alpha;
            eta[t] = 1.0 + alpha.sqrt() * eta[t - 1];
        }
        Ok(Self { kind, betas, abar, eta, shift: ShiftKind::Eta })
    }

    /// The same schedule with the mode shift growing as `shift` says.
    pub fn with_shift(mut self, shift: ShiftKind) -> Self {
        self.shift = shift;
        self
    }

    /// How the mode shift grows.
    pub fn shift(&self) -> ShiftKind {
        self.shift
    }

    /// The schedule kind.
    pub fn kind(&self) -> ScheduleKind {
        self.kind
    }
    /// The number of training steps T.
    pub fn train_steps(&self) -> usize {
        self.betas.len() - 1
    }
    /// `beta_t`, t in 1..=T (0 at t = 0).
    pub fn beta(&self, t: usize) -> f64 {
        self.betas[t]
    }
    /// `alpha_t = 1 - beta_t`.
    pub fn alpha(&self, t: usize) -> f64 {
        1.0 - self.betas[t]
    }
    /// `abar_t = prod_{s <= t} alpha_s`, `abar_0 = 1`.
    pub fn abar(&self, t: usize) -> f64 {
        self.abar[t]
    }
    /// `eta_t = 1 + sqrt(alpha_t) eta_{t-1}`, `eta_0 = 0` (docs/method.md, "The schedule").
    pub fn eta(&self, t: usize) -> f64 {
        self.eta[t]
    }
    /// The fraction `f_t` of the mode mean in the shift `m_t(L) = f_t mu_L`: `eta_t / eta_T`
    /// (docs/method.md, "The schedule"), or `(1 - a_t) / (1 - a_T)` for [`ShiftKind::Revert`].
    pub fn shift_fraction(&self, t: usize) -> f64 {
        let t_max = self.train_steps();
        match self.shift {
            ShiftKind::Eta => self.eta[t] / self.eta[t_max],
            ShiftKind::Revert => (1.0 - self.abar[t].sqrt()) / (1.0 - self.abar[t_max].sqrt()),
        }
    }
    /// The mode mean's coefficient in one forward step (`x_t = sqrt(alpha_t) x_{t-1} + ... +
    /// d_t mu_L`): `d_t = f_t - sqrt(alpha_t) f_{t-1}`, which is `1 / eta_T` for every t with
    /// the paper's shift.
    pub fn step_shift(&self, t: usize) -> f64 {
        match self.shift {
            ShiftKind::Eta => 1.0 / self.eta[self.train_steps()],
            ShiftKind::Revert => self.shift_fraction(t) - self.alpha(t).sqrt() * self.shift_fraction(t - 1),
        }
    }
    /// Lemma 2's x_0 coefficient `c0_t = sqrt(abar_{t-1}) beta_t / (1 - abar_t)`.
    pub fn c0(&self, t: usize) -> f64 {
        self.abar[t - 1].sqrt() * self.betas[t] / (1.0 - self.abar[t])
    }
    /// Lemma 2's x_t coefficient `c1_t = sqrt(alpha_t) (1 - abar_{t-1}) / (1 - abar_t)`.
    pub fn c1(&self, t: usize) -> f64 {
        self.alpha(t).sqrt() * (1.0 - self.abar[t - 1]) / (1.0 - self.abar[t])
    }
    /// Lemma 2's mode-mean coefficient `cmu_t = (eta_{t-1} - c1_t eta_t) / eta_T` (docs/method.md, "The
    /// reverse move"); `f_{t-1} - c1_t f_t` in general.
    pub fn cmu(&self, t: usize) -> f64 {
        match self.shift {
            ShiftKind::Eta => (self.eta[t - 1] - self.c1(t) * self.eta[t]) / self.eta[self.train_steps()],
            ShiftKind::Revert => self.shift_fraction(t - 1) - self.c1(t) * self.shift_fraction(t),
        }
    }
    /// The posterior variance factor `btilde_t = (1 - abar_{t-1}) beta_t / (1 - abar_t)` (times sigma_L^2).
    pub fn posterior_variance(&self, t: usize) -> f64 {
        (1.0 - self.abar[t - 1]) * self.betas[t] / (1.0 - self.abar[t])
    }

    /// The sampling subsequence of `steps` points, descending and 1-based (docs/method.md, "Sampling").
    /// `steps = T` gives every step for every spacing.
    pub fn timesteps(&self, steps: usize, spacing: Spacing) -> Result<Vec<usize>> {
        let t_max = self.train_steps();
        if steps == 0 || steps > t_max {
            return Err(Error::invalid(format!("sampling steps must be in 1..={t_max} (T), got {steps}")));
        }
        let (tf, sf) = (t_max as f64, steps as f64);
        let taus: Vec<usize> = match spacing {
            Spacing::Leading => (0..steps).map(|j| j * (t_max / steps) + 1).collect(),
            Spacing::Trailing => {
                (0..steps).map(|j| round_half_even(tf - j as f64 * tf / sf) as usize).collect()
            }
            Spacing::Linspace => (0..steps)
                .map(|j| {
                    let v = if steps == 1 { 0.0 } else { (tf - 1.0) * j as f64 / (sf - 1.0) };
                    round_half_even(v) as usize + 1
                })
                .collect(),
        };
        distinct_descending(taus, steps, t_max, spacing)
    }
}

impl Schedule {
    /// The timesteps of a multistep solver (docs/method.md, "Sampling"): diffusers'
    /// `DPMSolverMultistepScheduler` places them differently from DDIM for `linspace` (S + 1
    /// points over [0, T - 1], the last dropped) and `leading` (stride `T // (S + 1)`); `trailing`
    /// is the same. 1-based (diffusers' timesteps plus one), descending.
    pub fn solver_timesteps(&self, steps: usize, spacing: Spacing) -> Result<Vec<usize>> {
        let t_max = self.train_steps();
        if steps == 0 || steps > t_max {
            return Err(Error::invalid(format!("sampling steps must be in 1..={t_max} (T), got {steps}")));
        }
        let (tf, sf) = (t_max as f64, steps as f64);
        let taus: Vec<usize> = match spacing {
            Spacing::Trailing => return self.timesteps(steps, spacing),
            Spacing::Linspace => (0..=steps)
                .map(|j| round_half_even((tf - 1.0) * j as f64 / sf) as usize + 1)
                .skip(1)
                .collect(),
            Spacing::Leading => (1..=steps).map(|j| j * (t_max / (steps + 1)) + 1).collect(),
        };
        distinct_descending(taus, steps, t_max, spacing)
    }
}

/// `taus` sorted descending without repeats, refused unless it holds `steps` distinct steps in
/// `1..=t_max`.
fn distinct_descending(
    mut taus: Vec<usize>,
    steps: usize,
    t_max: usize,
    spacing: Spacing,
) -> Result<Vec<usize>> {
    taus.sort_unstable_by(|a, b| b.cmp(a));
    taus.dedup();
    if taus.len() != steps || taus.iter().any(|&t| t == 0 || t > t_max) {
        return Err(Error::invalid(format!(
            "spacing {spacing:?} cannot place {steps} distinct steps in 1..={t_max}"
        )));
    }
    Ok(taus)
}

/// Round half to even, as numpy's `round` (docs/method.md, "Sampling").
pub fn round_half_even(v: f64) -> f64 {
    v.round_ties_even()
}
