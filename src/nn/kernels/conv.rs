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

    /// Per row and per tap with any position in range: `(row, tap, a, n, b)` with, for a
    /// Conv1d, `n` outputs from `a` reading inputs from `b` on (`stride` apart); for a
    /// ConvTranspose1d, `n` inputs from `a` writing outputs from `b` on.
    fn row_taps(&self, transposed: bool) -> impl Iterator<Item = (usize, usize, usize, usize, usize)> + '_ {
        let (lout, lin) = (self.lout(), self.lin);
        let (first, second) = if transposed { (lin, lout) } else { (lout, lin) };
        (0..self.rows).flat_map(move |r| {
            (0..self.kernel).filter_map(move |k| {
                let (a, n, b) = self.span(k, first, second);
                (n > 0).then_some((r, k, a, n, b))
            })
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
    for (r, k, lo, n, l) in s.row_taps(false) {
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

/// Conv1d input gradient: `dx (+)= conv^T(dy, w)` (dx at `ldx`, dy at `ldy`).
pub fn conv1d_backward_input<F: Scalar>(s: &ConvShape, w: &[F], dy: &[F], dx: &mut [F], accumulate: bool) {
    s.check(false, dx, dy, w);
    let (cin, cout, lin, kk, st) = (s.cin, s.cout, s.lin, s.kernel, s.stride);
    let lout = s.lout();
    init_rows(dx, s.rows, cin, lin, s.ldx, None, accumulate);
    for (r, k, lo, n, l) in s.row_taps(false) {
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
    for (r, k, lo, n, l) in s.row_taps(false) {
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
    for (r, k, i, n, j) in s.row_taps(true) {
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
    for (r, k, i, n, j) in s.row_taps(true) {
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
    for (r, k, i, n, j) in s.row_taps(true) {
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
    if let Some(db) = db {
        bias_grad(dy, s.rows, cout, lout, s.ldy, db);
    }
}

#[cfg(test)]
mod tests;
