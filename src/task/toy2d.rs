//! `toy2d` (paper Fig. 3, docs/tasks.md): four 2-D modes of unequal weight, one rare.
//!
//! Definition (fixed; every number below is normative for this task):
//! - Mode L is a Gaussian centred at a corner `c_L` of the square `[-2, 2]^2`, elongated
//!   like a short arc of the circle through the corners: standard deviation `SIGMA_T = 0.5`
//!   along the tangential direction `t_L = (-c_y, c_x) / |c|` and `SIGMA_R = 0.25` along the radial
//!   direction `r_L = c / |c|`, truncated to its 3-sigma ellipse (a draw with Mahalanobis
//!   distance `m_L(x) > 3` is redrawn), so every data point lies in its mode's region.
//! - Modes, centres and weights: 0 `NE` (2, 2) 0.40; 1 `NW` (-2, 2) 0.30;
//!   2 `SW` (-2, -2) 0.22; 3 `SE` (2, -2) 0.08 (the rare mode).
//! - Labeller g(x): the mode of smallest Mahalanobis distance
//!   `m_L(x)^2 = ((x - c_L).r_L / SIGMA_R)^2 + ((x - c_L).t_L / SIGMA_T)^2` (ties: lower index).
//! - Spurious: `min_L m_L(x) > 3`, i.e. outside every mode's 3-sigma ellipse. The ellipses
//!   are far apart (the closest points of neighbouring ellipses are 1.63 apart), so
//!   anything between modes is spurious, and the data's own spurious rate is exactly 0.
//! - Surrogate for guidance: the exact posterior of the (untruncated) mixture,
//!   `log p(L | x) = s_L - logsumexp_j s_j`, `s_j = log w_j - m_j(x)^2 / 2` (equal
//!   determinants cancel). Its argmax equals g(x) inside every mode's region.
//! - Generation: one Philox stream (`PhiloxStream::new(seed, 0x746f7932)`), consumed row by row: a uniform
//!   picks the mode by the cumulative weights, then pairs of normals until one lies inside the
//!   ellipse. So `generate(n, s)` is a prefix of `generate(n + m, s)`.

use std::path::Path;

use super::metrics::Metrics;
use super::plot::{bounds_2d, mode_color, Figure, Mark, LIGHT_GREY};
use super::{Samples, Task};
use crate::data::{Dataset, RowContext};
use crate::error::{Error, Result};
use crate::rng::PhiloxStream;

/// Mode centres `c_L`.
pub const CENTRES: [[f64; 2]; 4] = [[2.0, 2.0], [-2.0, 2.0], [-2.0, -2.0], [2.0, -2.0]];
/// Mode weights `w_L` (sum 1; mode 3 is rare).
pub const WEIGHTS: [f64; 4] = [0.40, 0.30, 0.22, 0.08];
/// Mode names.
pub const NAMES: [&str; 4] = ["NE", "NW", "SW", "SE"];
/// Standard deviation across the circumference (radial).
pub const SIGMA_R: f64 = 0.25;
/// Standard deviation along the circumference (tangential).
pub const SIGMA_T: f64 = 0.5;
/// Mahalanobis radius of each mode's region (3 sigma).
pub const REGION: f64 = 3.0;
/// Outline colour of the mode regions in plots.
const REGION_GREY: [u8; 3] = [120, 120, 120];
/// Philox tag of the generator.
const TAG_TOY2D: u32 = 0x746f_7932;

/// The toy2d task; see the module documentation for its definition.
#[derive(Clone, Copy, Debug, Default)]
pub struct Toy2d;

impl Toy2d {
    /// The task.
    pub fn new() -> Self {
        Toy2d
    }

    /// Radial and tangential unit vectors of mode L.
    fn frame(l: usize) -> ([f64; 2], [f64; 2]) {
        let c = CENTRES[l];
        let n = (c[0] * c[0] + c[1] * c[1]).sqrt();
        ([c[0] / n, c[1] / n], [-c[1] / n, c[0] / n])
    }

    /// Coordinates of x relative to mode L in sigma units: (radial, tangential).
    fn whitened(x: &[f64], l: usize) -> (f64, f64) {
        let (r, t) = Self::frame(l);
        let d = [x[0] - CENTRES[l][0], x[1] - CENTRES[l][1]];
        ((d[0] * r[0] + d[1] * r[1]) / SIGMA_R, (d[0] * t[0] + d[1] * t[1]) / SIGMA_T)
    }

    /// Squared Mahalanobis distance `m_L(x)^2` of x to mode L.
    pub fn mahalanobis2(x: &[f64], l: usize) -> f64 {
        let (a, b) = Self::whitened(x, l);
        a * a + b * b
    }

    /// The labeller on an f64 point: the mode of smallest Mahalanobis distance.
    pub fn nearest(x: &[f64]) -> (u32, f64) {
        (0..4).map(|l| (l as u32, Self::mahalanobis2(x, l))).fold((0, f64::INFINITY), |a, b| {
            if b.1 < a.1 {
                b
            } else {
                a
            }
        })
    }

    /// True when x is in no mode's 3-sigma ellipse.
    pub fn is_spurious(x: &[f32]) -> bool {
        Self::nearest(&[x[0] as f64, x[1] as f64]).1 > REGION * REGION
    }

    /// One point of mode L drawn from the truncated Gaussian.
    fn draw(rng: &mut PhiloxStream, l: usize) -> [f32; 2] {
        let (r, t) = Self::frame(l);
        loop {
            let (a, b) = (rng.normal(), rng.normal());
            if a * a + b * b <= REGION * REGION {
                let (dr, dt) = (a * SIGMA_R, b * SIGMA_T);
                let x = CENTRES[l][0] + dr * r[0] + dt * t[0];
                let y = CENTRES[l][1] + dr * r[1] + dt * t[1];
                return [x as f32, y as f32];
            }
        }
    }

    /// Points on the 3-sigma ellipse of mode L, closed.
    fn ellipse(l: usize) -> Vec<(f64, f64)> {
        let (r, t) = Self::frame(l);
        (0..=96)
            .map(|i| {
                let a = i as f64 / 96.0 * std::f64::consts::TAU;
                let (dr, dt) = (REGION * SIGMA_R * a.cos(), REGION * SIGMA_T * a.sin());
                (CENTRES[l][0] + dr * r[0] + dt * t[0], CENTRES[l][1] + dr * r[1] + dt * t[1])
            })
            .collect()
    }
}

impl Task for Toy2d {
    fn name(&self) -> &'static str {
        "toy2d"
    }

    fn dim(&self) -> usize {
        2
    }

    fn modes(&self) -> usize {
        4
    }

    fn label_names(&self) -> Vec<String> {
        NAMES.iter().map(|s| s.to_string()).collect()
    }

    fn generate(&self, n: usize, seed: u64) -> Result<Dataset> {
        let mut rng = PhiloxStream::new(seed, TAG_TOY2D);
        let mut x = Vec::with_capacity(2 * n);
        let mut labels = Vec::with_capacity(n);
        for _ in 0..n {
            let u = rng.uniform();
            let mut acc = 0.0;
            let l = WEIGHTS.iter().position(|w| {
                acc += w;
                u < acc
            });
            let p = Self::draw(&mut rng, l.unwrap_or(3));
            labels.push(self.label(&p, RowContext::none()));
            x.extend(p);
        }
        let mut d = Dataset::new(2, x, labels, 4);
        d.label_names = self.label_names();
        Ok(d)
    }

    fn label(&self, x: &[f32], _ctx: RowContext<'_>) -> u32 {
        Self::nearest(&[x[0] as f64, x[1] as f64]).0
    }

    fn soft_log_posterior(&self, x: &[f64], target: u32, _ctx: RowContext<'_>) -> (f64, Vec<f64>) {
        // s_j = log w_j - m_j^2 / 2, grad s_j = -Sigma_j^{-1} (x - c_j).
        let mut s = [0.0f64; 4];
        let mut g = [[0.0f64; 2]; 4];
        for l in 0..4 {
            let (a, b) = Self::whitened(x, l);
            s[l] = WEIGHTS[l].ln() - 0.5 * (a * a + b * b);
            let (r, t) = Self::frame(l);
            for i in 0..2 {
                g[l][i] = -(a / SIGMA_R * r[i] + b / SIGMA_T * t[i]);
            }
        }
        let mx = s.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
        let z: f64 = s.iter().map(|v| (v - mx).exp()).sum();
        let lse = mx + z.ln();
        let tgt = (target as usize).min(3);
        let mut grad = g[tgt].to_vec();
        for l in 0..4 {
            let p = (s[l] - lse).exp();
            for i in 0..2 {
                grad[i] -= p * g[l][i];
            }
        }
        (s[tgt] - lse, grad)
    }

    fn has_covariance_ratios(&self) -> bool {
        true
    }

    fn score(&self, samples: &Samples<'_>, held_out: &Dataset) -> Result<Metrics> {
        samples.check(2, 4, held_out.len())?;
        if held_out.dim != 2 || held_out.k != 4 {
            return Err(Error::data(format!(
                "held-out data has D = {}, k = {}; toy2d needs D = 2, k = 4",
                held_out.dim, held_out.k
            )));
        }
        let labels = self.label_all(samples, held_out);
        let spurious: Vec<bool> = samples.x.chunks_exact(2).map(Self::is_spurious).collect();
        Metrics::classify(self.name(), &self.label_names(), samples.requested, &labels, Some(&spurious))
    }

    fn plot(&self, path: &Path, data: &Dataset, samples: &Samples<'_>) -> Result<()> {
        samples.check(2, 4, usize::MAX)?;
        let ((x0, x1), (y0, y1)) = bounds_2d(&[&data.x, samples.x], 0.05);
        // Always show the whole square of modes; never zoom out past +-10 for stray samples.
        let lim = x0.abs().max(x1.abs()).max(y0.abs()).max(y1.abs()).clamp(3.5, 10.0);
        let mut f = Figure::new(1180, 900, (-lim, lim), (-lim, lim));
        f.reserve_legend(290);
        f.axes("x", "y");
        f.scatter(&data.x, LIGHT_GREY, 2.0, 1.0);
        for l in 0..4 {
            f.polyline(&Self::ellipse(l), REGION_GREY, 1.0);
        }
        let mut legend = vec![
            (format!("data ({})", data.len()), LIGHT_GREY, Mark::Dot),
            ("3-sigma regions".to_string(), REGION_GREY, Mark::Line),
        ];
        for l in 0..4u32 {
            let pts: Vec<f32> = samples
                .x
                .chunks_exact(2)
                .zip(samples.requested)
                .filter(|(_, &m)| m == l)
                .flat_map(|(p, _)| p.iter().copied())
                .collect();
            if !pts.is_empty() {
                f.scatter(&pts, mode_color(l as usize), 2.5, 0.7);
                let name = format!("{} ({})", NAMES[l as usize], pts.len() / 2);
                legend.push((name, mode_color(l as usize), Mark::Dot));
            }
        }
        f.legend(&legend);
        f.title("toy2d: samples by requested mode");
        f.save(path)
    }
}
