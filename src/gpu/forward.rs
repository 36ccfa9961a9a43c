//! One forward per architecture on the device (docs/formats.md, "Model files"), recorded either plain or
//! keeping a tape (`gpu::tape`) for the vector-Jacobian product ([`super::vjp`]): the same walker emits both, so the
//! two cannot drift. Keeping a tape changes only where activations live: the residual stream
//! gets one slot per state (a copy, then the forward's accumulating GEMM: the same bits), a GEMM
//! with a fused activation writes its pre-activation to the tape and applies the activation
//! separately (`act_fwd`, the same expression), and each attention's projections get their own
//! slot.

use crate::error::Result;

use super::buffer::GBuf;
use super::engine::{Buf, ChunkInputs, GpuBackend, Workspace};
use super::net_ops::{GpuOps, StepRow};
use super::ops::attention::{cross_attention, self_attention};
use super::ops::{Act, AttentionParams, GemmParams, LayerNormParams, Resid, RowsParams};
use super::recorder::Recorder;
use super::tape::{NetTape, Tape, TapeLens, TfTape};
use super::weights::{Lin, Net, TfNet};
use crate::nn::mlp::{Keep, MlpIn};
use crate::nn::ops::{Ops, Slot, Steps, Tensor};
use crate::nn::unet1d::UnetIn;

/// One forward being recorded: the recorder, the engine's buffers and weights, and whether it
/// keeps a tape.
struct Walk<'a> {
    rec: &'a mut Recorder,
    ws: &'a mut Workspace,
    /// f32 parameters.
    wb: GBuf,
    /// GEMM weights.
    mb: GBuf,
    keep: bool,
}

impl Walk<'_> {
    /// `out = lin(a)` (bias and residual as `p` says).
    fn gemm(&mut self, a: &GBuf, out: &GBuf, p: GemmParams) {
        self.rec.gemm(a, &self.mb, &self.wb, &self.wb, out, p);
    }

    /// `out = act(lin(a))` with `lin` given by `p`; a tape keeps the pre-activation in `z` at
    /// element `z_off` and applies the activation separately.
    fn act_linear(&mut self, a: &GBuf, p: GemmParams, act: Act, out: &GBuf, z: Option<(&GBuf, usize)>) {
        match z {
            None => self.gemm(a, out, p.act(act)),
            Some((z, off)) => {
                self.gemm(a, z, GemmParams { out_off: off as u32, ..p });
                self.rec.act_fwd(z, off, out, 0, (p.m * p.n) as usize, act);
            }
        }
    }

    /// A layer's projection buffer and offset: the shared scratch buffer, or layer `i`'s slot of
    /// `len` numbers on the tape.
    fn slot(&self, tape: Option<&GBuf>, scratch: &GBuf, i: usize, len: usize) -> (GBuf, usize) {
        match tape {
            Some(t) => (t.clone(), i * len),
            None => (scratch.clone(), 0),
        }
    }
}

/// The residual stream: one buffer updated in place, or (with a tape) one slot of `len` numbers
/// per state, so that every LayerNorm's input stays.
struct Stream {
    buf: GBuf,
    len: usize,
    slot: usize,
    keep: bool,
}

impl Stream {
    /// Where the current state starts.
    fn off(&self) -> u32 {
        (self.slot * self.len) as u32
    }

    /// LayerNorm of the current state into `out`: gamma at `p.gamma_off` of the parameters,
    /// the shift at `p.shift_off` of `shift` (the parameters, or the mlp's per-step tables).
    fn layer_norm(&self, w: &mut Walk, shift: &GBuf, out: &GBuf, p: LayerNormParams) {
        w.rec.layer_norm(&self.buf, &w.wb, shift, out, LayerNormParams { x_off: self.off(), ..p });
    }

    /// `state += lin(a)` for the Linear `lin` (`m` rows); a tape copies the state to the next
    /// slot first.
    fn add(&mut self, w: &mut Walk, a: &GBuf, m: usize, lin: Lin) {
        if self.keep {
            w.rec.copy_within(&w.wb, &self.buf, self.slot * self.len, (self.slot + 1) * self.len, self.len);
            self.slot += 1;
        }
        let p = GemmParams {
            out_off: self.off(),
            ..GemmParams::linear(m, lin.out, lin.inp, lin.w, lin.b).resid(Resid::Accumulate)
        };
        w.gemm(a, &self.buf, p);
    }
}

impl GpuBackend {
    /// One network evaluation `xhat = f(x, t_i)` for step row `step` of the tables (row width
    /// `tw`), from buffer `x` into `xhat`, keeping nothing.
    pub(super) fn record_forward(
        &mut self,
        rec: &mut Recorder,
        inp: &ChunkInputs,
        step: usize,
        tables: &GBuf,
        tw: usize,
    ) -> Result<()> {
        let d = self.arch.dim();
        let x = self.ws.buf(Buf::X, inp.rows * d)?;
        let xhat = self.ws.buf(Buf::Xhat, inp.rows * d)?;
        self.walk(rec, inp, step * tw, tables, &x, &xhat, false).map(drop)
    }

    /// The forward of [`GpuBackend::record_forward`] from `x [inp.rows, D]` into `xhat`, keeping
    /// the [`Tape`] for [`GpuBackend::record_backward`]. `inp` comes from `prepare` (labels,
    /// condition, the scene's K/V recorded once per chunk); `x` and `xhat` may be any buffers the
    /// tape does not use.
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
    ) -> Result<Tape> {
        let tape = self.walk(rec, inp, step * tw, tables, x, xhat, true)?;
        Ok(tape.expect("a forward that keeps a tape returns one"))
    }

    /// The once-per-chunk dispatches: the mlp's condition and label base, the transformer's
    /// scene encoder and each layer's cross-attention K/V.
    pub(super) fn record_once(
        &mut self,
        rec: &mut Recorder,
        inp: &ChunkInputs,
        has_cond: bool,
    ) -> Result<()> {
        let wb = self.weights.clone();
        let mb = self.mats.clone();
        let rows = inp.rows;
        match &self.net {
            Net::Mlp(m) => {
                let cond = match (m.net.cond_proj, has_cond) {
                    (Some(cp), true) => {
                        Some(Tensor::new(self.ws.buf(Buf::Cond, rows * cp.inp)?, rows, cp.inp))
                    }
                    _ => None,
                };
                let labels = match inp.labels {
                    Some(_) => Some(self.ws.buf(Buf::Labels, rows)?),
                    None => None,
                };
                let mut o =
                    GpuOps { rec, ws: &mut self.ws, wb, mb, step: None, labels, mask: None, scene: None };
                m.net.base(&mut o, rows, cond.as_ref())?;
            }
            // the unet1d adds its condition and labels to temb inside each forward
            Net::Unet(_) => {}
            Net::Tf(t) => {
                let Some(ci) = t.ctx_in else { return Ok(()) };
                let (w, r, m) = (t.cfg.width, t.cfg.ratio, inp.ctx_tokens);
                let heads = t.cfg.heads;
                let nl = t.layers.len();
                let feats = self.ws.buf(Buf::CtxFeatures, m * ci.inp)?;
                let mask = self.ws.buf(Buf::CtxMask, m)?;
                let e = self.ws.buf(Buf::CtxE, m * w)?;
                let en = self.ws.buf(Buf::CtxN, m * w)?;
                let qkv = self.ws.buf(Buf::CtxQkv, m * 3 * w)?;
                let att = self.ws.buf(Buf::CtxAtt, m * w)?;
                let hid = self.ws.buf(Buf::CtxHid, m * r * w)?;
                let kv = self.ws.buf(Buf::CtxKv, nl * m * 2 * w)?;
                rec.gemm(&feats, &mb, &wb, &wb, &e, GemmParams::linear(m, w, ci.inp, ci.w, ci.b));
                for l in &t.enc {
                    rec.layer_norm(&e, &wb, &wb, &en, LayerNormParams::new(m, w, l.ln1.g, l.ln1.b));
                    let q = l.attn.qkv;
                    rec.gemm(&en, &mb, &wb, &wb, &qkv, GemmParams::linear(m, q.out, w, q.w, q.b));
                    rec.attention(&qkv, &qkv, &mask, &att, self_attention(1, m, w, heads, true));
                    let o = l.attn.o;
                    rec.gemm(
                        &att,
                        &mb,
                        &wb,
                        &wb,
                        &e,
                        GemmParams::linear(m, w, w, o.w, o.b).resid(Resid::Accumulate),
                    );
                    rec.layer_norm(&e, &wb, &wb, &en, LayerNormParams::new(m, w, l.ln2.g, l.ln2.b));
                    rec.gemm(
                        &en,
                        &mb,
                        &wb,
                        &wb,
                        &hid,
                        GemmParams::linear(m, r * w, w, l.l1.w, l.l1.b).act(Act::Gelu),
                    );
                    rec.gemm(
                        &hid,
                        &mb,
                        &wb,
                        &wb,
                        &e,
                        GemmParams::linear(m, w, r * w, l.l2.w, l.l2.b).resid(Resid::Accumulate),
                    );
                }
                for (i, l) in t.layers.iter().enumerate() {
                    let c = l.cross.as_ref().expect("context model has cross-attention");
                    let mut p = GemmParams::linear(m, 2 * w, w, c.kv.w, c.kv.b);
                    p.out_off = (i * m * 2 * w) as u32;
                    rec.gemm(&e, &mb, &wb, &wb, &kv, p);
                }
            }
        }
        Ok(())
    }

    /// The forward of either kind: the step's table row at `t0`; with `keep`, the tape.
    #[allow(clippy::too_many_arguments)]
    fn walk(
        &mut self,
        rec: &mut Recorder,
        inp: &ChunkInputs,
        t0: usize,
        tables: &GBuf,
        x: &GBuf,
        xhat: &GBuf,
        keep: bool,
    ) -> Result<Option<Tape>> {
        let lens = self.net.tape_lens(inp.rows);
        let net = match &self.net {
            Net::Mlp(m) => {
                let (c, rows) = (&m.net.cfg, inp.rows);
                let step = Some(StepRow { tables: tables.clone(), t0, width: c.hidden });
                let mut o = GpuOps {
                    rec,
                    ws: &mut self.ws,
                    wb: self.weights.clone(),
                    mb: self.mats.clone(),
                    step,
                    labels: None,
                    mask: None,
                    scene: None,
                };
                let base = match m.net.cond_proj.is_some() || m.net.label_emb.is_some() {
                    true => Some(o.scratch(Slot::Base, rows, c.hidden, 1)?),
                    false => None,
                };
                let (xt, out) = (Tensor::new(x.clone(), rows, c.dim), Tensor::new(xhat.clone(), rows, c.dim));
                let what = if keep { Keep::InputGrad } else { Keep::Nothing };
                m.net.forward(
                    &mut o,
                    Steps::Table,
                    &MlpIn { x: &xt, cond: None, base: base.as_ref() },
                    &out,
                    what,
                )?;
                keep.then_some(NetTape::Mlp)
            }
            Net::Unet(u) => {
                let (c, rows) = (&u.net.cfg, inp.rows);
                let step = Some(StepRow { tables: tables.clone(), t0, width: c.c0() });
                let labels = match inp.labels {
                    Some(_) => Some(self.ws.buf(Buf::Labels, rows)?),
                    None => None,
                };
                let cond = match c.cond_dim {
                    Some(cd) => Some(Tensor::new(self.ws.buf(Buf::Cond, rows * cd)?, rows, cd)),
                    None => None,
                };
                let mut o = GpuOps {
                    rec,
                    ws: &mut self.ws,
                    wb: self.weights.clone(),
                    mb: self.mats.clone(),
                    step,
                    labels,
                    mask: None,
                    scene: None,
                };
                let (xt, out) = (Tensor::new(x.clone(), rows, c.dim), Tensor::new(xhat.clone(), rows, c.dim));
                u.net.forward(&mut o, Steps::Table, &UnetIn { x: &xt, cond: cond.as_ref() }, &out)?;
                keep.then_some(NetTape::Unet)
            }
            Net::Tf(t) => {
                let mut w =
                    Walk { rec, ws: &mut self.ws, wb: self.weights.clone(), mb: self.mats.clone(), keep };
                tf(&mut w, t, inp, t0, tables, x, xhat, lens)?.map(|t| NetTape::Tf(Box::new(t)))
            }
        };
        Ok(net.map(|net| Tape { rows: inp.rows, net }))
    }
}

/// The transformer denoiser (docs/formats.md, "Model files"): data tokens `tok_in(x_j) + pos_j` in sequence
/// rows `1..=P` and the time token (`temb (+ label_emb) (+ cond_proj(c))`) in row 0, pre-LN layers of
/// self-attention, cross-attention to the scene (context models) and a GELU MLP, then `tok_out(out_ln(.))` of
/// the data tokens.
#[allow(clippy::too_many_arguments)]
fn tf(
    w: &mut Walk,
    t: &TfNet,
    inp: &ChunkInputs,
    t0: usize,
    tables: &GBuf,
    x: &GBuf,
    xhat: &GBuf,
    lens: TapeLens,
) -> Result<Option<TfTape>> {
    let (pn, wd, r, heads) = (t.cfg.tokens, t.cfg.width, t.cfg.ratio, t.cfg.heads);
    let (rows, m) = (inp.rows, inp.ctx_tokens);
    let (l, p) = (pn + 1, t.cfg.dim / pn);
    let nt = rows * l;
    let sl = nt * wd;
    let (sb, tqkv, tq, tz) = match (w.keep, lens) {
        (true, TapeLens::Tf { s, qkv, q, z }) => (
            w.ws.buf(Buf::TapeS, s)?,
            Some(w.ws.buf(Buf::TapeQkv, qkv)?),
            if t.ctx_in.is_some() { Some(w.ws.buf(Buf::TapeQ, q)?) } else { None },
            Some(w.ws.buf(Buf::TapeZ, z)?),
        ),
        _ => (w.ws.buf(Buf::TfStream, sl)?, None, None, None),
    };
    let nb = w.ws.buf(Buf::TfNormed, sl)?;
    // the plain forward's projections (self-attention q|k|v, then cross-attention q)
    let qkv = if w.keep { w.wb.clone() } else { w.ws.buf(Buf::TfQkv, 3 * sl)? };
    let att = w.ws.buf(Buf::TfAtt, sl)?;
    let hid = w.ws.buf(Buf::TfHid, r * sl)?;
    let labels = if inp.labels.is_some() { w.ws.buf(Buf::Labels, rows)? } else { w.wb.clone() };
    let scene = match t.ctx_in {
        Some(_) => Some((w.ws.buf(Buf::CtxKv, t.layers.len() * m * 2 * wd)?, w.ws.buf(Buf::CtxMask, m)?)),
        None => None,
    };
    let (kv, mask) = scene.clone().unwrap_or_else(|| (w.wb.clone(), labels.clone()));
    // data tokens straight into sequence rows 1..=P, time token into row 0
    let ti = t.tok_in;
    let pt = GemmParams { bias_rows: pn as u32, ..GemmParams::linear(rows * pn, wd, p, ti.w, ti.b) }
        .map_out(pn, l, 1);
    w.gemm(x, &sb, pt);
    let tp = RowsParams {
        rows: rows as u32,
        width: wd as u32,
        use_table: 1,
        t_off: t0 as u32,
        use_emb: t.label_emb.is_some() as u32,
        e_off: t.label_emb.unwrap_or(0),
        out_stride: l as u32,
        ldo: wd as u32,
        ..Default::default()
    };
    w.rec.rows(tables, &w.wb, &labels, &sb, tp);
    if let Some(cp) = t.cond {
        let c = w.ws.buf(Buf::Cond, rows * cp.inp)?;
        let pc = GemmParams::linear(rows, wd, cp.inp, cp.w, cp.b).map_out(1, l, 0).resid(Resid::Accumulate);
        w.gemm(&c, &sb, pc);
    }
    let wb = w.wb.clone();
    let mut s = Stream { buf: sb, len: sl, slot: 0, keep: w.keep };
    let ln = |w: &mut Walk, s: &Stream, g, b| s.layer_norm(w, &wb, &nb, LayerNormParams::new(nt, wd, g, b));
    for (i, ly) in t.layers.iter().enumerate() {
        ln(w, &s, ly.ln1.g, ly.ln1.b);
        let q = ly.attn.qkv;
        let (qb, qo) = w.slot(tqkv.as_ref(), &qkv, i, 3 * sl);
        w.gemm(&nb, &qb, GemmParams { out_off: qo as u32, ..GemmParams::linear(nt, q.out, wd, q.w, q.b) });
        let mut ap = self_attention(rows, l, wd, heads, false);
        ap.q_off = qo as u32;
        ap.k_off += qo as u32;
        ap.v_off += qo as u32;
        w.rec.attention(&qb, &qb, &mask, &att, ap);
        s.add(w, &att, nt, ly.attn.o);
        if let Some(c) = &ly.cross {
            ln(w, &s, c.ln2.g, c.ln2.b);
            let (qb, qo) = w.slot(tq.as_ref(), &qkv, i, sl);
            w.gemm(
                &nb,
                &qb,
                GemmParams { out_off: qo as u32, ..GemmParams::linear(nt, wd, wd, c.q.w, c.q.b) },
            );
            let ap = AttentionParams { q_off: qo as u32, ..cross_attention(i, nt, m, wd, heads) };
            w.rec.attention(&qb, &kv, &mask, &att, ap);
            s.add(w, &att, nt, c.o);
        }
        ln(w, &s, ly.ln3.g, ly.ln3.b);
        let p1 = GemmParams::linear(nt, r * wd, wd, ly.l1.w, ly.l1.b);
        w.act_linear(&nb, p1, Act::Gelu, &hid, tz.as_ref().map(|z| (z, i * r * sl)));
        s.add(w, &hid, nt, ly.l2);
    }
    ln(w, &s, t.out_ln.g, t.out_ln.b);
    let to = t.tok_out;
    w.gemm(&nb, xhat, GemmParams::linear(rows * pn, p, wd, to.w, to.b).map_a(pn, l, 1));
    let slots = s.slot + 1;
    debug_assert!(!w.keep || matches!(lens, TapeLens::Tf { s, .. } if s == slots * sl));
    let scene = scene.map(|(kv, mask)| (kv, mask, m));
    Ok(tqkv.zip(tz).map(|(qkv, z)| TfTape { s: s.buf, slots, qkv, q: tq, z, scene }))
}
