//! The mlp denoiser's recorded forward and its backward (SPEC §2 `mlp`, SPEC §3 VJP and weight
//! gradients). The time path is either a shared [`StepTable`] (guidance: constant, no gradient)
//! or one step per row (training: `time.l1`, `time.l2` and every `blocks.i.t` get gradients).

use super::backward::{silu_backward, silu_grad, TimeTape};
use super::denoiser::StepTable;
use super::layers::{scratch, silu_inplace};
use super::mlp::Mlp;
use super::scalar::Scalar;

/// The step of a recorded forward: one table for every row, or one step per row.
#[derive(Clone, Copy, Debug)]
pub(crate) enum TimeIn<'a, F> {
    Table(&'a StepTable<F>),
    Rows(&'a [usize]),
}

/// What the mlp's recorded forward keeps, plus backward scratch; grows to the largest call.
#[derive(Clone, Debug, Default)]
pub(crate) struct MlpTape<F> {
    pub rows: usize,
    /// One step per row (the time path was recorded and gets gradients).
    pub per_row: bool,
    x: Vec<F>,
    cond: Vec<F>,
    /// Label row of each row (the null label K where none was given), empty without labels.
    labels: Vec<usize>,
    time: TimeTape<F>,
    /// `silu(temb) [rows, H]` (per-row steps).
    st: Vec<F>,
    /// `h` entering block i, and entering `out_ln` last: `[B+1, rows, H]`.
    hs: Vec<F>,
    /// `u = ln(h) + t(silu(temb))` of block i: `[B, rows, H]`.
    us: Vec<F>,
    /// `l1(u)` of block i before silu: `[B, rows, rH]`.
    zs: Vec<F>,
    /// `out_ln(h) [rows, H]`.
    nout: Vec<F>,
    shift: Vec<F>,
    a: Vec<F>,
    dh: Vec<F>,
    du: Vec<F>,
    dz: Vec<F>,
    dst: Vec<F>,
}

fn keep<F: Copy>(dst: &mut Vec<F>, src: &[F]) {
    dst.clear();
    dst.extend_from_slice(src);
}

impl<F: Scalar> Mlp<F> {
    /// `out [rows, D] = xhat_0`, recorded into `tp`. With a table it computes exactly the bits of
    /// [`Mlp::forward`].
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn forward_record(
        &self,
        x: &[F],
        rows: usize,
        time: TimeIn<F>,
        cond: Option<&[F]>,
        labels: Option<&[u32]>,
        tp: &mut MlpTape<F>,
        out: &mut [F],
    ) {
        let (hd, rh, nb, d) =
            (self.cfg.hidden, self.cfg.ratio * self.cfg.hidden, self.blocks.len(), self.cfg.dim);
        let n = rows * hd;
        tp.rows = rows;
        tp.per_row = matches!(time, TimeIn::Rows(_));
        keep(&mut tp.x, &x[..rows * d]);
        keep(&mut tp.cond, cond.unwrap_or(&[]));
        tp.labels.clear();
        if let Some(k) = self.cfg.labels {
            tp.labels.extend((0..rows).map(|r| labels.map_or(k, |l| l[r] as usize)));
        }
        let MlpTape { time: tt, st, hs, us, zs, nout, shift, a, labels, .. } = tp;
        let hs = scratch(hs, (nb + 1) * n);
        let us = scratch(us, nb * n);
        let zs = scratch(zs, nb * rows * rh);
        let a = scratch(a, rows * rh);

        let h0 = &mut hs[..n];
        match time {
            TimeIn::Table(tb) => {
                for hr in h0.chunks_exact_mut(hd) {
                    hr.copy_from_slice(&tb.h_bias);
                }
            }
            TimeIn::Rows(ts) => {
                self.time.forward_rows(ts, tt);
                for (hr, te) in h0.chunks_exact_mut(hd).zip(tt.temb.chunks_exact(hd)) {
                    for ((v, &b), &e) in hr.iter_mut().zip(&self.in_proj.bias).zip(te) {
                        *v = b + e;
                    }
                    if let Some(cp) = &self.cond_proj {
                        for (v, &b) in hr.iter_mut().zip(&cp.bias) {
                            *v = *v + b;
                        }
                    }
                }
                let st = scratch(st, n);
                st.copy_from_slice(&tt.temb[..n]);
                silu_inplace(st);
            }
        }
        if let Some(emb) = &self.label_emb {
            for (hr, &l) in h0.chunks_exact_mut(hd).zip(labels.iter()) {
                for (v, &e) in hr.iter_mut().zip(&emb[l * hd..(l + 1) * hd]) {
                    *v = *v + e;
                }
            }
        }
        self.in_proj.accumulate(x, rows, h0);
        if let (Some(cp), Some(c)) = (&self.cond_proj, cond) {
            cp.accumulate(c, rows, h0);
        }

        for (i, blk) in self.blocks.iter().enumerate() {
            let (done, rest) = hs.split_at_mut((i + 1) * n);
            let (hi, hn) = (&done[i * n..], &mut rest[..n]);
            let u = &mut us[i * n..(i + 1) * n];
            let shifts: &[F] = match time {
                TimeIn::Table(tb) => &tb.block_shift[i],
                TimeIn::Rows(_) => {
                    let sh = scratch(shift, n);
                    blk.t.forward(&st[..n], rows, sh);
                    for sr in sh.chunks_exact_mut(hd) {
                        for (v, &b) in sr.iter_mut().zip(&blk.ln.bias) {
                            *v = b + *v;
                        }
                    }
                    sh
                }
            };
            let per_row = matches!(time, TimeIn::Rows(_));
            for (r, ((hr, ur), hnr)) in
                hi.chunks_exact(hd).zip(u.chunks_exact_mut(hd)).zip(hn.chunks_exact_mut(hd)).enumerate()
            {
                let sr = if per_row { &shifts[r * hd..(r + 1) * hd] } else { shifts };
                blk.ln.normalize_row(hr, sr, ur);
                for ((o, &v), &b) in hnr.iter_mut().zip(hr).zip(&blk.l2.bias) {
                    *o = v + b;
                }
            }
            let z = &mut zs[i * rows * rh..(i + 1) * rows * rh];
            blk.l1.forward(u, rows, z);
            a.copy_from_slice(z);
            silu_inplace(a);
            blk.l2.accumulate(a, rows, hn);
        }
        let nout = scratch(nout, n);
        self.out_ln.forward(&hs[nb * n..], rows, nout);
        self.out_proj.forward(nout, rows, out);
    }

    /// Backward of the last [`Mlp::forward_record`] for `d_out [rows, D]`: writes `d_x [rows, D]`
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
        let MlpTape { x, cond, labels, time: tt, st, hs, us, zs, nout, a, dh, du, dz, dst, .. } = tp;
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
