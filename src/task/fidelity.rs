//! Fidelity (docs/tasks.md, "Fidelity: precision and recall"): how well the samples of one mode reproduce
//! that mode's held-out data, beyond carrying its label.
//!
//! - **Improved precision and recall** (Kynkäänniemi et al. 2019, k = [`PR_K`]): for a point z
//!   of a set, `radius(z)` is the Euclidean distance to its k-th nearest neighbour in the same
//!   set (itself excluded). Precision is the fraction of samples that lie inside the ball of
//!   some data point; recall the fraction of data points inside the ball of some sample. Both
//!   sets are cut to their first `n = min(n_data, n_samples)` rows, so neither side's larger
//!   size inflates its balls' coverage. Identical sets give 1 / 1, far-apart sets 0 / 0, and a
//!   collapsed copy (all samples on a few data points) precision 1 with low recall.
//! - **Covariance eigenvalue ratios** (toy2d): both eigenvalues of a mode's sample covariance,
//!   largest first, each divided by the same eigenvalue of the data's (ideal 1; below 1 means
//!   the samples are narrower than the data along that axis).
//!
//! Brute force over all pairs with O(n) memory; rows run in parallel but every result is a
//! count or a per-row minimum, so it never depends on the thread count. A non-finite value in
//! either set makes the result NaN (a metric never hides a broken sample).

use rayon::prelude::*;

/// Neighbour rank k of the precision/recall balls (Kynkäänniemi et al. use k = 3..5; dmc: 5,
/// docs/tasks.md, "Fidelity: precision and recall").
pub const PR_K: usize = 5;

/// Precision and recall of one set of samples against one set of data.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PrecisionRecall {
    /// Fraction of the samples inside some data point's k-NN ball (NaN for non-finite input).
    pub precision: f64,
    /// Fraction of the data points inside some sample's k-NN ball (NaN for non-finite input).
    pub recall: f64,
    /// Rows used from each side, `min(n_data, n_samples)`.
    pub n: usize,
}

/// Squared Euclidean distance, accumulated in eight f32 lanes (vectorises) and then summed in
/// a fixed order. Exactly symmetric: `(x - y)^2 == (y - x)^2` in floating point.
pub(crate) fn sq_dist(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0f32; 8];
    let (ca, cb) = (a.chunks_exact(8), b.chunks_exact(8));
    let (ra, rb) = (ca.remainder(), cb.remainder());
    for (x, y) in ca.zip(cb) {
        for l in 0..8 {
            let d = x[l] - y[l];
            acc[l] += d * d;
        }
    }
    let mut tail = 0f32;
    for (x, y) in ra.iter().zip(rb) {
        let d = x - y;
        tail += d * d;
    }
    ((acc[0] + acc[4]) + (acc[1] + acc[5])) + ((acc[2] + acc[6]) + (acc[3] + acc[7])) + tail
}

/// Squared distance from every row of `x` (`[n, d]`) to its k-th nearest other row.
/// Needs `n > k`.
pub fn kth_neighbour_sq(x: &[f32], d: usize, k: usize) -> Vec<f32> {
    let n = x.len() / d;
    assert!(k >= 1 && n > k, "k-th neighbour needs more than k = {k} rows, got {n}");
    (0..n)
        .into_par_iter()
        .map(|i| {
            let xi = &x[i * d..(i + 1) * d];
            // the k smallest distances so far, ascending
            let mut best = vec![f32::INFINITY; k];
            for (j, xj) in x.chunks_exact(d).enumerate() {
                if j == i {
                    continue;
                }
                let s = sq_dist(xi, xj);
                if s < best[k - 1] {
                    let mut p = k - 1;
                    while p > 0 && best[p - 1] > s {
                        best[p] = best[p - 1];
                        p -= 1;
                    }
                    best[p] = s;
                }
            }
            best[k - 1]
        })
        .collect()
}

/// Fraction of the rows of `probe` that lie within some row's ball of `balls` (squared radii
/// `radius_sq`, one per row of `balls`).
fn coverage(probe: &[f32], balls: &[f32], radius_sq: &[f32], d: usize) -> f64 {
    let n = probe.len() / d;
    let inside = probe
        .par_chunks_exact(d)
        .filter(|p| balls.chunks_exact(d).zip(radius_sq).any(|(b, &r)| sq_dist(p, b) <= r))
        .count();
    inside as f64 / n as f64
}

/// Improved precision and recall of `samples` against `data` (rows of `d` values), on the first
/// `n = min` rows of each, with neighbour rank `k`. `None` when `n <= k` (no k-th neighbour).
pub fn precision_recall(samples: &[f32], data: &[f32], d: usize, k: usize) -> Option<PrecisionRecall> {
    assert!(d > 0 && samples.len() % d == 0 && data.len() % d == 0, "rows of {d} values");
    let n = (samples.len() / d).min(data.len() / d);
    if n <= k {
        return None;
    }
    let (s, x) = (&samples[..n * d], &data[..n * d]);
    if !s.iter().chain(x).all(|v| v.is_finite()) {
        return Some(PrecisionRecall { precision: f64::NAN, recall: f64::NAN, n });
    }
    let (rs, rx) = (kth_neighbour_sq(s, d, k), kth_neighbour_sq(x, d, k));
    Some(PrecisionRecall { precision: coverage(s, x, &rx, d), recall: coverage(x, s, &rs, d), n })
}

/// Eigenvalues of the sample covariance (denominator n - 1) of 2-D points `[n, 2]`, largest
/// first, in f64. NaN for fewer than two points or non-finite input.
pub fn covariance_eigenvalues_2d(x: &[f32]) -> [f64; 2] {
    let n = x.len() / 2;
    if n < 2 {
        return [f64::NAN; 2];
    }
    let mean = x.chunks_exact(2).fold([0.0f64; 2], |m, p| [m[0] + p[0] as f64, m[1] + p[1] as f64]);
    let mean = [mean[0] / n as f64, mean[1] / n as f64];
    let (mut a, mut b, mut c) = (0.0f64, 0.0f64, 0.0f64);
    for p in x.chunks_exact(2) {
        let (u, v) = (p[0] as f64 - mean[0], p[1] as f64 - mean[1]);
        a += u * u;
        b += u * v;
        c += v * v;
    }
    let (a, b, c) = (a / (n - 1) as f64, b / (n - 1) as f64, c / (n - 1) as f64);
    let (half_trace, r) = ((a + c) / 2.0, ((a - c) / 2.0).hypot(b));
    [half_trace + r, half_trace - r]
}

/// Both eigenvalues of the covariance of `samples` over those of `data` (2-D points), largest
/// with largest: `[l1(samples) / l1(data), l2(samples) / l2(data)]`.
pub fn covariance_ratios_2d(samples: &[f32], data: &[f32]) -> [f64; 2] {
    let (s, d) = (covariance_eigenvalues_2d(samples), covariance_eigenvalues_2d(data));
    [s[0] / d[0], s[1] / d[1]]
}
