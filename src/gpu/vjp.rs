//! The vector-Jacobian product of the denoiser with respect to its input on the device (SPEC §3,
//! for classifier guidance, SPEC §1.7 `cg`): `dx = (d xhat_0 / d x_t)^T g`, the quantity of the
//! CPU engine's `Denoiser::vjp` (weights, step, labels, condition and scene frozen).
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
use crate::gpu::kernels::{
    Act, AttentionParams, AttnBwdParams, GemmParams, LayerNormParams, LnBwdParams, Recorder, Resid,
    RowsParams,
};

use super::{cross_attention, self_attention, ChunkInputs, GpuBackend, Net};
use crate::gpu::GBuf;

/// What the last recorded forward left on the device.
#[derive(Clone, Copy, Debug)]
pub(super) struct TapeInfo {
    rows: usize,
    ctx_tokens: usize,
}

impl GpuBackend {
    /// The most rows one [`GpuBackend::forward_tape`] takes (the tape's largest buffer within
    /// the adapter's storage binding limit); [`GpuBackend::vjp`] splits larger inputs itself.
    pub fn max_vjp_rows(&self) -> usize {
        let limit = self.ctx.limits.max_storage_buffer_binding_size.min(self.ctx.limits.max_buffer_size);
        let words = match &self.net {
            Net::Mlp(m) => {
                let (h, b) = (m.cfg.hidden, m.cfg.blocks);
                ((b + 1) * h).max(b * m.cfg.ratio * h).max(m.cfg.ratio * h).max(m.cfg.dim)
            }
            Net::Tf(t) => {
                let (l, w, nl) = (t.cfg.tokens + 1, t.cfg.width, t.layers.len());
                let slots = 1 + nl * (2 + t.ctx_in.is_some() as usize);
                l * (slots * w).max(nl * 3 * w).max(nl * t.cfg.ratio * w)
            }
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
        let mut rec = Recorder::new();
        let inp = self.prepare(&mut rec, chunk, rows)?;
        let (tables, tw) = self.time_tables(&[t])?;
        let xb = self.ws.buf("x", rows * d)?;
        self.ctx.write_f32(&xb, 0, x);
        let xhat = self.ws.buf("xhat", rows * d)?;
        let info = self.record_forward_tape(&mut rec, &inp, 0, &tables, tw, &xb, &xhat)?;
        rec.submit(&self.ctx, &mut self.ws.cache, self.profile.as_mut())?;
        let out = self.ctx.read_f32(&xhat, rows * d)?;
        self.tape = Some(info);
        Ok(out)
    }

    /// The vector-Jacobian product of the last [`GpuBackend::forward_tape`]: `dx [rows, D] =
    /// (d xhat_0 / d x)^T g` for the cotangent `g [rows, D]`. The record stays, so several
    /// cotangents may follow one forward.
    pub fn vjp_tape(&mut self, g: &[f32]) -> Result<Vec<f32>> {
        let Some(info) = self.tape else {
            return Err(Error::invalid("vjp_tape needs a recorded forward (forward_tape) first"));
        };
        let d = self.arch.dim();
        let rows = info.rows;
        if g.len() != rows * d {
            return Err(Error::data(format!("the cotangent has {} numbers, expected {rows} x {d}", g.len())));
        }
        let gb = self.ws.buf("bwd.g", rows * d)?;
        self.ctx.write_f32(&gb, 0, g);
        let dx = self.ws.buf("bwd.dx", rows * d)?;
        let mut rec = Recorder::new();
        self.record_backward(&mut rec, info)?;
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

    /// Record the forward of `record_forward` (step row `step` of `tables`, row width `tw`) from
    /// `x [inp.rows, D]` into `xhat`, keeping the tape (buffers `tape.*`) for
    /// [`GpuBackend::record_backward`]. `inp` comes from `prepare` (labels, condition, the scene's
    /// K/V recorded once per chunk); `x` and `xhat` may be any buffers the tape does not use.
    #[allow(clippy::too_many_arguments)]
    pub(super) fn record_forward_tape(
        &mut self,
        rec: &mut Recorder,
        inp: &ChunkInputs,
        step: usize,
        tables: &GBuf,
        tw: usize,
        x: &GBuf,
        xhat: &GBuf,
    ) -> Result<TapeInfo> {
        let wb = self.weights.clone();
        let mb = self.mats.clone();
        let d = self.arch.dim();
        let (rows, has_labels, ctx_tokens) = (inp.rows, inp.labels.is_some(), inp.ctx_tokens);
        let t0 = step * tw;
        let (x, xhat) = (x.clone(), xhat.clone());
        match &self.net {
            Net::Mlp(m) => {
                let (h, rh, nb) = (m.cfg.hidden, m.cfg.ratio * m.cfg.hidden, m.blocks.len());
                let has_base = m.cond.is_some() || m.label_emb.is_some();
                let (sh, sz) = (rows * h, rows * rh);
                let th = self.ws.buf("tape.h", (nb + 1) * sh)?;
                let tz = self.ws.buf("tape.z", nb * sz)?;
                let ub = self.ws.buf("u", sh)?;
                let ab = self.ws.buf("a", sz)?;
                let base = if has_base { self.ws.buf("base", sh)? } else { wb.clone() };
                let ip = m.in_proj;
                let mut p = GemmParams::linear(rows, h, d, ip.w, t0 as u32);
                if has_base {
                    p = p.resid(Resid::Buffer);
                }
                rec.gemm(&x, &mb, tables, &base, &th, p);
                for (i, b) in m.blocks.iter().enumerate() {
                    let shift = (t0 + (1 + i) * h) as u32;
                    let lp = LayerNormParams {
                        x_off: (i * sh) as u32,
                        ..LayerNormParams::new(rows, h, b.ln.g, shift)
                    };
                    rec.layer_norm(&th, &wb, tables, &ub, lp);
                    let p1 = GemmParams {
                        out_off: (i * sz) as u32,
                        ..GemmParams::linear(rows, rh, h, b.l1.w, b.l1.b)
                    };
                    rec.gemm(&ub, &mb, &wb, &wb, &tz, p1);
                    rec.act_fwd(&tz, i * sz, &ab, 0, sz, Act::Silu);
                    // h_{i+1} = h_i + l2(a) in the next slot (a copy, then the forward's
                    // accumulating GEMM: the same bits as the forward)
                    rec.copy_within(&wb, &th, i * sh, (i + 1) * sh, sh);
                    let p2 = GemmParams {
                        out_off: ((i + 1) * sh) as u32,
                        ..GemmParams::linear(rows, h, rh, b.l2.w, b.l2.b).resid(Resid::Accumulate)
                    };
                    rec.gemm(&ab, &mb, &wb, &wb, &th, p2);
                }
                let lp = LayerNormParams {
                    x_off: (nb * sh) as u32,
                    ..LayerNormParams::new(rows, h, m.out_ln.g, m.out_ln.b)
                };
                rec.layer_norm(&th, &wb, &wb, &ub, lp);
                let op = m.out_proj;
                rec.gemm(&ub, &mb, &wb, &wb, &xhat, GemmParams::linear(rows, d, h, op.w, op.b));
            }
            Net::Tf(t) => {
                let (pn, w, r, heads) = (t.cfg.tokens, t.cfg.width, t.cfg.ratio, t.cfg.heads);
                let (l, p) = (pn + 1, d / pn);
                let nt = rows * l;
                let nl = t.layers.len();
                let sl = nt * w;
                let slots = 1 + nl * (2 + t.ctx_in.is_some() as usize);
                let ts = self.ws.buf("tape.s", slots * sl)?;
                let tqkv = self.ws.buf("tape.qkv", nl * 3 * sl)?;
                let tq = if t.ctx_in.is_some() { self.ws.buf("tape.q", nl * sl)? } else { wb.clone() };
                let tz = self.ws.buf("tape.z", nl * r * sl)?;
                let nb = self.ws.buf("n", sl)?;
                let att = self.ws.buf("att", sl)?;
                let hid = self.ws.buf("hid", r * sl)?;
                let labels = if has_labels { self.ws.buf("labels", rows)? } else { wb.clone() };
                let (kv, mask) = if t.ctx_in.is_some() {
                    (self.ws.buf("ctx.kv", nl * ctx_tokens * 2 * w)?, self.ws.buf("ctx.mask", ctx_tokens)?)
                } else {
                    (wb.clone(), labels.clone())
                };
                let ti = t.tok_in;
                let pt =
                    GemmParams { bias_rows: pn as u32, ..GemmParams::linear(rows * pn, w, p, ti.w, ti.b) }
                        .map_out(pn, l, 1);
                rec.gemm(&x, &mb, &wb, &wb, &ts, pt);
                let tp = RowsParams {
                    rows: rows as u32,
                    width: w as u32,
                    use_table: 1,
                    t_off: t0 as u32,
                    use_emb: t.label_emb.is_some() as u32,
                    e_off: t.label_emb.unwrap_or(0),
                    out_stride: l as u32,
                    ldo: w as u32,
                    ..Default::default()
                };
                rec.rows(tables, &wb, &labels, &ts, tp);
                // slot `cur` holds the residual stream; each sublayer adds into the next slot
                let mut cur = 0usize;
                let ln = |rec: &mut Recorder, cur: usize, g: u32, b: u32| {
                    let lp =
                        LayerNormParams { x_off: (cur * sl) as u32, ..LayerNormParams::new(nt, w, g, b) };
                    rec.layer_norm(&ts, &wb, &wb, &nb, lp);
                };
                let resid_gemm = |rec: &mut Recorder, cur: usize, a: &GBuf, lin: super::Lin| {
                    rec.copy_within(&wb, &ts, cur * sl, (cur + 1) * sl, sl);
                    let pp = GemmParams {
                        out_off: ((cur + 1) * sl) as u32,
                        ..GemmParams::linear(nt, w, lin.inp, lin.w, lin.b).resid(Resid::Accumulate)
                    };
                    rec.gemm(a, &mb, &wb, &wb, &ts, pp);
                };
                for (i, ly) in t.layers.iter().enumerate() {
                    ln(rec, cur, ly.ln1.g, ly.ln1.b);
                    let q = ly.attn.qkv;
                    let qo = i * 3 * sl;
                    rec.gemm(
                        &nb,
                        &mb,
                        &wb,
                        &wb,
                        &tqkv,
                        GemmParams { out_off: qo as u32, ..GemmParams::linear(nt, q.out, w, q.w, q.b) },
                    );
                    let mut ap = self_attention(rows, l, w, heads, false);
                    ap.q_off = qo as u32;
                    ap.k_off += qo as u32;
                    ap.v_off += qo as u32;
                    rec.attention(&tqkv, &tqkv, &mask, &att, ap);
                    resid_gemm(rec, cur, &att, ly.attn.o);
                    cur += 1;
                    if let Some(c) = &ly.cross {
                        ln(rec, cur, c.ln2.g, c.ln2.b);
                        let qo = i * sl;
                        rec.gemm(
                            &nb,
                            &mb,
                            &wb,
                            &wb,
                            &tq,
                            GemmParams { out_off: qo as u32, ..GemmParams::linear(nt, w, w, c.q.w, c.q.b) },
                        );
                        let ap = AttentionParams {
                            q_off: qo as u32,
                            ..cross_attention(i, nt, ctx_tokens, w, heads)
                        };
                        rec.attention(&tq, &kv, &mask, &att, ap);
                        resid_gemm(rec, cur, &att, c.o);
                        cur += 1;
                    }
                    ln(rec, cur, ly.ln3.g, ly.ln3.b);
                    let zo = i * r * sl;
                    rec.gemm(
                        &nb,
                        &mb,
                        &wb,
                        &wb,
                        &tz,
                        GemmParams {
                            out_off: zo as u32,
                            ..GemmParams::linear(nt, r * w, w, ly.l1.w, ly.l1.b)
                        },
                    );
                    rec.act_fwd(&tz, zo, &hid, 0, r * sl, Act::Gelu);
                    resid_gemm(rec, cur, &hid, ly.l2);
                    cur += 1;
                }
                debug_assert_eq!(cur + 1, slots);
                ln(rec, cur, t.out_ln.g, t.out_ln.b);
                let to = t.tok_out;
                rec.gemm(
                    &nb,
                    &mb,
                    &wb,
                    &wb,
                    &xhat,
                    GemmParams::linear(rows * pn, p, w, to.w, to.b).map_a(pn, l, 1),
                );
            }
        }
        Ok(TapeInfo { rows, ctx_tokens })
    }

    /// The device buffers [`GpuBackend::record_backward`] reads the cotangent from and writes dx
    /// to: `(bwd.g, bwd.dx)`, each at least `rows x D` (for the engine's own guided moves: write
    /// g, record the backward, submit, read dx).
    pub(super) fn vjp_io(&mut self, rows: usize) -> Result<(GBuf, GBuf)> {
        let d = self.arch.dim();
        Ok((self.ws.buf("bwd.g", rows * d)?, self.ws.buf("bwd.dx", rows * d)?))
    }

    /// Record the backward over the tape of `info` (the last [`GpuBackend::record_forward_tape`],
    /// executed or still recorded before this): buffer `bwd.dx [rows, D] = (d xhat / d x)^T
    /// bwd.g` (write the cotangent into `bwd.g` first).
    pub(super) fn record_backward(&mut self, rec: &mut Recorder, info: TapeInfo) -> Result<()> {
        let wb = self.weights.clone();
        let mb = self.mats.clone();
        let d = self.arch.dim();
        let rows = info.rows;
        let g = self.ws.buf("bwd.g", rows * d)?;
        let dx = self.ws.buf("bwd.dx", rows * d)?;
        match &self.net {
            Net::Mlp(m) => {
                let (h, rh, nb) = (m.cfg.hidden, m.cfg.ratio * m.cfg.hidden, m.blocks.len());
                let (sh, sz) = (rows * h, rows * rh);
                let th = self.ws.buf("tape.h", (nb + 1) * sh)?;
                let tz = self.ws.buf("tape.z", nb * sz)?;
                let du = self.ws.buf("bwd.du", sh)?;
                let dh = self.ws.buf("bwd.dh", sh)?;
                let da = self.ws.buf("bwd.da", sz)?;
                let op = m.out_proj;
                rec.gemm_t(&g, &mb, &g, &du, GemmParams::linear(rows, h, d, op.w, 0).no_bias());
                let lp =
                    LnBwdParams { x_off: (nb * sh) as u32, ..LnBwdParams::new(rows, h, m.out_ln.g, false) };
                rec.layer_norm_bwd(&th, &wb, &du, &dh, lp);
                for (i, b) in m.blocks.iter().enumerate().rev() {
                    let p2 = GemmParams {
                        resid_off: (i * sz) as u32,
                        ..GemmParams::linear(rows, rh, h, b.l2.w, 0)
                    }
                    .no_bias()
                    .act_grad(Act::Silu);
                    rec.gemm_t(&dh, &mb, &tz, &da, p2);
                    rec.gemm_t(&da, &mb, &da, &du, GemmParams::linear(rows, h, rh, b.l1.w, 0).no_bias());
                    let lp =
                        LnBwdParams { x_off: (i * sh) as u32, ..LnBwdParams::new(rows, h, b.ln.g, true) };
                    rec.layer_norm_bwd(&th, &wb, &du, &dh, lp);
                }
                let ip = m.in_proj;
                rec.gemm_t(&dh, &mb, &dh, &dx, GemmParams::linear(rows, d, h, ip.w, 0).no_bias());
            }
            Net::Tf(t) => {
                let (pn, w, r, heads) = (t.cfg.tokens, t.cfg.width, t.cfg.ratio, t.cfg.heads);
                let (l, p) = (pn + 1, d / pn);
                let nt = rows * l;
                let nl = t.layers.len();
                let sl = nt * w;
                let m = info.ctx_tokens;
                let slots = 1 + nl * (2 + t.ctx_in.is_some() as usize);
                let ts = self.ws.buf("tape.s", slots * sl)?;
                let tqkv = self.ws.buf("tape.qkv", nl * 3 * sl)?;
                let tq = if t.ctx_in.is_some() { self.ws.buf("tape.q", nl * sl)? } else { wb.clone() };
                let tz = self.ws.buf("tape.z", nl * r * sl)?;
                let (kv, mask) = if t.ctx_in.is_some() {
                    (self.ws.buf("ctx.kv", nl * m * 2 * w)?, self.ws.buf("ctx.mask", m)?)
                } else {
                    (wb.clone(), wb.clone())
                };
                let dn = self.ws.buf("bwd.dn", sl)?;
                let ds = self.ws.buf("bwd.ds", sl)?;
                let datt = self.ws.buf("bwd.datt", sl)?;
                let dqkv = self.ws.buf("bwd.dqkv", 3 * sl)?;
                let dhid = self.ws.buf("bwd.dhid", r * sl)?;
                let stats = self.ws.buf("bwd.stats", 2 * nt * heads)?;
                // d(out_ln output): the data tokens' rows from the cotangent, zeros for the time token
                rec.fill(&wb, &dn, 0, sl, 0.0);
                let to = t.tok_out;
                rec.gemm_t(
                    &g,
                    &mb,
                    &g,
                    &dn,
                    GemmParams::linear(rows * pn, w, p, to.w, 0).no_bias().map_out(pn, l, 1),
                );
                let mut cur = slots - 1;
                let ln_bwd = |rec: &mut Recorder, cur: usize, gamma: u32, acc: bool| {
                    let lp = LnBwdParams { x_off: (cur * sl) as u32, ..LnBwdParams::new(nt, w, gamma, acc) };
                    rec.layer_norm_bwd(&ts, &wb, &dn, &ds, lp);
                };
                ln_bwd(rec, cur, t.out_ln.g, false);
                for (i, ly) in t.layers.iter().enumerate().rev() {
                    // S += l2(gelu(l1(ln3(S))))
                    cur -= 1;
                    let zo = i * r * sl;
                    let p2 =
                        GemmParams { resid_off: zo as u32, ..GemmParams::linear(nt, r * w, w, ly.l2.w, 0) }
                            .no_bias()
                            .act_grad(Act::Gelu);
                    rec.gemm_t(&ds, &mb, &tz, &dhid, p2);
                    rec.gemm_t(
                        &dhid,
                        &mb,
                        &dhid,
                        &dn,
                        GemmParams::linear(nt, w, r * w, ly.l1.w, 0).no_bias(),
                    );
                    ln_bwd(rec, cur, ly.ln3.g, true);
                    // S += cross_attn(ln2(S), e): the query path only
                    if let Some(c) = &ly.cross {
                        cur -= 1;
                        rec.gemm_t(&ds, &mb, &ds, &datt, GemmParams::linear(nt, w, w, c.o.w, 0).no_bias());
                        let fwd =
                            AttentionParams { q_off: (i * sl) as u32, ..cross_attention(i, nt, m, w, heads) };
                        let bp = AttnBwdParams {
                            do_ld: w as u32,
                            dq_ld: w as u32,
                            ..AttnBwdParams::from_forward(&fwd)
                        };
                        rec.attention_bwd(&tq, &kv, &mask, &datt, &dqkv, &stats, bp, false);
                        rec.gemm_t(&dqkv, &mb, &dqkv, &dn, GemmParams::linear(nt, w, w, c.q.w, 0).no_bias());
                        ln_bwd(rec, cur, c.ln2.g, true);
                    }
                    // S += self_attn(ln1(S)): q, k and v paths through the fused projection
                    cur -= 1;
                    rec.gemm_t(&ds, &mb, &ds, &datt, GemmParams::linear(nt, w, w, ly.attn.o.w, 0).no_bias());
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
                    rec.attention_bwd(&tqkv, &tqkv, &wb, &datt, &dqkv, &stats, bp, true);
                    let q = ly.attn.qkv;
                    rec.gemm_t(&dqkv, &mb, &dqkv, &dn, GemmParams::linear(nt, w, q.out, q.w, 0).no_bias());
                    ln_bwd(rec, cur, ly.ln1.g, true);
                }
                debug_assert_eq!(cur, 0);
                // x's chunk j entered as tok_in(chunk_j) in sequence row 1 + j
                let ti = t.tok_in;
                rec.gemm_t(
                    &ds,
                    &mb,
                    &ds,
                    &dx,
                    GemmParams::linear(rows * pn, p, w, ti.w, 0).no_bias().map_a(pn, l, 1),
                );
            }
        }
        Ok(())
    }
}
