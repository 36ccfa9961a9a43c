//! The modal-coupled forward and reverse processes, written once (docs/method.md, "The coupled forward
//! process" and "The reverse move").
//!
//! Everything is derived in y-space, `y_t = (x_t - m_t(L)) / sigma_L`, where the process is plain
//! DDPM; a reverse move from step t to an earlier subsequence point s is then affine,
//! `x_s = a_x0 xhat_0 + a_xt x_t + a_mu mu_L + noise sigma_L z`, and [`StepCoeffs`] holds those four
//! numbers. The CPU engine calls [`reverse_step`]; the WGSL reverse-step kernel mirrors it.

use num_traits::Float;
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::schedule::Schedule;

/// The reverse update rule (docs/method.md, "The reverse move").
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum SamplerKind {
    /// Ancestral DDPM (also over a strided subsequence).
    Ddpm,
    /// DDIM with `eta_ddim` in [0, 1] (0: deterministic).
    Ddim,
    /// DPM-Solver++ (Lu et al. 2022), data prediction, second order multistep (docs/method.md, "Sampling").
    #[serde(rename = "dpm++2m")]
    #[value(name = "dpm++2m")]
    DpmPp2m,
    /// Its stochastic variant (SDE-DPM-Solver++ 2M), noise from Philox stream i.
    #[serde(rename = "dpm++2m-sde")]
    #[value(name = "dpm++2m-sde")]
    DpmPp2mSde,
    /// The multistep consistency sampler (Song et al. 2023) for consistency-distilled students:
    /// each move re-noises the clean prediction to the next step, `y_s = a_s yhat_0 + s_s z`.
    Consistency,
}

impl SamplerKind {
    /// Whether moves use the previous move's `xhat_0` as well (multistep solvers).
    pub fn is_multistep(self) -> bool {
        matches!(self, SamplerKind::DpmPp2m | SamplerKind::DpmPp2mSde)
    }
}

/// One reverse move from step `t` to step `s < t` in x-space:
/// `x_s = a_x0 xhat_0 + a_xt x_t + a_mu mu_L + a_prev xhat_0' + noise sigma_L z`, where `xhat_0'`
/// is the previous move's clean prediction (multistep solvers only; `a_prev = 0` otherwise).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct StepCoeffs {
    /// The step moved from.
    pub t: usize,
    /// The step moved to (0 = clean data).
    pub s: usize,
    /// Coefficient of the network's clean prediction.
    pub a_x0: f64,
    /// Coefficient of the current state.
    pub a_xt: f64,
    /// Coefficient of the mode mean (`(eta_s - a_xt eta_t) / eta_T`).
    pub a_mu: f64,
    /// Noise standard deviation in y-space; the x-space variance is `(noise sigma_L)^2`.
    pub noise: f64,
    /// Coefficient of the previous move's `xhat_0` (DPM-Solver++'s second order term).
    #[serde(default)]
    pub a_prev: f64,
}

impl StepCoeffs {
    fn from_y(sched: &Schedule, t: usize, s: usize, a: f64, b: f64, c: f64) -> Self {
        let a_mu = sched.shift_fraction(s) - b * sched.shift_fraction(t);
        Self { t, s, a_x0: a, a_xt: b, a_mu, noise: c, a_prev: 0.0 }
    }

    /// A DPM-Solver++ move from t to s < t (docs/method.md, "Sampling", in y-space with `a = sqrt(abar)`,
    /// `s = sqrt(1 - abar)`, `lambda = ln(a / s)`, `h = lambda_s - lambda_t`): first order when
    /// `h_prev` is `None`, else second order (midpoint) with `r = h_prev / h`; `sde` adds the
    /// stochastic variant's noise. The move to s = 0 is first order and returns `xhat_0` itself.
    pub fn dpm(sched: &Schedule, t: usize, s: usize, h_prev: Option<f64>, sde: bool) -> Self {
        assert!(s < t && t <= sched.train_steps());
        if s == 0 {
            return Self::from_y(sched, t, s, 1.0, 0.0, 0.0);
        }
        let s_t = (1.0 - sched.abar(t)).sqrt();
        let (a_s, s_s) = (sched.abar(s).sqrt(), (1.0 - sched.abar(s)).sqrt());
        let h = Self::log_snr_step(sched, t, s);
        // y_s = A y_t + B (D + (D - D') / (2 r)) [+ noise z]
        let (a, b, noise) = if sde {
            (
                s_s / s_t * (-h).exp(),
                a_s * (1.0 - (-2.0 * h).exp()),
                s_s * (1.0 - (-2.0 * h).exp()).max(0.0).sqrt(),
            )
        } else {
            (s_s / s_t, -a_s * ((-h).exp() - 1.0), 0.0)
        };
        let mut c = Self::from_y(sched, t, s, b, a, noise);
        if let Some(hp) = h_prev {
            let half_over_r = 0.5 * h / hp;
            c.a_x0 = b * (1.0 + half_over_r);
            c.a_prev = -b * half_over_r;
        }
        c
    }

    /// `lambda_t - lambda_s` of this move (`h` of docs/method.md, "Sampling"; infinite for the move to 0).
    pub fn log_snr_step(sched: &Schedule, t: usize, s: usize) -> f64 {
        let l = |u: usize| (sched.abar(u).sqrt() / (1.0 - sched.abar(u)).sqrt()).ln();
        if s == 0 {
            f64::INFINITY
        } else {
            l(s) - l(t)
        }
    }

    /// A consistency move from t to s: the clean prediction noised afresh to s, `y_s = a_s
    /// yhat_0 + s_s z` (y_t itself is not kept: a consistency model maps any point of a
    /// trajectory to its clean end); the move to 0 returns `yhat_0`.
    pub fn consistency(sched: &Schedule, t: usize, s: usize) -> Self {
        assert!(s < t && t <= sched.train_steps());
        let ab_s = sched.abar(s);
        Self::from_y(sched, t, s, ab_s.sqrt(), 0.0, (1.0 - ab_s).max(0.0).sqrt())
    }

    /// Ancestral DDPM from t to s: the Gaussian posterior `q(y_s | y_t, y_0)` of the strided chain,
    /// with `abar_s` at the previous subsequence point (docs/method.md, "Sampling"; Lemma 2 when s = t - 1).
    pub fn ddpm(sched: &Schedule, t: usize, s: usize) -> Self {
        assert!(s < t && t <= sched.train_steps());
        let (ab_t, ab_s) = (sched.abar(t), sched.abar(s));
        let alpha = ab_t / ab_s;
        let a = ab_s.sqrt() * (1.0 - alpha) / (1.0 - ab_t);
        let b = alpha.sqrt() * (1.0 - ab_s) / (1.0 - ab_t);
        let var = (1.0 - ab_s) / (1.0 - ab_t) * (1.0 - alpha);
        Self::from_y(sched, t, s, a, b, var.max(0.0).sqrt())
    }

    /// DDIM from t to s with `eta_ddim` in [0, 1] (Song et al. eq. 12, in y-space).
    pub fn ddim(sched: &Schedule, t: usize, s: usize, eta_ddim: f64) -> Self {
        assert!(s < t && t <= sched.train_steps());
        let (ab_t, ab_s) = (sched.abar(t), sched.abar(s));
        let sig = eta_ddim * ((1.0 - ab_s) / (1.0 - ab_t) * (1.0 - ab_t / ab_s)).max(0.0).sqrt();
        let dir = (1.0 - ab_s - sig * sig).max(0.0).sqrt();
        let b = dir / (1.0 - ab_t).sqrt();
        let a = ab_s.sqrt() - b * ab_t.sqrt();
        Self::from_y(sched, t, s, a, b, sig)
    }

    /// The x-space variance of this move for a mode of scale `sigma` (CG scales its gradient by it).
    pub fn variance(&self, sigma: f64) -> f64 {
        (self.noise * sigma).powi(2)
    }
}

/// The reverse moves of a whole chain over `timesteps` (descending, 1-based), ending at t = 0.
pub fn reverse_plan(
    sched: &Schedule,
    sampler: SamplerKind,
    timesteps: &[usize],
    eta_ddim: f64,
) -> Result<Vec<StepCoeffs>> {
    if !(0.0..=1.0).contains(&eta_ddim) {
        return Err(Error::invalid(format!("eta_ddim must be in [0, 1], got {eta_ddim}")));
    }
    if timesteps.is_empty() || timesteps.windows(2).any(|w| w[0] <= w[1]) {
        return Err(Error::invalid("timesteps must be non-empty and strictly descending"));
    }
    Ok(timesteps
        .iter()
        .enumerate()
        .map(|(i, &t)| {
            let s = timesteps.get(i + 1).copied().unwrap_or(0);
            match sampler {
                SamplerKind::Ddpm => StepCoeffs::ddpm(sched, t, s),
                SamplerKind::Ddim => StepCoeffs::ddim(sched, t, s, eta_ddim),
                SamplerKind::Consistency => StepCoeffs::consistency(sched, t, s),
                SamplerKind::DpmPp2m | SamplerKind::DpmPp2mSde => {
                    // first order on the first move (no earlier xhat_0) and on the move to 0
                    // (diffusers' final_sigmas_type "zero"; with order 2 its lower_order_second
                    // changes nothing), second order in between
                    let h_prev = (i > 0).then(|| StepCoeffs::log_snr_step(sched, timesteps[i - 1], t));
                    StepCoeffs::dpm(sched, t, s, h_prev, sampler == SamplerKind::DpmPp2mSde)
                }
            }
        })
        .collect())
}

/// What the network's output means (docs/method.md, "Prediction types"); every method works on the `xhat_0`
/// it converts to.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
pub enum Prediction {
    /// The clean sample `xhat_0` itself (the paper's; files without the `prediction` key).
    #[default]
    #[serde(rename = "x0")]
    #[value(name = "x0")]
    X0,
    /// The noise `epshat` of y-space: `yhat_0 = (y_t - s_t epshat) / a_t`.
    #[serde(rename = "eps")]
    #[value(name = "eps")]
    Eps,
    /// The velocity `vhat = a_t eps - s_t y_0` (Salimans & Ho): `yhat_0 = a_t y_t - s_t vhat`.
    #[serde(rename = "v")]
    #[value(name = "v")]
    V,
    /// Karras et al. (2022)'s preconditioning in y-space for data of spread `sigma_data`:
    /// `yhat_0 = c_skip y_t + c_out f` with `c_skip = sd^2 a_t / (s_t^2 + a_t^2 sd^2)` and
    /// `c_out = s_t sd / sqrt(s_t^2 + a_t^2 sd^2)` (`sd` = `sigma_data`, the model's key), the
    /// linear estimate of `y_0` from `y_t` plus a residual of unit variance. At `sd` = 1 it is
    /// `v` with the output's sign flipped.
    #[serde(rename = "edm")]
    #[value(name = "edm")]
    Edm,
}

/// `c_skip` and `c_out` of [`Prediction::Edm`] at a step of `abar_t = abar` for a y-space
/// spread `sd`, with `(a, s) = (sqrt(abar), sqrt(1 - abar))`.
fn edm_coeffs(abar: f64, sd: f64) -> (f64, f64) {
    let (a, s) = (abar.sqrt(), (1.0 - abar).sqrt());
    let q = s * s + a * a * sd * sd;
    (sd * sd * a / q, s * sd / q.sqrt())
}

impl Prediction {
    /// Whether this is [`Prediction::X0`] (the key is then left out of model files).
    pub fn is_x0(&self) -> bool {
        *self == Prediction::X0
    }

    /// The name used in model metadata and on the command line.
    pub fn name(self) -> &'static str {
        match self {
            Prediction::X0 => "x0",
            Prediction::Eps => "eps",
            Prediction::V => "v",
            Prediction::Edm => "edm",
        }
    }

    /// Whether the conversion reads the data's spread `sigma_data` ([`Prediction::Edm`]).
    pub fn uses_sigma_data(self) -> bool {
        self == Prediction::Edm
    }

    /// What is wrong with a `sigma_data` of `sd` for this type, as a sentence that names it by
    /// `key` (`"metadata sigma_data"`, `"--sigma-data"`): `edm` needs a finite, positive one,
    /// the other types none.
    pub fn sigma_data_problem(self, sd: Option<f64>, key: &str) -> Option<String> {
        match (self.uses_sigma_data(), sd) {
            (true, None) => {
                Some(format!("prediction edm needs {key} (the y-space spread its conversion reads)"))
            }
            (true, Some(v)) if !(v > 0.0 && v.is_finite()) => {
                Some(format!("{key} must be finite and > 0, got {v}"))
            }
            (false, Some(_)) => {
                Some(format!("{key} is read only by prediction edm, not by {:?}", self.name()))
            }
            _ => None,
        }
    }

    /// How the network's output at step `t` becomes `xhat_0` in x-space (`None` for `x0`, whose
    /// output is used as it is, with no arithmetic). `sigma_data` is the y-space spread `edm`
    /// is preconditioned for; the other types ignore it.
    pub fn to_x0(self, sched: &Schedule, t: usize, sigma_data: f64) -> Option<ToX0> {
        let (a, s, m) = (sched.abar(t).sqrt(), (1.0 - sched.abar(t)).sqrt(), sched.shift_fraction(t));
        match self {
            Prediction::X0 => None,
            // xhat_0 = sigma (y_t - s epshat) / a with y_t = (x_t - m mu) / sigma
            Prediction::Eps => Some(ToX0 { c_x: 1.0 / a, c_mu: -m / a, c_f: -s / a }),
            // xhat_0 = sigma (a y_t - s vhat)
            Prediction::V => Some(ToX0 { c_x: a, c_mu: -a * m, c_f: -s }),
            // xhat_0 = sigma (c_skip y_t + c_out f)
            Prediction::Edm => {
                let (skip, out) = edm_coeffs(sched.abar(t), sigma_data);
                Some(ToX0 { c_x: skip, c_mu: -skip * m, c_f: out })
            }
        }
    }

    /// The conversions of every move of `plan` (`None` for `x0`).
    pub fn plan_to_x0(self, sched: &Schedule, plan: &[StepCoeffs], sigma_data: f64) -> Option<Vec<ToX0>> {
        plan.iter().map(|c| self.to_x0(sched, c.t, sigma_data)).collect()
    }

    /// The training target of one row (docs/method.md, "Prediction types"): `x_0` itself, the noise `eps`,
    /// `v = a_t eps - s_t x_0 / sigma` (y-space), or `edm`'s residual
    /// `(y_0 - c_skip y_t) / c_out = (s_t y_0 - sd^2 a_t eps) / (sd sqrt(s_t^2 + a_t^2 sd^2))`
    /// with `y_0 = x_0 / sigma`, for a row noised at step `t` with scale `sigma`.
    #[allow(clippy::too_many_arguments)]
    pub fn target<F: Float>(
        self,
        sched: &Schedule,
        t: usize,
        x0: &[F],
        eps: &[F],
        sigma: F,
        sigma_data: f64,
        out: &mut [F],
    ) {
        match self {
            Prediction::X0 => out.copy_from_slice(x0),
            Prediction::Eps => out.copy_from_slice(eps),
            Prediction::V => {
                let (a, s) = (cast::<F>(sched.abar(t).sqrt()), cast::<F>((1.0 - sched.abar(t)).sqrt()));
                for i in 0..out.len() {
                    out[i] = a * eps[i] - s * x0[i] / sigma;
                }
            }
            // with y_t = a y_0 + s eps: (1 - c_skip a) / c_out = c_out / sd^2 on y_0 and
            // c_skip s / c_out on eps, both free of cancellation
            Prediction::Edm => {
                let (skip, c_out) = edm_coeffs(sched.abar(t), sigma_data);
                let s = (1.0 - sched.abar(t)).sqrt();
                let (cy, ce) = (cast::<F>(c_out / (sigma_data * sigma_data)), cast::<F>(skip * s / c_out));
                for i in 0..out.len() {
                    out[i] = cy * x0[i] / sigma - ce * eps[i];
                }
            }
        }
    }
}

impl Prediction {
    /// The Min-SNR-gamma loss weight (Hang et al. 2023) of a row noised at step `t`, relative
    /// to this prediction's own squared error. With `snr = abar_t / (1 - abar_t)` (y-space),
    /// every type's weighted loss is `min(snr, gamma)` times the squared error of `yhat_0`, up
    /// to a constant per type: `x0`'s error is `sigma^2 |dy_0|^2`, `eps`'s `snr |dy_0|^2`,
    /// `v`'s `(snr + 1) |dy_0|^2` and `edm`'s `|dy_0|^2 / c_out^2 = (snr + 1 / sd^2) |dy_0|^2`,
    /// so the weights are `min(snr, gamma) / gamma`, `min(snr, gamma) / snr`,
    /// `min(snr, gamma) / (snr + 1)` and `min(snr, gamma) / (snr + 1 / sd^2)` (each at most 1).
    pub fn min_snr_weight(self, sched: &Schedule, t: usize, gamma: f64, sigma_data: f64) -> f64 {
        let abar = sched.abar(t);
        let snr = abar / (1.0 - abar);
        let m = snr.min(gamma);
        match self {
            Prediction::X0 => m / gamma,
            Prediction::Eps => m / snr,
            Prediction::V => m / (snr + 1.0),
            Prediction::Edm => m / (snr + 1.0 / (sigma_data * sigma_data)),
        }
    }

    /// The loss weight that makes a row's squared error that of its clean prediction,
    /// `|xhat_0 - x_0|^2` (x-space, `x0`'s own loss), for a row noised at step `t` with scale
    /// `sigma`: 1 for `x0`, `sigma^2 (1 - abar_t)` for `v` (`xhat_0 = ... - sigma s_t vhat`),
    /// `sigma^2 / snr_t` for `eps` (`xhat_0 = ... - sigma (s_t / a_t) epshat`) and
    /// `sigma^2 c_out^2` for `edm`.
    pub fn x0_weight(self, sched: &Schedule, t: usize, sigma: f64, sigma_data: f64) -> f64 {
        let abar = sched.abar(t);
        match self {
            Prediction::X0 => 1.0,
            Prediction::Eps => sigma * sigma * (1.0 - abar) / abar,
            Prediction::V => sigma * sigma * (1.0 - abar),
            Prediction::Edm => {
                let (_, out) = edm_coeffs(abar, sigma_data);
                sigma * sigma * out * out
            }
        }
    }
}

/// The affine map from a network output `f` at one step to the clean prediction in x-space
/// (docs/method.md, "Prediction types"): `xhat_0 = c_x x_t + c_mu mu_L + c_f sigma_L f`. Its Jacobian in
/// `x_t` is `c_x I + c_f sigma_L (df/dx_t)`, which classifier guidance goes back through.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct ToX0 {
    /// Coefficient of `x_t`.
    pub c_x: f64,
    /// Coefficient of `mu_L`.
    pub c_mu: f64,
    /// Coefficient of `sigma_L f`.
    pub c_f: f64,
}

impl ToX0 {
    /// `f` (one row's network output) becomes `xhat_0` in place, for a row at `x_t` of mode
    /// `(mu, sigma)`.
    pub fn apply<F: Float>(&self, x_t: &[F], mu: &[F], sigma: F, f: &mut [F]) {
        let (cx, cm, cf) = (cast::<F>(self.c_x), cast::<F>(self.c_mu), cast::<F>(self.c_f) * sigma);
        for i in 0..f.len() {
            f[i] = cx * x_t[i] + cm * mu[i] + cf * f[i];
        }
    }
}

#[inline]
fn cast<F: Float>(v: f64) -> F {
    F::from(v).expect("f64 fits the float type")
}

/// Lemma 1's marginal: `x_t = sqrt(abar_t) x_0 + (eta_t/eta_T) mu + sqrt(1 - abar_t) sigma eps`.
pub fn noise_to<F: Float>(
    sched: &Schedule,
    t: usize,
    x0: &[F],
    mu: &[F],
    sigma: F,
    eps: &[F],
    out: &mut [F],
) {
    let (a, m, s) = (
        cast::<F>(sched.abar(t).sqrt()),
        cast::<F>(sched.shift_fraction(t)),
        cast::<F>((1.0 - sched.abar(t)).sqrt()),
    );
    for i in 0..out.len() {
        out[i] = a * x0[i] + m * mu[i] + s * sigma * eps[i];
    }
}

/// One forward step (Lemma 1): `x_t = sqrt(alpha_t) x_{t-1} + sqrt(1-alpha_t) sigma eps + d_t mu`
/// ([`Schedule::step_shift`]: `1 / eta_T` with the paper's shift).
pub fn forward_step<F: Float>(sched: &Schedule, t: usize, x_prev: &mut [F], mu: &[F], sigma: F, eps: &[F]) {
    let (a, b, m) = (
        cast::<F>(sched.alpha(t).sqrt()),
        cast::<F>((1.0 - sched.alpha(t)).sqrt()),
        cast::<F>(sched.step_shift(t)),
    );
    for i in 0..x_prev.len() {
        x_prev[i] = a * x_prev[i] + b * sigma * eps[i] + m * mu[i];
    }
}

/// One reverse move for one trajectory of mode (mu, sigma): `x_s` into `out` from `x_t`, the
/// network's `xhat0` and standard normals `z` (ignored when the move is noiseless); `prev` is the
/// previous move's `xhat0`, read only when the move has a second order term (`a_prev != 0`).
#[allow(clippy::too_many_arguments)]
pub fn reverse_step<F: Float>(
    c: &StepCoeffs,
    x_t: &[F],
    xhat0: &[F],
    prev: &[F],
    mu: &[F],
    sigma: F,
    z: &[F],
    out: &mut [F],
) {
    let (a0, at, am, an) =
        (cast::<F>(c.a_x0), cast::<F>(c.a_xt), cast::<F>(c.a_mu), cast::<F>(c.noise) * sigma);
    let ap = cast::<F>(c.a_prev);
    for i in 0..out.len() {
        let mut mean = a0 * xhat0[i] + at * x_t[i] + am * mu[i];
        if c.a_prev != 0.0 {
            mean = mean + ap * prev[i];
        }
        out[i] = if c.noise > 0.0 { mean + an * z[i] } else { mean };
    }
}
