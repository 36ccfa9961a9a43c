//! The layers of SPEC §2 for the CPU reference engine: Linear, LayerNorm, silu, gelu, the
//! sinusoidal time embedding and multi-head attention for short sequences.
//!
//! Layers are plain structs over row-major `[rows, features]` slices, so that a backward pass can
//! mirror each one. Heavy work goes through [`Scalar::gemm`]; nothing here allocates per call
//! except `load`.

use crate::error::{Error, Result};
use crate::tensor::Weights;

use super::scalar::Scalar;

/// LayerNorm epsilon (PyTorch's default, SPEC §2).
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

/// `silu(x) = x / (1 + e^-x)` (SPEC §2).
#[inline]
pub fn silu<F: Scalar>(x: F) -> F {
    x / (F::one() + (-x).act_exp())
}

/// `gelu`, tanh approximation as PyTorch's `approximate="tanh"` (SPEC §2):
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

/// The sinusoidal embedding of integer step `t` into `out` (`E = out.len()`, even), SPEC §2:
/// `f_j = exp(-ln(10000) j / (E/2))`, `out = [sin(t f_j)]_j ++ [cos(t f_j)]_j`.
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

/// The time path `temb = time.l2(silu(time.l1(emb(t))))` (SPEC §2).
#[derive(Clone, Debug)]
pub struct TimeEmbed<F> {
    pub l1: Linear<F>,
    pub l2: Linear<F>,
}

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
    pub weight: Vec<F>,
    pub bias: Vec<F>,
    pub inp: usize,
    pub out: usize,
}

impl<F: Scalar> Linear<F> {
    /// `name.weight [out, inp]` and `name.bias [out]` from `w`.
    pub fn load(w: &Weights, name: &str, out: usize, inp: usize) -> Result<Self> {
        Ok(Self {
            weight: load_tensor(w, &format!("{name}.weight"), &[out, inp])?,
            bias: load_tensor(w, &format!("{name}.bias"), &[out])?,
            inp,
            out,
        })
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

    /// `y += x W^T` (no bias).
    pub fn accumulate(&self, x: &[F], rows: usize, y: &mut [F]) {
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
    pub weight: Vec<F>,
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

/// Scratch buffers of [`Attention`], reused across calls.
#[derive(Clone, Debug, Default)]
pub struct AttnScratch<F> {
    pub q: Vec<F>,
    pub k: Vec<F>,
    pub v: Vec<F>,
    pub att: Vec<F>,
    pub p: Vec<F>,
}

/// Keys and values of a fixed key sequence, projected once (cross-attention to a scene).
#[derive(Clone, Debug)]
pub struct CachedKv<F> {
    /// Number of keys (only the real, unmasked ones are kept).
    pub len: usize,
    /// `k(x) [len, W]`.
    pub k: Vec<F>,
    /// `v(x) [len, W]`.
    pub v: Vec<F>,
}

/// Multi-head attention, `q, k, v, o` Linear layers with bias, heads split evenly (SPEC §2):
/// `o(softmax(q k^T / sqrt(W/h) + mask) v)` per head, concatenated over heads before `o`.
///
/// **Fully masked queries (normative choice):** a query whose keys are all masked (or that has
/// no keys at all) gets a zero attention result, and the `o` projection is still applied, so the
/// layer outputs exactly `o.bias` for it. Masked keys are skipped, never multiplied, so their
/// values, even non-finite ones, cannot reach the output.
#[derive(Clone, Debug)]
pub struct Attention<F> {
    pub q: Linear<F>,
    pub k: Linear<F>,
    pub v: Linear<F>,
    pub o: Linear<F>,
    pub heads: usize,
}

impl<F: Scalar> Attention<F> {
    /// `prefix.{q,k,v,o}` from `w`, each `[width, width]`.
    pub fn load(w: &Weights, prefix: &str, width: usize, heads: usize) -> Result<Self> {
        let lin = |n: &str| Linear::load(w, &format!("{prefix}.{n}"), width, width);
        Ok(Self { q: lin("q")?, k: lin("k")?, v: lin("v")?, o: lin("o")?, heads })
    }

    /// The model width W.
    pub fn width(&self) -> usize {
        self.o.out
    }

    /// `1 / sqrt(W / h)`.
    pub fn scale(&self) -> F {
        F::one() / F::from_f64((self.width() / self.heads) as f64).sqrt()
    }

    /// `seqs` independent sequences: queries from `xq [seqs*lq, W]`, keys and values from
    /// `xkv [seqs*lk, W]` (the same slice for self-attention), `mask [seqs*lk]` (true = a real
    /// key; `None` = all real). Writes `out [seqs*lq, W]`.
    #[allow(clippy::too_many_arguments)]
    pub fn forward(
        &self,
        xq: &[F],
        lq: usize,
        xkv: &[F],
        lk: usize,
        seqs: usize,
        mask: Option<&[bool]>,
        s: &mut AttnScratch<F>,
        out: &mut [F],
    ) {
        self.run(xq, lq, xkv, lk, seqs, mask, s, out, false)
    }

    /// As [`Attention::forward`], adding the layer output to `out` (a residual connection).
    #[allow(clippy::too_many_arguments)]
    pub fn forward_residual(
        &self,
        xq: &[F],
        lq: usize,
        xkv: &[F],
        lk: usize,
        seqs: usize,
        mask: Option<&[bool]>,
        s: &mut AttnScratch<F>,
        out: &mut [F],
    ) {
        self.run(xq, lq, xkv, lk, seqs, mask, s, out, true)
    }

    #[allow(clippy::too_many_arguments)]
    fn run(
        &self,
        xq: &[F],
        lq: usize,
        xkv: &[F],
        lk: usize,
        seqs: usize,
        mask: Option<&[bool]>,
        s: &mut AttnScratch<F>,
        out: &mut [F],
        residual: bool,
    ) {
        let w = self.width();
        let (nq, nk) = (seqs * lq, seqs * lk);
        if let Some(m) = mask {
            assert_eq!(m.len(), nk, "attention mask length");
        }
        let q = scratch(&mut s.q, nq * w);
        let k = scratch(&mut s.k, nk * w);
        let v = scratch(&mut s.v, nk * w);
        let att = scratch(&mut s.att, nq * w);
        let p = scratch(&mut s.p, lk);
        self.q.forward(xq, nq, q);
        self.k.forward(xkv, nk, k);
        self.v.forward(xkv, nk, v);
        for b in 0..seqs {
            attend(
                &q[b * lq * w..(b + 1) * lq * w],
                &k[b * lk * w..(b + 1) * lk * w],
                &v[b * lk * w..(b + 1) * lk * w],
                lq,
                lk,
                w,
                self.heads,
                self.scale(),
                mask.map(|m| &m[b * lk..(b + 1) * lk]),
                p,
                &mut att[b * lq * w..(b + 1) * lq * w],
            );
        }
        if residual {
            self.o.forward_residual(att, nq, out);
        } else {
            self.o.forward(att, nq, out);
        }
    }

    /// Project a key sequence `x [n, W]` once, keeping only the keys with `mask` true.
    pub fn cache_kv(&self, x: &[F], n: usize, mask: &[bool]) -> CachedKv<F> {
        let w = self.width();
        assert_eq!(mask.len(), n, "attention mask length");
        let real: Vec<F> =
            (0..n).filter(|&i| mask[i]).flat_map(|i| x[i * w..(i + 1) * w].iter().copied()).collect();
        let len = real.len() / w;
        let mut k = vec![F::zero(); len * w];
        let mut v = vec![F::zero(); len * w];
        self.k.forward(&real, len, &mut k);
        self.v.forward(&real, len, &mut v);
        CachedKv { len, k, v }
    }

    /// Every query of `xq [nq, W]` attends to the same cached keys and values; per head two GEMMs
    /// over all queries (scores, then scores times values). Adds the layer output to `out`
    /// (`out += o(attention)`, a residual connection).
    pub fn forward_cached_residual(
        &self,
        xq: &[F],
        nq: usize,
        kv: &CachedKv<F>,
        s: &mut AttnScratch<F>,
        out: &mut [F],
    ) {
        let w = self.width();
        let (heads, dh, m) = (self.heads, w / self.heads, kv.len);
        let q = scratch(&mut s.q, nq * w);
        let att = scratch(&mut s.att, nq * w);
        if m == 0 {
            att.fill(F::zero());
        } else {
            let scores = scratch(&mut s.p, nq * m);
            self.q.forward(xq, nq, q);
            for h in 0..heads {
                let off = h * dh;
                F::gemm(
                    nq,
                    dh,
                    m,
                    self.scale(),
                    &q[off..],
                    w,
                    1,
                    &kv.k[off..],
                    1,
                    w,
                    F::zero(),
                    scores,
                    m,
                    1,
                );
                for row in scores.chunks_exact_mut(m) {
                    softmax_inplace(row);
                }
                F::gemm(
                    nq,
                    m,
                    dh,
                    F::one(),
                    scores,
                    m,
                    1,
                    &kv.v[off..],
                    w,
                    1,
                    F::zero(),
                    &mut att[off..],
                    w,
                    1,
                );
            }
        }
        self.o.forward_residual(att, nq, out);
    }
}

/// Numerically stable softmax of one row in place (`exp(s - max) / sum`).
#[inline]
pub(crate) fn softmax_inplace<F: Scalar>(row: &mut [F]) {
    let mx = row.iter().copied().fold(F::neg_infinity(), F::max);
    let mut total = F::zero();
    for v in row.iter_mut() {
        *v = (*v - mx).act_exp();
        total = total + *v;
    }
    for v in row.iter_mut() {
        *v = *v / total;
    }
}

/// Attention of one sequence, all heads: `q [lq, W]`, `k, v [lk, W]`, `out [lq, W]`; masked keys
/// are skipped, and a query with no real key gets zeros. `p` is scratch of `lk` elements.
#[allow(clippy::too_many_arguments)]
fn attend<F: Scalar>(
    q: &[F],
    k: &[F],
    v: &[F],
    lq: usize,
    lk: usize,
    w: usize,
    heads: usize,
    scale: F,
    mask: Option<&[bool]>,
    p: &mut [F],
    out: &mut [F],
) {
    let dh = w / heads;
    let real = |j: usize| mask.is_none_or(|m| m[j]);
    let any = (0..lk).any(real);
    for h in 0..heads {
        let off = h * dh;
        for i in 0..lq {
            let oi = &mut out[i * w + off..i * w + off + dh];
            oi.fill(F::zero());
            if !any {
                continue;
            }
            let qi = &q[i * w + off..i * w + off + dh];
            let mut mx = F::neg_infinity();
            for (j, pj) in p[..lk].iter_mut().enumerate() {
                if real(j) {
                    *pj = dot(qi, &k[j * w + off..j * w + off + dh]) * scale;
                    mx = mx.max(*pj);
                }
            }
            let mut total = F::zero();
            for (j, pj) in p[..lk].iter_mut().enumerate() {
                if real(j) {
                    *pj = (*pj - mx).act_exp();
                    total = total + *pj;
                }
            }
            for (j, &pj) in p[..lk].iter().enumerate() {
                if real(j) {
                    let a = pj / total;
                    for (o, &vv) in oi.iter_mut().zip(&v[j * w + off..j * w + off + dh]) {
                        *o = *o + a * vv;
                    }
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::PhiloxStream;
    use crate::tensor::Tensor;

    fn randn(r: &mut PhiloxStream, n: usize) -> Vec<f64> {
        (0..n).map(|_| r.normal()).collect()
    }

    fn attn_weights(w: usize, seed: u64) -> Weights {
        let mut r = PhiloxStream::new(seed, 7);
        let mut ws = Weights::new();
        for n in ["q", "k", "v", "o"] {
            let wt: Vec<f32> = (0..w * w).map(|_| (r.normal() * 0.3) as f32).collect();
            let b: Vec<f32> = (0..w).map(|_| r.normal() as f32).collect();
            ws.insert(format!("a.{n}.weight"), Tensor::new(vec![w, w], wt));
            ws.insert(format!("a.{n}.bias"), Tensor::new(vec![w], b));
        }
        ws
    }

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

    #[test]
    fn fully_masked_queries_output_o_bias_exactly() {
        let (w, heads, lq, lk) = (6, 2, 3, 4);
        let a = Attention::<f32>::load(&attn_weights(w, 1), "a", w, heads).unwrap();
        let mut r = PhiloxStream::new(9, 2);
        let xq: Vec<f32> = randn(&mut r, lq * w).iter().map(|&v| v as f32).collect();
        let xkv: Vec<f32> = randn(&mut r, lk * w).iter().map(|&v| v as f32).collect();
        let mut s = AttnScratch::default();
        let mut out = vec![f32::NAN; lq * w];
        a.forward(&xq, lq, &xkv, lk, 1, Some(&[false; 4]), &mut s, &mut out);
        for row in out.chunks_exact(w) {
            assert_eq!(row, &a.o.bias[..]);
        }
        // the cached path with no real key: residual adds exactly o.bias
        let kv = a.cache_kv(&xkv, lk, &[false; 4]);
        assert_eq!(kv.len, 0);
        let mut acc = vec![0.0f32; lq * w];
        a.forward_cached_residual(&xq, lq, &kv, &mut s, &mut acc);
        for row in acc.chunks_exact(w) {
            assert_eq!(row, &a.o.bias[..]);
        }
    }

    #[test]
    fn masked_keys_have_no_influence_and_cached_path_agrees() {
        let (w, heads, lq, lk) = (8, 2, 3, 5);
        let a = Attention::<f64>::load(&attn_weights(w, 2), "a", w, heads).unwrap();
        let mut r = PhiloxStream::new(4, 2);
        let xq = randn(&mut r, lq * w);
        let mut xkv = randn(&mut r, lk * w);
        let mask = [true, false, true, true, false];
        let mut s = AttnScratch::default();
        let mut o1 = vec![0.0; lq * w];
        a.forward(&xq, lq, &xkv, lk, 1, Some(&mask), &mut s, &mut o1);
        for (j, &m) in mask.iter().enumerate() {
            if !m {
                for v in &mut xkv[j * w..(j + 1) * w] {
                    *v = f64::NAN;
                }
            }
        }
        let mut o2 = vec![0.0; lq * w];
        a.forward(&xq, lq, &xkv, lk, 1, Some(&mask), &mut s, &mut o2);
        assert_eq!(o1, o2);
        let kv = a.cache_kv(&xkv, lk, &mask);
        assert_eq!(kv.len, 3);
        let mut o3 = vec![0.0; lq * w];
        a.forward_cached_residual(&xq, lq, &kv, &mut s, &mut o3);
        for (x, y) in o1.iter().zip(&o3) {
            assert!((x - y).abs() < 1e-13, "{x} vs {y}");
        }
    }
}
