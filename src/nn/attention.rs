//! Multi-head attention's CPU kernels (docs/formats.md, "Model files"): the self-attention of
//! token sequences (the context encoder's with a key padding mask), the cross-attention to a
//! scene's cached keys, and their backward. The CPU engine's [`super::cpu_ops::CpuOps`] runs
//! them as the op interface's `attention` and `attention_dx`; the projections `q, k, v, o` around
//! them are the walk's own Linear layers.
//!
//! **Fully masked queries (normative choice):** a query whose keys are all masked (or that has
//! no keys at all) gets a zero attention result, and the `o` projection is still applied, so the
//! layer outputs exactly `o.bias` for it. Masked keys are skipped, never multiplied, so their
//! values, even non-finite ones, cannot reach the output.
//!
//! Backward, with `P = softmax(S)`, `S = scale q k^T`: `dP = dA v^T`,
//! `dS = P (dP - rowsum(P dP))`, `dq = scale dS k`, `dk = scale dS^T q`, `dv = P^T dA`. Masked
//! keys and fully masked queries have `P = 0`, so no gradient reaches or leaves them.

use super::layers::{dot, scratch, Linear};
use super::scalar::Scalar;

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

/// Project a key sequence `x [n, W]` once with `k` and `v`, keeping only the keys with `mask`
/// true.
pub(crate) fn cache_kv<F: Scalar>(
    k: &Linear<F>,
    v: &Linear<F>,
    x: &[F],
    n: usize,
    mask: &[bool],
) -> CachedKv<F> {
    let w = k.inp;
    assert_eq!(mask.len(), n, "attention mask length");
    let real: Vec<F> =
        (0..n).filter(|&i| mask[i]).flat_map(|i| x[i * w..(i + 1) * w].iter().copied()).collect();
    let len = real.len() / w;
    let mut kk = vec![F::zero(); len * k.out];
    let mut vv = vec![F::zero(); len * v.out];
    k.forward(&real, len, &mut kk);
    v.forward(&real, len, &mut vv);
    CachedKv { len, k: kk, v: vv }
}

/// `1 / sqrt(W / heads)`.
pub(crate) fn scale<F: Scalar>(w: usize, heads: usize) -> F {
    F::one() / F::from_f64((w / heads) as f64).sqrt()
}

/// The kernels' scratch (scores and their gradient, the real keys of a sequence), reused.
#[derive(Clone, Debug)]
pub(crate) struct AttnScratch<F> {
    p: Vec<F>,
    idx: Vec<usize>,
}

impl<F> Default for AttnScratch<F> {
    fn default() -> Self {
        Self { p: Vec::new(), idx: Vec::new() }
    }
}

/// `seqs` independent sequences: queries `q [seqs*lq, W]`, keys and values `k, v [seqs*lk, W]`,
/// `mask [seqs*lk]` (true = a real key; `None` = all real).
#[derive(Clone, Copy, Debug)]
pub(crate) struct Seqs<'a, F> {
    pub q: &'a [F],
    pub k: &'a [F],
    pub v: &'a [F],
    pub lq: usize,
    pub lk: usize,
    pub seqs: usize,
    pub w: usize,
    pub heads: usize,
    pub mask: Option<&'a [bool]>,
}

impl<F: Scalar> Seqs<'_, F> {
    /// `out [seqs*lq, W]`; with `probs`, records the attention weights `[seqs, heads, lq, lk]`
    /// there (0 for masked keys and fully masked queries).
    pub(crate) fn forward(&self, s: &mut AttnScratch<F>, out: &mut [F], probs: Option<&mut Vec<F>>) {
        let Seqs { q, k, v, lq, lk, seqs, w, heads, mask } = *self;
        if let Some(m) = mask {
            assert_eq!(m.len(), seqs * lk, "attention mask length");
        }
        let p = scratch(&mut s.p, lk);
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
                heads,
                scale(w, heads),
                real,
                p,
                &mut out[b * lq * w..(b + 1) * lq * w],
                probs.as_deref_mut().map(|pr| &mut pr[b * heads * lq * lk..(b + 1) * heads * lq * lk]),
            );
        }
    }

    /// The backward for `datt = dL/d(out)` from the recorded weights `probs`: writes `dq`, `dk`
    /// and `dv`.
    pub(crate) fn backward(
        &self,
        probs: &[F],
        datt: &[F],
        s: &mut AttnScratch<F>,
        dq: &mut [F],
        dk: &mut [F],
        dv: &mut [F],
    ) {
        let Seqs { q, k, v, lq, lk, seqs, w, heads, mask } = *self;
        let (dh, scale) = (w / heads, scale::<F>(w, heads));
        dq.fill(F::zero());
        dk.fill(F::zero());
        dv.fill(F::zero());
        let AttnScratch { p: dp, idx } = s;
        let dp = scratch(dp, lk);
        for b in 0..seqs {
            let real = real_keys(mask.map(|m| &m[b * lk..(b + 1) * lk]), lk, idx);
            if real.is_empty() {
                continue; // every query of this sequence output zeros before `o`
            }
            for h in 0..heads {
                let off = h * dh;
                for i in 0..lq {
                    let pr = &probs[((b * heads + h) * lq + i) * lk..][..lk];
                    let qi = (b * lq + i) * w + off;
                    let dai = &datt[qi..qi + dh];
                    let mut c = F::zero();
                    for &j in real {
                        let kj = (b * lk + j) * w + off;
                        dp[j] = dot(dai, &v[kj..kj + dh]);
                        c = c + pr[j] * dp[j];
                    }
                    for &j in real {
                        let kj = (b * lk + j) * w + off;
                        let ds = pr[j] * (dp[j] - c) * scale;
                        axpy(ds, &k[kj..kj + dh], &mut dq[qi..qi + dh]);
                        axpy(ds, &q[qi..qi + dh], &mut dk[kj..kj + dh]);
                        axpy(pr[j], dai, &mut dv[kj..kj + dh]);
                    }
                }
            }
        }
    }
}

#[inline]
fn axpy<F: Scalar>(a: F, x: &[F], y: &mut [F]) {
    for (yv, &xv) in y.iter_mut().zip(x) {
        *yv = *yv + a * xv;
    }
}

/// Every query of `q [nq, W]` attends to the same cached keys and values; per head two GEMMs
/// over all queries (scores, then scores times values) into `att [nq, W]`; with `probs`, records
/// the weights `[heads, nq, len]`.
pub(crate) fn attend_cached<F: Scalar>(
    q: &[F],
    nq: usize,
    kv: &CachedKv<F>,
    heads: usize,
    s: &mut AttnScratch<F>,
    att: &mut [F],
    probs: Option<&mut Vec<F>>,
) {
    let (m, w) = (kv.len, att.len() / nq.max(1));
    if m == 0 {
        return att.fill(F::zero());
    }
    let (dh, scale) = (w / heads, scale::<F>(w, heads));
    let scores = scratch(&mut s.p, nq * m);
    let mut probs = probs.map(|pr| scratch(pr, heads * nq * m));
    for h in 0..heads {
        let off = h * dh;
        F::gemm(nq, dh, m, scale, &q[off..], w, 1, &kv.k[off..], 1, w, F::zero(), scores, m, 1);
        for row in scores.chunks_exact_mut(m) {
            softmax_inplace(row);
        }
        if let Some(pr) = probs.as_deref_mut() {
            pr[h * nq * m..(h + 1) * nq * m].copy_from_slice(scores);
        }
        F::gemm(nq, m, dh, F::one(), scores, m, 1, &kv.v[off..], w, 1, F::zero(), &mut att[off..], w, 1);
    }
}

/// The backward of [`attend_cached`] with the keys and values frozen: writes `dq [nq, W]` for
/// `datt`, from the recorded weights `probs`.
pub(crate) fn attend_cached_backward<F: Scalar>(
    kv: &CachedKv<F>,
    heads: usize,
    probs: &[F],
    datt: &[F],
    s: &mut AttnScratch<F>,
    dq: &mut [F],
) {
    let m = kv.len;
    if m == 0 {
        return dq.fill(F::zero()); // the layer outputs o.bias: constant in the queries
    }
    let w = kv.k.len() / m;
    let nq = dq.len() / w;
    let (dh, scale) = (w / heads, scale::<F>(w, heads));
    let dp = scratch(&mut s.p, nq * m);
    for h in 0..heads {
        let off = h * dh;
        let p = &probs[h * nq * m..(h + 1) * nq * m];
        // dP = dA_h V_h^T
        F::gemm(nq, dh, m, F::one(), &datt[off..], w, 1, &kv.v[off..], 1, w, F::zero(), dp, m, 1);
        for (pr, dr) in p.chunks_exact(m).zip(dp.chunks_exact_mut(m)) {
            let c = dot(pr, dr);
            for (d, &pv) in dr.iter_mut().zip(pr) {
                *d = pv * (*d - c);
            }
        }
        // dq_h = scale dS K_h
        F::gemm(nq, m, dh, scale, dp, m, 1, &kv.k[off..], w, 1, F::zero(), &mut dq[off..], w, 1);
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
    use crate::nn::backward::fd::*;
    use crate::nn::reference::randn;

    /// The real rows of `x [n, W]` as a scene's cached keys or values.
    fn real_rows(x: &[f64], w: usize, mask: &[bool]) -> Vec<f64> {
        x.chunks_exact(w).zip(mask).filter(|(_, &m)| m).flat_map(|(r, _)| r.iter().copied()).collect()
    }

    fn run(a: &Seqs<f64>) -> Vec<f64> {
        let mut out = vec![f64::NAN; a.seqs * a.lq * a.w];
        a.forward(&mut AttnScratch::default(), &mut out, None);
        out
    }

    #[test]
    fn fully_masked_queries_get_zeros() {
        let (w, heads, lq, lk) = (6, 2, 3, 4);
        let (q, k, v) = (randn(1, 1, lq * w), randn(1, 2, lk * w), randn(1, 3, lk * w));
        let a = Seqs { q: &q, k: &k, v: &v, lq, lk, seqs: 1, w, heads, mask: Some(&[false; 4]) };
        assert!(run(&a).iter().all(|&x| x == 0.0));
        let kv = CachedKv { len: 0, k: Vec::new(), v: Vec::new() };
        let mut att = vec![f64::NAN; lq * w];
        attend_cached(&q, lq, &kv, heads, &mut AttnScratch::default(), &mut att, None);
        assert!(att.iter().all(|&x| x == 0.0));
    }

    #[test]
    fn masked_keys_have_no_influence_and_cached_path_agrees() {
        let (w, heads, lq, lk) = (8, 2, 3, 5);
        let mask = [true, false, true, true, false];
        let q = randn(2, 1, lq * w);
        let (mut k, mut v) = (randn(2, 2, lk * w), randn(2, 3, lk * w));
        let o1 = run(&Seqs { q: &q, k: &k, v: &v, lq, lk, seqs: 1, w, heads, mask: Some(&mask) });
        for j in (0..lk).filter(|&j| !mask[j]) {
            k[j * w..(j + 1) * w].fill(f64::NAN);
            v[j * w..(j + 1) * w].fill(f64::INFINITY);
        }
        let o2 = run(&Seqs { q: &q, k: &k, v: &v, lq, lk, seqs: 1, w, heads, mask: Some(&mask) });
        assert_eq!(o1, o2);
        let kv = CachedKv { len: 3, k: real_rows(&k, w, &mask), v: real_rows(&v, w, &mask) };
        let mut o3 = vec![0.0; lq * w];
        attend_cached(&q, lq, &kv, heads, &mut AttnScratch::default(), &mut o3, None);
        assert!(rel(&o3, &o1) < 1e-13);
    }

    #[test]
    fn backward_matches_finite_differences_and_the_cached_backward() {
        let (w, heads, lq, lk, seqs) = (8, 4, 3, 5, 3);
        let (q, k, v) = (randn(3, 1, seqs * lq * w), randn(3, 2, seqs * lk * w), randn(3, 3, seqs * lk * w));
        // sequence 1 fully masked
        let mut mask = vec![true; seqs * lk];
        for j in [1, 3, 5, 6, 7, 8, 9] {
            mask[j] = false;
        }
        let wt = randn(3, 4, seqs * lq * w);
        let at = |q: &[f64], k: &[f64], v: &[f64]| {
            wsum(&wt, &run(&Seqs { q, k, v, lq, lk, seqs, w, heads, mask: Some(&mask) }))
        };
        let a = Seqs { q: &q, k: &k, v: &v, lq, lk, seqs, w, heads, mask: Some(&mask) };
        let (mut s, mut probs) = (AttnScratch::default(), Vec::new());
        let mut out = vec![0.0; q.len()];
        a.forward(&mut s, &mut out, Some(&mut probs));
        assert_eq!(out, run(&a), "recording changes nothing");
        let (mut dq, mut dk, mut dv) = (vec![0.0; q.len()], vec![0.0; k.len()], vec![0.0; v.len()]);
        a.backward(&probs, &wt, &mut s, &mut dq, &mut dk, &mut dv);
        let all = |n: usize| (0..n).collect::<Vec<_>>();
        let nq = central(&mut q.clone(), &all(q.len()), |x| at(x, &k, &v));
        let nk = central(&mut k.clone(), &all(k.len()), |x| at(&q, x, &v));
        let nv = central(&mut v.clone(), &all(v.len()), |x| at(&q, &k, x));
        for (got, num, what) in [(&dq, &nq, "q"), (&dk, &nk, "k"), (&dv, &nv, "v")] {
            assert!(rel(got, num) < FD_REL_TOL, "d{what}: {}", rel(got, num));
        }
        for j in (0..seqs * lk).filter(|&j| !mask[j]) {
            assert!(dk[j * w..(j + 1) * w].iter().chain(&dv[j * w..(j + 1) * w]).all(|&x| x == 0.0));
        }

        // every query of sequence 0 against its keys cached: the same query gradient
        let (q0, k0, v0, m0) = (&q[..lq * w], &k[..lk * w], &v[..lk * w], &mask[..lk]);
        let a0 = Seqs { q: q0, k: k0, v: v0, lq, lk, seqs: 1, w, heads, mask: Some(m0) };
        a0.forward(&mut s, &mut out[..lq * w], Some(&mut probs));
        let (mut d1, mut dk0, mut dv0) = (vec![0.0; lq * w], vec![0.0; lk * w], vec![0.0; lk * w]);
        a0.backward(&probs, &wt[..lq * w], &mut s, &mut d1, &mut dk0, &mut dv0);
        let len = m0.iter().filter(|&&m| m).count();
        let kv = CachedKv { len, k: real_rows(k0, w, m0), v: real_rows(v0, w, m0) };
        let mut att = vec![0.0; lq * w];
        attend_cached(q0, lq, &kv, heads, &mut s, &mut att, Some(&mut probs));
        let mut d2 = vec![0.0; lq * w];
        attend_cached_backward(&kv, heads, &probs, &wt[..lq * w], &mut s, &mut d2);
        assert!(rel(&d2, &d1) < 1e-13);
    }
}
