//! Multi-head attention for short sequences (docs/formats.md, "Model files"): self-attention of a token
//! sequence, the masked self-attention of the context encoder, and cross-attention to a scene's cached keys.

use crate::error::Result;
use crate::tensor::Weights;

use super::layers::{dot, scratch, Linear};
use super::scalar::Scalar;

/// Scratch buffers of [`Attention`], reused across calls.
#[derive(Clone, Debug, Default)]
pub struct AttnScratch<F> {
    /// Query projections of the current call.
    pub q: Vec<F>,
    /// Key projections of the current call.
    pub k: Vec<F>,
    /// Value projections of the current call.
    pub v: Vec<F>,
    /// Attention results, before the output projection.
    pub att: Vec<F>,
    /// Scores and softmax weights over the keys (one query's, or a block of queries').
    pub p: Vec<F>,
    /// The real keys of the current sequence.
    pub idx: Vec<usize>,
}

/// What one attention layer's recorded forward keeps for its backward: its own `q, k, v, att`
/// (the forward works in them instead of the shared scratch) and the attention weights `probs`
/// (`[seqs, heads, lq, lk]`, or `[heads, nq, m]` for cached keys; 0 for masked keys and fully
/// masked queries).
#[derive(Clone, Debug, Default)]
pub(crate) struct AttnTape<F> {
    pub s: AttnScratch<F>,
    pub probs: Vec<F>,
}

/// Where a forward works: in its record `tape` (kept for the backward), or in the shared `ws`.
fn site<'a, F>(
    tape: Option<&'a mut AttnTape<F>>,
    ws: &'a mut AttnScratch<F>,
) -> (&'a mut AttnScratch<F>, Option<&'a mut Vec<F>>) {
    match tape {
        Some(t) => (&mut t.s, Some(&mut t.probs)),
        None => (ws, None),
    }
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

/// Multi-head attention, `q, k, v, o` Linear layers with bias, heads split evenly (docs/formats.md, "Model
/// files"): `o(softmax(q k^T / sqrt(W/h) + mask) v)` per head, concatenated over heads before `o`.
///
/// **Fully masked queries (normative choice):** a query whose keys are all masked (or that has
/// no keys at all) gets a zero attention result, and the `o` projection is still applied, so the
/// layer outputs exactly `o.bias` for it. Masked keys are skipped, never multiplied, so their
/// values, even non-finite ones, cannot reach the output.
#[derive(Clone, Debug)]
pub struct Attention<F> {
    /// Query projection `q`.
    pub q: Linear<F>,
    /// Key projection `k`.
    pub k: Linear<F>,
    /// Value projection `v`.
    pub v: Linear<F>,
    /// Output projection `o`.
    pub o: Linear<F>,
    /// Number of heads (the width splits evenly among them).
    pub heads: usize,
}

impl<F: Scalar> Attention<F> {
    /// The four projections, `q, k, v, o`.
    pub(crate) fn gemm_layers_mut(&mut self, f: &mut dyn FnMut(&mut Linear<F>)) {
        for l in [&mut self.q, &mut self.k, &mut self.v, &mut self.o] {
            f(l);
        }
    }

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
        self.run(xq, lq, xkv, lk, seqs, mask, s, None, out, false)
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
        self.run(xq, lq, xkv, lk, seqs, mask, s, None, out, true)
    }

    /// The one attention walk, [`Attention::forward`] (or its residual form) working in `ws`, or
    /// with a tape in the tape, which then holds what the backward reads.
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn run(
        &self,
        xq: &[F],
        lq: usize,
        xkv: &[F],
        lk: usize,
        seqs: usize,
        mask: Option<&[bool]>,
        ws: &mut AttnScratch<F>,
        tape: Option<&mut AttnTape<F>>,
        out: &mut [F],
        residual: bool,
    ) {
        let (s, probs) = site(tape, ws);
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
        let heads = self.heads;
        let mut probs = probs.map(|pr| scratch(pr, seqs * heads * lq * lk));
        for b in 0..seqs {
            let real = real_keys(mask.map(|m| &m[b * lk..(b + 1) * lk]), lk, &mut s.idx);
            attend(
                &q[b * lq * w..(b + 1) * lq * w],
                &k[b * lk * w..(b + 1) * lk * w],
                &v[b * lk * w..(b + 1) * lk * w],
                lq,
                lk,
                w,
                self.heads,
                self.scale(),
                real,
                p,
                &mut att[b * lq * w..(b + 1) * lq * w],
                probs.as_deref_mut().map(|pr| &mut pr[b * heads * lq * lk..(b + 1) * heads * lq * lk]),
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
        self.run_cached(xq, nq, kv, s, None, out)
    }

    /// The one cached-keys walk, [`Attention::forward_cached_residual`] working in `ws`, or with a
    /// tape in the tape (the backward reads `q`, `att` and the weights).
    pub(crate) fn run_cached(
        &self,
        xq: &[F],
        nq: usize,
        kv: &CachedKv<F>,
        ws: &mut AttnScratch<F>,
        tape: Option<&mut AttnTape<F>>,
        out: &mut [F],
    ) {
        let (s, probs) = site(tape, ws);
        let w = self.width();
        let (heads, dh, m) = (self.heads, w / self.heads, kv.len);
        let q = scratch(&mut s.q, nq * w);
        let att = scratch(&mut s.att, nq * w);
        if m == 0 {
            att.fill(F::zero());
        } else {
            let scores = scratch(&mut s.p, nq * m);
            let mut probs = probs.map(|pr| scratch(pr, heads * nq * m));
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
                if let Some(pr) = probs.as_deref_mut() {
                    pr[h * nq * m..(h + 1) * nq * m].copy_from_slice(scores);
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

/// Numerically stable softmax of one row in place (`exp(s - max) / sum`). The exponentials are
/// one pass of their own, so that they vectorise; the sum then runs in index order, as before.
#[inline]
pub(crate) fn softmax_inplace<F: Scalar>(row: &mut [F]) {
    let mx = row.iter().copied().fold(F::neg_infinity(), F::max);
    exp_shifted(row, mx);
    let total = row.iter().fold(F::zero(), |t, &v| t + v);
    for v in row.iter_mut() {
        *v = *v / total;
    }
}

/// `v = e^(v - mx)` for every `v` of `row`, eight at a time so that the compiler vectorises it.
#[inline(always)]
fn exp_shifted<F: Scalar>(row: &mut [F], mx: F) {
    let mut chunks = row.chunks_exact_mut(8);
    for c in &mut chunks {
        let c: &mut [F; 8] = c.try_into().expect("a chunk of 8");
        for v in c.iter_mut() {
            *v = (*v - mx).act_exp();
        }
    }
    for v in chunks.into_remainder() {
        *v = (*v - mx).act_exp();
    }
}

/// The real keys of one sequence in ascending order (all of `0..lk` without a mask), in `idx`.
pub(crate) fn real_keys<'a>(mask: Option<&[bool]>, lk: usize, idx: &'a mut Vec<usize>) -> &'a [usize] {
    idx.clear();
    match mask {
        Some(m) => idx.extend((0..lk).filter(|&j| m[j])),
        None => idx.extend(0..lk),
    }
    idx
}

/// Attention of one sequence, all heads: `q [lq, W]`, `k, v [lk, W]`, `out [lq, W]`; only the
/// keys in `real` (ascending) are read, and a query with no real key gets zeros. `p` is scratch
/// of `lk` elements; `probs` (`[heads, lq, lk]`) records the attention weights.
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
    real: &[usize],
    p: &mut [F],
    out: &mut [F],
    mut probs: Option<&mut [F]>,
) {
    let dh = w / heads;
    if let Some(pr) = probs.as_deref_mut() {
        pr.fill(F::zero());
    }
    let p = &mut p[..real.len()];
    for h in 0..heads {
        let off = h * dh;
        for i in 0..lq {
            let oi = &mut out[i * w + off..i * w + off + dh];
            oi.fill(F::zero());
            if real.is_empty() {
                continue;
            }
            let qi = &q[i * w + off..i * w + off + dh];
            for (pj, &j) in p.iter_mut().zip(real) {
                *pj = dot(qi, &k[j * w + off..j * w + off + dh]) * scale;
            }
            let mx = p.iter().copied().fold(F::neg_infinity(), F::max);
            exp_shifted(p, mx);
            let total = p.iter().fold(F::zero(), |t, &v| t + v);
            let mut rec = probs.as_deref_mut().map(|pr| &mut pr[(h * lq + i) * lk..(h * lq + i + 1) * lk]);
            for (&pj, &j) in p.iter().zip(real) {
                let a = pj / total;
                if let Some(r) = rec.as_deref_mut() {
                    r[j] = a;
                }
                for (o, &vv) in oi.iter_mut().zip(&v[j * w + off..j * w + off + dh]) {
                    *o = *o + a * vv;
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
