//! Conv1d and ConvTranspose1d over `[rows, C, L]` rows (PyTorch's `nn.Conv1d` and
//! `nn.ConvTranspose1d` with zero padding, dilation 1, one group), and their backward.
//!
//! Conv1d, weight `[Cout, Cin, K]`: `y[co, lo] = b[co] + sum_ci sum_k w[co, ci, k] x[ci, lo s + k - p]`
//! (x zero outside `0..Lin`), `Lout = (Lin + 2p - K) / s + 1`.
//!
//! ConvTranspose1d, weight `[Cin, Cout, K]`: `y[co, i s + k - p] += w[ci, co, k] x[ci, i]` over
//! every `ci, i, k` landing in `0..Lout` (plus `b[co]`), `Lout = (Lin - 1) s - 2p + K`.
//!
//! Each kernel tap `k` is one strided GEMM over the output positions it reaches, so nothing is
//! copied or allocated. The transposed convolution's forward is the convolution's input gradient
//! and the other way round.

use crate::nn::layers::sum;
use crate::nn::Scalar;

/// The shape of a Conv1d or ConvTranspose1d applied to `rows` rows, and the row strides of its
/// input (`ldx`, shared by the input gradient) and output (`ldy`, shared by the output gradient).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ConvShape {
    /// Number of rows (samples).
    pub rows: usize,
    /// Input channels.
    pub cin: usize,
    /// Output channels.
    pub cout: usize,
    /// Input length `Lin`.
    pub lin: usize,
    /// Kernel size `K`.
    pub kernel: usize,
    /// Stride `s` (at least 1).
    pub stride: usize,
    /// Zero padding `p` on each side.
    pub pad: usize,
    /// A transposed convolution (ConvTranspose1d) when true.
    pub transposed: bool,
    /// Row stride of the input x (and of its gradient dx), at least `cin * lin`.
    pub ldx: usize,
    /// Row stride of the output y (and of dy), at least `cout * lout()`.
    pub ldy: usize,
}

impl ConvShape {
    /// A Conv1d over contiguous rows. Panics if the padded input is shorter than the kernel.
    pub fn conv(
        rows: usize,
        cin: usize,
        cout: usize,
        lin: usize,
        kernel: usize,
        stride: usize,
        pad: usize,
    ) -> Self {
        Self::contiguous(Self {
            rows,
            cin,
            cout,
            lin,
            kernel,
            stride,
            pad,
            transposed: false,
            ldx: 0,
            ldy: 0,
        })
    }

    /// A ConvTranspose1d over contiguous rows. Panics if the output would be empty.
    pub fn transposed(
        rows: usize,
        cin: usize,
        cout: usize,
        lin: usize,
        kernel: usize,
        stride: usize,
        pad: usize,
    ) -> Self {
        Self::contiguous(Self { rows, cin, cout, lin, kernel, stride, pad, transposed: true, ldx: 0, ldy: 0 })
    }

    fn contiguous(mut s: Self) -> Self {
        assert!(s.stride >= 1 && s.kernel >= 1, "conv: stride and kernel must be positive: {s:?}");
        s.ldx = s.cin * s.lin;
        s.ldy = s.cout * s.lout();
        s
    }

    /// The same shape with other row strides.
    pub fn with_ld(self, ldx: usize, ldy: usize) -> Self {
        Self { ldx, ldy, ..self }
    }

    /// The output length `Lout`.
    pub fn lout(&self) -> usize {
        let (l, k, s, p) = (self.lin, self.kernel, self.stride, self.pad);
        if self.transposed {
            let full = (l.max(1) - 1) * s + k;
            assert!(l >= 1 && full > 2 * p, "conv_transpose1d: empty output for {self:?}");
            full - 2 * p
        } else {
            assert!(l + 2 * p >= k, "conv1d: input of {l} padded by {p} is shorter than the kernel {k}");
            (l + 2 * p - k) / s + 1
        }
    }

    /// Number of weights, `Cout Cin K` (`[Cout, Cin, K]` or `[Cin, Cout, K]`).
    pub fn weights(&self) -> usize {
        self.cout * self.cin * self.kernel
    }

    fn check<F>(&self, transposed: bool, x: &[F], y: &[F], w: &[F]) {
        assert_eq!(self.transposed, transposed, "conv: shape of the other kind of convolution: {self:?}");
        let lout = self.lout();
        assert!(
            self.ldx >= self.cin * self.lin && self.ldy >= self.cout * lout,
            "conv: row strides too small: {self:?}"
        );
        assert_eq!(w.len(), self.weights(), "conv: weight length");
        if self.rows > 0 {
            assert!(x.len() >= (self.rows - 1) * self.ldx + self.cin * self.lin, "conv: input too short");
            assert!(y.len() >= (self.rows - 1) * self.ldy + self.cout * lout, "conv: output too short");
        }
    }

    /// For kernel tap `k`: the first position `a` of the "short" side (the Conv1d output, the
    /// ConvTranspose1d input) and how many consecutive ones reach `b = a s + k - p` inside the
    /// "long" side's `0..long`; `short` is the short side's length.
    fn span(&self, k: usize, short: usize, long: usize) -> (usize, usize, usize) {
        let (s, p) = (self.stride, self.pad);
        let a0 = if p > k { (p - k).div_ceil(s) } else { 0 };
        if long + p < k + 1 || short == 0 {
            return (a0, 0, 0);
        }
        let hi = ((long - 1 + p - k) / s).min(short - 1);
        if hi < a0 {
            return (a0, 0, 0);
        }
        (a0, hi - a0 + 1, a0 * s + k - p)
    }

    /// Per tap of a Conv1d: (output start, count, input start).
    fn direct_taps(&self) -> impl Iterator<Item = (usize, usize, usize, usize)> + '_ {
        let lout = self.lout();
        (0..self.kernel).map(move |k| {
            let (a, n, b) = self.span(k, lout, self.lin);
            (k, a, n, b)
        })
    }

    /// Per tap of a ConvTranspose1d: (input start, count, output start).
    fn transposed_taps(&self) -> impl Iterator<Item = (usize, usize, usize, usize)> + '_ {
        let lout = self.lout();
        (0..self.kernel).map(move |k| {
            let (a, n, b) = self.span(k, self.lin, lout);
            (k, a, n, b)
        })
    }
}

/// Rows `0..rows` of a `[rows, c, len]` view: set each channel to `bias[c]` (or zero), or with
/// `accumulate` add the bias to what is there.
fn init_rows<F: Scalar>(
    y: &mut [F],
    rows: usize,
    c: usize,
    len: usize,
    ld: usize,
    bias: Option<&[F]>,
    accumulate: bool,
) {
    if let Some(b) = bias {
        assert_eq!(b.len(), c, "conv: bias length");
    }
    if accumulate && bias.is_none() {
        return;
    }
    for r in 0..rows {
        for ch in 0..c {
            let v = bias.map_or(F::zero(), |b| b[ch]);
            let row = &mut y[r * ld + ch * len..r * ld + (ch + 1) * len];
            if accumulate {
                row.iter_mut().for_each(|o| *o = *o + v);
            } else {
                row.fill(v);
            }
        }
    }
}

/// `b[c] += sum_l dy[r, c, l]` over every row.
fn bias_grad<F: Scalar>(dy: &[F], rows: usize, c: usize, len: usize, ld: usize, db: &mut [F]) {
    assert_eq!(db.len(), c, "conv: bias gradient length");
    for r in 0..rows {
        for (ch, d) in db.iter_mut().enumerate() {
            *d = *d + sum(&dy[r * ld + ch * len..r * ld + (ch + 1) * len]);
        }
    }
}

/// Conv1d forward: `y = conv(x, w) + b` with `w [Cout, Cin, K]`, `b [Cout]` (or no bias);
/// `accumulate` adds into `y` instead (a residual 1x1 convolution added to a block's output).
pub fn conv1d<F: Scalar>(s: &ConvShape, x: &[F], w: &[F], b: Option<&[F]>, y: &mut [F], accumulate: bool) {
    s.check(false, x, y, w);
    let (cin, cout, lin, kk, st) = (s.cin, s.cout, s.lin, s.kernel, s.stride);
    let lout = s.lout();
    init_rows(y, s.rows, cout, lout, s.ldy, b, accumulate);
    for r in 0..s.rows {
        for (k, lo, n, l) in s.direct_taps() {
            if n == 0 {
                continue;
            }
            // y[co, lo..lo+n] += W_k [Cout, Cin] x[ci, l, l+s, ..]
            F::gemm(
                cout,
                cin,
                n,
                F::one(),
                &w[k..],
                cin * kk,
                kk,
                &x[r * s.ldx + l..],
                lin,
                st,
                F::one(),
                &mut y[r * s.ldy + lo..],
                lout,
                1,
            );
        }
    }
}

/// Conv1d input gradient: `dx (+)= conv^T(dy, w)` (dx at `ldx`, dy at `ldy`).
pub fn conv1d_backward_input<F: Scalar>(s: &ConvShape, w: &[F], dy: &[F], dx: &mut [F], accumulate: bool) {
    s.check(false, dx, dy, w);
    let (cin, cout, lin, kk, st) = (s.cin, s.cout, s.lin, s.kernel, s.stride);
    let lout = s.lout();
    init_rows(dx, s.rows, cin, lin, s.ldx, None, accumulate);
    for r in 0..s.rows {
        for (k, lo, n, l) in s.direct_taps() {
            if n == 0 {
                continue;
            }
            // dx[ci, l, l+s, ..] += W_k^T [Cin, Cout] dy[co, lo..lo+n]
            F::gemm(
                cin,
                cout,
                n,
                F::one(),
                &w[k..],
                kk,
                cin * kk,
                &dy[r * s.ldy + lo..],
                lout,
                1,
                F::one(),
                &mut dx[r * s.ldx + l..],
                lin,
                st,
            );
        }
    }
}

/// Conv1d weight gradients, added to `dw [Cout, Cin, K]` and `db [Cout]` (when given).
pub fn conv1d_backward_weight<F: Scalar>(
    s: &ConvShape,
    x: &[F],
    dy: &[F],
    dw: &mut [F],
    db: Option<&mut [F]>,
) {
    s.check(false, x, dy, dw);
    let (cin, cout, lin, kk, st) = (s.cin, s.cout, s.lin, s.kernel, s.stride);
    let lout = s.lout();
    for r in 0..s.rows {
        for (k, lo, n, l) in s.direct_taps() {
            if n == 0 {
                continue;
            }
            // dW_k [Cout, Cin] += dy[co, lo..lo+n] x[ci, l, l+s, ..]^T
            F::gemm(
                cout,
                n,
                cin,
                F::one(),
                &dy[r * s.ldy + lo..],
                lout,
                1,
                &x[r * s.ldx + l..],
                st,
                lin,
                F::one(),
                &mut dw[k..],
                cin * kk,
                kk,
            );
        }
    }
    if let Some(db) = db {
        bias_grad(dy, s.rows, cout, lout, s.ldy, db);
    }
}

/// ConvTranspose1d forward: `y = convT(x, w) + b` with `w [Cin, Cout, K]`, `b [Cout]` (or no
/// bias); `accumulate` adds into `y`.
pub fn conv_transpose1d<F: Scalar>(
    s: &ConvShape,
    x: &[F],
    w: &[F],
    b: Option<&[F]>,
    y: &mut [F],
    accumulate: bool,
) {
    s.check(true, x, y, w);
    let (cin, cout, lin, kk, st) = (s.cin, s.cout, s.lin, s.kernel, s.stride);
    let lout = s.lout();
    init_rows(y, s.rows, cout, lout, s.ldy, b, accumulate);
    for r in 0..s.rows {
        for (k, i, n, j) in s.transposed_taps() {
            if n == 0 {
                continue;
            }
            // y[co, j, j+s, ..] += W_k^T [Cout, Cin] x[ci, i..i+n]
            F::gemm(
                cout,
                cin,
                n,
                F::one(),
                &w[k..],
                kk,
                cout * kk,
                &x[r * s.ldx + i..],
                lin,
                1,
                F::one(),
                &mut y[r * s.ldy + j..],
                lout,
                st,
            );
        }
    }
}

/// ConvTranspose1d input gradient: `dx (+)= convT^T(dy, w)`, a strided Conv1d of dy.
pub fn conv_transpose1d_backward_input<F: Scalar>(
    s: &ConvShape,
    w: &[F],
    dy: &[F],
    dx: &mut [F],
    accumulate: bool,
) {
    s.check(true, dx, dy, w);
    let (cin, cout, lin, kk, st) = (s.cin, s.cout, s.lin, s.kernel, s.stride);
    let lout = s.lout();
    init_rows(dx, s.rows, cin, lin, s.ldx, None, accumulate);
    for r in 0..s.rows {
        for (k, i, n, j) in s.transposed_taps() {
            if n == 0 {
                continue;
            }
            // dx[ci, i..i+n] += W_k [Cin, Cout] dy[co, j, j+s, ..]
            F::gemm(
                cin,
                cout,
                n,
                F::one(),
                &w[k..],
                cout * kk,
                kk,
                &dy[r * s.ldy + j..],
                lout,
                st,
                F::one(),
                &mut dx[r * s.ldx + i..],
                lin,
                1,
            );
        }
    }
}

/// ConvTranspose1d weight gradients, added to `dw [Cin, Cout, K]` and `db [Cout]` (when given).
pub fn conv_transpose1d_backward_weight<F: Scalar>(
    s: &ConvShape,
    x: &[F],
    dy: &[F],
    dw: &mut [F],
    db: Option<&mut [F]>,
) {
    s.check(true, x, dy, dw);
    let (cin, cout, lin, kk, st) = (s.cin, s.cout, s.lin, s.kernel, s.stride);
    let lout = s.lout();
    for r in 0..s.rows {
        for (k, i, n, j) in s.transposed_taps() {
            if n == 0 {
                continue;
            }
            // dW_k [Cin, Cout] += x[ci, i..i+n] dy[co, j, j+s, ..]^T
            F::gemm(
                cin,
                n,
                cout,
                F::one(),
                &x[r * s.ldx + i..],
                lin,
                1,
                &dy[r * s.ldy + j..],
                st,
                lout,
                F::one(),
                &mut dw[k..],
                cout * kk,
                kk,
            );
        }
    }
    if let Some(db) = db {
        bias_grad(dy, s.rows, cout, lout, s.ldy, db);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::backward::fd::{central, rel, wsum, FD_REL_TOL};
    use crate::nn::reference::randn;
    use crate::testing::assert_close;

    /// The shapes every test runs: diffusers' convolutions (k 5 pad 2, the 1x1 residual, the
    /// downsampling k 3 s 2 p 1 on even and odd lengths, the upsampling transposed k 4 s 2 p 1)
    /// and awkward ones (padding wider than the kernel reaches, stride 3, length 1).
    fn shapes() -> Vec<ConvShape> {
        let c = ConvShape::conv;
        let t = ConvShape::transposed;
        vec![
            c(2, 3, 4, 8, 5, 1, 2),
            c(3, 5, 2, 7, 1, 1, 0),
            c(2, 4, 3, 8, 3, 2, 1),
            c(2, 3, 3, 7, 3, 2, 1),
            c(1, 2, 3, 5, 3, 3, 4),
            c(2, 3, 2, 1, 5, 1, 2),
            t(2, 4, 3, 4, 4, 2, 1),
            t(2, 3, 2, 5, 4, 2, 1),
            t(1, 2, 3, 3, 3, 3, 0),
            t(2, 2, 2, 1, 4, 2, 1),
            t(1, 3, 2, 4, 5, 1, 2),
        ]
    }

    /// Strided rows: each shape again with its rows `extra` elements apart (garbage between).
    fn strided(s: ConvShape) -> ConvShape {
        s.with_ld(s.ldx + 3, s.ldy + 5)
    }

    /// The definitions of the module docs, one output element at a time.
    fn naive(s: &ConvShape, x: &[f64], w: &[f64], b: &[f64]) -> Vec<f64> {
        let lout = s.lout();
        let (ci_n, co_n, kk, st, p) = (s.cin, s.cout, s.kernel, s.stride as i64, s.pad as i64);
        let mut y = vec![0.0; s.rows * s.ldy];
        for r in 0..s.rows {
            for co in 0..co_n {
                for j in 0..lout {
                    y[r * s.ldy + co * lout + j] = b[co];
                }
            }
            for ci in 0..ci_n {
                for co in 0..co_n {
                    for k in 0..kk {
                        if s.transposed {
                            for i in 0..s.lin {
                                let j = i as i64 * st + k as i64 - p;
                                if (0..lout as i64).contains(&j) {
                                    y[r * s.ldy + co * lout + j as usize] +=
                                        w[(ci * co_n + co) * kk + k] * x[r * s.ldx + ci * s.lin + i];
                                }
                            }
                        } else {
                            for lo in 0..lout {
                                let l = lo as i64 * st + k as i64 - p;
                                if (0..s.lin as i64).contains(&l) {
                                    y[r * s.ldy + co * lout + lo] +=
                                        w[(co * ci_n + ci) * kk + k] * x[r * s.ldx + ci * s.lin + l as usize];
                                }
                            }
                        }
                    }
                }
            }
        }
        y
    }

    fn fwd(s: &ConvShape, x: &[f64], w: &[f64], b: Option<&[f64]>, y: &mut [f64], acc: bool) {
        if s.transposed {
            conv_transpose1d(s, x, w, b, y, acc)
        } else {
            conv1d(s, x, w, b, y, acc)
        }
    }

    /// Only the rows' `[C, L]` parts of a strided buffer.
    fn valid(v: &[f64], rows: usize, ld: usize, n: usize) -> Vec<f64> {
        (0..rows).flat_map(|r| v[r * ld..r * ld + n].to_vec()).collect()
    }

    #[test]
    fn forward_matches_the_direct_formula() {
        for (i, s0) in shapes().into_iter().enumerate() {
            for s in [s0, strided(s0)] {
                let seed = 10 + i as u64;
                let x = randn(seed, 1, s.rows * s.ldx);
                let w = randn(seed, 2, s.weights());
                let b = randn(seed, 3, s.cout);
                let n = s.cout * s.lout();
                let want = valid(&naive(&s, &x, &w, &b), s.rows, s.ldy, n);
                let mut y = vec![f64::NAN; s.rows * s.ldy];
                fwd(&s, &x, &w, Some(&b), &mut y, false);
                assert_close(&valid(&y, s.rows, s.ldy, n), &want, 1e-12, &format!("{s:?}"));
                // accumulate adds the convolution (with its bias, if given) to what is there
                let zero = vec![0.0; s.cout];
                let no_bias = valid(&naive(&s, &x, &w, &zero), s.rows, s.ldy, n);
                fwd(&s, &x, &w, None, &mut y, true);
                let twice: Vec<f64> = want.iter().zip(&no_bias).map(|(a, b)| a + b).collect();
                assert_close(&valid(&y, s.rows, s.ldy, n), &twice, 1e-12, &format!("{s:?} accumulate"));
                fwd(&s, &x, &w, Some(&b), &mut y, true);
                let thrice: Vec<f64> = twice.iter().zip(&want).map(|(a, b)| a + b).collect();
                assert_close(
                    &valid(&y, s.rows, s.ldy, n),
                    &thrice,
                    1e-12,
                    &format!("{s:?} accumulate, bias"),
                );
                // f32 against f64
                let f = |v: &[f64]| v.iter().map(|&a| a as f32).collect::<Vec<f32>>();
                let mut y32 = vec![f32::NAN; s.rows * s.ldy];
                if s.transposed {
                    conv_transpose1d(&s, &f(&x), &f(&w), Some(&f(&b)), &mut y32, false);
                } else {
                    conv1d(&s, &f(&x), &f(&w), Some(&f(&b)), &mut y32, false);
                }
                let got: Vec<f64> =
                    valid(&y32.iter().map(|&v| v as f64).collect::<Vec<_>>(), s.rows, s.ldy, n);
                assert_close(&got, &want, 1e-5, &format!("{s:?} f32"));
            }
        }
    }

    #[test]
    fn lengths_follow_pytorch() {
        // diffusers' Downsample1D (k 3, s 2, p 1) halves even lengths and rounds odd ones up;
        // its Upsample1D (transposed k 4, s 2, p 1) doubles
        assert_eq!(ConvShape::conv(1, 1, 1, 16, 3, 2, 1).lout(), 8);
        assert_eq!(ConvShape::conv(1, 1, 1, 7, 3, 2, 1).lout(), 4);
        assert_eq!(ConvShape::conv(1, 1, 1, 16, 5, 1, 2).lout(), 16);
        assert_eq!(ConvShape::transposed(1, 1, 1, 8, 4, 2, 1).lout(), 16);
        assert_eq!(ConvShape::transposed(1, 1, 1, 3, 3, 3, 0).lout(), 9);
    }

    /// `L = sum(c * y)`: dx, dw and db against central differences.
    #[test]
    fn backward_matches_finite_differences() {
        for (i, s0) in shapes().into_iter().enumerate() {
            for s in [s0, strided(s0)] {
                let seed = 40 + i as u64;
                let mut x = randn(seed, 1, s.rows * s.ldx);
                let mut w = randn(seed, 2, s.weights());
                let mut b = randn(seed, 3, s.cout);
                let c = randn(seed, 4, s.rows * s.ldy);
                let loss = |x: &[f64], w: &[f64], b: &[f64]| {
                    let mut y = vec![0.0; s.rows * s.ldy];
                    fwd(&s, x, w, Some(b), &mut y, false);
                    wsum(&c, &y)
                };
                // dx, accumulated onto a known start
                let mut dx = vec![1.0; s.rows * s.ldx];
                let mut dw = vec![0.5; s.weights()];
                let mut db = vec![0.25; s.cout];
                if s.transposed {
                    conv_transpose1d_backward_input(&s, &w, &c, &mut dx, true);
                    conv_transpose1d_backward_weight(&s, &x, &c, &mut dw, Some(&mut db));
                } else {
                    conv1d_backward_input(&s, &w, &c, &mut dx, true);
                    conv1d_backward_weight(&s, &x, &c, &mut dw, Some(&mut db));
                }
                let xi: Vec<usize> = (0..s.rows)
                    .flat_map(|r| (r * s.ldx..r * s.ldx + s.cin * s.lin).collect::<Vec<_>>())
                    .collect();
                let (wc, bc) = (w.clone(), b.clone());
                let nx = central(&mut x, &xi, |x| loss(x, &wc, &bc));
                let gx: Vec<f64> = xi.iter().map(|&i| dx[i] - 1.0).collect();
                let e = rel(&gx, &nx);
                assert!(e < FD_REL_TOL, "{s:?} dx: {e}");
                let xc = x.clone();
                let all: Vec<usize> = (0..w.len()).collect();
                let nw = central(&mut w, &all, |w| loss(&xc, w, &bc));
                let gw: Vec<f64> = dw.iter().map(|v| v - 0.5).collect();
                let e = rel(&gw, &nw);
                assert!(e < FD_REL_TOL, "{s:?} dw: {e}");
                let wc = w.clone();
                let all: Vec<usize> = (0..b.len()).collect();
                let nb = central(&mut b, &all, |b| loss(&xc, &wc, b));
                let gb: Vec<f64> = db.iter().map(|v| v - 0.25).collect();
                let e = rel(&gb, &nb);
                assert!(e < FD_REL_TOL, "{s:?} db: {e}");
                // without accumulate dx is overwritten (the gaps between rows untouched)
                let mut dx2 = vec![f64::NAN; s.rows * s.ldx];
                if s.transposed {
                    conv_transpose1d_backward_input(&s, &w, &c, &mut dx2, false);
                } else {
                    conv1d_backward_input(&s, &w, &c, &mut dx2, false);
                }
                let got: Vec<f64> = xi.iter().map(|&i| dx2[i]).collect();
                assert_close(&got, &gx, 1e-12, &format!("{s:?} dx written"));
            }
        }
    }

    /// The transposed convolution is the convolution's input gradient (same weights, same
    /// stride and padding), as the GPU kernels rely on.
    #[test]
    fn transposed_forward_is_the_input_gradient() {
        let s = ConvShape::conv(2, 3, 4, 9, 3, 2, 1);
        let t = ConvShape::transposed(2, 4, 3, s.lout(), 3, 2, 1);
        let w = randn(7, 1, s.weights());
        let dy = randn(7, 2, s.rows * s.ldy);
        let mut dx = vec![0.0; s.rows * s.ldx];
        conv1d_backward_input(&s, &w, &dy, &mut dx, false);
        // convT of Lin 5 gives (5 - 1) 2 - 2 + 3 = 9
        assert_eq!(t.lout(), s.lin);
        let mut y = vec![0.0; t.rows * t.ldy];
        conv_transpose1d(&t, &dy, &w, None, &mut y, false);
        assert_close(&y, &dx, 1e-12, "convT = conv'");
    }
}
