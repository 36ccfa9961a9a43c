//! The Gaussian-mixture prior, one component per mode (docs/method.md, "The prior"), its separation report,
//! and mode assignment for requests (mixture draws and exact stratified quotas, docs/method.md, "Sampling"
//! and "Determinism").

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::rng::{self, PhiloxStream};
use crate::stats;

/// How the k simplex vertices are placed in R^D, or the sphere arrangement for k > D+1 (docs/method.md, "The
/// prior").
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Embedding {
    /// The paper's: the first k coordinates (needs k <= D).
    Pad,
    /// Coordinates in an orthonormal basis of the sum-zero subspace (k - 1 dims; k <= D+1).
    Helmert,
    /// A seeded random orthonormal map of the Helmert coordinates over all D dims (k <= D+1).
    Spread,
    /// k points of maximal minimum distance on the sphere of radius delta (any k; regular k-gon in 2-D).
    Sphere,
}

/// The rule that picks sigma from a confidence level c (docs/method.md, "The prior").
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum SigmaRule {
    /// As printed in the paper: `sigma sqrt(chi2_{D,c}) <= d`.
    Paper,
    /// Balls do not overlap: `sigma sqrt(chi2_{D,c}) <= d / 2`.
    Disjoint,
}

impl SigmaRule {
    /// The largest allowed c-ball radius for pairwise distance d.
    pub fn radius_limit(self, d: f64) -> f64 {
        match self {
            SigmaRule::Paper => d,
            SigmaRule::Disjoint => d / 2.0,
        }
    }
}

/// Where sigma comes from.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SigmaChoice {
    /// A given value (default 1).
    Given(f64),
    /// The largest sigma a rule allows at the spec's confidence.
    Rule(SigmaRule),
}

/// Everything that defines a geometric (non-empirical) prior.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PriorSpec {
    /// Number of modes k.
    pub modes: usize,
    /// Data dimension D.
    pub dim: usize,
    /// Radius delta: every mean has this norm.
    pub delta: f64,
    /// `None`: pad when k <= D, helmert when k = D+1, else sphere.
    pub embedding: Option<Embedding>,
    /// How sigma is chosen.
    pub sigma: SigmaChoice,
    /// Confidence level c of the sigma rules and the report.
    pub confidence: f64,
    /// Seed of the `spread` map and the `sphere` repulsion start.
    pub seed: u64,
    /// Mixture weights; `None` means uniform.
    pub weights: Option<Vec<f64>>,
}

impl PriorSpec {
    /// A spec with the defaults of `dmc prior`: sigma 1, confidence 0.95, seed 0, uniform weights.
    pub fn new(modes: usize, dim: usize, delta: f64) -> Self {
        Self {
            modes,
            dim,
            delta,
            embedding: None,
            sigma: SigmaChoice::Given(1.0),
            confidence: 0.95,
            seed: 0,
            weights: None,
        }
    }
}

/// A k-component isotropic Gaussian mixture in normalised data space.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Prior {
    /// Component means `mu_L`, k rows of D.
    pub means: Vec<Vec<f64>>,
    /// Component scales `sigma_L`.
    pub sigmas: Vec<f64>,
    /// Mixture weights `r_L` (sum 1).
    pub weights: Vec<f64>,
}

fn check_confidence(c: f64) -> Result<()> {
    if !(c > 0.0 && c < 1.0) {
        return Err(Error::invalid(format!("confidence must be inside (0, 1), got {c}")));
    }
    Ok(())
}

fn check_weights(w: &[f64], k: usize) -> Result<Vec<f64>> {
    if w.len() != k {
        return Err(Error::invalid(format!("weights: {} given for {k} modes", w.len())));
    }
    if w.iter().any(|&x| !(x >= 0.0 && x.is_finite())) {
        return Err(Error::invalid("weights must be finite and non-negative"));
    }
    normalized(w).ok_or_else(|| Error::invalid("weights must not all be zero"))
}

/// `w / sum(w)` for finite non-negative weights, scaled by the largest first so the sum cannot
/// overflow (`1e308` x 4 is four equal weights); `None` when all are zero.
pub fn normalized(w: &[f64]) -> Option<Vec<f64>> {
    let s: f64 = w.iter().sum();
    if s.is_finite() {
        // the plain quotient when the sum is representable (the same bits as always)
        return (s > 0.0).then(|| w.iter().map(|x| x / s).collect());
    }
    let m = w.iter().copied().fold(0.0, f64::max);
    if m.is_nan() || m <= 0.0 {
        return None;
    }
    let s: f64 = w.iter().map(|x| x / m).sum();
    Some(w.iter().map(|x| x / m / s).collect())
}

/// Unit simplex vertices `v_i = sqrt(k/(k-1)) (e_i - 1/k)` in R^k.
fn simplex_vertices(k: usize) -> Vec<Vec<f64>> {
    let s = (k as f64 / (k as f64 - 1.0)).sqrt();
    (0..k).map(|i| (0..k).map(|j| s * (if i == j { 1.0 } else { 0.0 } - 1.0 / k as f64)).collect()).collect()
}

/// Coordinates of x (in R^k, sum-zero) in the Helmert basis `h_j = (1,..,1,-j,0,..)/sqrt(j(j+1))`.
fn helmert_coords(x: &[f64]) -> Vec<f64> {
    let k = x.len();
    (1..k)
        .map(|j| {
            let s: f64 = x[..j].iter().sum::<f64>() - j as f64 * x[j];
            s / ((j * (j + 1)) as f64).sqrt()
        })
        .collect()
}

/// A seeded D x m matrix with orthonormal columns (Gram–Schmidt on Philox normals), column-major.
fn random_orthonormal(d: usize, m: usize, seed: u64) -> Vec<Vec<f64>> {
    let mut g = PhiloxStream::new(seed, 0x5052_4952); // "PRIR"
    let mut cols: Vec<Vec<f64>> = Vec::with_capacity(m);
    while cols.len() < m {
        let mut v: Vec<f64> = (0..d).map(|_| g.normal()).collect();
        for _ in 0..2 {
            for c in &cols {
                let p: f64 = v.iter().zip(c).map(|(a, b)| a * b).sum();
                v.iter_mut().zip(c).for_each(|(a, b)| *a -= p * b);
            }
        }
        let n = v.iter().map(|a| a * a).sum::<f64>().sqrt();
        if n > 1e-6 {
            cols.push(v.into_iter().map(|a| a / n).collect());
        }
    }
    cols
}

/// k points on the unit sphere in R^D with (locally) maximal minimum distance: the regular k-gon
/// for D = 2, else a deterministic repulsion solution (seeded start, projected gradient steps on
/// a Riesz energy of growing exponent).
fn sphere_points(k: usize, d: usize, seed: u64) -> Vec<Vec<f64>> {
    if d == 2 {
        return (0..k)
            .map(|i| {
                let a = std::f64::consts::PI / k as f64 + std::f64::consts::TAU * i as f64 / k as f64;
                vec![a.cos(), a.sin()]
            })
            .collect();
    }
    let mut g = PhiloxStream::new(seed, 0x5350_4852); // "SPHR"
    let norm = |v: &mut Vec<f64>| {
        let n = v.iter().map(|a| a * a).sum::<f64>().sqrt();
        v.iter_mut().for_each(|a| *a /= n);
    };
    let mut p: Vec<Vec<f64>> = (0..k)
        .map(|_| {
            let mut v: Vec<f64> = (0..d).map(|_| g.normal()).collect();
            norm(&mut v);
            v
        })
        .collect();
    for (exp, iters) in [(2.0f64, 1500), (8.0, 1500), (32.0, 2000)] {
        for it in 0..iters {
            let lr = 0.05 / (1.0 + it as f64 / 300.0);
            let mut grad = vec![vec![0.0; d]; k];
            let mut dmin = f64::INFINITY;
            for i in 0..k {
                for j in 0..k {
                    if i != j {
                        dmin = dmin.min(dist(&p[i], &p[j]));
                    }
                }
            }
            for i in 0..k {
                for j in 0..k {
                    if i == j {
                        continue;
                    }
                    let r = dist(&p[i], &p[j]).max(1e-9);
                    // repulsion ~ (dmin/r)^(exp+1) / r, normalised so large exponents stay stable
                    let w = (dmin / r).powf(exp + 1.0) / r;
                    for c in 0..d {
                        grad[i][c] += w * (p[i][c] - p[j][c]);
                    }
                }
            }
            for i in 0..k {
                let gn = grad[i].iter().map(|a| a * a).sum::<f64>().sqrt().max(1e-12);
                for c in 0..d {
                    p[i][c] += lr * grad[i][c] / gn;
                }
                norm(&mut p[i]);
            }
        }
    }
    p
}

fn dist(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| (x - y).powi(2)).sum::<f64>().sqrt()
}

impl Embedding {
    /// The default: pad when k <= D, helmert when k = D+1, else sphere (docs/method.md, "The prior").
    pub fn default_for(k: usize, d: usize) -> Self {
        if k <= d {
            Embedding::Pad
        } else if k == d + 1 {
            Embedding::Helmert
        } else {
            Embedding::Sphere
        }
    }
}

impl Prior {
    /// Build a geometric prior from a spec (docs/method.md, "The prior").
    pub fn build(spec: &PriorSpec) -> Result<Self> {
        let (k, d, delta) = (spec.modes, spec.dim, spec.delta);
        if k < 2 {
            return Err(Error::invalid(format!("modes must be at least 2, got {k}")));
        }
        if d == 0 {
            return Err(Error::invalid("dim must be at least 1"));
        }
        if k > crate::limits::MAX_MODES {
            return Err(Error::invalid(format!(
                "modes k = {k} is more than {} (the separation report compares every pair)",
                crate::limits::MAX_MODES
            )));
        }
        crate::limits::check_memory("the prior's means", crate::limits::bytes_of(&[k, k.max(d), 2], 8))?;
        if !(delta > 0.0 && delta.is_finite()) {
            return Err(Error::invalid(format!("delta must be positive, got {delta}")));
        }
        check_confidence(spec.confidence)?;
        let emb = spec.embedding.unwrap_or(Embedding::default_for(k, d));
        let unit: Vec<Vec<f64>> = match emb {
            Embedding::Pad => {
                if k > d {
                    return Err(Error::invalid(format!(
                        "embedding pad needs modes <= dim (got k = {k}, D = {d}); use helmert (k <= D+1) or sphere"
                    )));
                }
                simplex_vertices(k)
                    .into_iter()
                    .map(|v| (0..d).map(|j| v.get(j).copied().unwrap_or(0.0)).collect())
                    .collect()
            }
            Embedding::Helmert | Embedding::Spread => {
                if k > d + 1 {
                    return Err(Error::invalid(format!(
                        "embedding {} needs modes <= dim + 1 (got k = {k}, D = {d}); use sphere",
                        if emb == Embedding::Helmert { "helmert" } else { "spread" }
                    )));
                }
                let coords: Vec<Vec<f64>> = simplex_vertices(k).iter().map(|v| helmert_coords(v)).collect();
                if emb == Embedding::Helmert {
                    coords
                        .into_iter()
                        .map(|c| (0..d).map(|j| c.get(j).copied().unwrap_or(0.0)).collect())
                        .collect()
                } else {
                    let q = random_orthonormal(d, k - 1, spec.seed);
                    coords
                        .iter()
                        .map(|c| (0..d).map(|r| (0..k - 1).map(|j| q[j][r] * c[j]).sum()).collect())
                        .collect()
                }
            }
            Embedding::Sphere => {
                if d == 1 && k > 2 {
                    return Err(Error::invalid(format!("a 1-D sphere holds only 2 points, got k = {k}")));
                }
                sphere_points(k, d, spec.seed)
            }
        };
        let means: Vec<Vec<f64>> =
            unit.into_iter().map(|v| v.into_iter().map(|x| delta * x).collect()).collect();
        let weights = match &spec.weights {
            Some(w) => check_weights(w, k)?,
            None => vec![1.0 / k as f64; k],
        };
        let mut prior = Prior { means, sigmas: vec![1.0; k], weights };
        let sigma = match spec.sigma {
            SigmaChoice::Given(s) => {
                if !(s > 0.0 && s.is_finite()) {
                    return Err(Error::invalid(format!("sigma must be positive, got {s}")));
                }
                s
            }
            SigmaChoice::Rule(rule) => {
                let dmin = prior.min_distance().0;
                rule.radius_limit(dmin) / stats::chi2_quantile(d, spec.confidence).sqrt()
            }
        };
        prior.sigmas = vec![sigma; k];
        Ok(prior)
    }

    /// The unimodal baseline's prior: k copies of N(0, I) (plain DDPM, docs/method.md, "The coupled forward
    /// process").
    pub fn standard(k: usize, d: usize) -> Self {
        Prior { means: vec![vec![0.0; d]; k], sigmas: vec![1.0; k], weights: vec![1.0 / k as f64; k] }
    }

    /// The empirical prior ("EM"): per mode, the mean of its normalised data and the root mean
    /// per-dimension variance; weights are the label frequencies (docs/method.md, "The prior").
    pub fn empirical(x: &[f64], d: usize, labels: &[usize], k: usize) -> Result<Self> {
        if k < 2 {
            return Err(Error::invalid(format!("modes must be at least 2, got {k}")));
        }
        if d == 0 || x.len() != labels.len() * d {
            return Err(Error::data(format!(
                "x has {} numbers, expected {} rows x {d}",
                x.len(),
                labels.len()
            )));
        }
        let mut sum = vec![vec![0.0; d]; k];
        let mut sq = vec![vec![0.0; d]; k];
        let mut count = vec![0usize; k];
        for (row, &l) in x.chunks(d).zip(labels) {
            if l >= k {
                return Err(Error::data(format!("label {l} out of range 0..{k}")));
            }
            count[l] += 1;
            for j in 0..d {
                sum[l][j] += row[j];
                sq[l][j] += row[j] * row[j];
            }
        }
        if let Some(l) = count.iter().position(|&c| c < 2) {
            return Err(Error::data(format!(
                "mode {l} has {} samples; the empirical prior needs at least 2",
                count[l]
            )));
        }
        let n: usize = count.iter().sum();
        let mut means = Vec::with_capacity(k);
        let mut sigmas = Vec::with_capacity(k);
        for l in 0..k {
            let c = count[l] as f64;
            let m: Vec<f64> = sum[l].iter().map(|s| s / c).collect();
            let var: f64 = (0..d).map(|j| (sq[l][j] / c - m[j] * m[j]).max(0.0)).sum::<f64>() / d as f64;
            if var.is_nan() || var <= 0.0 {
                return Err(Error::data(format!(
                    "mode {l} has zero variance; the empirical prior needs spread"
                )));
            }
            means.push(m);
            sigmas.push(var.sqrt());
        }
        let weights = count.iter().map(|&c| c as f64 / n as f64).collect();
        Ok(Prior { means, sigmas, weights })
    }

    /// Number of modes k.
    pub fn modes(&self) -> usize {
        self.means.len()
    }
    /// Data dimension D.
    pub fn dim(&self) -> usize {
        self.means.first().map_or(0, |m| m.len())
    }

    /// Every pairwise distance `|mu_i - mu_j|`, i < j.
    pub fn pairwise(&self) -> Vec<(usize, usize, f64)> {
        let k = self.modes();
        let mut v = Vec::new();
        for i in 0..k {
            for j in i + 1..k {
                v.push((i, j, dist(&self.means[i], &self.means[j])));
            }
        }
        v
    }

    /// The closest pair and its distance.
    pub fn min_distance(&self) -> (f64, usize, usize) {
        self.pairwise()
            .into_iter()
            .fold((f64::INFINITY, 0, 0), |acc, (i, j, d)| if d < acc.0 { (d, i, j) } else { acc })
    }

    /// The separation report at confidence c (docs/method.md, "The prior").
    pub fn separation(&self, confidence: f64) -> Result<Separation> {
        check_confidence(confidence)?;
        let d = self.dim();
        let chi2_exact = stats::chi2_quantile(d, confidence);
        let chi2_wh = stats::chi2_quantile_wh(d, confidence);
        let pairs: Vec<PairSeparation> = self
            .pairwise()
            .into_iter()
            .map(|(i, j, dist)| {
                // Equal sigmas: the Bayes error of two isotropic Gaussians is Phi(-d / (2 sigma));
                // unequal sigmas use the larger one (a conservative stand-in).
                let s = self.sigmas[i].max(self.sigmas[j]);
                PairSeparation { i, j, distance: dist, bayes_error: stats::normal_cdf(-dist / (2.0 * s)) }
            })
            .collect();
        let worst = pairs.iter().cloned().fold(None::<PairSeparation>, |w, p| match w {
            Some(w) if w.bayes_error >= p.bayes_error => Some(w),
            _ => Some(p),
        });
        let (dmin, _, _) = self.min_distance();
        let smax = self.sigmas.iter().cloned().fold(0.0, f64::max);
        let radius = smax * chi2_exact.sqrt();
        let rules = [SigmaRule::Paper, SigmaRule::Disjoint]
            .into_iter()
            .map(|rule| {
                let limit = rule.radius_limit(dmin);
                RuleVerdict {
                    rule,
                    radius,
                    limit,
                    holds: radius <= limit,
                    max_sigma: limit / chi2_exact.sqrt(),
                }
            })
            .collect();
        Ok(Separation {
            confidence,
            chi2_exact,
            chi2_wilson_hilferty: chi2_wh,
            min_distance: dmin,
            pairs,
            worst_pair: worst,
            rules,
        })
    }

    /// The mode of trajectory n in a mixture draw: the first L with `u < r_0 + .. + r_L`,
    /// u from Philox stream `0xffffffff` (docs/method.md, "Determinism").
    pub fn draw_mode(weights: &[f64], key: [u32; 2], n: u64) -> usize {
        let u = rng::mode_uniform(key, n);
        let mut acc = 0.0;
        for (l, w) in weights.iter().enumerate() {
            acc += w;
            if u < acc {
                return l;
            }
        }
        weights.iter().rposition(|&w| w > 0.0).unwrap_or(0)
    }
}

/// Exact stratified quotas of n over weights by largest remainders (ties to the lower index);
/// they sum to n exactly.
pub fn stratified_quotas(n: usize, weights: &[f64]) -> Result<Vec<usize>> {
    let w = check_weights(weights, weights.len())?;
    let exact: Vec<f64> = w.iter().map(|x| x * n as f64).collect();
    let mut q: Vec<usize> = exact.iter().map(|x| (x.floor() as usize).min(n)).collect();
    let mut order: Vec<usize> = (0..w.len()).collect();
    order.sort_by(|&a, &b| {
        (exact[b] - exact[b].floor()).total_cmp(&(exact[a] - exact[a].floor())).then(a.cmp(&b))
    });
    // For n beyond 2^53 the floors are rounded and may sum past n: take the excess back from
    // the smallest remainders first (u128: the sum of k values <= n cannot wrap).
    let mut sum: u128 = q.iter().map(|&v| v as u128).sum();
    while sum > n as u128 {
        for &i in order.iter().rev() {
            let take = (q[i] as u128).min(sum - n as u128);
            q[i] -= take as usize;
            sum -= take;
        }
    }
    // The rest by largest remainders, spread evenly: no loop runs longer than k x (left / k + 1).
    let mut left = n - sum as usize;
    let k = q.len();
    let per = left / k;
    if per > 0 {
        for v in q.iter_mut() {
            *v += per;
        }
        left -= per * k;
    }
    for &i in order.iter().take(left) {
        q[i] += 1;
    }
    Ok(q)
}

/// One pair's separation.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct PairSeparation {
    /// The first component.
    pub i: usize,
    /// The second component.
    pub j: usize,
    /// Distance between their means.
    pub distance: f64,
    /// Bayes error of telling the two components apart with equal priors.
    pub bayes_error: f64,
}

/// A chi-square ball rule's verdict for the prior's sigma.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct RuleVerdict {
    /// The rule.
    pub rule: SigmaRule,
    /// `sigma sqrt(chi2_{D,c})` (largest sigma).
    pub radius: f64,
    /// The rule's limit on the radius.
    pub limit: f64,
    /// Whether the prior satisfies it.
    pub holds: bool,
    /// The largest sigma the rule allows.
    pub max_sigma: f64,
}

/// The separation report (docs/method.md, "The prior").
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Separation {
    /// Confidence level c.
    pub confidence: f64,
    /// `chi2_{D,c}`, exact.
    pub chi2_exact: f64,
    /// `chi2_{D,c}` by Wilson–Hilferty.
    pub chi2_wilson_hilferty: f64,
    /// Smallest distance between two means.
    pub min_distance: f64,
    /// Every pair of components.
    pub pairs: Vec<PairSeparation>,
    /// The pair with the largest Bayes error.
    pub worst_pair: Option<PairSeparation>,
    /// Each rule's verdict.
    pub rules: Vec<RuleVerdict>,
}
