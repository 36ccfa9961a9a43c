//! The `mlp` of docs/formats.md, "Model files", written once over the op interface
//! ([`super::ops::Ops`]) for every engine: `h = in_proj(x) + temb [+ base]` with
//! `base = cond_proj(c) + label_emb[L]`; per block `u = ln(h) + t(silu(temb))`,
//! `h = h + l2(silu(l1(u)))`; `xhat_0 = out_proj(out_ln(h))`. Its backward (the input VJP of
//! guidance, and the weight gradients of training on engines that train) is the same walk in
//! reverse.

use crate::error::Result;
use crate::tensor::Weights;

use super::call::{StepTable, Workspace};
use super::config::MlpConfig;
use super::cpu_ops::{Cpu, CpuBuf, CpuIo, CpuOps};
use super::layers::{load_tensor, silu_inplace, LayerNorm, Linear, Time};
use super::ops::{Act, Bias, EmbRows, Ops, Params, Resid, Shift, Slot, StepVec, Steps, Tensor};
use super::record::{call_tensors, grad_tensors, CallTape, TimeIn};
use super::scalar::Scalar;

/// One residual block `blocks.i`.
pub struct MlpBlock<P: Params> {
    /// `blocks.i.ln`.
    pub ln: P::Norm,
    /// Projection of `silu(temb)`, a per-step table entry.
    pub t: P::Lin,
    /// `blocks.i.l1 [rH, H]`.
    pub l1: P::Lin,
    /// `blocks.i.l2 [H, rH]`.
    pub l2: P::Lin,
}

super::ops::params_struct_impls!(MlpBlock { ln, t, l1, l2 });

/// The mlp denoiser's layers on one engine (`P`: its parameter types).
pub struct Mlp<P: Params> {
    /// The sizes.
    pub cfg: MlpConfig,
    /// The time path.
    pub time: Time<P>,
    /// `in_proj [H, D]`.
    pub in_proj: P::Lin,
    /// `cond_proj [H, C]`: a global condition added to `h`.
    pub cond_proj: Option<P::Lin>,
    /// `label_emb.weight [K+1, H]`, row K the null label.
    pub label_emb: Option<P::Emb>,
    /// The residual blocks.
    pub blocks: Vec<MlpBlock<P>>,
    /// `out_ln`.
    pub out_ln: P::Norm,
    /// `out_proj [D, H]`.
    pub out_proj: P::Lin,
}

super::ops::params_struct_impls!(Mlp { cfg, time, in_proj, cond_proj, label_emb, blocks, out_ln, out_proj });

/// What a forward keeps for its backward.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Keep {
    /// Nothing (sampling).
    Nothing,
    /// What the input VJP reads: the residual stream before each LayerNorm and each
    /// pre-activation.
    InputGrad,
    /// Also each LayerNorm's output, which the weight gradients read (training).
    Weights,
}

/// The inputs of one walk: `x [rows, D]`, the global condition `[rows, C]` when the model has
/// one, and the base ([`Mlp::base`]) when the model has a condition or labels.
#[derive(Clone, Debug)]
pub struct MlpIn<'a, B> {
    /// The noisy sample.
    pub x: &'a Tensor<B>,
    /// The global condition.
    pub cond: Option<&'a Tensor<B>>,
    /// `cond_proj(c) + label_emb[L]`.
    pub base: Option<&'a Tensor<B>>,
}

impl<P: Params> Mlp<P> {
    fn sizes(&self) -> (usize, usize, usize) {
        (self.cfg.hidden, self.cfg.ratio * self.cfg.hidden, self.blocks.len())
    }

    /// The once-per-chunk part of the input, `base [rows, H] = cond_proj(c) + label_emb[L]`
    /// (the call's labels), in [`Slot::Base`]; `None` for a model with neither.
    pub fn base<O: Ops<P = P>>(
        &self,
        o: &mut O,
        rows: usize,
        cond: Option<&Tensor<O::Buf>>,
    ) -> Result<Option<Tensor<O::Buf>>> {
        if self.cond_proj.is_none() && self.label_emb.is_none() {
            return Ok(None);
        }
        let base = o.scratch(Slot::Base, rows, self.cfg.hidden, 1)?;
        let mut written = false;
        if let (Some(cp), Some(c)) = (&self.cond_proj, cond) {
            o.linear(c, cp, &base, Bias::Layer, Resid::None, Act::None);
            written = true;
        }
        if let Some(e) = &self.label_emb {
            o.emb_rows(e, EmbRows::Labels, &base, written);
        }
        Ok(Some(base))
    }

    /// The forward, `out [rows, D] = xhat_0`, at the engine's step table or with one step per
    /// row (which must keep [`Keep::Weights`]: the time path then gets gradients), keeping what
    /// `keep` says in the engine's tape slots.
    pub fn forward<O: Ops<P = P>>(
        &self,
        o: &mut O,
        time: Steps<O::RowSteps>,
        inp: &MlpIn<O::Buf>,
        out: &Tensor<O::Buf>,
        keep: Keep,
    ) -> Result<()> {
        let (hd, rh, nb) = self.sizes();
        let rows = inp.x.rows;
        let tape = keep != Keep::Nothing;
        let h = o.scratch(Slot::Stream, rows, hd, if tape { nb + 1 } else { 1 })?;
        let u = o.scratch(Slot::Normed, rows, hd, 1)?;
        let a = o.scratch(Slot::Hidden, rows, rh, 1)?;
        let z = if tape { Some(o.scratch(Slot::PreAct, rows, rh, nb)?) } else { None };
        let kept =
            if keep == Keep::Weights { Some(o.scratch(Slot::NormedKept, rows, hd, nb + 1)?) } else { None };

        // h = in_proj(x) + the step's bias (+ base); with per-row steps the bias is the row's temb
        let st = match time {
            Steps::Table => {
                let resid = inp.base.map_or(Resid::None, |b| Resid::Add(b.clone()));
                o.linear(inp.x, &self.in_proj, &h, Bias::Step(StepVec::Input), resid, Act::None);
                None
            }
            Steps::Rows(ts) => {
                let temb = self.time.rows(o, ts, rows)?;
                let st = o.scratch(Slot::TembSilu, rows, hd, 1)?;
                o.act(&temb, &st, Act::Silu);
                let with_base = match inp.base {
                    Some(b) => {
                        let tb = o.scratch(Slot::TembBase, rows, hd, 1)?;
                        o.add(&temb, b, &tb);
                        tb
                    }
                    None => temb,
                };
                o.linear(inp.x, &self.in_proj, &h, Bias::Layer, Resid::Add(with_base), Act::None);
                Some(st)
            }
        };

        for (i, blk) in self.blocks.iter().enumerate() {
            let hi = if tape { h.nth(i) } else { h.clone() };
            // u = ln(h) + t(silu(temb)): a table folds the step into the norm's shift once
            let shift = match &st {
                None => Shift::Step(StepVec::Shift(i)),
                Some(st) => {
                    let sh = o.scratch(Slot::Shift, rows, hd, 1)?;
                    o.linear(st, &blk.t, &sh, Bias::Layer, Resid::None, Act::None);
                    Shift::Rows(sh)
                }
            };
            o.layer_norm(&hi, &blk.ln, shift, &u);
            if let Some(k) = &kept {
                o.copy(&u, &k.nth(i));
            }
            match &z {
                None => o.linear(&u, &blk.l1, &a, Bias::Layer, Resid::None, Act::Silu),
                Some(z) => {
                    o.linear(&u, &blk.l1, &z.nth(i), Bias::Layer, Resid::None, Act::None);
                    o.act(&z.nth(i), &a, Act::Silu);
                }
            }
            // h += l2(a); a tape keeps the state before it
            let next = if tape {
                o.copy(&hi, &h.nth(i + 1));
                h.nth(i + 1)
            } else {
                hi
            };
            o.linear(&a, &blk.l2, &next, Bias::Layer, Resid::Accumulate, Act::None);
        }
        let hl = if tape { h.nth(nb) } else { h };
        o.layer_norm(&hl, &self.out_ln, Shift::Bias, &u);
        if let Some(k) = &kept {
            o.copy(&u, &k.nth(nb));
        }
        o.linear(&u, &self.out_proj, out, Bias::Layer, Resid::None, Act::None);
        Ok(())
    }

    /// The backward of the last [`Mlp::forward`] that kept a tape (the same `time` and inputs),
    /// for `d_out [rows, D]`: writes `dx` when given, and with `grad` (a forward that kept
    /// [`Keep::Weights`]) adds every weight gradient — the time path's only for per-row steps (a
    /// table is a constant).
    pub fn backward<O: Ops<P = P>>(
        &self,
        o: &mut O,
        time: Steps<O::RowSteps>,
        inp: &MlpIn<O::Buf>,
        d_out: &Tensor<O::Buf>,
        dx: Option<&Tensor<O::Buf>>,
        mut grad: Option<&mut Mlp<O::G>>,
    ) -> Result<()> {
        let (hd, rh, nb) = self.sizes();
        let rows = d_out.rows;
        let h = o.scratch(Slot::Stream, rows, hd, nb + 1)?;
        let z = o.scratch(Slot::PreAct, rows, rh, nb)?;
        let du = o.scratch(Slot::GradNormed, rows, hd, 1)?;
        let dh = o.scratch(Slot::GradStream, rows, hd, 1)?;
        let dz = o.scratch(Slot::GradPreAct, rows, rh, 1)?;
        let kept = match grad {
            Some(_) => Some(o.scratch(Slot::NormedKept, rows, hd, nb + 1)?),
            None => None,
        };
        let time_grads = matches!(time, Steps::Rows(_)) && grad.is_some();
        let (st, dst) = if time_grads {
            let dst = o.scratch(Slot::GradTembSilu, rows, hd, 1)?;
            o.fill(&dst, 0.0);
            (Some(o.scratch(Slot::TembSilu, rows, hd, 1)?), Some(dst))
        } else {
            (None, None)
        };

        if let (Some(g), Some(k)) = (grad.as_deref_mut(), &kept) {
            o.linear_dw(&mut g.out_proj, &k.nth(nb), d_out);
        }
        o.linear_dx(d_out, &self.out_proj, &du, None, false);
        o.layer_norm_dx(
            &h.nth(nb),
            &self.out_ln,
            &du,
            &dh,
            false,
            grad.as_deref_mut().map(|g| &mut g.out_ln),
        );
        for (i, blk) in self.blocks.iter().enumerate().rev() {
            let zi = z.nth(i);
            let mut gb = grad.as_deref_mut().map(|g| &mut g.blocks[i]);
            if let Some(g) = gb.as_deref_mut() {
                let a = o.scratch(Slot::Recomputed, rows, rh, 1)?;
                o.act(&zi, &a, Act::Silu);
                o.linear_dw(&mut g.l2, &a, &dh);
            }
            o.linear_dx(&dh, &blk.l2, &dz, Some((Act::Silu, &zi)), false);
            if let (Some(g), Some(k)) = (gb.as_deref_mut(), &kept) {
                o.linear_dw(&mut g.l1, &k.nth(i), &dz);
            }
            o.linear_dx(&dz, &blk.l1, &du, None, false);
            o.layer_norm_dx(&h.nth(i), &blk.ln, &du, &dh, true, gb.as_deref_mut().map(|g| &mut g.ln));
            if let (Some(g), Some(st), Some(dst)) = (gb, &st, &dst) {
                o.linear_dw(&mut g.t, st, &du);
                o.linear_dx(&du, &blk.t, dst, None, true);
            }
        }
        if let Some(dx) = dx {
            o.linear_dx(&dh, &self.in_proj, dx, None, false);
        }
        let Some(g) = grad else { return Ok(()) };
        o.linear_dw(&mut g.in_proj, inp.x, &dh);
        if let (Some(gc), Some(c)) = (&mut g.cond_proj, inp.cond) {
            o.linear_dw(gc, c, &dh);
        }
        if let Some(ge) = &mut g.label_emb {
            o.emb_rows_dw(ge, EmbRows::Labels, &dh);
        }
        if let Some(dst) = dst {
            // temb feeds h directly and every block through silu: dtemb = dh + dst silu'(temb)
            let temb = o.scratch(Slot::Temb, rows, hd, 1)?;
            let dt = o.scratch(Slot::GradTemb, rows, hd, 1)?;
            o.add_act_grad(&dh, &dst, &temb, Act::Silu, &dt);
            self.time.rows_backward(o, &dt, &mut g.time)?;
        }
        Ok(())
    }
}

impl<F: Scalar> Mlp<Cpu<F>> {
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
            time: Time::load(w, cfg.time_dim, h)?,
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

    /// `temb`, every `blocks.i.t(silu(temb))`, and the biases they fold into: the input's
    /// `in_proj.bias + temb` ([`StepVec::Input`]) and each block's `ln.bias + t(silu(temb))`
    /// ([`StepVec::Shift`]).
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
        let h_bias: Vec<F> = self.in_proj.bias.iter().zip(&temb).map(|(&b, &e)| b + e).collect();
        StepTable { t, temb, block_t, h_bias, block_shift }
    }
}

/// What the CPU engine keeps of a recorded mlp call besides its slots (which hold the tape):
/// the inputs the backward reads again.
pub(crate) type MlpTape<F> = CallTape<F>;

impl<F: Scalar> Mlp<Cpu<F>> {
    /// The CPU engine's walk: `out [rows, D] = xhat_0` with the working buffers in `ws`. With a
    /// tape, also keeps what [`Mlp::run_backward`] reads (the arithmetic is the same either way).
    /// Per-row steps (training) need a tape, which then holds the time path.
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn run(
        &self,
        x: &[F],
        rows: usize,
        time: TimeIn<F>,
        cond: Option<&[F]>,
        labels: Option<&[u32]>,
        ws: &mut Workspace<F>,
        tape: Option<&mut MlpTape<F>>,
        out: &mut [F],
    ) {
        let d = self.cfg.dim;
        let keep = match (&tape, time) {
            (None, TimeIn::Table(_)) => Keep::Nothing,
            (None, TimeIn::Rows(_)) => panic!("per-row steps are recorded"),
            (Some(_), TimeIn::Table(_)) => Keep::InputGrad,
            (Some(_), TimeIn::Rows(_)) => Keep::Weights,
        };
        if let Some(tp) = tape {
            tp.keep(&x[..rows * d], rows, time, cond.unwrap_or(&[]), labels);
        }
        let (table, steps) = match time {
            TimeIn::Table(t) => (Some(t), Steps::Table),
            TimeIn::Rows(ts) => (None, Steps::Rows(ts)),
        };
        let io = CpuIo {
            x: &x[..rows * d],
            cond: cond.unwrap_or(&[]),
            out: Some(&mut out[..rows * d]),
            ..Default::default()
        };
        let mut o = CpuOps::new(&mut ws.slots, io, table, labels, self.cfg.labels.unwrap_or(0));
        let (xt, ct) = call_tensors(rows, d, self.cfg.cond_dim.filter(|_| cond.is_some()));
        let base = self.base(&mut o, rows, ct.as_ref()).expect("the CPU's scratch does not fail");
        let inp = MlpIn { x: &xt, cond: ct.as_ref(), base: base.as_ref() };
        self.forward(&mut o, steps, &inp, &Tensor::new(CpuBuf::Out, rows, d), keep)
            .expect("the CPU's scratch does not fail");
    }

    /// Backward of the last recorded [`Mlp::run`] for `d_out [rows, D]`: writes `d_x [rows, D]`
    /// when given, and with `grad` adds every weight gradient (the time path's only for per-row
    /// steps; a shared table is a constant).
    pub(crate) fn run_backward(
        &self,
        tp: &MlpTape<F>,
        ws: &mut Workspace<F>,
        d_out: &[F],
        grad: Option<&mut Mlp<Cpu<F>>>,
        d_x: Option<&mut [F]>,
    ) {
        let (rows, d) = (tp.rows, self.cfg.dim);
        let io = tp.backward_io(d, d_out, d_x);
        let has_dx = io.dx.is_some();
        let mut o = CpuOps::new(&mut ws.slots, io, None, tp.labels(), self.cfg.labels.unwrap_or(0));
        let (xt, ct) = call_tensors(rows, d, self.cfg.cond_dim.filter(|_| !tp.cond.is_empty()));
        let inp = MlpIn { x: &xt, cond: ct.as_ref(), base: None };
        let (dot, dx) = grad_tensors(rows, d, has_dx);
        self.backward(&mut o, tp.steps(), &inp, &dot, dx.as_ref(), grad)
            .expect("the CPU's scratch does not fail");
    }
}
