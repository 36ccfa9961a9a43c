//! The engine's calls into the networks (each written once over the op interface: `nn::mlp`,
//! `nn::transformer`, `nn::unet1d`) through [`GpuOps`]: the once-per-chunk work, the forward
//! recorded plain or keeping a tape in the workspace's slots, and the backward over that tape,
//! the vector-Jacobian product of classifier guidance (`dx = (d xhat_0 / d x_t)^T g` with the
//! weights, step, labels, condition and scene frozen: the quantity of the CPU engine's
//! `Denoiser::vjp`; docs/method.md, "Methods and guidance", `cg`).

use crate::backend::Chunk;
use crate::error::{Error, Result};
use crate::nn::mlp::{Keep, MlpIn};
use crate::nn::ops::{Act, Bias, Linear as _, Ops, Resid, Slot, Steps, Tensor};
use crate::nn::transformer::{Ctx, TfIn};
use crate::nn::unet1d::UnetIn;

use super::buffer::GBuf;
use super::engine::{Buf, ChunkInputs, Eval, GpuBackend, TableRow, Workspace};
use super::net_ops::{GpuOps, StepRow};
use super::recorder::Recorder;
use super::tape::{Bind, NetTape, Tape};
use super::weights::{Lin, Net};

/// What a walk binds of the chunk `inp`.
fn bind(inp: &ChunkInputs) -> Bind {
    Bind { rows: inp.rows, labels: inp.labels.is_some(), ctx_tokens: inp.ctx_tokens }
}

/// The engine's ops for one walk of `net`: the step row (where the walk reads the tables), and
/// the chunk's labels, key mask and scene where the network has them.
fn ops<'a>(
    ws: &'a mut Workspace,
    rec: &'a mut Recorder,
    (wb, mb): (&GBuf, &GBuf),
    net: &Net,
    step: Option<StepRow>,
    at: Bind,
) -> Result<GpuOps<'a>> {
    let labels = match at.labels {
        true => Some(ws.buf(Buf::Labels, at.rows)?),
        false => None,
    };
    let (mask, scene) = match net {
        Net::Tf(t) if t.ctx.is_some() => {
            let (m, kv) = (at.ctx_tokens, 2 * t.layers.len() * t.cfg.width);
            (Some(ws.buf(Buf::CtxMask, m)?), Some((ws.buf(Buf::CtxKv, m * kv)?, m)))
        }
        _ => (None, None),
    };
    Ok(GpuOps { rec, ws, wb: wb.clone(), mb: mb.clone(), step, labels, mask, scene })
}

/// The chunk's global condition `[rows, C]` where the network reads it (`proj` its projection).
fn cond(ws: &mut Workspace, rows: usize, proj: Option<&Lin>) -> Result<Option<Tensor<GBuf>>> {
    match proj {
        Some(cp) => Ok(Some(Tensor::new(ws.buf(Buf::Cond, rows * cp.inp)?, rows, cp.inp))),
        None => Ok(None),
    }
}

impl GpuBackend {
    /// The once-per-chunk work: the mlp's condition and label base; the transformer's scene
    /// encoded (`nn::transformer::ContextEncoder`) and each layer's cross-attention keys and
    /// values projected from it into `Buf::CtxKv [layers, M, 2W]` (one GEMM each, over the
    /// stacked k|v). The unet1d adds its condition and labels inside each forward.
    pub(super) fn record_once(
        &mut self,
        rec: &mut Recorder,
        inp: &ChunkInputs,
        has_cond: bool,
    ) -> Result<()> {
        let rows = inp.rows;
        let ws = &mut self.ws;
        let w = (&self.weights, &self.mats);
        match &self.net {
            Net::Mlp(m) => {
                let cond = cond(ws, rows, m.net.cond_proj.as_ref().filter(|_| has_cond))?;
                let mut o = ops(ws, rec, w, &self.net, None, bind(inp))?;
                m.net.base(&mut o, rows, cond.as_ref()).map(drop)
            }
            Net::Unet(_) => Ok(()),
            Net::Tf(t) => {
                let Some(enc) = &t.ctx else { return Ok(()) };
                let (m, wd, cd) = (inp.ctx_tokens, t.cfg.width, enc.ctx_in.inp);
                let feats = Tensor::new(ws.buf(Buf::CtxFeatures, m * cd)?, m, cd);
                let mut o = ops(ws, rec, w, &self.net, None, bind(inp))?;
                let (kv, _) = o.scene.clone().expect("a context model's scene");
                let e = enc.forward(&mut o, &feats, m, false)?;
                for (i, l) in t.layers.iter().enumerate() {
                    let a = &l.cross.as_ref().expect("a context model has cross-attention").attn;
                    let lin = Lin::stacked(&[&a.k, &a.v]).expect("the packed k|v of a cross-attention");
                    let out = Tensor::at(kv.clone(), i * m * 2 * wd, m, 2 * wd);
                    o.linear(&e, &lin, &out, Bias::Layer, Resid::None, Act::None);
                }
                Ok(())
            }
        }
    }

    /// One network evaluation `xhat = f(x, t_i)` at `row` of the step tables, from buffer
    /// `Buf::X` into `Buf::Xhat`, keeping nothing.
    pub(super) fn record_forward(
        &mut self,
        rec: &mut Recorder,
        inp: &ChunkInputs,
        row: TableRow,
    ) -> Result<()> {
        let d = self.arch.dim();
        let x = self.ws.buf(Buf::X, inp.rows * d)?;
        let xhat = self.ws.buf(Buf::Xhat, inp.rows * d)?;
        self.walk(rec, inp, row, (&x, &xhat), false).map(drop)
    }

    /// The forward of [`GpuBackend::record_forward`] from `x [inp.rows, D]` into `xhat`, keeping
    /// the tape in the workspace's slots for [`GpuBackend::record_backward`]. `inp` comes from
    /// `prepare`; `x` and `xhat` may be any buffers the walk's slots are not.
    pub(super) fn record_forward_tape(
        &mut self,
        rec: &mut Recorder,
        inp: &ChunkInputs,
        row: TableRow,
        (x, xhat): (&GBuf, &GBuf),
    ) -> Result<Tape> {
        Ok(self.walk(rec, inp, row, (x, xhat), true)?.expect("a forward that keeps a tape returns one"))
    }

    /// The forward of either kind; with `keep`, what the backward reads.
    fn walk(
        &mut self,
        rec: &mut Recorder,
        inp: &ChunkInputs,
        row: TableRow,
        (x, xhat): (&GBuf, &GBuf),
        keep: bool,
    ) -> Result<Option<Tape>> {
        let (rows, d) = (inp.rows, self.arch.dim());
        let (x, xhat) = (&Tensor::new(x.clone(), rows, d), &Tensor::new(xhat.clone(), rows, d));
        let step = StepRow { tables: row.tables.clone(), t0: row.step * row.tw, width: row.tw };
        let what = if keep { Keep::InputGrad } else { Keep::Nothing };
        let ws = &mut self.ws;
        let w = (&self.weights, &self.mats);
        let at = bind(inp);
        let net = match &self.net {
            Net::Mlp(m) => {
                let hidden = m.net.cfg.hidden;
                let mut o = ops(ws, rec, w, &self.net, Some(StepRow { width: hidden, ..step }), at)?;
                let base = match m.net.cond_proj.is_some() || m.net.label_emb.is_some() {
                    true => Some(o.scratch(Slot::Base, rows, hidden, 1)?),
                    false => None,
                };
                m.net.forward(
                    &mut o,
                    Steps::Table,
                    &MlpIn { x, cond: None, base: base.as_ref() },
                    xhat,
                    what,
                )?;
                NetTape::Mlp
            }
            Net::Unet(u) => {
                let cond = cond(ws, rows, u.net.cond_proj.as_ref())?;
                let mut o = ops(ws, rec, w, &self.net, Some(step), at)?;
                u.net.forward(&mut o, Steps::Table, &UnetIn { x, cond: cond.as_ref() }, xhat)?;
                NetTape::Unet
            }
            Net::Tf(t) => {
                let cond = cond(ws, rows, t.cond_proj.as_ref())?;
                let mut o = ops(ws, rec, w, &self.net, Some(step), at)?;
                let ctx = if t.ctx.is_some() { Ctx::Scene } else { Ctx::None };
                t.forward(&mut o, Steps::Table, &TfIn { x, cond: cond.as_ref(), ctx }, xhat, what)?;
                NetTape::Tf
            }
        };
        Ok(keep.then_some(Tape { at, net }))
    }

    /// The most rows one [`GpuBackend::forward_tape`] takes (the largest slot of its walk and
    /// backward within the adapter's storage binding limit); [`GpuBackend::vjp`] splits larger
    /// inputs itself.
    pub fn max_vjp_rows(&self) -> usize {
        let limit = self.ctx.limits.max_storage_buffer_binding_size.min(self.ctx.limits.max_buffer_size);
        let words = self.net.largest_slot_per_row().max(self.arch.dim());
        ((limit / (4 * words.max(1)) as u64) as usize).min(self.max_rows).max(1)
    }

    /// One network evaluation `xhat_0 [rows, D]` at normalised `x [rows, D]`, step `t`, with the
    /// chunk's labels, condition and scene (as [`GpuBackend::denoise`], same numbers), recorded
    /// on the device for [`GpuBackend::vjp_tape`]. `rows = chunk.rows()` (the modes themselves
    /// are unused) and at most [`GpuBackend::max_vjp_rows`]. Any other evaluation on this engine
    /// ([`GpuBackend::denoise`], a run) discards the record.
    pub fn forward_tape(&mut self, x: &[f32], t: usize, chunk: &Chunk) -> Result<Vec<f32>> {
        let rows = chunk.rows();
        if rows > self.max_vjp_rows() {
            return Err(Error::invalid(format!(
                "{rows} rows exceed the {} of one recorded forward on this adapter",
                self.max_vjp_rows()
            )));
        }
        let Eval { mut rec, inp, tables, tw, x, xhat } = self.begin(x, t, chunk)?;
        let tape =
            self.record_forward_tape(&mut rec, &inp, TableRow { tables: &tables, step: 0, tw }, (&x, &xhat))?;
        rec.submit(&self.ctx, &mut self.ws.cache, self.profile.as_mut())?;
        let out = self.ctx.read_f32(&xhat, rows * self.arch.dim())?;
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
        let rows = tape.at.rows;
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
    /// to: `(Buf::BwdG, Buf::BwdDx)`, each at least `rows x D` (for the engine's own guided
    /// moves: write g, record the backward, submit, read dx).
    pub(super) fn vjp_io(&mut self, rows: usize) -> Result<(GBuf, GBuf)> {
        let d = self.arch.dim();
        Ok((self.ws.buf(Buf::BwdG, rows * d)?, self.ws.buf(Buf::BwdDx, rows * d)?))
    }

    /// Record the backward over `tape` (the last [`GpuBackend::record_forward_tape`], executed or
    /// still recorded before this): `Buf::BwdDx [rows, D] = (d xhat / d x)^T Buf::BwdG` (write the
    /// cotangent into `Buf::BwdG` first, see [`GpuBackend::vjp_io`]).
    pub(super) fn record_backward(&mut self, rec: &mut Recorder, tape: Tape) -> Result<()> {
        let (g, dx) = self.vjp_io(tape.at.rows)?;
        let (rows, d) = (tape.at.rows, self.arch.dim());
        let (gt, dxt) = (Tensor::new(g, rows, d), Tensor::new(dx, rows, d));
        let mut o = ops(&mut self.ws, rec, (&self.weights, &self.mats), &self.net, None, tape.at)?;
        // the walks' inputs are read only by weight gradients, which this engine does not take
        match (&self.net, tape.net) {
            (Net::Mlp(m), NetTape::Mlp) => {
                let inp = MlpIn { x: &dxt, cond: None, base: None };
                m.net.backward(&mut o, Steps::Table, &inp, &gt, Some(&dxt), None)
            }
            (Net::Unet(u), NetTape::Unet) => {
                u.net.backward(&mut o, Steps::Table, &UnetIn { x: &dxt, cond: None }, &gt, Some(&dxt), None)
            }
            (Net::Tf(t), NetTape::Tf) => {
                let ctx = if t.ctx.is_some() { Ctx::Scene } else { Ctx::None };
                t.backward(&mut o, Steps::Table, &TfIn { x: &dxt, cond: None, ctx }, &gt, Some(&dxt), None)
            }
            _ => unreachable!("a tape of another architecture"),
        }
    }
}
