//! The `mlp` of docs/formats.md, "Model files": `h = in_proj(x) + temb [+ cond_proj(c)] [+ label_emb[L]]`;
//! per block `u = ln(h) + t(silu(temb))`, `h = h + l2(silu(l1(u)))`; `xhat_0 = out_proj(out_ln(h))`.

use crate::error::Result;
use crate::tensor::Weights;

use super::backward::TimeTape;
use super::config::MlpConfig;
use super::denoiser::{Extra, StepTable, Workspace};
use super::layers::{load_tensor, scratch, silu_inplace, LayerNorm, Linear, TimeEmbed};
use super::mlp_backward::MlpScratch;
use super::record::{keep, Recorder, TimeIn};
use super::scalar::Scalar;

/// One residual block `blocks.i`.
#[derive(Clone, Debug)]
pub struct MlpBlock<F> {
    /// `blocks.i.ln`.
    pub ln: LayerNorm<F>,
    /// Projection of `silu(temb)`, a per-step table entry.
    pub t: Linear<F>,
    /// `blocks.i.l1 [rH, H]`.
    pub l1: Linear<F>,
    /// `blocks.i.l2 [H, rH]`.
    pub l2: Linear<F>,
}

/// The mlp denoiser's layers.
#[derive(Clone, Debug)]
pub struct Mlp<F> {
    /// The sizes.
    pub cfg: MlpConfig,
    /// The time path.
    pub time: TimeEmbed<F>,
    /// `in_proj [H, D]`.
    pub in_proj: Linear<F>,
    /// `cond_proj [H, C]`: a global condition added to `h`.
    pub cond_proj: Option<Linear<F>>,
    /// `label_emb.weight [K+1, H]`, row K the null label.
    pub label_emb: Option<Vec<F>>,
    /// The residual blocks.
    pub blocks: Vec<MlpBlock<F>>,
    /// `out_ln`.
    pub out_ln: LayerNorm<F>,
    /// `out_proj [D, H]`.
    pub out_proj: Linear<F>,
}

/// What the mlp's forward records for its backward, plus the backward's scratch; grows to the
/// largest call.
#[derive(Clone, Debug, Default)]
pub(crate) struct MlpTape<F> {
    pub(super) rows: usize,
    /// One step per row (the time path was recorded and gets gradients).
    pub(super) per_row: bool,
    pub(super) x: Vec<F>,
    pub(super) cond: Vec<F>,
    /// Label row of each row (the null label K where none was given), empty without labels.
    pub(super) labels: Vec<usize>,
    pub(super) time: TimeTape<F>,
    /// `silu(temb) [rows, H]` (per-row steps).
    pub(super) st: Vec<F>,
    /// `h` entering block i, and entering `out_ln` last: `[B+1, rows, H]`.
    pub(super) hs: Vec<F>,
    /// `u = ln(h) + t(silu(temb))` of block i: `[B, rows, H]`.
    pub(super) us: Vec<F>,
    /// `l1(u)` of block i before silu: `[B, rows, rH]`.
    pub(super) zs: Vec<F>,
    /// `out_ln(h) [rows, H]`.
    pub(super) nout: Vec<F>,
    pub(super) scratch: MlpScratch<F>,
}

impl<F: Scalar> Mlp<F> {
    /// Every tensor of `cfg` from `w`.
    pub fn load(cfg: &MlpConfig, w: &Weights) -> Result<Self> {
        let h = cfg.hidden;
        let rh = cfg.ratio * h;
        let blocks = (0..cfg.blocks)
            .map(|i| {
                let n = |s: &str| format!("blocks.{i}.{s}");
                Ok(MlpBlock {
                    ln: LayerNorm::load(w, &n("ln"), h)?,
                    t: Linear::load(w, &n("t"), h, h)?,
                    l1: Linear::load(w, &n("l1"), rh, h)?,
                    l2: Linear::load(w, &n("l2"), h, rh)?,
                })
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(Self {
            cfg: cfg.clone(),
            time: TimeEmbed::load(w, cfg.time_dim, h)?,
            in_proj: Linear::load(w, "in_proj", h, cfg.dim)?,
            cond_proj: cfg.cond_dim.map(|c| Linear::load(w, "cond_proj", h, c)).transpose()?,
            label_emb: cfg.labels.map(|k| load_tensor(w, "label_emb.weight", &[k + 1, h])).transpose()?,
            blocks,
            out_ln: LayerNorm::load(w, "out_ln", h)?,
            out_proj: Linear::load(w, "out_proj", cfg.dim, h)?,
        })
    }

    /// Every GEMM layer of the network (docs/method.md, "Reduced precision"): the time path
    /// (`time.l1`, `time.l2`, `blocks.i.t`), a per-step table, is not one.
    pub(crate) fn gemm_layers_mut(&mut self, f: &mut dyn FnMut(&mut Linear<F>)) {
        f(&mut self.in_proj);
        if let Some(cp) = &mut self.cond_proj {
            f(cp);
        }
        for b in &mut self.blocks {
            f(&mut b.l1);
            f(&mut b.l2);
        }
        f(&mut self.out_proj);
    }

    /// `temb`, every `blocks.i.t(silu(temb))`, and the biases they fold into.
    pub fn step_table(&self, t: usize) -> StepTable<F> {
        let temb = self.time.temb(t);
        let mut st = temb.clone();
        silu_inplace(&mut st);
        let block_t: Vec<Vec<F>> = self.blocks.iter().map(|b| b.t.apply(&st)).collect();
        let block_shift = self
            .blocks
            .iter()
            .zip(&block_t)
            .map(|(b, tv)| b.ln.bias.iter().zip(tv).map(|(&x, &y)| x + y).collect())
            .collect();
        let mut h_bias: Vec<F> = self.in_proj.bias.iter().zip(&temb).map(|(&b, &e)| b + e).collect();
        if let Some(cp) = &self.cond_proj {
            for (v, &b) in h_bias.iter_mut().zip(&cp.bias) {
                *v = *v + b;
            }
        }
        StepTable { t, temb, block_t, h_bias, block_shift }
    }

    /// `out [rows, D] = xhat_0` at the step of `table`: `Mlp::run` recording nothing.
    pub fn forward(
        &self,
        x: &[F],
        rows: usize,
        table: &StepTable<F>,
        extra: &Extra<F>,
        ws: &mut Workspace<F>,
        out: &mut [F],
    ) {
        self.run(x, rows, TimeIn::Table(table), extra.cond, extra.labels, ws, (), out)
    }

    /// The mlp's one forward walk, `out [rows, D] = xhat_0` with the working buffers in `ws`:
    /// row-wise passes for the elementwise work, GEMMs for the rest. With a tape, also keeps what
    /// [`Mlp::backward`] reads (copies; the arithmetic is the same either way). Per-row steps
    /// (training) need a tape, which then holds the time path.
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn run<R: Recorder<MlpTape<F>>>(
        &self,
        x: &[F],
        rows: usize,
        time: TimeIn<F>,
        cond: Option<&[F]>,
        labels: Option<&[u32]>,
        ws: &mut Workspace<F>,
        mut rec: R,
        out: &mut [F],
    ) {
        let (hd, rh, nb) = (self.cfg.hidden, self.cfg.ratio * self.cfg.hidden, self.blocks.len());
        let n = rows * hd;
        let null = self.cfg.labels.unwrap_or(0);
        let label = |r: usize| labels.map_or(null, |l| l[r] as usize);
        if let Some(tp) = rec.tape() {
            (tp.rows, tp.per_row) = (rows, time.per_row());
            keep(&mut tp.x, &x[..rows * self.cfg.dim]);
            keep(&mut tp.cond, cond.unwrap_or(&[]));
            tp.labels.clear();
            if self.label_emb.is_some() {
                tp.labels.extend((0..rows).map(label));
            }
            scratch(&mut tp.hs, (nb + 1) * n);
            scratch(&mut tp.us, nb * n);
            scratch(&mut tp.zs, nb * rows * rh);
        }
        let Workspace { a: h, b: u, hid: a, tok: shift, .. } = ws;
        let h = scratch(h, n);
        let u = scratch(u, n);
        let a = scratch(a, rows * rh);

        // h = bias + temb (+ cond bias) (+ label row), then the input GEMMs accumulate onto it
        match time {
            TimeIn::Table(tb) => {
                for hr in h.chunks_exact_mut(hd) {
                    hr.copy_from_slice(&tb.h_bias);
                }
            }
            TimeIn::Rows(ts) => {
                let tp = rec.tape().expect("per-row steps are recorded");
                self.time.forward_rows(ts, &mut tp.time);
                for (hr, te) in h.chunks_exact_mut(hd).zip(tp.time.temb.chunks_exact(hd)) {
                    for ((v, &b), &e) in hr.iter_mut().zip(&self.in_proj.bias).zip(te) {
                        *v = b + e;
                    }
                    if let Some(cp) = &self.cond_proj {
                        for (v, &b) in hr.iter_mut().zip(&cp.bias) {
                            *v = *v + b;
                        }
                    }
                }
                let st = scratch(&mut tp.st, n);
                st.copy_from_slice(&tp.time.temb[..n]);
                silu_inplace(st);
            }
        }
        if let Some(emb) = &self.label_emb {
            for (r, hr) in h.chunks_exact_mut(hd).enumerate() {
                let l = label(r);
                for (v, &e) in hr.iter_mut().zip(&emb[l * hd..(l + 1) * hd]) {
                    *v = *v + e;
                }
            }
        }
        self.in_proj.accumulate(x, rows, h);
        if let (Some(cp), Some(c)) = (&self.cond_proj, cond) {
            cp.accumulate(c, rows, h);
        }

        for (i, blk) in self.blocks.iter().enumerate() {
            if let Some(tp) = rec.tape() {
                tp.hs[i * n..(i + 1) * n].copy_from_slice(h);
            }
            // a shared table folds t(silu(temb)) into ln's bias once; per-row steps project each row
            let shifts: &[F] = match time {
                TimeIn::Table(tb) => &tb.block_shift[i],
                TimeIn::Rows(_) => {
                    let tp = rec.tape().expect("per-row steps are recorded");
                    let sh = scratch(shift, n);
                    blk.t.forward(&tp.st[..n], rows, sh);
                    for sr in sh.chunks_exact_mut(hd) {
                        for (v, &b) in sr.iter_mut().zip(&blk.ln.bias) {
                            *v = b + *v;
                        }
                    }
                    sh
                }
            };
            // u = ln(h) + t(silu(temb)); the same pass adds l2's bias to the residual stream
            for (r, (hr, ur)) in h.chunks_exact_mut(hd).zip(u.chunks_exact_mut(hd)).enumerate() {
                let sr = if time.per_row() { &shifts[r * hd..(r + 1) * hd] } else { shifts };
                blk.ln.normalize_row(hr, sr, ur);
                for (v, &b) in hr.iter_mut().zip(&blk.l2.bias) {
                    *v = *v + b;
                }
            }
            blk.l1.forward(u, rows, a);
            if let Some(tp) = rec.tape() {
                tp.us[i * n..(i + 1) * n].copy_from_slice(u);
                tp.zs[i * rows * rh..(i + 1) * rows * rh].copy_from_slice(a);
            }
            silu_inplace(a);
            blk.l2.accumulate(a, rows, h);
        }
        self.out_ln.forward(h, rows, u);
        if let Some(tp) = rec.tape() {
            tp.hs[nb * n..(nb + 1) * n].copy_from_slice(h);
            keep(&mut tp.nout, u);
        }
        self.out_proj.forward(u, rows, out);
    }
}
