//! The CPU engine's implementation of the op interface ([`Ops`]): each op runs at once on
//! slices with the layers' own kernels (`Linear`'s GEMMs through matrixmultiply, LayerNorm's
//! eight-lane reductions, the activations), generic over f32 and f64, so a walk over
//! [`CpuOps`] computes exactly what those kernels compute.

use crate::error::Result;

use super::attention::{attend_cached, attend_cached_backward};
use super::kernels;
use super::layers::Conv1d;
pub use super::layers::Cpu;
use super::layers::{time_embedding, LayerNorm, Linear};
use super::ops::{
    Act, Attend, Bias, ConvOp, EmbRows, Keys, KvGrads, Ops, Resid, RowMap, Shift, Slot, StepVec, Tensor,
};
use super::scalar::Scalar;

mod io;

use io::{act_grad, act_inplace, channel_vec, conv_shape, norm_shape};
pub use io::{CpuBuf, CpuIo, CpuOps};

impl<'a, F: Scalar> Ops for CpuOps<'a, F> {
    type Buf = CpuBuf;
    type P = Cpu<F>;
    type G = Cpu<F>;
    type RowSteps = [usize];

    fn scratch(&mut self, slot: Slot, rows: usize, cols: usize, len: usize) -> Result<Tensor<CpuBuf>> {
        let v = &mut self.slots.bufs[slot.index()];
        let n = rows * cols * len;
        if v.len() < n {
            v.resize(n, F::zero());
        }
        Ok(Tensor::new(CpuBuf::Slot(slot), rows, cols))
    }

    fn linear(
        &mut self,
        x: &Tensor<CpuBuf>,
        l: &Linear<F>,
        out: &Tensor<CpuBuf>,
        bias: Bias,
        resid: Resid<CpuBuf>,
        act: Act,
    ) {
        assert!(x.cols == l.inp && out.cols == l.out && x.rows == out.rows, "linear: shapes");
        let b: Option<&[F]> = match bias {
            Bias::None => None,
            Bias::Layer => Some(&l.bias),
            Bias::Step(v) => Some(self.step(v)),
        };
        self.with_out(out, |s, o| {
            match (&resid, b) {
                (Resid::None, Some(b)) => o.chunks_exact_mut(l.out).for_each(|r| r.copy_from_slice(b)),
                (Resid::None, None) => o.fill(F::zero()),
                (Resid::Accumulate, Some(b)) => {
                    for r in o.chunks_exact_mut(l.out) {
                        r.iter_mut().zip(b).for_each(|(v, &b)| *v = *v + b);
                    }
                }
                (Resid::Accumulate, None) => {}
                (Resid::Add(t), b) => {
                    assert!(t.rows == out.rows && t.cols == out.cols, "linear: residual shape");
                    for (orow, rrow) in o.chunks_exact_mut(l.out).zip(s.read(t).chunks_exact(l.out)) {
                        match b {
                            Some(b) => {
                                for ((v, &b), &r) in orow.iter_mut().zip(b).zip(rrow) {
                                    *v = b + r;
                                }
                            }
                            None => orow.copy_from_slice(rrow),
                        }
                    }
                }
            }
            l.accumulate(s.read(x), x.rows, o);
            act_inplace(o, act);
        })
    }

    fn layer_norm(
        &mut self,
        x: &Tensor<CpuBuf>,
        n: &LayerNorm<F>,
        shift: Shift<CpuBuf>,
        out: &Tensor<CpuBuf>,
    ) {
        let d = n.weight.len();
        assert!(x.cols == d && out.cols == d && x.rows == out.rows, "layer_norm: shapes");
        let mut row = std::mem::take(&mut self.slots.row);
        let fixed: Option<&[F]> = match &shift {
            Shift::Bias => Some(&n.bias),
            Shift::Step(v) => Some(self.step(*v)),
            Shift::Rows(_) => None,
        };
        self.with_out(out, |s, o| {
            let rows = match &shift {
                Shift::Rows(t) => Some(s.read(t)),
                _ => None,
            };
            for (r, (xr, yr)) in s.read(x).chunks_exact(d).zip(o.chunks_exact_mut(d)).enumerate() {
                match (fixed, rows) {
                    (Some(sh), _) => n.normalize_row(xr, sh, yr),
                    (None, Some(t)) => {
                        row.clear();
                        row.extend(n.bias.iter().zip(&t[r * d..(r + 1) * d]).map(|(&b, &v)| b + v));
                        n.normalize_row(xr, &row, yr)
                    }
                    (None, None) => unreachable!(),
                }
            }
        });
        self.slots.row = row;
    }

    fn act(&mut self, z: &Tensor<CpuBuf>, out: &Tensor<CpuBuf>, act: Act) {
        assert_eq!(z.len(), out.len(), "act: shapes");
        if z == out {
            return self.with_out(out, |_, o| act_inplace(o, act));
        }
        self.with_out(out, |s, o| {
            o.copy_from_slice(s.read(z));
            act_inplace(o, act);
        })
    }

    fn fill(&mut self, t: &Tensor<CpuBuf>, value: f32) {
        let v = F::from_f64(value as f64);
        self.with_out(t, |_, o| o.fill(v))
    }

    fn copy(&mut self, src: &Tensor<CpuBuf>, dst: &Tensor<CpuBuf>) {
        assert_eq!(src.len(), dst.len(), "copy: shapes");
        if let (CpuBuf::Slot(s), true) = (src.buf, src.buf == dst.buf) {
            let v = &mut self.slots.bufs[s.index()];
            return v.copy_within(src.off..src.off + src.len(), dst.off);
        }
        self.with_out(dst, |s, o| o.copy_from_slice(s.read(src)))
    }

    fn add(&mut self, a: &Tensor<CpuBuf>, b: &Tensor<CpuBuf>, out: &Tensor<CpuBuf>) {
        assert!(a.len() == out.len() && b.len() == out.len(), "add: shapes");
        self.with_out(out, |s, o| {
            for ((v, &x), &y) in o.iter_mut().zip(s.read(a)).zip(s.read(b)) {
                *v = x + y;
            }
        })
    }

    fn emb_rows(&mut self, emb: &Vec<F>, rows: EmbRows, out: &Tensor<CpuBuf>, accumulate: bool) {
        let h = out.cols;
        self.with_out(out, |s, o| {
            for (r, orow) in o.chunks_exact_mut(h).enumerate() {
                let l = s.emb_row(rows, r);
                let e = &emb[l * h..(l + 1) * h];
                if accumulate {
                    orow.iter_mut().zip(e).for_each(|(v, &e)| *v = *v + e);
                } else {
                    orow.copy_from_slice(e);
                }
            }
        })
    }

    fn step_rows(&mut self, v: StepVec, out: &Tensor<CpuBuf>) {
        let sv = self.step(v);
        assert_eq!(sv.len(), out.cols, "step_rows: shapes");
        self.with_out(out, |_, o| o.chunks_exact_mut(sv.len()).for_each(|r| r.copy_from_slice(sv)))
    }

    fn scatter_rows(&mut self, src: &Tensor<CpuBuf>, map: RowMap, dst: &Tensor<CpuBuf>) {
        let w = src.cols;
        assert!(dst.cols == w && src.buf != dst.buf, "scatter_rows: shapes");
        assert_eq!(src.rows / map.n * map.stride, dst.rows, "scatter_rows: rows");
        self.with_out(dst, |s, o| {
            for (i, r) in s.read(src).chunks_exact(w).enumerate() {
                let d = (i / map.n) * map.stride + map.off + i % map.n;
                o[d * w..(d + 1) * w].copy_from_slice(r);
            }
        })
    }

    fn gather_rows(&mut self, src: &Tensor<CpuBuf>, map: RowMap, dst: &Tensor<CpuBuf>) {
        let w = src.cols;
        assert!(dst.cols == w && src.buf != dst.buf, "gather_rows: shapes");
        assert_eq!(dst.rows / map.n * map.stride, src.rows, "gather_rows: rows");
        self.with_out(dst, |s, o| {
            let x = s.read(src);
            for (i, r) in o.chunks_exact_mut(w).enumerate() {
                let d = (i / map.n) * map.stride + map.off + i % map.n;
                r.copy_from_slice(&x[d * w..(d + 1) * w]);
            }
        })
    }

    fn attention(&mut self, a: &Attend<CpuBuf>, out: &Tensor<CpuBuf>, record: Option<usize>) {
        assert!(out.rows == a.q.rows && out.cols == a.q.cols, "attention: output shape");
        let mut sc = std::mem::take(&mut self.slots.attn);
        let mut rec = record.map(|i| self.take_record(i));
        self.with_out(out, |s, o| match a.keys {
            Keys::Seq { .. } => s.seqs(a).forward(&mut sc, o, rec.as_mut()),
            Keys::Scene(i) => {
                attend_cached(s.read(a.q), a.q.rows, &s.io.kv[*i], a.heads, &mut sc, o, rec.as_mut())
            }
        });
        self.slots.attn = sc;
        if let (Some(i), Some(r)) = (record, rec) {
            self.slots.records[i] = r;
        }
    }

    fn attention_dx(
        &mut self,
        a: &Attend<CpuBuf>,
        d_out: &Tensor<CpuBuf>,
        dq: &Tensor<CpuBuf>,
        dkv: Option<KvGrads<CpuBuf>>,
        record: usize,
    ) {
        assert!(
            dq.rows == a.q.rows && dq.cols == a.q.cols && d_out.len() == dq.len(),
            "attention_dx: shapes"
        );
        let mut sc = std::mem::take(&mut self.slots.attn);
        let probs = std::mem::take(&mut self.slots.records[record]);
        let mut gq = self.take(dq);
        let rq = dq.off..dq.off + dq.len();
        match (a.keys, dkv) {
            (Keys::Seq { k, .. }, Some(KvGrads { dk, dv })) => {
                assert!(dk.len() == k.len() && dv.len() == k.len(), "attention_dx: key shapes");
                assert!(
                    dq.buf != dk.buf && dq.buf != dv.buf && dk.buf != dv.buf,
                    "attention_dx: distinct outputs"
                );
                let (mut gk, mut gv) = (self.take(dk), self.take(dv));
                let (rk, rv) = (dk.off..dk.off + dk.len(), dv.off..dv.off + dv.len());
                self.seqs(a).backward(
                    &probs,
                    self.read(d_out),
                    &mut sc,
                    &mut gq[rq],
                    &mut gk[rk],
                    &mut gv[rv],
                );
                self.put(dk, gk);
                self.put(dv, gv);
            }
            (Keys::Scene(i), None) => attend_cached_backward(
                &self.io.kv[*i],
                a.heads,
                &probs,
                self.read(d_out),
                &mut sc,
                &mut gq[rq],
            ),
            _ => panic!("attention_dx: a sequence's keys get gradients, a scene's do not"),
        }
        self.put(dq, gq);
        self.slots.records[record] = probs;
        self.slots.attn = sc;
    }

    fn sinusoid(&mut self, steps: &[usize], out: &Tensor<CpuBuf>) {
        assert_eq!(steps.len(), out.rows, "sinusoid: one step per row");
        self.with_out(out, |_, o| {
            for (row, &t) in o.chunks_exact_mut(out.cols).zip(steps) {
                time_embedding(t, row);
            }
        })
    }

    fn linear_dx(
        &mut self,
        dy: &Tensor<CpuBuf>,
        l: &Linear<F>,
        dx: &Tensor<CpuBuf>,
        act_grad_at: Option<(Act, &Tensor<CpuBuf>)>,
        accumulate: bool,
    ) {
        assert!(dy.cols == l.out && dx.cols == l.inp && dy.rows == dx.rows, "linear_dx: shapes");
        assert!(!(accumulate && act_grad_at.is_some()), "linear_dx: an activation's derivative writes");
        self.with_out(dx, |s, o| {
            l.backward_input(s.read(dy), dy.rows, o, accumulate);
            if let Some((act, z)) = act_grad_at {
                for (v, &zv) in o.iter_mut().zip(s.read(z)) {
                    *v = *v * act_grad(zv, act);
                }
            }
        })
    }

    fn linear_dw(&mut self, g: &mut Linear<F>, x: &Tensor<CpuBuf>, dy: &Tensor<CpuBuf>) {
        assert!(x.cols == g.inp && dy.cols == g.out && x.rows == dy.rows, "linear_dw: shapes");
        g.accumulate_grad(self.read(x), self.read(dy), x.rows);
    }

    fn layer_norm_dx(
        &mut self,
        x: &Tensor<CpuBuf>,
        n: &LayerNorm<F>,
        dy: &Tensor<CpuBuf>,
        dx: &Tensor<CpuBuf>,
        accumulate: bool,
        grad: Option<&mut LayerNorm<F>>,
    ) {
        let d = n.weight.len();
        assert!(x.cols == d && dy.cols == d && dx.cols == d, "layer_norm_dx: shapes");
        self.with_out(dx, |s, o| {
            if !accumulate {
                o.fill(F::zero());
            }
            n.backward(s.read(x), x.rows, s.read(dy), o, grad);
        })
    }

    fn emb_rows_dw(&mut self, g: &mut Vec<F>, rows: EmbRows, dy: &Tensor<CpuBuf>) {
        let h = dy.cols;
        for (r, dr) in self.read(dy).chunks_exact(h).enumerate() {
            let l = self.emb_row(rows, r);
            for (v, &d) in g[l * h..(l + 1) * h].iter_mut().zip(dr) {
                *v = *v + d;
            }
        }
    }

    fn add_act_grad(
        &mut self,
        a: &Tensor<CpuBuf>,
        b: &Tensor<CpuBuf>,
        z: &Tensor<CpuBuf>,
        act: Act,
        out: &Tensor<CpuBuf>,
    ) {
        assert!(a.len() == out.len() && b.len() == out.len() && z.len() == out.len(), "add_act_grad: shapes");
        self.with_out(out, |s, o| {
            for (((v, &x), &y), &zv) in o.iter_mut().zip(s.read(a)).zip(s.read(b)).zip(s.read(z)) {
                *v = x + y * act_grad(zv, act);
            }
        })
    }

    // The unet1d's ops, on the kernels of `nn::kernels`.

    fn step_tensor(&mut self, v: StepVec, cols: usize) -> Tensor<CpuBuf> {
        assert_eq!(self.step(v).len(), cols, "step_tensor: width");
        Tensor::new(CpuBuf::Step(v), 1, cols)
    }

    fn unet_sinusoid(&mut self, steps: &[usize], out: &Tensor<CpuBuf>) {
        assert_eq!(steps.len(), out.rows, "unet_sinusoid: one step per row");
        self.with_out(out, |_, o| {
            for (row, &t) in o.chunks_exact_mut(out.cols).zip(steps) {
                kernels::unet_time_embedding(t.saturating_sub(1), row);
            }
        })
    }

    fn conv(
        &mut self,
        x: &Tensor<CpuBuf>,
        c: &Conv1d<F>,
        op: ConvOp,
        out: &Tensor<CpuBuf>,
        accumulate: bool,
    ) {
        let s = conv_shape(x, c, op, out);
        self.with_out(out, |st, o| {
            if op.transposed {
                kernels::conv_transpose1d(&s, st.read(x), &c.weight, Some(&c.bias), o, accumulate)
            } else {
                kernels::conv1d(&s, st.read(x), &c.weight, Some(&c.bias), o, accumulate)
            }
        })
    }

    fn conv_dx(
        &mut self,
        dy: &Tensor<CpuBuf>,
        c: &Conv1d<F>,
        op: ConvOp,
        dx: &Tensor<CpuBuf>,
        accumulate: bool,
    ) {
        let s = conv_shape(dx, c, op, dy);
        self.with_out(dx, |st, o| {
            if op.transposed {
                kernels::conv_transpose1d_backward_input(&s, &c.weight, st.read(dy), o, accumulate)
            } else {
                kernels::conv1d_backward_input(&s, &c.weight, st.read(dy), o, accumulate)
            }
        })
    }

    fn conv_dw(&mut self, g: &mut Conv1d<F>, x: &Tensor<CpuBuf>, op: ConvOp, dy: &Tensor<CpuBuf>) {
        let s = conv_shape(x, g, op, dy);
        let (x, dy) = (self.read(x), self.read(dy));
        if op.transposed {
            kernels::conv_transpose1d_backward_weight(&s, x, dy, &mut g.weight, Some(&mut g.bias))
        } else {
            kernels::conv1d_backward_weight(&s, x, dy, &mut g.weight, Some(&mut g.bias))
        }
    }

    fn group_norm(
        &mut self,
        x: &Tensor<CpuBuf>,
        n: &LayerNorm<F>,
        channels: usize,
        groups: usize,
        out: &Tensor<CpuBuf>,
    ) {
        let s = norm_shape(x, channels, groups, out);
        self.with_out(out, |st, o| kernels::group_norm(&s, st.read(x), &n.weight, &n.bias, o))
    }

    fn group_norm_dx(
        &mut self,
        x: &Tensor<CpuBuf>,
        n: &LayerNorm<F>,
        channels: usize,
        groups: usize,
        dy: &Tensor<CpuBuf>,
        dx: &Tensor<CpuBuf>,
        accumulate: bool,
        grad: Option<&mut LayerNorm<F>>,
    ) {
        let s = norm_shape(x, channels, groups, dy);
        assert_eq!((dx.rows, dx.cols), (x.rows, x.cols), "group_norm_dx: dx shape");
        if let Some(g) = grad {
            kernels::group_norm_backward_weight(&s, self.read(x), self.read(dy), &mut g.weight, &mut g.bias);
        }
        self.with_out(dx, |st, o| {
            kernels::group_norm_backward_input(&s, st.read(x), &n.weight, st.read(dy), o, accumulate)
        })
    }

    fn act_dx(
        &mut self,
        z: &Tensor<CpuBuf>,
        dy: &Tensor<CpuBuf>,
        dx: &Tensor<CpuBuf>,
        act: Act,
        accumulate: bool,
    ) {
        assert!(z.len() == dx.len() && dy.len() == dx.len(), "act_dx: shapes");
        self.with_out(dx, |s, o| {
            for ((v, &g), &zv) in o.iter_mut().zip(s.read(dy)).zip(s.read(z)) {
                let u = g * act_grad(zv, act);
                *v = if accumulate { *v + u } else { u };
            }
        })
    }

    fn add_channels(&mut self, v: &Tensor<CpuBuf>, y: &Tensor<CpuBuf>) {
        let (ldv, len) = channel_vec(v, y);
        self.with_out(y, |s, o| kernels::add_channels(y.rows, v.cols, len, s.read(v), ldv, o, y.cols))
    }

    fn add_channels_dv(&mut self, dy: &Tensor<CpuBuf>, dv: &Tensor<CpuBuf>) {
        let (ldv, len) = channel_vec(dv, dy);
        self.with_out(dv, |s, o| {
            kernels::add_channels_backward(dy.rows, dv.cols, len, s.read(dy), dy.cols, o, ldv)
        })
    }

    fn cat(&mut self, a: &Tensor<CpuBuf>, b: &Tensor<CpuBuf>, out: &Tensor<CpuBuf>) {
        assert!(a.rows == out.rows && b.rows == out.rows && a.cols + b.cols == out.cols, "cat: shapes");
        self.with_out(out, |s, o| {
            let (ra, rb) = (s.read(a).chunks_exact(a.cols), s.read(b).chunks_exact(b.cols));
            for ((orow, xa), xb) in o.chunks_exact_mut(out.cols).zip(ra).zip(rb) {
                orow[..a.cols].copy_from_slice(xa);
                orow[a.cols..].copy_from_slice(xb);
            }
        })
    }

    fn cat_dx(&mut self, d: &Tensor<CpuBuf>, da: &Tensor<CpuBuf>, db: &Tensor<CpuBuf>) {
        assert!(da.rows == d.rows && db.rows == d.rows && da.cols + db.cols == d.cols, "cat_dx: shapes");
        for (part, lo) in [(da, 0), (db, da.cols)] {
            self.with_out(part, |s, o| {
                for (orow, drow) in o.chunks_exact_mut(part.cols).zip(s.read(d).chunks_exact(d.cols)) {
                    orow.iter_mut().zip(&drow[lo..lo + part.cols]).for_each(|(v, &g)| *v = *v + g);
                }
            })
        }
    }

    fn transpose(&mut self, x: &Tensor<CpuBuf>, out: &Tensor<CpuBuf>, a: usize, b: usize) {
        assert!(x.rows == out.rows && x.cols == a * b && out.cols == a * b, "transpose: shapes");
        self.with_out(out, |s, o| kernels::transpose(x.rows, a, b, s.read(x), o))
    }
}
