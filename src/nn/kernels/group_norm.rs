//! GroupNorm over `[rows, C, L]` rows (PyTorch's `nn.GroupNorm(G, C)`, eps 1e-5, affine), and
//! its backward.
//!
//! Per row and group g of `C / G` consecutive channels, the mean and biased variance are taken
//! over the group's `C / G x L` numbers (contiguous in the channel-major layout), and
//! `y[c, l] = (x[c, l] - mean_g) / sqrt(var_g + eps) gamma[c] + beta[c]`. The backward recomputes
//! the statistics from x: with `xh = (x - mean) rstd` and `g = dy gamma`,
//! `dx = rstd (g - mean_group(g) - xh mean_group(g xh))`, `dgamma[c] = sum_l dy xh`,
//! `dbeta[c] = sum_l dy`.

use crate::nn::layers::sum;
use crate::nn::Scalar;

/// GroupNorm's epsilon (PyTorch's default).
pub const GN_EPS: f64 = 1e-5;

/// The shape of a GroupNorm over `rows` rows of `[channels, len]`, and the row strides of its
/// input (`ldx`, shared by dx) and output (`ldy`, shared by dy).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct NormShape {
    /// Number of rows.
    pub rows: usize,
    /// Channels C (a multiple of `groups`).
    pub channels: usize,
    /// Length L.
    pub len: usize,
    /// Groups G.
    pub groups: usize,
    /// Row stride of x and dx, at least `C L`.
    pub ldx: usize,
    /// Row stride of y and dy, at least `C L`.
    pub ldy: usize,
}

impl NormShape {
    /// Contiguous rows. Panics unless `groups` divides `channels`.
    pub fn new(rows: usize, channels: usize, len: usize, groups: usize) -> Self {
        assert!(
            groups > 0 && channels % groups == 0,
            "group_norm: {groups} groups do not divide {channels} channels"
        );
        let n = channels * len;
        Self { rows, channels, len, groups, ldx: n, ldy: n }
    }

    /// The same shape with other row strides.
    pub fn with_ld(self, ldx: usize, ldy: usize) -> Self {
        Self { ldx, ldy, ..self }
    }

    /// Numbers per group, `C / G x L`.
    fn group_len(&self) -> usize {
        self.channels / self.groups * self.len
    }

    fn check<F>(&self, x: &[F], y: &[F], gamma: &[F]) {
        let n = self.channels * self.len;
        assert!(
            self.groups > 0 && self.channels % self.groups == 0,
            "group_norm: groups must divide channels"
        );
        assert!(self.ldx >= n && self.ldy >= n, "group_norm: row strides too small: {self:?}");
        assert_eq!(gamma.len(), self.channels, "group_norm: gamma length");
        if self.rows > 0 {
            assert!(x.len() >= (self.rows - 1) * self.ldx + n, "group_norm: input too short");
            assert!(y.len() >= (self.rows - 1) * self.ldy + n, "group_norm: output too short");
        }
    }
}

/// `(mean, 1 / sqrt(var + eps))` of one group's numbers (two passes, biased variance).
fn stats<F: Scalar>(x: &[F]) -> (F, F) {
    let n = F::from_f64(x.len() as f64);
    let mean = sum(x) / n;
    let mut acc = [F::zero(); 4];
    let mut chunks = x.chunks_exact(4);
    for c in &mut chunks {
        for i in 0..4 {
            let d = c[i] - mean;
            acc[i] = acc[i] + d * d;
        }
    }
    let mut ss = (acc[0] + acc[2]) + (acc[1] + acc[3]);
    for &v in chunks.remainder() {
        ss = ss + (v - mean) * (v - mean);
    }
    (mean, F::one() / (ss / n + F::from_f64(GN_EPS)).sqrt())
}

/// GroupNorm forward with affine `gamma [C]`, `beta [C]`.
pub fn group_norm<F: Scalar>(s: &NormShape, x: &[F], gamma: &[F], beta: &[F], y: &mut [F]) {
    s.check(x, y, gamma);
    assert_eq!(beta.len(), s.channels, "group_norm: beta length");
    let (gl, cpg, len) = (s.group_len(), s.channels / s.groups, s.len);
    for r in 0..s.rows {
        for g in 0..s.groups {
            let xo = r * s.ldx + g * gl;
            let yo = r * s.ldy + g * gl;
            let (mean, rstd) = stats(&x[xo..xo + gl]);
            for cc in 0..cpg {
                let c = g * cpg + cc;
                let (a, b) = (rstd * gamma[c], beta[c]);
                let xs = &x[xo + cc * len..xo + (cc + 1) * len];
                for (o, &v) in y[yo + cc * len..yo + (cc + 1) * len].iter_mut().zip(xs) {
                    *o = (v - mean) * a + b;
                }
            }
        }
    }
}

/// GroupNorm input gradient: `dx (+)= GN'(x)^T dy` (x and dx at `ldx`, dy at `ldy`).
pub fn group_norm_backward_input<F: Scalar>(
    s: &NormShape,
    x: &[F],
    gamma: &[F],
    dy: &[F],
    dx: &mut [F],
    accumulate: bool,
) {
    s.check(x, dy, gamma);
    assert!(s.rows == 0 || dx.len() >= (s.rows - 1) * s.ldx + s.channels * s.len, "group_norm: dx too short");
    let (gl, cpg, len) = (s.group_len(), s.channels / s.groups, s.len);
    let n = F::from_f64(gl as f64);
    for r in 0..s.rows {
        for g in 0..s.groups {
            let xo = r * s.ldx + g * gl;
            let yo = r * s.ldy + g * gl;
            let (mean, rstd) = stats(&x[xo..xo + gl]);
            let (mut sg, mut sgx) = (F::zero(), F::zero());
            for cc in 0..cpg {
                let gm = gamma[g * cpg + cc];
                for l in 0..len {
                    let i = cc * len + l;
                    let gv = dy[yo + i] * gm;
                    sg = sg + gv;
                    sgx = sgx + gv * (x[xo + i] - mean) * rstd;
                }
            }
            let (mg, mgx) = (sg / n, sgx / n);
            for cc in 0..cpg {
                let gm = gamma[g * cpg + cc];
                for l in 0..len {
                    let i = cc * len + l;
                    let xh = (x[xo + i] - mean) * rstd;
                    let v = rstd * (dy[yo + i] * gm - mg - xh * mgx);
                    dx[xo + i] = if accumulate { dx[xo + i] + v } else { v };
                }
            }
        }
    }
}

/// GroupNorm weight gradients, added to `dgamma [C]` and `dbeta [C]`.
pub fn group_norm_backward_weight<F: Scalar>(
    s: &NormShape,
    x: &[F],
    dy: &[F],
    dgamma: &mut [F],
    dbeta: &mut [F],
) {
    s.check(x, dy, dgamma);
    assert_eq!(dbeta.len(), s.channels, "group_norm: dbeta length");
    let (gl, cpg, len) = (s.group_len(), s.channels / s.groups, s.len);
    for r in 0..s.rows {
        for g in 0..s.groups {
            let xo = r * s.ldx + g * gl;
            let yo = r * s.ldy + g * gl;
            let (mean, rstd) = stats(&x[xo..xo + gl]);
            for cc in 0..cpg {
                let c = g * cpg + cc;
                let d = &dy[yo + cc * len..yo + (cc + 1) * len];
                let xs = &x[xo + cc * len..xo + (cc + 1) * len];
                let mut acc = F::zero();
                for (&dv, &xv) in d.iter().zip(xs) {
                    acc = acc + dv * (xv - mean) * rstd;
                }
                dgamma[c] = dgamma[c] + acc;
                dbeta[c] = dbeta[c] + sum(d);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::backward::fd::{central, rel, wsum, FD_REL_TOL};
    use crate::nn::reference::randn;
    use crate::testing::assert_close;

    fn shapes() -> Vec<NormShape> {
        let n = NormShape::new;
        vec![n(2, 8, 6, 8), n(3, 8, 5, 4), n(1, 6, 1, 2), n(2, 4, 7, 1), n(2, 6, 4, 3).with_ld(30, 27)]
    }

    /// The definition, one group at a time in f64 with the textbook variance.
    fn naive(s: &NormShape, x: &[f64], gamma: &[f64], beta: &[f64]) -> Vec<f64> {
        let cpg = s.channels / s.groups;
        let mut y = vec![0.0; s.rows * s.ldy];
        for r in 0..s.rows {
            for g in 0..s.groups {
                let idx: Vec<(usize, usize)> =
                    (g * cpg..(g + 1) * cpg).flat_map(|c| (0..s.len).map(move |l| (c, l))).collect();
                let v: Vec<f64> = idx.iter().map(|&(c, l)| x[r * s.ldx + c * s.len + l]).collect();
                let m = v.iter().sum::<f64>() / v.len() as f64;
                let var = v.iter().map(|a| (a - m) * (a - m)).sum::<f64>() / v.len() as f64;
                for (&(c, l), a) in idx.iter().zip(&v) {
                    y[r * s.ldy + c * s.len + l] = (a - m) / (var + GN_EPS).sqrt() * gamma[c] + beta[c];
                }
            }
        }
        y
    }

    fn valid(v: &[f64], s: &NormShape, ld: usize) -> Vec<f64> {
        (0..s.rows).flat_map(|r| v[r * ld..r * ld + s.channels * s.len].to_vec()).collect()
    }

    #[test]
    fn forward_matches_the_definition() {
        for (i, s) in shapes().into_iter().enumerate() {
            let x: Vec<f64> = randn(i as u64, 1, s.rows * s.ldx).iter().map(|v| 3.0 * v + 2.0).collect();
            let gamma = randn(i as u64, 2, s.channels);
            let beta = randn(i as u64, 3, s.channels);
            let mut y = vec![f64::NAN; s.rows * s.ldy];
            group_norm(&s, &x, &gamma, &beta, &mut y);
            let want = naive(&s, &x, &gamma, &beta);
            assert_close(&valid(&y, &s, s.ldy), &valid(&want, &s, s.ldy), 1e-12, &format!("{s:?}"));
        }
    }

    #[test]
    fn backward_matches_finite_differences() {
        for (i, s) in shapes().into_iter().enumerate() {
            let seed = 20 + i as u64;
            let mut x = randn(seed, 1, s.rows * s.ldx);
            let mut gamma: Vec<f64> = randn(seed, 2, s.channels).iter().map(|v| 1.0 + 0.3 * v).collect();
            let mut beta = randn(seed, 3, s.channels);
            let c = randn(seed, 4, s.rows * s.ldy);
            let loss = |x: &[f64], g: &[f64], b: &[f64]| {
                let mut y = vec![0.0; s.rows * s.ldy];
                group_norm(&s, x, g, b, &mut y);
                wsum(&c, &y)
            };
            let mut dx = vec![2.0; s.rows * s.ldx];
            group_norm_backward_input(&s, &x, &gamma, &c, &mut dx, true);
            let mut dg = vec![0.5; s.channels];
            let mut db = vec![0.25; s.channels];
            group_norm_backward_weight(&s, &x, &c, &mut dg, &mut db);
            let xi: Vec<usize> = (0..s.rows)
                .flat_map(|r| (r * s.ldx..r * s.ldx + s.channels * s.len).collect::<Vec<_>>())
                .collect();
            let (g0, b0) = (gamma.clone(), beta.clone());
            let nx = central(&mut x, &xi, |x| loss(x, &g0, &b0));
            let gx: Vec<f64> = xi.iter().map(|&i| dx[i] - 2.0).collect();
            let e = rel(&gx, &nx);
            assert!(e < FD_REL_TOL, "{s:?} dx: {e}");
            let x0 = x.clone();
            let all: Vec<usize> = (0..s.channels).collect();
            let ng = central(&mut gamma, &all, |g| loss(&x0, g, &b0));
            let e = rel(&dg.iter().map(|v| v - 0.5).collect::<Vec<_>>(), &ng);
            assert!(e < FD_REL_TOL, "{s:?} dgamma: {e}");
            let nb = central(&mut beta, &all, |b| loss(&x0, &g0, b));
            let e = rel(&db.iter().map(|v| v - 0.25).collect::<Vec<_>>(), &nb);
            assert!(e < FD_REL_TOL, "{s:?} dbeta: {e}");
            let mut dx2 = vec![f64::NAN; s.rows * s.ldx];
            group_norm_backward_input(&s, &x, &gamma, &c, &mut dx2, false);
            let got: Vec<f64> = xi.iter().map(|&i| dx2[i]).collect();
            assert_close(&got, &gx, 1e-12, &format!("{s:?} dx written"));
        }
    }
}
