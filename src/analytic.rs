//! An exact denoiser for Gaussian data per mode, used to test samplers without a network.
//!
//! For data `x_0 ~ N(a_L, s_L^2 I)` of mode L with weight r_L, the coupled forward process
//! (docs/method.md, "The coupled forward process") makes `x_t | L ~ N(sqrt(abar_t) a_L + m_t(L), v_L I)` with
//! `v_L = abar_t s_L^2 + (1 - abar_t) sigma_L^2`, so `E[x_0 | x_t]` is a posterior-weighted sum of
//! per-mode linear predictors. A sampler that is correct reproduces the data from each component.

use crate::prior::Prior;
use crate::schedule::Schedule;

/// Gaussian data per mode: `x_0 ~ N(means[L], stds[L]^2 I)` with mixture weights.
#[derive(Clone, Debug)]
pub struct GaussianModes {
    /// Mean of each mode, `[k][D]`.
    pub means: Vec<Vec<f64>>,
    /// Standard deviation of each mode (the same in every dimension).
    pub stds: Vec<f64>,
    /// Mixture weight of each mode (sums to 1).
    pub weights: Vec<f64>,
}

impl GaussianModes {
    /// `E[x_0 | x_t]` at step t (>= 1) when data are coupled to `prior` (the network's ideal output:
    /// it does not know the mode).
    pub fn posterior_mean(&self, sched: &Schedule, prior: &Prior, t: usize, x_t: &[f64], out: &mut [f64]) {
        let d = x_t.len();
        let ab = sched.abar(t);
        let f = sched.shift_fraction(t);
        let k = self.means.len();
        let mut logw = vec![0.0; k];
        let mut preds = vec![vec![0.0; d]; k];
        for l in 0..k {
            let v = ab * self.stds[l].powi(2) + (1.0 - ab) * prior.sigmas[l].powi(2);
            let mut r2 = 0.0;
            for j in 0..d {
                let m = ab.sqrt() * self.means[l][j] + f * prior.means[l][j];
                let e = x_t[j] - m;
                r2 += e * e;
                preds[l][j] = self.means[l][j] + ab.sqrt() * self.stds[l].powi(2) / v * e;
            }
            logw[l] = self.weights[l].ln() - 0.5 * d as f64 * v.ln() - 0.5 * r2 / v;
        }
        let mx = logw.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
        let w: Vec<f64> = logw.iter().map(|l| (l - mx).exp()).collect();
        let z: f64 = w.iter().sum();
        for j in 0..d {
            out[j] = (0..k).map(|l| w[l] * preds[l][j]).sum::<f64>() / z;
        }
    }
}

/// [`GaussianModes`]' exact denoiser behind the CPU engine's network interface, so the batched
/// [`crate::sampler::Sampler`] can be tested without a network.
#[derive(Clone, Debug)]
pub struct AnalyticNet {
    /// The Gaussian data the denoiser is exact for.
    pub data: GaussianModes,
    /// The noise schedule the chain runs on.
    pub schedule: Schedule,
    /// The prior the data are coupled to.
    pub prior: Prior,
}

impl crate::sampler::CpuNet for AnalyticNet {
    type Step = usize;
    type Scene = ();
    type Scratch = Vec<f64>;

    fn dim(&self) -> usize {
        self.prior.dim()
    }
    fn step(&self, t: usize) -> usize {
        t
    }
    fn scene(&self, _: Option<crate::backend::SceneRef>) -> crate::Result<Option<()>> {
        Ok(None)
    }
    fn denoise(
        &self,
        x: &[f32],
        rows: usize,
        t: &usize,
        _: Option<&()>,
        _: Option<&[f32]>,
        _: Option<&[u32]>,
        scratch: &mut Vec<f64>,
        out: &mut [f32],
    ) {
        let d = self.dim();
        scratch.resize(2 * d, 0.0);
        for r in 0..rows {
            let (xi, xo) = scratch.split_at_mut(d);
            for j in 0..d {
                xi[j] = x[r * d + j] as f64;
            }
            self.data.posterior_mean(&self.schedule, &self.prior, *t, xi, xo);
            for j in 0..d {
                out[r * d + j] = xo[j] as f32;
            }
        }
    }
}
