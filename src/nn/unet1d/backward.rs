//! The unet1d's backward: the forward's walk in reverse over the activations it kept, each
//! op adding into its input's gradient (the stream's gradients start at zero), with the weight
//! gradients where the engine takes them.

use crate::error::Result;

use super::super::ops::{Act, EmbRows, Ops, Params, Slot, StepVec, Steps, Tensor};
use super::{grad_of, Bufs, Place, Places, ResActs, ResBlock, Step, TimeGrad, Unet1d, UnetIn};
use super::{DOWN, FORWARD_SLOTS, K1, K5, RESNET_GROUPS, UP};

impl<P: Params> Unet1d<P> {
    /// The backward of the last [`Unet1d::forward`] (the same `time` and inputs) for `d_out
    /// [rows, D]`: writes `dx` when given, and with `grad` adds every weight gradient (the time
    /// MLP's only for per-row steps: a table is a constant).
    pub fn backward<O: Ops<P = P>>(
        &self,
        o: &mut O,
        time: Steps<O::RowSteps>,
        inp: &UnetIn<O::Buf>,
        d_out: &Tensor<O::Buf>,
        dx: Option<&Tensor<O::Buf>>,
        mut grad: Option<&mut Unet1d<O::G>>,
    ) -> Result<()> {
        let cfg = &self.cfg;
        let (rows, c0, hz) = (d_out.rows, cfg.c0(), cfg.horizon);
        let per_row = matches!(time, Steps::Rows(_));
        let lay = Places::new(self, rows, per_row, self.has_base());
        let b = Bufs::get(o, &lay.used, &FORWARD_SLOTS)?;
        // the gradients of the stream, zeroed (every op adds into its input's)
        let mut used = [0; Slot::COUNT];
        for s in [Slot::UnetStreamA, Slot::UnetStreamB, Slot::UnetCat] {
            used[grad_of(&Tensor::new(s, 0, 0)).buf.index()] = lay.used[s.index()];
        }
        let (mut widest, mut widest_tp) = (c0 * hz, 0);
        for st in &lay.steps {
            if let Step::Res { acts, .. } = st {
                widest = widest.max(acts.c1.cols);
                widest_tp = widest_tp.max(acts.tp.cols);
            }
        }
        let trows = lay.mt.rows;
        for (s, n) in [
            (Slot::UnetGradNorm, rows * widest),
            (Slot::UnetGradConv, rows * widest),
            (Slot::UnetGradMid, rows * widest),
            (Slot::UnetGradTproj, trows * widest_tp),
            (Slot::UnetGradTembMish, trows * c0),
            (Slot::UnetGradTemb, trows * c0),
            (Slot::UnetGradTimeS, if per_row { rows * 4 * c0 } else { 0 }),
        ] {
            used[s.index()] = n;
        }
        let gb = Bufs::get(
            o,
            &used,
            &[
                Slot::UnetGradA,
                Slot::UnetGradB,
                Slot::UnetGradCat,
                Slot::UnetGradNorm,
                Slot::UnetGradConv,
                Slot::UnetGradMid,
                Slot::UnetGradTproj,
                Slot::UnetGradTembMish,
                Slot::UnetGradTemb,
                Slot::UnetGradTimeS,
            ],
        )?;
        for s in [Slot::UnetGradA, Slot::UnetGradB, Slot::UnetGradCat] {
            if used[s.index()] > 0 {
                o.fill(&gb.at(&Tensor::new(s, 1, used[s.index()])), 0.0);
            }
        }
        let scratch = |s: Slot, rows: usize, cols: usize| gb.at(&Tensor::new(s, rows, cols));
        let time_grads = grad.is_some();
        let (mt, dmt) = (b.at(&lay.mt), scratch(Slot::UnetGradTembMish, trows, c0));
        if time_grads {
            o.fill(&dmt, 0.0);
        }

        // the output block
        let dy = gb.at(&grad_of(&lay.y));
        o.transpose(d_out, &dy, hz, cfg.channels);
        let (c1, g, m) = (b.at(&lay.c1), b.at(&lay.g), b.at(&lay.m));
        let (dm, dg, dc) = (
            scratch(Slot::UnetGradMid, rows, c0 * hz),
            scratch(Slot::UnetGradNorm, rows, c0 * hz),
            scratch(Slot::UnetGradConv, rows, c0 * hz),
        );
        if let Some(gr) = grad.as_deref_mut() {
            o.conv_dw(&mut gr.out_conv2, &m, K1, &dy);
        }
        o.conv_dx(&dy, &self.out_conv2, K1, &dm, false);
        o.act_dx(&g, &dm, &dg, Act::Mish, false);
        o.group_norm_dx(
            &c1,
            &self.out_norm,
            c0,
            cfg.norm_num_groups,
            &dg,
            &dc,
            false,
            grad.as_deref_mut().map(|g| &mut g.out_norm),
        );
        let h = b.at(&lay.h);
        if let Some(gr) = grad.as_deref_mut() {
            o.conv_dw(&mut gr.out_conv1, &h, K5, &dc);
        }
        o.conv_dx(&dc, &self.out_conv1, K5, &gb.at(&grad_of(&lay.h)), true);

        for st in lay.steps.iter().rev() {
            match st {
                Step::Res { k, inp, out, acts } => {
                    let gk = grad.as_deref_mut().map(|g| &mut g.resnets[*k]);
                    let tm = time_grads.then_some((&mt, &dmt));
                    self.res_backward(o, &b, &gb, *k, inp, out, acts, tm, gk);
                }
                Step::Down { l, inp, out } => {
                    let dout = gb.at(&grad_of(out));
                    if let Some(gr) = grad.as_deref_mut() {
                        o.conv_dw(&mut gr.downsample[*l], &b.at(inp), DOWN, &dout);
                    }
                    o.conv_dx(&dout, &self.downsample[*l], DOWN, &gb.at(&grad_of(inp)), true);
                }
                Step::Cat { a, b: s, out } => {
                    o.cat_dx(&gb.at(&grad_of(out)), &gb.at(&grad_of(a)), &gb.at(&grad_of(s)))
                }
                Step::Up { j, inp, out } => {
                    let dout = gb.at(&grad_of(out));
                    if let Some(gr) = grad.as_deref_mut() {
                        o.conv_dw(&mut gr.upsample[*j], &b.at(inp), UP, &dout);
                    }
                    o.conv_dx(&dout, &self.upsample[*j], UP, &gb.at(&grad_of(inp)), true);
                }
            }
        }
        if let Some(dx) = dx {
            o.transpose(&gb.at(&grad_of(&lay.x)), dx, cfg.channels, hz);
        }
        let Some(g) = grad else { return Ok(()) };

        // the time vector: mt = mish(temb [+ base])
        let tvec = match (&lay.tb, &lay.time_rows) {
            (Some(tb), _) => b.at(tb),
            (None, Some([_, _, _, t])) => b.at(t),
            (None, None) => o.step_tensor(StepVec::Temb, c0),
        };
        let dt = scratch(Slot::UnetGradTemb, trows, c0);
        o.act_dx(&tvec, &dmt, &dt, Act::Mish, false);
        if let (Some(gc), Some(c)) = (&mut g.cond_proj, inp.cond) {
            o.linear_dw(gc, c, &dt);
        }
        if let Some(ge) = &mut g.label_emb {
            o.emb_rows_dw(ge, EmbRows::Labels, &dt);
        }
        if let (Steps::Rows(_), Some([e, z1, s1, _])) = (time, &lay.time_rows) {
            let ds1 = scratch(Slot::UnetGradTimeS, rows, 4 * c0);
            o.linear_dw(&mut g.time.l2, &b.at(s1), &dt);
            o.linear_dx(&dt, &self.time.l2, &ds1, Some((Act::Mish, &b.at(z1))), false);
            o.linear_dw(&mut g.time.l1, &b.at(e), &ds1);
        }
        Ok(())
    }

    /// A residual block's backward: adds its input's gradient, and with `time = (mt, dmt)` the
    /// gradient of the time vector's Mish `mt` into `dmt` (and with `grad` the block's weight
    /// gradients).
    #[allow(clippy::too_many_arguments)]
    fn res_backward<O: Ops<P = P>>(
        &self,
        o: &mut O,
        b: &Bufs<O::Buf>,
        gb: &Bufs<O::Buf>,
        k: usize,
        inp: &Place,
        out: &Place,
        a: &ResActs,
        time: TimeGrad<O::Buf>,
        mut grad: Option<&mut ResBlock<O::G>>,
    ) {
        let p = &self.resnets[k];
        let ch = p.channels();
        let (x, dx, dy) = (b.at(inp), gb.at(&grad_of(inp)), gb.at(&grad_of(out)));
        let (c1, g1, u, c2, g2) = (b.at(&a.c1), b.at(&a.g1), b.at(&a.u), b.at(&a.c2), b.at(&a.g2));
        let (rows, cols) = (c1.rows, c1.cols);
        let scratch = |s: Slot| gb.at(&Tensor::new(s, rows, cols));
        let (dg, dc, du) =
            (scratch(Slot::UnetGradNorm), scratch(Slot::UnetGradConv), scratch(Slot::UnetGradMid));
        // out = mish(g2) + residual(h)
        match &p.residual {
            Some(r) => {
                if let Some(g) = grad.as_deref_mut() {
                    o.conv_dw(g.residual.as_mut().expect("the same layers"), &x, K1, &dy);
                }
                o.conv_dx(&dy, r, K1, &dx, true);
            }
            None => o.act_dx(&dy, &dy, &dx, Act::None, true),
        }
        o.act_dx(&g2, &dy, &dg, Act::Mish, false);
        o.group_norm_dx(
            &c2,
            &p.norm_out,
            ch,
            RESNET_GROUPS,
            &dg,
            &dc,
            false,
            grad.as_deref_mut().map(|g| &mut g.norm_out),
        );
        if let Some(g) = grad.as_deref_mut() {
            o.conv_dw(&mut g.conv_out, &u, K5, &dc);
        }
        o.conv_dx(&dc, &p.conv_out, K5, &du, false);
        // u = mish(g1) + tp[:, None]
        if let Some((mt, dmt)) = time {
            let tp = b.at(&a.tp);
            let dtp = gb.at(&Tensor::new(Slot::UnetGradTproj, tp.rows, tp.cols));
            o.fill(&dtp, 0.0);
            o.add_channels_dv(&du, &dtp);
            if let Some(g) = grad.as_deref_mut() {
                o.linear_dw(&mut g.time_emb, mt, &dtp);
            }
            o.linear_dx(&dtp, &p.time_emb, dmt, None, true);
        }
        o.act_dx(&g1, &du, &dg, Act::Mish, false);
        o.group_norm_dx(
            &c1,
            &p.norm_in,
            ch,
            RESNET_GROUPS,
            &dg,
            &dc,
            false,
            grad.as_deref_mut().map(|g| &mut g.norm_in),
        );
        if let Some(g) = grad {
            o.conv_dw(&mut g.conv_in, &x, K5, &dc);
        }
        o.conv_dx(&dc, &p.conv_in, K5, &dx, true);
    }
}
