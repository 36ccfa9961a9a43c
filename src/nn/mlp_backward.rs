//! The mlp denoiser's backward (`mlp` of docs/formats.md, "Model files"; the VJP and weight gradients of
//! docs/architecture.md, "Engines") of a forward recorded by [`Mlp::run`]. The time path was either a shared
//! step table (guidance: constant, no gradient) or one step per row (training: `time.l1`, `time.l2` and every
//! `blocks.i.t` get gradients).

use super::backward::{silu_backward, silu_grad};
use super::layers::{scratch, silu_inplace};
use super::mlp::{Mlp, MlpTape};
use super::scalar::Scalar;

/// The mlp backward's scratch, kept on the tape so that it grows once.
#[derive(Clone, Debug, Default)]
pub(crate) struct MlpScratch<F> {
    a: Vec<F>,
    dh: Vec<F>,
    du: Vec<F>,
    dz: Vec<F>,
    dst: Vec<F>,
}

impl<F: Scalar> Mlp<F> {
    /// Backward of the last recorded [`Mlp::run`] for `d_out [rows, D]`: writes `d_x [rows, D]`
    /// when given, and with `grad` adds every weight gradient (the time path's only for per-row
    /// steps; a shared table is a constant).
    pub(crate) fn backward(
        &self,
        tp: &mut MlpTape<F>,
        d_out: &[F],
        mut grad: Option<&mut Mlp<F>>,
        d_x: Option<&mut [F]>,
    ) {
        let (hd, rh, nb) = (self.cfg.hidden, self.cfg.ratio * self.cfg.hidden, self.blocks.len());
        let rows = tp.rows;
        let n = rows * hd;
        let per_row = tp.per_row;
        let MlpTape {
            x,
            cond,
            labels,
            time: tt,
            st,
            hs,
            us,
            zs,
            nout,
            scratch: MlpScratch { a, dh, du, dz, dst },
            ..
        } = tp;
        let du = scratch(du, n);
        if let Some(g) = grad.as_deref_mut() {
            g.out_proj.accumulate_grad(nout, d_out, rows);
        }
        self.out_proj.backward_input(d_out, rows, du, false);
        let dh = scratch(dh, n);
        dh.fill(F::zero());
        self.out_ln.backward(&hs[nb * n..], rows, du, dh, grad.as_deref_mut().map(|g| &mut g.out_ln));
        let time_grads = per_row && grad.is_some();
        let dst = scratch(dst, n);
        dst.fill(F::zero());
        let a = scratch(a, rows * rh);
        let dz = scratch(dz, rows * rh);
        for (i, blk) in self.blocks.iter().enumerate().rev() {
            let z = &zs[i * rows * rh..(i + 1) * rows * rh];
            let (u, hi) = (&us[i * n..(i + 1) * n], &hs[i * n..(i + 1) * n]);
            let mut gb = grad.as_deref_mut().map(|g| &mut g.blocks[i]);
            if let Some(g) = gb.as_deref_mut() {
                a.copy_from_slice(z);
                silu_inplace(a);
                g.l2.accumulate_grad(a, dh, rows);
            }
            blk.l2.backward_input(dh, rows, dz, false);
            silu_backward(z, dz);
            if let Some(g) = gb.as_deref_mut() {
                g.l1.accumulate_grad(u, dz, rows);
            }
            blk.l1.backward_input(dz, rows, du, false);
            blk.ln.backward(hi, rows, du, dh, gb.as_deref_mut().map(|g| &mut g.ln));
            if let (true, Some(g)) = (time_grads, gb) {
                g.t.accumulate_grad(&st[..n], du, rows);
                blk.t.backward_input(du, rows, dst, true);
            }
        }
        if let Some(dx) = d_x {
            self.in_proj.backward_input(dh, rows, dx, false);
        }
        let Some(g) = grad else { return };
        g.in_proj.accumulate_grad(x, dh, rows);
        if let (Some(gc), false) = (&mut g.cond_proj, cond.is_empty()) {
            gc.accumulate_grad(cond, dh, rows);
        }
        if let Some(ge) = &mut g.label_emb {
            for (dr, &l) in dh.chunks_exact(hd).zip(labels.iter()) {
                for (v, &d) in ge[l * hd..(l + 1) * hd].iter_mut().zip(dr) {
                    *v = *v + d;
                }
            }
        }
        if per_row {
            // temb feeds h directly and every block through silu: dtemb = dh + dst silu'(temb)
            let dt = du;
            for ((o, &a), (&b, &te)) in dt.iter_mut().zip(dh.iter()).zip(dst.iter().zip(&tt.temb)) {
                *o = a + b * silu_grad(te);
            }
            self.time.backward_rows(tt, dt, &mut g.time);
        }
    }
}
