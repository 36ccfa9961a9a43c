//! Mish, the per-channel add of a block's time projection, and the transpose between dmc's
//! time-major rows and the channel-major layout, with their backward.

use crate::nn::layers::sum;
use crate::nn::Scalar;

/// Above this Mish is the identity (PyTorch's softplus threshold: `softplus(x) = x` past 20, and
/// `tanh(20) = 1` in f32 and f64).
const MISH_LINEAR: f64 = 20.0;

/// `mish(x) = x tanh(softplus(x))`, evaluated as `x n / (n + 2)` with `n = e^x (e^x + 2)`
/// (`tanh(ln(1 + e^x))` without the cancellation of a tanh near 1).
#[inline]
pub fn mish<F: Scalar>(x: F) -> F {
    if x > F::from_f64(MISH_LINEAR) {
        return x;
    }
    let e = x.act_exp();
    let n = e * (e + F::from_f64(2.0));
    x * n / (n + F::from_f64(2.0))
}

/// `mish'(x) = t + x (1 - t^2) sigmoid(x)` with `t = tanh(softplus(x))`.
#[inline]
pub fn mish_grad<F: Scalar>(x: F) -> F {
    if x > F::from_f64(MISH_LINEAR) {
        return F::one();
    }
    let e = x.act_exp();
    let n = e * (e + F::from_f64(2.0));
    let t = n / (n + F::from_f64(2.0));
    let sig = e / (F::one() + e);
    t + x * (F::one() - t * t) * sig
}

/// `y[i] = mish(x[i])`.
pub fn mish_slice<F: Scalar>(x: &[F], y: &mut [F]) {
    assert_eq!(x.len(), y.len(), "mish: lengths");
    for (o, &v) in y.iter_mut().zip(x) {
        *o = mish(v);
    }
}

/// Mish input gradient: `dx[i] (+)= dy[i] mish'(x[i])`.
pub fn mish_backward<F: Scalar>(x: &[F], dy: &[F], dx: &mut [F], accumulate: bool) {
    assert!(x.len() == dy.len() && x.len() == dx.len(), "mish_backward: lengths");
    for ((d, &g), &v) in dx.iter_mut().zip(dy).zip(x) {
        let u = g * mish_grad(v);
        *d = if accumulate { *d + u } else { u };
    }
}

/// `y[r, c, l] += v[r ldv + c]` over `[rows, channels, len]` rows `ldy` apart: a block's time
/// projection added to every position (`ldv = 0`: one vector for every row, the case of a batch
/// at one step).
pub fn add_channels<F: Scalar>(
    rows: usize,
    channels: usize,
    len: usize,
    v: &[F],
    ldv: usize,
    y: &mut [F],
    ldy: usize,
) {
    assert!(ldy >= channels * len, "add_channels: row stride");
    for r in 0..rows {
        for c in 0..channels {
            let a = v[r * ldv + c];
            for o in &mut y[r * ldy + c * len..r * ldy + (c + 1) * len] {
                *o = *o + a;
            }
        }
    }
}

/// The gradient of [`add_channels`] for its vector: `dv[r ldv + c] += sum_l dy[r, c, l]` (with
/// `ldv = 0` every row adds into the one vector).
pub fn add_channels_backward<F: Scalar>(
    rows: usize,
    channels: usize,
    len: usize,
    dy: &[F],
    ldy: usize,
    dv: &mut [F],
    ldv: usize,
) {
    assert!(ldy >= channels * len, "add_channels_backward: row stride");
    for r in 0..rows {
        for c in 0..channels {
            let o = r * ldv + c;
            dv[o] = dv[o] + sum(&dy[r * ldy + c * len..r * ldy + (c + 1) * len]);
        }
    }
}

/// Per row, `x [a, b]` to `y [b, a]`: `y[r, j, i] = x[r, i, j]` (contiguous rows of `a b`).
/// dmc's time-major sample `[L, C]` becomes the channel-major `[C, L]` with `(a, b) = (L, C)`,
/// and back with `(C, L)`; each direction is the other's gradient.
pub fn transpose<F: Scalar>(rows: usize, a: usize, b: usize, x: &[F], y: &mut [F]) {
    let n = a * b;
    assert!(x.len() >= rows * n && y.len() >= rows * n, "transpose: lengths");
    for r in 0..rows {
        let (xs, ys) = (&x[r * n..(r + 1) * n], &mut y[r * n..(r + 1) * n]);
        for i in 0..a {
            for j in 0..b {
                ys[j * a + i] = xs[i * b + j];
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

    /// The definition through the standard library's softplus and tanh.
    fn naive(x: f64) -> f64 {
        let sp = if x > 20.0 { x } else { x.exp().ln_1p() };
        x * sp.tanh()
    }

    #[test]
    fn mish_matches_the_definition() {
        let mut x: Vec<f64> = randn(1, 1, 400).iter().map(|v| 6.0 * v).collect();
        x.extend([0.0, -30.0, -90.0, -800.0, 19.9, 20.0, 20.1, 25.0, 1e4]);
        let got: Vec<f64> = x.iter().map(|&v| mish(v)).collect();
        let want: Vec<f64> = x.iter().map(|&v| naive(v)).collect();
        assert_close(&got, &want, 1e-14, "mish f64");
        let got32: Vec<f64> = x.iter().map(|&v| mish(v as f32) as f64).collect();
        let want32: Vec<f64> = x.iter().map(|&v| naive(v as f32 as f64)).collect();
        for ((g, w), v) in got32.iter().zip(&want32).zip(&x) {
            assert!((g - w).abs() <= 1e-6 * w.abs().max(1e-3), "mish f32 at {v}: {g} vs {w}");
        }
        assert!(mish(-800.0f64).abs() < 1e-300 && mish(-800.0f32).abs() < 1e-30);
    }

    #[test]
    fn mish_backward_matches_finite_differences() {
        let mut x: Vec<f64> = randn(2, 1, 60).iter().map(|v| 4.0 * v).collect();
        x.extend([0.0, -12.0, 19.0, 21.0]);
        let c = randn(2, 2, x.len());
        let mut dx = vec![1.0; x.len()];
        mish_backward(&x, &c, &mut dx, true);
        let all: Vec<usize> = (0..x.len()).collect();
        let num = central(&mut x, &all, |x| {
            let mut y = vec![0.0; x.len()];
            mish_slice(x, &mut y);
            wsum(&c, &y)
        });
        let got: Vec<f64> = dx.iter().map(|v| v - 1.0).collect();
        let e = rel(&got, &num);
        assert!(e < FD_REL_TOL, "mish dx: {e}");
        let mut dx2 = vec![f64::NAN; x.len()];
        mish_backward(&x, &c, &mut dx2, false);
        assert_close(&dx2, &got, 1e-12, "mish dx written");
    }

    #[test]
    fn add_channels_and_its_gradient() {
        let (rows, ch, len, ldy) = (3, 4, 5, 23);
        let y0 = randn(3, 1, rows * ldy);
        let v = randn(3, 2, rows * 6);
        for ldv in [0, 6] {
            let mut y = y0.clone();
            add_channels(rows, ch, len, &v, ldv, &mut y, ldy);
            for r in 0..rows {
                for i in 0..ldy {
                    let want =
                        if i < ch * len { y0[r * ldy + i] + v[r * ldv + i / len] } else { y0[r * ldy + i] };
                    assert_eq!(y[r * ldy + i], want);
                }
            }
            let c = randn(3, 3, rows * ldy);
            let mut dv = vec![0.5; v.len()];
            add_channels_backward(rows, ch, len, &c, ldy, &mut dv, ldv);
            let mut vv = v.clone();
            let idx: Vec<usize> =
                if ldv == 0 { (0..ch).collect() } else { (0..rows * ldv).filter(|i| i % ldv < ch).collect() };
            let num = central(&mut vv, &idx, |v| {
                let mut y = y0.clone();
                add_channels(rows, ch, len, v, ldv, &mut y, ldy);
                wsum(&c, &y)
            });
            let got: Vec<f64> = idx.iter().map(|&i| dv[i] - 0.5).collect();
            assert!(rel(&got, &num) < FD_REL_TOL, "add_channels dv (ldv {ldv})");
        }
    }

    #[test]
    fn transpose_round_trips() {
        let (rows, l, c) = (3, 5, 4);
        let x = randn(4, 1, rows * l * c);
        let mut t = vec![0.0; x.len()];
        transpose(rows, l, c, &x, &mut t);
        assert_eq!(t[2 * l * c + 3 * l + 1], x[2 * l * c + c + 3]); // row 2, channel 3, step 1
        let mut back = vec![0.0; x.len()];
        transpose(rows, c, l, &t, &mut back);
        assert_eq!(back, x);
    }
}
