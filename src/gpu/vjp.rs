//! The vector-Jacobian product of the denoiser with respect to its input on the device (docs/architecture.md,
//! "Engines", for classifier guidance, docs/method.md, "Methods and guidance", `cg`): `dx = (d xhat_0 / d
//! x_t)^T g`, the quantity of the CPU engine's `Denoiser::vjp` (weights, step, labels, condition and scene
//! frozen).
//!
//! [`GpuBackend::forward_tape`] runs the forward with every activation the backward needs kept
//! in device buffers (the tape: each residual-stream state before a LayerNorm, each pre-activation
//! of a GEMM + activation, each attention's q|k|v); [`GpuBackend::vjp_tape`] uploads the cotangent
//! and runs the backward kernels over it: transposed GEMMs (`dX = dY W`, with the activation's
//! derivative fused), LayerNorm input gradients accumulated into the residual stream's gradient,
//! and attention backward (q, k and v paths for self-attention, the query path only for
//! cross-attention, whose keys come from the frozen scene).

use crate::backend::Chunk;
use crate::error::{Error, Result};

use super::buffer::GBuf;
use super::engine::{Buf, GpuBackend};
use super::net_ops::GpuOps;
use super::ops::attention::{cross_attention, self_attention};
use super::ops::{Act, AttentionParams, AttnBwdParams, GemmParams, LnBwdParams};
use super::recorder::Recorder;
use super::tape::{NetTape, Tape, TfTape};
use super::weights::{Net, TfNet};
use crate::nn::mlp::MlpIn;
use crate::nn::ops::{Steps, Tensor};
use crate::nn::unet1d::UnetIn;

impl GpuBackend {
    /// The most rows one [`GpuBackend::forward_tape`] takes (the tape's largest buffer within
    /// the adapter's storage binding limit); [`GpuBackend::vjp`] splits larger inputs itself.
    pub fn max_vjp_rows(&self) -> usize {
        let limit = self.ctx.limits.max_storage_buffer_binding_size.min(self.ctx.limits.max_buffer_size);
        // the tape's buffers of one row, and the mlp's widest scratch row (`a`, `x`)
        let words = match (&self.net, self.net.tape_lens(1)) {
            (Net::Mlp(m), lens) => lens.largest().max(m.net.cfg.ratio * m.net.cfg.hidden).max(m.net.cfg.dim),
            (Net::Tf(_), lens) => lens.largest(),
            (Net::Unet(u), lens) => lens.largest().max(u.net.cfg.dim),
        };
        ((limit / (4 * words.max(1)) as u64) as usize).min(self.max_rows).max(1)
    }

    /// One network evaluation `xhat_0 [rows, D]` at normalised `x [rows, D]`, step `t`, with the
    /// chunk's labels, condition and scene (as [`GpuBackend::denoise`], same numbers), recorded
    /// on the device for [`GpuBackend::vjp_tape`]. `rows = chunk.rows()` (the modes themselves
    /// are unused) and at most [`GpuBackend::max_vjp_rows`]. Any other evaluation on this engine
    /// ([`GpuBackend::denoise`], a run) discards the record.
    pub fn forward_tape(&mut self, x: &[f32], t: usize, chunk: &Chunk) -> Result<Vec<f32>> {
        let rows = chunk.rows();
        let d = self.arch.dim();
        if x.len() != rows * d {
            return Err(Error::data(format!("x has {} numbers, expected {rows} x {d}", x.len())));
        }
        if rows > self.max_vjp_rows() {
            return Err(Error::invalid(format!(
                "{rows} rows exceed the {} of one recorded forward on this adapter",
                self.max_vjp_rows()
            )));
        }
        self.tape = None;
        let mut rec = self.recorder();
        let inp = self.prepare(&mut rec, chunk, rows)?;
        let (tables, tw) = self.time_tables(&[t])?;
        let xb = self.ws.buf(Buf::X, rows * d)?;
        self.ctx.write_f32(&xb, 0, x);
        let xhat = self.ws.buf(Buf::Xhat, rows * d)?;
        let tape = self.record_forward_tape(&mut rec, &inp, 0, &tables, tw, &xb, &xhat)?;
        rec.submit(&self.ctx, &mut self.ws.cache, self.profile.as_mut())?;
        let out = self.ctx.read_f32(&xhat, rows * d)?;
        self.tape = Some(tape);
        Ok(out)
    }

    /// The vector-Jacobian product of the last [`GpuBackend::forward_tape`]: `dx [rows, D] =
    /// (d xhat_0 / d x)^T g` for the cotangent `g [rows, D]`. The record stays, so several
    /// cotangents may follow one forward.
    pub fn vjp_tape(&mut self, g: &[f32]) -> Result<Vec<f32>> {
        let Some(tape) = self.tape.clone() else {
            return Err(Error::invalid("vjp_tape needs a recorded forward (forward_tape) first"));
        };
        let d = self.arch.dim();
        let rows = tape.rows;
        if g.len() != rows * d {
            return Err(Error::data(format!("the cotangent has {} numbers, expected {rows} x {d}", g.len())));
        }
        let (gb, dx) = self.vjp_io(rows)?;
        self.ctx.write_f32(&gb, 0, g);
        let mut rec = self.recorder();
        self.record_backward(&mut rec, tape)?;
        rec.submit(&self.ctx, &mut self.ws.cache, self.profile.as_mut())?;
        self.ctx.read_f32(&dx, rows * d)
    }

    /// `dx = (d xhat_0 / d x)^T g` at `x [rows, D]`, step `t`, with the chunk's labels, condition
    /// and scene: the device twin of the CPU engine's `Denoiser::vjp` (rows split by
    /// [`GpuBackend::max_vjp_rows`]; rows are independent). Returns `(xhat_0, dx)`.
    pub fn vjp(&mut self, x: &[f32], t: usize, chunk: &Chunk, g: &[f32]) -> Result<(Vec<f32>, Vec<f32>)> {
        let (rows, d) = (chunk.rows(), self.arch.dim());
        if x.len() != rows * d || g.len() != rows * d {
            return Err(Error::data(format!(
                "x and the cotangent have {} and {} numbers, expected {rows} x {d}",
                x.len(),
                g.len()
            )));
        }
        let cw = chunk.cond.map_or(0, |c| c.len() / rows.max(1));
        let step = self.max_vjp_rows();
        let (mut xhat, mut dx) = (Vec::with_capacity(rows * d), Vec::with_capacity(rows * d));
        let mut a = 0;
        while a < rows {
            let b = (a + step).min(rows);
            let sub = Chunk {
                first_index: chunk.first_index + a as u64,
                modes: &chunk.modes[a..b],
                labels: chunk.labels.map(|l| &l[a..b]),
                cond: chunk.cond.map(|c| &c[a * cw..b * cw]),
                context: chunk.context,
            };
            xhat.extend(self.forward_tape(&x[a * d..b * d], t, &sub)?);
            dx.extend(self.vjp_tape(&g[a * d..b * d])?);
            a = b;
        }
        Ok((xhat, dx))
    }

    /// The device buffers [`GpuBackend::record_backward`] reads the cotangent from and writes dx
    /// to: `(Buf::BwdG, Buf::BwdDx)`, each at least `rows x D` (for the engine's own guided moves: write
    /// g, record the backward, submit, read dx).
    pub(super) fn vjp_io(&mut self, rows: usize) -> Result<(GBuf, GBuf)> {
        let d = self.arch.dim();
        Ok((self.ws.buf(Buf::BwdG, rows * d)?, self.ws.buf(Buf::BwdDx, rows * d)?))
    }

    /// Record the backward over `tape` (the last [`GpuBackend::record_forward_tape`], executed or
    /// still recorded before this): buffer `Buf::BwdDx [rows, D] = (d xhat / d x)^T Buf::BwdG` (write the
    /// cotangent into `Buf::BwdG` first, see [`GpuBackend::vjp_io`]).
    pub(super) fn record_backward(&mut self, rec: &mut Recorder, tape: Tape) -> Result<()> {
        let (g, dx) = self.vjp_io(tape.rows)?;
        let (wb, mb) = (self.weights.clone(), self.mats.clone());
        match (&self.net, &tape.net) {
            (Net::Mlp(m), NetTape::Mlp) => {
                let (rows, d) = (tape.rows, m.net.cfg.dim);
                let mut o = GpuOps {
                    rec,
                    ws: &mut self.ws,
                    wb,
                    mb,
                    step: None,
                    labels: None,
                    mask: None,
                    scene: None,
                };
                let (gt, dxt) = (Tensor::new(g, rows, d), Tensor::new(dx, rows, d));
                // the inputs are read only by weight gradients, which this engine does not take
                let inp = MlpIn { x: &dxt, cond: None, base: None };
                m.net.backward(&mut o, Steps::Table, &inp, &gt, Some(&dxt), None)
            }
            (Net::Tf(n), NetTape::Tf(t)) => {
                let mut b = Back { rec, ws: &mut self.ws, wb, mb };
                tf_backward(&mut b, n, t, tape.rows, &g, &dx)
            }
            (Net::Unet(u), NetTape::Unet) => {
                let (rows, d) = (tape.rows, u.net.cfg.dim);
                let mut o = GpuOps {
                    rec,
                    ws: &mut self.ws,
                    wb,
                    mb,
                    step: None,
                    labels: None,
                    mask: None,
                    scene: None,
                };
                let (gt, dxt) = (Tensor::new(g, rows, d), Tensor::new(dx, rows, d));
                // the inputs are read only by weight gradients, which this engine does not take
                let inp = UnetIn { x: &dxt, cond: None };
                u.net.backward(&mut o, Steps::Table, &inp, &gt, Some(&dxt), None)
            }
            _ => unreachable!("a tape of another architecture"),
        }
    }
}

/// One backward being recorded.
struct Back<'a> {
    rec: &'a mut Recorder,
    ws: &'a mut super::engine::Workspace,
    /// f32 parameters.
    wb: GBuf,
    /// GEMM weights.
    mb: GBuf,
}

impl Back<'_> {
    /// `out (+)= a W (* act'(z))` for the Linear weight of `p` (see [`Recorder::gemm_t`]).
    fn gemm_t(&mut self, a: &GBuf, z: &GBuf, out: &GBuf, p: GemmParams) {
        self.rec.gemm_t(a, &self.mb, z, out, p);
    }
}

/// The transformer's backward: `tok_out` into the data tokens' rows, then per layer (last first)
/// the MLP, the cross-attention's query path (the scene is frozen) and the self-attention's q, k
/// and v paths, each LayerNorm's gradient accumulated into the stream's; finally `tok_in`.
fn tf_backward(b: &mut Back, n: &TfNet, t: &TfTape, rows: usize, g: &GBuf, dx: &GBuf) -> Result<()> {
    let (pn, w, r, heads) = (n.cfg.tokens, n.cfg.width, n.cfg.ratio, n.cfg.heads);
    let (l, p) = (pn + 1, n.cfg.dim / pn);
    let nt = rows * l;
    let sl = nt * w;
    let wb = b.wb.clone();
    let dn = b.ws.buf(Buf::BwdDn, sl)?;
    let ds = b.ws.buf(Buf::BwdDs, sl)?;
    let datt = b.ws.buf(Buf::BwdDatt, sl)?;
    let dqkv = b.ws.buf(Buf::BwdDqkv, 3 * sl)?;
    let dhid = b.ws.buf(Buf::BwdDhid, r * sl)?;
    let stats = b.ws.buf(Buf::BwdStats, 2 * nt * heads)?;
    // d(out_ln output): the data tokens' rows from the cotangent, zeros for the time token
    b.rec.fill(&wb, &dn, 0, sl, 0.0);
    let to = n.tok_out;
    b.gemm_t(g, g, &dn, GemmParams::linear(rows * pn, w, p, to.w, 0).no_bias().map_out(pn, l, 1));
    let mut cur = t.slots - 1;
    let ln_bwd = |b: &mut Back, cur: usize, gamma: u32, acc: bool| {
        let lp = LnBwdParams { x_off: (cur * sl) as u32, ..LnBwdParams::new(nt, w, gamma, acc) };
        b.rec.layer_norm_bwd(&t.s, &wb, &dn, &ds, lp);
    };
    ln_bwd(b, cur, n.out_ln.g, false);
    for (i, ly) in n.layers.iter().enumerate().rev() {
        // S += l2(gelu(l1(ln3(S))))
        cur -= 1;
        let zo = i * r * sl;
        let p2 = GemmParams { resid_off: zo as u32, ..GemmParams::linear(nt, r * w, w, ly.l2.w, 0) }
            .no_bias()
            .act_grad(Act::Gelu);
        b.gemm_t(&ds, &t.z, &dhid, p2);
        b.gemm_t(&dhid, &dhid, &dn, GemmParams::linear(nt, w, r * w, ly.l1.w, 0).no_bias());
        ln_bwd(b, cur, ly.ln3.g, true);
        // S += cross_attn(ln2(S), e): the query path only
        if let (Some(c), Some(tq), Some((kv, mask, m))) = (&ly.cross, &t.q, &t.scene) {
            cur -= 1;
            b.gemm_t(&ds, &ds, &datt, GemmParams::linear(nt, w, w, c.o.w, 0).no_bias());
            let fwd = AttentionParams { q_off: (i * sl) as u32, ..cross_attention(i, nt, *m, w, heads) };
            let bp = AttnBwdParams { do_ld: w as u32, dq_ld: w as u32, ..AttnBwdParams::from_forward(&fwd) };
            b.rec.attention_bwd(tq, kv, mask, &datt, &dqkv, &stats, bp, false);
            b.gemm_t(&dqkv, &dqkv, &dn, GemmParams::linear(nt, w, w, c.q.w, 0).no_bias());
            ln_bwd(b, cur, c.ln2.g, true);
        }
        // S += self_attn(ln1(S)): q, k and v paths through the fused projection
        cur -= 1;
        b.gemm_t(&ds, &ds, &datt, GemmParams::linear(nt, w, w, ly.attn.o.w, 0).no_bias());
        let qo = (i * 3 * sl) as u32;
        let mut fwd = self_attention(rows, l, w, heads, false);
        fwd.q_off = qo;
        fwd.k_off += qo;
        fwd.v_off += qo;
        let bp = AttnBwdParams {
            do_ld: w as u32,
            dq_ld: 3 * w as u32,
            dk_off: w as u32,
            dv_off: 2 * w as u32,
            dkv_ld: 3 * w as u32,
            ..AttnBwdParams::from_forward(&fwd)
        };
        b.rec.attention_bwd(&t.qkv, &t.qkv, &wb, &datt, &dqkv, &stats, bp, true);
        let q = ly.attn.qkv;
        b.gemm_t(&dqkv, &dqkv, &dn, GemmParams::linear(nt, w, q.out, q.w, 0).no_bias());
        ln_bwd(b, cur, ly.ln1.g, true);
    }
    debug_assert_eq!(cur, 0);
    // x's chunk j entered as tok_in(chunk_j) in sequence row 1 + j
    let ti = n.tok_in;
    b.gemm_t(&ds, &ds, dx, GemmParams::linear(rows * pn, p, w, ti.w, 0).no_bias().map_a(pn, l, 1));
    Ok(())
}
