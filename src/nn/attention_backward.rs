//! Backward of multi-head attention (docs/formats.md, "Model files") for the CPU engine: the general masked
//! form (self- and cross-attention of independent sequences, training) and the cached-keys form (frozen
//! scene, guidance). With `P = softmax(S)`, `S = scale q k^T`: `dP = dA v^T`,
//! `dS = P (dP - rowsum(P dP))`, `dq = scale dS k`, `dk = scale dS^T q`, `dv = P^T dA`.
//! Masked keys and fully masked queries have `P = 0`, so no gradient reaches or leaves them.

use super::attention::{real_keys, Attention, AttnTape, CachedKv};
use super::layers::{dot, scratch};
use super::scalar::Scalar;

/// Backward scratch shared by every attention layer of a network.
#[derive(Clone, Debug, Default)]
pub(crate) struct AttnGradScratch<F> {
    datt: Vec<F>,
    dq: Vec<F>,
    dk: Vec<F>,
    dv: Vec<F>,
    dp: Vec<F>,
    idx: Vec<usize>,
}

#[inline]
fn axpy<F: Scalar>(a: F, x: &[F], y: &mut [F]) {
    for (yv, &xv) in y.iter_mut().zip(x) {
        *yv = *yv + a * xv;
    }
}

impl<F: Scalar> Attention<F> {
    /// Backward of a recorded [`Attention::run`] for `d_out [seqs*lq, W]`: adds the query-side
    /// input gradient into `d_xq`, and the key/value-side one into `kv.1` (`kv = (xkv, d_xkv)`;
    /// `None` for self-attention, where `xkv` is `xq` and both go into `d_xq`). With `grad`, adds
    /// the weight gradients of `q, k, v, o`.
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn backward(
        &self,
        tape: &AttnTape<F>,
        xq: &[F],
        lq: usize,
        kv: Option<(&[F], &mut [F])>,
        lk: usize,
        seqs: usize,
        mask: Option<&[bool]>,
        d_out: &[F],
        gs: &mut AttnGradScratch<F>,
        grad: Option<&mut Attention<F>>,
        d_xq: &mut [F],
    ) {
        let w = self.width();
        let (heads, dh, scale) = (self.heads, w / self.heads, self.scale());
        let (nq, nk) = (seqs * lq, seqs * lk);
        let AttnGradScratch { datt, dq, dk, dv, dp, idx } = gs;
        let datt = scratch(datt, nq * w);
        self.o.backward_input(d_out, nq, datt, false);
        let s = &tape.s;
        let (q, k, v) = (&s.q[..nq * w], &s.k[..nk * w], &s.v[..nk * w]);
        let dq = scratch(dq, nq * w);
        let dk = scratch(dk, nk * w);
        let dv = scratch(dv, nk * w);
        dq.fill(F::zero());
        dk.fill(F::zero());
        dv.fill(F::zero());
        let dp = scratch(dp, lk);
        for b in 0..seqs {
            let real = real_keys(mask.map(|m| &m[b * lk..(b + 1) * lk]), lk, idx);
            if real.is_empty() {
                continue; // every query of this sequence output zeros before `o`
            }
            for h in 0..heads {
                let off = h * dh;
                for i in 0..lq {
                    let pr = &tape.probs[((b * heads + h) * lq + i) * lk..][..lk];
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
        let xkv = kv.as_ref().map_or(xq, |(x, _)| x);
        if let Some(g) = grad {
            g.o.accumulate_grad(&s.att, d_out, nq);
            g.q.accumulate_grad(xq, dq, nq);
            g.k.accumulate_grad(xkv, dk, nk);
            g.v.accumulate_grad(xkv, dv, nk);
        }
        self.q.backward_input(dq, nq, d_xq, true);
        let d_xkv = match kv {
            Some((_, d)) => d,
            None => d_xq,
        };
        self.k.backward_input(dk, nk, d_xkv, true);
        self.v.backward_input(dv, nk, d_xkv, true);
    }

    /// Backward of a recorded [`Attention::run_cached`] with the keys and values frozen (a
    /// scene encoded once, guidance): adds `d(out)/d(xq)^T d_out` into `d_xq [nq, W]`.
    pub(crate) fn backward_cached(
        &self,
        tape: &AttnTape<F>,
        kv: &CachedKv<F>,
        nq: usize,
        d_out: &[F],
        gs: &mut AttnGradScratch<F>,
        d_xq: &mut [F],
    ) {
        let (w, m) = (self.width(), kv.len);
        if m == 0 {
            return; // the layer outputs o.bias: constant in xq
        }
        let (heads, dh, scale) = (self.heads, w / self.heads, self.scale());
        let AttnGradScratch { datt, dq, dp, .. } = gs;
        let datt = scratch(datt, nq * w);
        self.o.backward_input(d_out, nq, datt, false);
        let dq = scratch(dq, nq * w);
        let dp = scratch(dp, nq * m);
        for h in 0..heads {
            let off = h * dh;
            let p = &tape.probs[h * nq * m..(h + 1) * nq * m];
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
        self.q.backward_input(dq, nq, d_xq, true);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::attention::AttnScratch;
    use crate::nn::backward::fd::*;
    use crate::nn::layers::Linear;
    use crate::nn::reference::randn;

    fn attn(w: usize, heads: usize, seed: u64) -> Attention<f64> {
        let lin = |t: u32| Linear {
            weight: randn(seed, t, w * w).iter().map(|v| 0.4 * v).collect(),
            bias: randn(seed, t + 10, w),
            inp: w,
            out: w,
            reduced: None,
        };
        Attention { q: lin(1), k: lin(2), v: lin(3), o: lin(4), heads }
    }

    fn zeros_like(a: &Attention<f64>) -> Attention<f64> {
        let mut g = a.clone();
        for l in [&mut g.q, &mut g.k, &mut g.v, &mut g.o] {
            l.weight.fill(0.0);
            l.bias.fill(0.0);
        }
        g
    }

    /// `out += attention(xq, xkv)`, recorded into `tape`.
    #[allow(clippy::too_many_arguments)]
    fn record(
        a: &Attention<f64>,
        xq: &[f64],
        lq: usize,
        xkv: &[f64],
        lk: usize,
        seqs: usize,
        mask: &[bool],
        tape: &mut AttnTape<f64>,
        out: &mut [f64],
    ) {
        a.run(xq, lq, xkv, lk, seqs, Some(mask), &mut AttnScratch::default(), Some(tape), out, true);
    }

    /// `L = sum(wt * (out0 + attention))` for self (`xkv = None`) or cross attention.
    #[allow(clippy::too_many_arguments)]
    fn check(
        a: &Attention<f64>,
        xq: &[f64],
        lq: usize,
        xkv: Option<&[f64]>,
        lk: usize,
        seqs: usize,
        mask: &[bool],
    ) {
        let w = a.width();
        let wt = randn(77, 1, seqs * lq * w);
        let loss = |a: &Attention<f64>, xq: &[f64], xkv: &[f64]| {
            let mut out = vec![0.0; seqs * lq * w];
            let mut s = AttnScratch::default();
            a.forward_residual(xq, lq, xkv, lk, seqs, Some(mask), &mut s, &mut out);
            wsum(&wt, &out)
        };
        let mut tape = AttnTape::default();
        let mut out = vec![0.0; seqs * lq * w];
        let kv_in = xkv.unwrap_or(xq);
        record(a, xq, lq, kv_in, lk, seqs, mask, &mut tape, &mut out);
        // recording does not change the forward, bit for bit
        let mut plain = vec![0.0; seqs * lq * w];
        a.forward(xq, lq, kv_in, lk, seqs, Some(mask), &mut AttnScratch::default(), &mut plain);
        assert_eq!(out, plain);
        let mut g = zeros_like(a);
        let mut gs = AttnGradScratch::default();
        let mut dxq = vec![0.0; seqs * lq * w];
        let mut dxkv = vec![0.0; seqs * lk * w];
        let kv = xkv.map(|x| (x, &mut dxkv[..]));
        a.backward(&tape, xq, lq, kv, lk, seqs, Some(mask), &wt, &mut gs, Some(&mut g), &mut dxq);

        let mut xq_v = xq.to_vec();
        let idx: Vec<usize> = (0..xq.len()).collect();
        let num = match xkv {
            None => central(&mut xq_v, &idx, |x| loss(a, x, x)),
            Some(kv) => central(&mut xq_v, &idx, |x| loss(a, x, kv)),
        };
        assert!(rel(&dxq, &num) < FD_REL_TOL, "d xq: {}", rel(&dxq, &num));
        if let Some(kv) = xkv {
            let mut kv_v = kv.to_vec();
            let idx: Vec<usize> = (0..kv.len()).collect();
            let num = central(&mut kv_v, &idx, |x| loss(a, xq, x));
            assert!(rel(&dxkv, &num) < FD_REL_TOL, "d xkv");
        }
        for which in 0..8 {
            let pick = |a: &Attention<f64>| -> Vec<f64> {
                let l = [&a.q, &a.k, &a.v, &a.o][which / 2];
                if which % 2 == 0 {
                    l.weight.clone()
                } else {
                    l.bias.clone()
                }
            };
            let mut v = pick(a);
            let idx: Vec<usize> = (0..v.len()).collect();
            let mut probe = a.clone();
            let num = central(&mut v, &idx, |v| {
                let l = [&mut probe.q, &mut probe.k, &mut probe.v, &mut probe.o]
                    .into_iter()
                    .nth(which / 2)
                    .unwrap();
                if which % 2 == 0 {
                    l.weight.copy_from_slice(v)
                } else {
                    l.bias.copy_from_slice(v)
                }
                loss(&probe, xq, kv_in)
            });
            assert!(rel(&pick(&g), &num) < FD_REL_TOL, "tensor {which}: {}", rel(&pick(&g), &num));
        }
    }

    #[test]
    fn masked_self_attention_grads_match_finite_differences() {
        let (w, heads, l, seqs) = (6, 2, 4, 3);
        let a = attn(w, heads, 1);
        let x = randn(1, 5, seqs * l * w);
        // sequence 0 partly masked, 1 fully masked (its queries output o.bias), 2 all real
        let mask = [true, false, true, false, false, false, false, false, true, true, true, true];
        check(&a, &x, l, None, l, seqs, &mask);
    }

    #[test]
    fn masked_cross_attention_grads_match_finite_differences() {
        let (w, heads, lq, lk, seqs) = (8, 4, 3, 5, 3);
        let a = attn(w, heads, 2);
        let xq = randn(2, 5, seqs * lq * w);
        let mut xkv = randn(2, 6, seqs * lk * w);
        let mut mask = vec![true; seqs * lk];
        for j in [1, 3, 5, 6, 7, 8, 9] {
            mask[j] = false; // sequence 1 fully masked
        }
        check(&a, &xq, lq, Some(&xkv), lk, seqs, &mask);
        // masked keys' features cannot matter to the gradient either
        let mut tape = AttnTape::default();
        let mut out = vec![0.0; seqs * lq * w];
        record(&a, &xq, lq, &xkv, lk, seqs, &mask, &mut tape, &mut out);
        let mut gs = AttnGradScratch::default();
        let d_out = randn(2, 7, seqs * lq * w);
        let grad = |tape: &AttnTape<f64>, xkv: &[f64], gs: &mut AttnGradScratch<f64>| {
            let (mut dq, mut dkv) = (vec![0.0; seqs * lq * w], vec![0.0; seqs * lk * w]);
            a.backward(
                tape,
                &xq,
                lq,
                Some((xkv, &mut dkv)),
                lk,
                seqs,
                Some(&mask),
                &d_out,
                gs,
                None,
                &mut dq,
            );
            (dq, dkv)
        };
        let (dq1, dkv1) = grad(&tape, &xkv, &mut gs);
        for j in (0..seqs * lk).filter(|&j| !mask[j]) {
            assert!(dkv1[j * w..(j + 1) * w].iter().all(|&v| v == 0.0), "masked key {j} got a gradient");
            xkv[j * w..(j + 1) * w].fill(1e3);
        }
        record(&a, &xq, lq, &xkv, lk, seqs, &mask, &mut tape, &mut out);
        let (dq2, _) = grad(&tape, &xkv, &mut gs);
        assert_eq!(dq1, dq2);
    }

    #[test]
    fn cached_backward_matches_general_backward() {
        let (w, heads, nq, lk) = (8, 2, 7, 5);
        let a = attn(w, heads, 3);
        let xq = randn(3, 1, nq * w);
        let xkv = randn(3, 2, lk * w);
        let mask = [true, false, true, true, false];
        let d_out = randn(3, 3, nq * w);
        let mut gs = AttnGradScratch::default();
        let mut t1 = AttnTape::default();
        let mut o1 = vec![0.0; nq * w];
        record(&a, &xq, nq, &xkv, lk, 1, &mask, &mut t1, &mut o1);
        let (mut d1, mut dkv) = (vec![0.0; nq * w], vec![0.0; lk * w]);
        a.backward(&t1, &xq, nq, Some((&xkv, &mut dkv)), lk, 1, Some(&mask), &d_out, &mut gs, None, &mut d1);
        let kv = a.cache_kv(&xkv, lk, &mask);
        let mut t2 = AttnTape::default();
        let mut o2 = vec![0.0; nq * w];
        a.run_cached(&xq, nq, &kv, &mut AttnScratch::default(), Some(&mut t2), &mut o2);
        let mut o3 = vec![0.0; nq * w];
        a.forward_cached_residual(&xq, nq, &kv, &mut AttnScratch::default(), &mut o3);
        assert_eq!(o2, o3, "recording changes nothing");
        let mut d2 = vec![0.0; nq * w];
        a.backward_cached(&t2, &kv, nq, &d_out, &mut gs, &mut d2);
        assert!(rel(&d2, &d1) < 1e-13);
        // no real key: no gradient
        let kv0 = a.cache_kv(&xkv, lk, &[false; 5]);
        a.run_cached(&xq, nq, &kv0, &mut AttnScratch::default(), Some(&mut t2), &mut o2);
        let mut d3 = vec![0.0; nq * w];
        a.backward_cached(&t2, &kv0, nq, &d_out, &mut gs, &mut d3);
        assert!(d3.iter().all(|&v| v == 0.0));
    }
}
