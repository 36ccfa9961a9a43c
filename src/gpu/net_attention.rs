//! The attention ops of [`GpuOps`] on `attention.wgsl` and `attention_backward.wgsl`. The kernels
//! take row strides, so the queries, keys and values may be column views of one fused q|k|v
//! tensor ([`Tensor::columns`]), and they read a sequence's keys and values from one buffer and
//! write `dq`, `dk` and `dv` into one buffer. Where a walk holds them in separate buffers, the
//! keys and values are first copied side by side (`Buf::AttnKv`) and the gradients written one
//! after another (`Buf::AttnGrad`) then copied out, moving every number as it is.

use crate::error::Result;
use crate::nn::ops::{Attend, Keys, KvGrads, Tensor};

use super::buffer::GBuf;
use super::engine::Buf;
use super::net_ops::{f32_of, f32_view, GpuOps};
use super::ops::attention::cross_attention;
use super::ops::{AttentionParams, AttnBwdParams, RowCopy};

/// One attention as the kernels take it: the key/value buffer, the mask buffer and the layout.
pub(super) struct Launch {
    kv: GBuf,
    mask: GBuf,
    p: AttentionParams,
}

impl GpuOps<'_> {
    /// The launch of `a`, or `None` where it has no key at all (every query gets zeros).
    fn launch(&mut self, a: &Attend<GBuf>) -> Result<Option<Launch>> {
        let (q, w, heads) = (a.q, a.q.cols, a.heads);
        assert!(heads > 0 && w % heads == 0, "attention: the heads split the width");
        let dh = w / heads;
        let mask_of = |o: &Self, masked: bool| match masked {
            true => o.mask.clone().expect("a masked attention was given the call's key mask"),
            false => o.wb.clone(),
        };
        match a.keys {
            Keys::Seq { k, v, lk, masked } => {
                let lk = *lk;
                assert!(k.cols == w && v.cols == w && v.rows == k.rows, "attention: key shapes");
                if lk == 0 || k.rows == 0 {
                    return Ok(None);
                }
                let seqs = k.rows / lk;
                assert!(k.rows == seqs * lk && q.rows % seqs == 0, "attention: sequences");
                let (kv, k_off, v_off, kv_ld) = if k.buf.id == v.buf.id && k.ld == v.ld {
                    (f32_view(k).clone(), k.off, v.off, k.ld)
                } else {
                    let kv = self.ws.buf(Buf::AttnKv, k.rows * 2 * w)?;
                    for (t, at) in [(k, 0), (v, w)] {
                        let c = RowCopy {
                            rows: t.rows,
                            width: w,
                            x_off: t.off,
                            ldx: t.ld,
                            y_off: at,
                            ldy: 2 * w,
                        };
                        self.rec.copy_rows(f32_view(t), &kv, c);
                    }
                    (kv, 0, w, 2 * w)
                };
                let p = AttentionParams {
                    seqs: seqs as u32,
                    lq: (q.rows / seqs) as u32,
                    lk: lk as u32,
                    heads: heads as u32,
                    dh: dh as u32,
                    scale: 1.0 / (dh as f32).sqrt(),
                    q_off: q.off as u32,
                    q_ld: q.ld as u32,
                    k_off: k_off as u32,
                    v_off: v_off as u32,
                    kv_ld: kv_ld as u32,
                    kv_seq_rows: lk as u32,
                    mask_mode: *masked as u32,
                    mask_seq_stride: lk as u32,
                    out_ld: w as u32,
                    ..Default::default()
                };
                Ok(Some(Launch { kv, mask: mask_of(self, *masked), p }))
            }
            Keys::Scene(i) => {
                let (kv, m) = self.scene.clone().expect("a cross-attention was given the scene's keys");
                if m == 0 {
                    return Ok(None);
                }
                let p = AttentionParams {
                    q_off: q.off as u32,
                    q_ld: q.ld as u32,
                    ..cross_attention(*i, q.rows, m, w, heads)
                };
                Ok(Some(Launch { kv, mask: mask_of(self, true), p }))
            }
        }
    }

    /// [`crate::nn::ops::Ops::attention`].
    pub(super) fn attend(&mut self, a: &Attend<GBuf>, out: &Tensor<GBuf>) -> Result<()> {
        assert!(out.rows == a.q.rows && out.cols == a.q.cols, "attention: output shape");
        let Some(Launch { kv, mask, mut p }) = self.launch(a)? else {
            self.fill_zero(out);
            return Ok(());
        };
        p.out_off = out.off as u32;
        self.rec.attention(f32_view(a.q), &kv, &mask, f32_of(out), p);
        Ok(())
    }

    /// [`crate::nn::ops::Ops::attention_dx`]: the forward's statistics are recomputed by the
    /// backward kernel, so nothing of the forward is recorded.
    pub(super) fn attend_dx(
        &mut self,
        a: &Attend<GBuf>,
        d_out: &Tensor<GBuf>,
        dq: &Tensor<GBuf>,
        dkv: Option<KvGrads<GBuf>>,
    ) -> Result<()> {
        let w = a.q.cols;
        assert!(dq.rows == a.q.rows && dq.cols == w && d_out.len() == dq.len(), "attention_dx: shapes");
        let seq_keys = match (a.keys, &dkv) {
            (Keys::Seq { k, .. }, Some(g)) => {
                assert!(g.dk.len() == k.len() && g.dv.len() == k.len(), "attention_dx: key shapes");
                k.rows
            }
            (Keys::Scene(_), None) => 0,
            _ => panic!("attention_dx: a sequence's keys get gradients, a scene's do not"),
        };
        let Some(Launch { kv, mask, p }) = self.launch(a)? else {
            self.fill_zero(dq);
            if let Some(g) = dkv {
                self.fill_zero(g.dk);
                self.fill_zero(g.dv);
            }
            return Ok(());
        };
        let stats = self.ws.buf(Buf::BwdStats, 2 * (p.seqs * p.heads * p.lq) as usize)?;
        let mut bp = AttnBwdParams {
            do_off: d_out.off as u32,
            do_ld: w as u32,
            dq_off: dq.off as u32,
            dq_ld: dq.ld as u32,
            dkv_ld: w as u32,
            ..AttnBwdParams::from_forward(&p)
        };
        let (q, dout) = (f32_view(a.q).clone(), f32_of(d_out).clone());
        let Some(KvGrads { dk, dv }) = dkv else {
            self.rec.attention_bwd(&q, &kv, &mask, &dout, f32_view(dq), &stats, bp, false);
            return Ok(());
        };
        if dq.buf.id == dk.buf.id && dk.buf.id == dv.buf.id && dk.ld == dv.ld {
            (bp.dk_off, bp.dv_off, bp.dkv_ld) = (dk.off as u32, dv.off as u32, dk.ld as u32);
            self.rec.attention_bwd(&q, &kv, &mask, &dout, f32_view(dq), &stats, bp, true);
            return Ok(());
        }
        let (nq, nk) = (dq.len(), seq_keys * w);
        let grad = self.ws.buf(Buf::AttnGrad, nq + 2 * nk)?;
        (bp.dq_off, bp.dk_off, bp.dv_off) = (0, nq as u32, (nq + nk) as u32);
        self.rec.attention_bwd(&q, &kv, &mask, &dout, &grad, &stats, bp, true);
        for (t, at) in [(dq, 0), (dk, nq), (dv, nq + nk)] {
            let c = RowCopy { rows: 1, width: t.len(), x_off: at, ldx: 0, y_off: t.off, ldy: 0 };
            self.rec.copy_rows(&grad, f32_of(t), c);
        }
        Ok(())
    }

    fn fill_zero(&mut self, t: &Tensor<GBuf>) {
        let wb = self.wb.clone();
        self.rec.fill(&wb, f32_of(t), t.off, t.len(), 0.0);
    }
}
