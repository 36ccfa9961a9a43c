//! The layers (docs/formats.md, "Model files") for the CPU reference engine: Linear, LayerNorm, silu, gelu
//! and the sinusoidal time embedding (attention is in `attention.rs`).
//!
//! Layers are plain structs over row-major `[rows, features]` slices, so that a backward pass can
//! mirror each one. Heavy work goes through [`Scalar::gemm`]; nothing here allocates per call
//! except `load`.

use crate::error::{Error, Result};
use crate::tensor::Weights;

use super::ops::{Act as OpAct, Bias, Linear as _, Ops, Params, Resid, Slot, Tensor};
use super::reduced::ReducedGemm;
use super::scalar::Scalar;

/// LayerNorm epsilon (PyTorch's default, docs/formats.md, "Model files").
pub const LN_EPS: f64 = 1e-5;

/// Grow `v` to at least `n` elements and return its first `n` (no allocation once warm).
#[inline]
pub(crate) fn scratch<F: Scalar>(v: &mut Vec<F>, n: usize) -> &mut [F] {
    if v.len() < n {
        v.resize(n, F::zero());
    }
    &mut v[..n]
}

/// A tensor of `w` by name, checked against `shape` and converted to `F`.
pub(crate) fn load_tensor<F: Scalar>(w: &Weights, name: &str, shape: &[usize]) -> Result<Vec<F>> {
    let t = w
        .get(name)
        .ok_or_else(|| Error::model(format!("tensor `{name}` is missing (expected shape {shape:?})")))?;
    if t.shape != shape {
        return Err(Error::model(format!("tensor `{name}` has shape {:?}, expected {shape:?}", t.shape)));
    }
    Ok(t.data.iter().map(|&v| F::from_f64(v as f64)).collect())
}

/// Sum with eight independent lanes (vectorisable, and a fixed order for determinism).
#[inline]
pub(crate) fn sum<F: Scalar>(x: &[F]) -> F {
    let mut acc = [F::zero(); 8];
    let mut chunks = x.chunks_exact(8);
    for c in &mut chunks {
        for i in 0..8 {
            acc[i] = acc[i] + c[i];
        }
    }
    let mut rest = F::zero();
    for &v in chunks.remainder() {
        rest = rest + v;
    }
    ((acc[0] + acc[4]) + (acc[1] + acc[5])) + ((acc[2] + acc[6]) + (acc[3] + acc[7])) + rest
}

/// Dot product with eight independent lanes.
#[inline]
pub(crate) fn dot<F: Scalar>(a: &[F], b: &[F]) -> F {
    debug_assert_eq!(a.len(), b.len());
    let mut acc = [F::zero(); 8];
    let mut ca = a.chunks_exact(8);
    let mut cb = b.chunks_exact(8);
    for (x, y) in (&mut ca).zip(&mut cb) {
        for i in 0..8 {
            acc[i] = acc[i] + x[i] * y[i];
        }
    }
    let mut rest = F::zero();
    for (&x, &y) in ca.remainder().iter().zip(cb.remainder()) {
        rest = rest + x * y;
    }
    ((acc[0] + acc[4]) + (acc[1] + acc[5])) + ((acc[2] + acc[6]) + (acc[3] + acc[7])) + rest
}

/// `silu(x) = x / (1 + e^-x)` (docs/formats.md, "Model files").
#[inline]
pub fn silu<F: Scalar>(x: F) -> F {
    x / (F::one() + (-x).act_exp())
}

/// `gelu`, tanh approximation as PyTorch's `approximate="tanh"` (docs/formats.md, "Model files"):
/// `0.5 x (1 + tanh(z))`, `z = sqrt(2/pi) (x + 0.044715 x^3)`, evaluated as the identical
/// `x / (1 + e^(-2z))` (an exp is several times cheaper than a tanh; saturates correctly).
#[inline]
pub fn gelu<F: Scalar>(x: F) -> F {
    let c2 = F::from_f64(2.0 * (2.0 / std::f64::consts::PI).sqrt());
    let k = F::from_f64(0.044715);
    x / (F::one() + (-(c2 * (x + k * x * x * x))).act_exp())
}

/// Apply [`silu`] in place.
pub fn silu_inplace<F: Scalar>(x: &mut [F]) {
    for v in x {
        *v = silu(*v);
    }
}

/// Apply [`gelu`] in place.
pub fn gelu_inplace<F: Scalar>(x: &mut [F]) {
    for v in x {
        *v = gelu(*v);
    }
}

/// The sinusoidal embedding of integer step `t` into `out` (`E = out.len()`, even), docs/formats.md, "Model
/// files": `f_j = exp(-ln(10000) j / (E/2))`, `out = [sin(t f_j)]_j ++ [cos(t f_j)]_j`.
/// Computed in f64 and rounded once to `F`, so the f32 and f64 engines see the nearest values.
pub fn time_embedding<F: Scalar>(t: usize, out: &mut [F]) {
    assert!(out.len() % 2 == 0, "time embedding width must be even");
    let half = out.len() / 2;
    let (sin, cos) = out.split_at_mut(half);
    for j in 0..half {
        let f = (-(10000f64.ln()) * j as f64 / half as f64).exp();
        let (s, c) = (t as f64 * f).sin_cos();
        sin[j] = F::from_f64(s);
        cos[j] = F::from_f64(c);
    }
}

/// The time path `temb = time.l2(silu(time.l1(emb(t))))` (docs/formats.md, "Model files") on
/// the engine whose parameters are `P`.
pub struct Time<P: Params> {
    /// `time.l1 [W, E]`.
    pub l1: P::Lin,
    /// `time.l2 [W, W]`.
    pub l2: P::Lin,
}

super::ops::params_struct_impls!(Time { l1, l2 });

impl<P: Params> Time<P> {
    /// `temb [rows, W]` of each row's own step (in [`Slot::Temb`]), the path kept in its slots
    /// ([`Slot::TimeSin`], [`Slot::TimeZ`], [`Slot::TimeS`]) for [`Time::rows_backward`].
    pub(crate) fn rows<O: Ops<P = P>>(
        &self,
        o: &mut O,
        ts: &O::RowSteps,
        rows: usize,
    ) -> Result<Tensor<O::Buf>> {
        let (l1, l2) = (&self.l1, &self.l2);
        let e = o.scratch(Slot::TimeSin, rows, l1.inp(), 1)?;
        o.sinusoid(ts, &e);
        let z1 = o.scratch(Slot::TimeZ, rows, l1.out(), 1)?;
        o.linear(&e, l1, &z1, Bias::Layer, Resid::None, OpAct::None);
        let s1 = o.scratch(Slot::TimeS, rows, l1.out(), 1)?;
        o.act(&z1, &s1, OpAct::Silu);
        let temb = o.scratch(Slot::Temb, rows, l2.out(), 1)?;
        o.linear(&s1, l2, &temb, Bias::Layer, Resid::None, OpAct::None);
        Ok(temb)
    }

    /// The weight gradients of the last [`Time::rows`] for `dtemb [rows, W]`, added into `g`.
    pub(crate) fn rows_backward<O: Ops<P = P>>(
        &self,
        o: &mut O,
        dtemb: &Tensor<O::Buf>,
        g: &mut Time<O::G>,
    ) -> Result<()> {
        let (l1, rows) = (&self.l1, dtemb.rows);
        let e = o.scratch(Slot::TimeSin, rows, l1.inp(), 1)?;
        let z1 = o.scratch(Slot::TimeZ, rows, l1.out(), 1)?;
        let s1 = o.scratch(Slot::TimeS, rows, l1.out(), 1)?;
        let ds1 = o.scratch(Slot::GradTimeS, rows, l1.out(), 1)?;
        o.linear_dw(&mut g.l2, &s1, dtemb);
        o.linear_dx(dtemb, &self.l2, &ds1, Some((OpAct::Silu, &z1)), false);
        o.linear_dw(&mut g.l1, &e, &ds1);
        Ok(())
    }
}

/// The CPU's parameter types ([`Params`]): the layers themselves, their weights in `F`.
#[derive(Clone, Copy, Debug, Default)]
pub struct Cpu<F>(std::marker::PhantomData<F>);

impl<F> Params for Cpu<F> {
    type Lin = Linear<F>;
    type Norm = LayerNorm<F>;
    type Emb = Vec<F>;
    type Conv = Conv1d<F>;
}

/// PyTorch's `Conv1d(inp, out, k)` (`weight [out, inp, k]`) or `ConvTranspose1d(inp, out, k)`
/// (`weight [inp, out, k]`), `bias [out]`.
#[derive(Clone, Debug)]
pub struct Conv1d<F> {
    /// The weights in PyTorch's layout for the kind.
    pub weight: Vec<F>,
    /// `bias [out]`.
    pub bias: Vec<F>,
    /// Input channels.
    pub inp: usize,
    /// Output channels.
    pub out: usize,
    /// Kernel size.
    pub kernel: usize,
}

impl<F> super::ops::Conv for Conv1d<F> {
    fn inp(&self) -> usize {
        self.inp
    }
    fn out(&self) -> usize {
        self.out
    }
    fn kernel(&self) -> usize {
        self.kernel
    }
}

impl<F: Scalar> Conv1d<F> {
    /// `name.weight` (`[out, inp, k]`, or `[inp, out, k]` when `transposed`) and `name.bias
    /// [out]` from `w`.
    pub fn load(
        w: &Weights,
        name: &str,
        inp: usize,
        out: usize,
        kernel: usize,
        transposed: bool,
    ) -> Result<Self> {
        let shape = if transposed { [inp, out, kernel] } else { [out, inp, kernel] };
        Ok(Self {
            weight: load_tensor(w, &format!("{name}.weight"), &shape)?,
            bias: load_tensor(w, &format!("{name}.bias"), &[out])?,
            inp,
            out,
            kernel,
        })
    }
}

/// The time path with the CPU's weights (the step tables of both engines are computed with it).
pub type TimeEmbed<F> = Time<Cpu<F>>;

impl<F: Scalar> TimeEmbed<F> {
    /// `time.l1 [width, dim]` and `time.l2 [width, width]` from `w`.
    pub fn load(w: &Weights, dim: usize, width: usize) -> Result<Self> {
        Ok(Self {
            l1: Linear::load(w, "time.l1", width, dim)?,
            l2: Linear::load(w, "time.l2", width, width)?,
        })
    }

    /// `temb` of integer step `t`.
    pub fn temb(&self, t: usize) -> Vec<F> {
        let mut e = vec![F::zero(); self.l1.inp];
        time_embedding(t, &mut e);
        let mut h = self.l1.apply(&e);
        silu_inplace(&mut h);
        self.l2.apply(&h)
    }
}

/// PyTorch `Linear(inp, out)`: `y = x W^T + b`, `weight [out, inp]` row-major, `bias [out]`.
#[derive(Clone, Debug)]
pub struct Linear<F> {
    /// `weight [out, inp]`, row-major.
    pub weight: Vec<F>,
    /// `bias [out]`.
    pub bias: Vec<F>,
    /// Input width.
    pub inp: usize,
    /// Output width.
    pub out: usize,
    /// A reduced-precision GEMM ([`Linear::reduce`]): `weight` then holds the rounded weights and
    /// each call rounds its input; `None`: the plain GEMM in `F`.
    pub reduced: Option<ReducedGemm>,
}

impl<F> super::ops::Linear for Linear<F> {
    fn inp(&self) -> usize {
        self.inp
    }
    fn out(&self) -> usize {
        self.out
    }
}

impl<F: Scalar> Linear<F> {
    /// `name.weight [out, inp]` and `name.bias [out]` from `w`.
    pub fn load(w: &Weights, name: &str, out: usize, inp: usize) -> Result<Self> {
        Ok(Self {
            weight: load_tensor(w, &format!("{name}.weight"), &[out, inp])?,
            bias: load_tensor(w, &format!("{name}.bias"), &[out])?,
            inp,
            out,
            reduced: None,
        })
    }

    /// Make the layer's GEMM reduced-precision (docs/method.md, "Reduced precision"): round the
    /// weights once to `g`'s type (nearest even; the bias stays) and, from now on, round each
    /// call's input to it too, accumulating in `F`. The backward ([`Linear::backward_input`] and
    /// the weight gradient) then runs in `F` on the rounded weights with unrounded cotangents.
    pub fn reduce(&mut self, g: ReducedGemm) {
        for v in &mut self.weight {
            *v = F::round_weight(g.ty, *v);
        }
        self.reduced = Some(g);
    }

    /// `y [rows, out] = x [rows, inp] W^T + b`: the bias is pre-filled, then one GEMM with
    /// `beta = 1` reads W transposed through its strides.
    pub fn forward(&self, x: &[F], rows: usize, y: &mut [F]) {
        let y = &mut y[..rows * self.out];
        for yr in y.chunks_exact_mut(self.out) {
            yr.copy_from_slice(&self.bias);
        }
        self.accumulate(x, rows, y);
    }

    /// `y += x W^T + b` (a residual connection around the layer).
    pub fn forward_residual(&self, x: &[F], rows: usize, y: &mut [F]) {
        let y = &mut y[..rows * self.out];
        for yr in y.chunks_exact_mut(self.out) {
            for (v, &b) in yr.iter_mut().zip(&self.bias) {
                *v = *v + b;
            }
        }
        self.accumulate(x, rows, y);
    }

    /// `y += x W^T` (no bias); a reduced layer multiplies `x` rounded to its type.
    pub fn accumulate(&self, x: &[F], rows: usize, y: &mut [F]) {
        let i = self.inp;
        let Some(g) = self.reduced else {
            return self.gemm(&x[..rows * i], rows, y);
        };
        F::with_scratch(rows * i, |xr| {
            F::round_activations(&g, &x[..rows * i], xr);
            self.gemm(xr, rows, y)
        })
    }

    /// `y += x W^T` in `F`, `x` as it is.
    fn gemm(&self, x: &[F], rows: usize, y: &mut [F]) {
        let (i, o) = (self.inp, self.out);
        F::gemm(
            rows,
            i,
            o,
            F::one(),
            &x[..rows * i],
            i,
            1,
            &self.weight,
            1,
            i,
            F::one(),
            &mut y[..rows * o],
            o,
            1,
        );
    }

    /// The layer on one vector (`x [inp]` to `y [out]`).
    pub fn apply(&self, x: &[F]) -> Vec<F> {
        let mut y = vec![F::zero(); self.out];
        self.forward(x, 1, &mut y);
        y
    }
}

/// PyTorch `LayerNorm(dim)`, eps 1e-5, biased variance.
#[derive(Clone, Debug)]
pub struct LayerNorm<F> {
    /// Scale `[dim]`.
    pub weight: Vec<F>,
    /// Shift `[dim]`.
    pub bias: Vec<F>,
}

impl<F: Scalar> LayerNorm<F> {
    /// `name.weight [dim]` and `name.bias [dim]` from `w`.
    pub fn load(w: &Weights, name: &str, dim: usize) -> Result<Self> {
        Ok(Self {
            weight: load_tensor(w, &format!("{name}.weight"), &[dim])?,
            bias: load_tensor(w, &format!("{name}.bias"), &[dim])?,
        })
    }

    /// Mean and `1 / sqrt(var + eps)` of one row (two passes, biased variance).
    #[inline]
    pub fn stats(x: &[F]) -> (F, F) {
        let n = F::from_f64(x.len() as f64);
        let mean = sum(x) / n;
        let mut acc = [F::zero(); 8];
        let mut chunks = x.chunks_exact(8);
        for c in &mut chunks {
            for i in 0..8 {
                let d = c[i] - mean;
                acc[i] = acc[i] + d * d;
            }
        }
        let mut rest = F::zero();
        for &v in chunks.remainder() {
            rest = rest + (v - mean) * (v - mean);
        }
        let ss = ((acc[0] + acc[4]) + (acc[1] + acc[5])) + ((acc[2] + acc[6]) + (acc[3] + acc[7])) + rest;
        let var = ss / n;
        (mean, F::one() / (var + F::from_f64(LN_EPS)).sqrt())
    }

    /// One row: `y = (x - mean) rstd weight + shift`, where `shift` is the bias, or the bias with a
    /// per-step vector already folded in (the mlp's `ln(h) + t(silu(temb))`, one pass).
    #[inline]
    pub fn normalize_row(&self, x: &[F], shift: &[F], y: &mut [F]) {
        let (mean, rstd) = Self::stats(x);
        for (((o, &v), &g), &s) in y.iter_mut().zip(x).zip(&self.weight).zip(shift) {
            *o = (v - mean) * rstd * g + s;
        }
    }

    /// `y [rows, dim] = LayerNorm(x [rows, dim])`.
    pub fn forward(&self, x: &[F], rows: usize, y: &mut [F]) {
        let d = self.weight.len();
        for (xr, yr) in x[..rows * d].chunks_exact(d).zip(y[..rows * d].chunks_exact_mut(d)) {
            self.normalize_row(xr, &self.bias, yr);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::tensor::Tensor;

    #[test]
    fn time_embedding_matches_hand_computation() {
        let mut e = [0.0f64; 8];
        time_embedding(3, &mut e);
        // E = 8, half = 4: f = 1, 10000^-1/4 = 0.1, 0.01, 0.001
        let f = [1.0f64, 0.1, 0.01, 0.001];
        for j in 0..4 {
            assert!((e[j] - (3.0 * f[j]).sin()).abs() < 1e-15, "sin {j}");
            assert!((e[4 + j] - (3.0 * f[j]).cos()).abs() < 1e-15, "cos {j}");
        }
        assert!((e[0] - 0.141_120_008_059_867_2).abs() < 1e-15);
        assert!((e[4] - (-0.989_992_496_600_445_4)).abs() < 1e-15);
        let mut z = [0.0f32; 4];
        time_embedding(0, &mut z);
        assert_eq!(z, [0.0, 0.0, 1.0, 1.0]);
    }

    #[test]
    fn activations_and_layer_norm() {
        assert_eq!(silu(0.0f64), 0.0);
        assert!((silu(1.0f64) - 1.0 / (1.0 + (-1.0f64).exp())).abs() < 1e-16);
        assert!((gelu(1.0f64) - 0.841_191_990_608_276_8).abs() < 1e-12);
        assert!((gelu(-2.0f64) - (-0.045_402_305_912_224_94)).abs() < 1e-12);
        let ln = LayerNorm { weight: vec![2.0f64, 2.0, 2.0, 2.0], bias: vec![1.0; 4] };
        let mut y = [0.0; 4];
        ln.forward(&[1.0, 2.0, 3.0, 4.0], 1, &mut y);
        // mean 2.5, biased var 1.25
        let r = 1.0 / (1.25f64 + 1e-5).sqrt();
        for (i, x) in [1.0, 2.0, 3.0, 4.0].iter().enumerate() {
            assert!((y[i] - ((x - 2.5) * r * 2.0 + 1.0)).abs() < 1e-14);
        }
    }

    #[test]
    fn linear_loads_and_reports_bad_shapes() {
        let mut w = Weights::new();
        w.insert("l.weight".into(), Tensor::new(vec![2, 3], vec![1., 2., 3., 4., 5., 6.]));
        w.insert("l.bias".into(), Tensor::new(vec![2], vec![0.5, -0.5]));
        let l = Linear::<f64>::load(&w, "l", 2, 3).unwrap();
        assert_eq!(l.apply(&[1.0, 0.0, -1.0]), vec![1.0 - 3.0 + 0.5, 4.0 - 6.0 - 0.5]);
        let e = Linear::<f32>::load(&w, "l", 3, 2).unwrap_err().to_string();
        assert!(e.contains("l.weight") && e.contains("[2, 3]"), "{e}");
        let e = Linear::<f32>::load(&w, "m", 2, 3).unwrap_err().to_string();
        assert!(e.contains("m.weight") && e.contains("missing"), "{e}");
    }
}
