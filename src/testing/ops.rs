//! The CPU engine's own ops in f64, shaped as the GPU kernels see them: the references every GPU
//! kernel test is held to. Each is the `nn` op itself (`Linear`, `LayerNorm`, the activations and
//! their derivatives, the attention kernel and its backward), not a second transcription of the math; the
//! CPU ops are checked against the naive reading of docs/formats.md, "Model files" in `nn::reference` and
//! against finite differences in their own unit tests.
//!
//! The attention kernels work on projected `q, k, v`; here they are picked from the rows by
//! selection matrices (exact in f64: one product by 1 and zeros) and attended by the CPU
//! engine's kernel (`nn::attention`), so the softmax, masking and backward are the engine's own.

use crate::gpu::Act;
use crate::nn::attention::{AttnScratch, Seqs};
use crate::nn::backward::{gelu_backward, silu_backward};
use crate::nn::cpu_ops::Cpu;
use crate::nn::layers::{gelu_inplace, silu_inplace, LayerNorm, Linear};
use crate::nn::transformer::Attention;

/// The values as f64.
pub fn f64s(v: &[f32]) -> Vec<f64> {
    v.iter().map(|&x| x as f64).collect()
}

fn activate(act: Act, v: &mut [f64]) {
    match act {
        Act::None => {}
        Act::Silu => silu_inplace(v),
        Act::Gelu => gelu_inplace(v),
    }
}

/// `act(x)` elementwise (the CPU engine's `silu` and `gelu`).
pub fn activation(x: &[f32], act: Act) -> Vec<f64> {
    let mut v = f64s(x);
    activate(act, &mut v);
    v
}

/// `act(a W^T + b)` for `a [m, k]`, `w [n, k]`, `b [n]` (`nn::layers::Linear` and its
/// activation).
pub fn linear(a: &[f32], w: &[f32], b: &[f32], m: usize, n: usize, k: usize, act: Act) -> Vec<f64> {
    let lin = Linear::<f64> { weight: f64s(w), bias: f64s(b), inp: k, out: n, reduced: None };
    let mut out = vec![0.0; m * n];
    lin.forward(&f64s(&a[..m * k]), m, &mut out);
    activate(act, &mut out);
    out
}

/// The transposed GEMM of the backward, `dx [m, k] = (dy W) * act'(z)` for `dy [m, n]`,
/// `w [n, k]` and pre-activations `z [m, k]` (`Linear::backward_input`, then the activation's
/// backward), plus `prev` when the gradient accumulates. Also returns `max|dy W|`, the scale a
/// comparison near a root of the derivative is measured against.
pub fn linear_backward_input(
    dy: &[f32],
    w: &[f32],
    z: &[f32],
    (m, n, k): (usize, usize, usize),
    act: Act,
    prev: Option<&[f32]>,
) -> (Vec<f64>, f64) {
    let lin = Linear::<f64> { weight: f64s(w), bias: vec![0.0; n], inp: k, out: n, reduced: None };
    let mut dx = vec![0.0; m * k];
    lin.backward_input(&f64s(dy), m, &mut dx, false);
    let scale = crate::testing::worst(dx.iter().map(|v| v.abs()));
    let z = f64s(z);
    match act {
        Act::None => {}
        Act::Silu => silu_backward(&z, &mut dx),
        Act::Gelu => gelu_backward(&z, &mut dx),
    }
    if let Some(p) = prev {
        dx.iter_mut().zip(p).for_each(|(d, &v)| *d += v as f64);
    }
    (dx, scale)
}

/// `LayerNorm(x [rows, w])` with weight `g` and bias `s` (`nn::layers::LayerNorm`, eps 1e-5).
pub fn layer_norm(x: &[f32], g: &[f32], s: &[f32], rows: usize, w: usize) -> Vec<f64> {
    let ln = LayerNorm::<f64> { weight: f64s(g), bias: f64s(s) };
    let mut out = vec![0.0; rows * w];
    ln.forward(&f64s(&x[..rows * w]), rows, &mut out);
    out
}

/// The LayerNorm input gradient for `dy [rows, w]` (`LayerNorm::backward`, no weight gradient).
pub fn layer_norm_backward(x: &[f32], g: &[f32], dy: &[f32], rows: usize, w: usize) -> Vec<f64> {
    let ln = LayerNorm::<f64> { weight: f64s(g), bias: vec![0.0; w] };
    let mut dx = vec![0.0; rows * w];
    ln.backward(&f64s(x), rows, &f64s(dy), &mut dx, None);
    dx
}

/// A selection matrix `[w, inp]`: output column `c` is input column `off + c`.
fn select(w: usize, inp: usize, off: usize) -> Linear<f64> {
    let mut weight = vec![0.0; w * inp];
    for c in 0..w {
        weight[c * inp + off + c] = 1.0;
    }
    Linear { weight, bias: vec![0.0; w], inp, out: w, reduced: None }
}

/// Where attention reads its operands: the width W, the heads, and the row widths and offsets of
/// `q` in the query rows and of `k, v` in the key rows (a fused `q|k|v` row: 3W wide, offsets 0,
/// W, 2W; a scene's `k|v` row: 2W wide, offsets 0 and W).
#[derive(Clone, Copy, Debug)]
pub struct AttnLayout {
    pub width: usize,
    pub heads: usize,
    pub q_row: usize,
    pub q_off: usize,
    pub kv_row: usize,
    pub k_off: usize,
    pub v_off: usize,
}

impl AttnLayout {
    /// Self-attention through fused `q|k|v` rows.
    pub fn fused(width: usize, heads: usize) -> Self {
        Self { width, heads, q_row: 3 * width, q_off: 0, kv_row: 3 * width, k_off: width, v_off: 2 * width }
    }

    /// Cross-attention: plain `q` rows against `k|v` key rows.
    pub fn cross(width: usize, heads: usize) -> Self {
        Self { width, heads, q_row: width, q_off: 0, kv_row: 2 * width, k_off: 0, v_off: width }
    }

    fn layer(&self) -> Attention<Cpu<f64>> {
        let w = self.width;
        Attention {
            q: select(w, self.q_row, self.q_off),
            k: select(w, self.kv_row, self.k_off),
            v: select(w, self.kv_row, self.v_off),
            o: select(w, w, 0),
            heads: self.heads,
        }
    }
}

/// `softmax(q k^T / sqrt(W / heads)) v` per head for `seqs` sequences of `lq` query rows `xq`
/// against `lk` key rows `xkv` each (`None`: the query rows are the key rows, self-attention),
/// `mask [seqs * lk]` true for a real key (the CPU engine's `Attention`: masked keys skipped, a
/// query with no real key gives zeros). Returns `[seqs * lq, W]`.
pub fn attention(
    lay: AttnLayout,
    xq: &[f32],
    xkv: Option<&[f32]>,
    (seqs, lq, lk): (usize, usize, usize),
    mask: Option<&[bool]>,
) -> Vec<f64> {
    let (a, q, k, v) = project(lay, xq, xkv, (seqs, lq, lk));
    let mut out = vec![0.0; seqs * lq * lay.width];
    let at = Seqs { q: &q, k: &k, v: &v, lq, lk, seqs, w: lay.width, heads: a.heads, mask };
    at.forward(&mut AttnScratch::default(), &mut out, None);
    out
}

/// The selection layers of `lay` and the queries, keys and values they pick from the rows.
fn project(
    lay: AttnLayout,
    xq: &[f32],
    xkv: Option<&[f32]>,
    (seqs, lq, lk): (usize, usize, usize),
) -> (Attention<Cpu<f64>>, Vec<f64>, Vec<f64>, Vec<f64>) {
    let a = lay.layer();
    let xq = f64s(xq);
    let xkv = xkv.map(f64s);
    let kv_in = xkv.as_deref().unwrap_or(&xq);
    let w = lay.width;
    let (mut q, mut k, mut v) =
        (vec![0.0; seqs * lq * w], vec![0.0; seqs * lk * w], vec![0.0; seqs * lk * w]);
    a.q.forward(&xq, seqs * lq, &mut q);
    a.k.forward(kv_in, seqs * lk, &mut k);
    a.v.forward(kv_in, seqs * lk, &mut v);
    (a, q, k, v)
}

/// The backward of [`attention`] for the output gradient `d_out [seqs * lq, W]`: the gradient
/// of the query rows (with self-attention, of the fused rows: `dq|dk|dv`) and of the key rows
/// (cross-attention only), by the CPU engine's attention backward.
pub fn attention_backward(
    lay: AttnLayout,
    xq: &[f32],
    xkv: Option<&[f32]>,
    (seqs, lq, lk): (usize, usize, usize),
    mask: Option<&[bool]>,
    d_out: &[f32],
) -> (Vec<f64>, Vec<f64>) {
    let (a, q, k, v) = project(lay, xq, xkv, (seqs, lq, lk));
    let w = lay.width;
    let at = Seqs { q: &q, k: &k, v: &v, lq, lk, seqs, w, heads: a.heads, mask };
    let mut s = AttnScratch::default();
    let (mut out, mut probs) = (vec![0.0; seqs * lq * w], Vec::new());
    at.forward(&mut s, &mut out, Some(&mut probs));
    let (mut dq, mut dk, mut dv) = (vec![0.0; q.len()], vec![0.0; k.len()], vec![0.0; v.len()]);
    at.backward(&probs, &f64s(d_out), &mut s, &mut dq, &mut dk, &mut dv);
    let mut d_xq = vec![0.0; xq.len()];
    let mut d_xkv = vec![0.0; xkv.map_or(0, |v| v.len())];
    a.q.backward_input(&dq, seqs * lq, &mut d_xq, true);
    let d_kv = if xkv.is_some() { &mut d_xkv } else { &mut d_xq };
    a.k.backward_input(&dk, seqs * lk, d_kv, true);
    a.v.backward_input(&dv, seqs * lk, d_kv, true);
    (d_xq, d_xkv)
}
