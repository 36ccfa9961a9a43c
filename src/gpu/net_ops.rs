//! The GPU engine's implementation of the op interface ([`Ops`]): each op records its WGSL
//! kernel (the fused GEMM, LayerNorm, the elementwise and row kernels) into the command
//! recorder; nothing runs until the recorder is submitted. Tensors are f32 device buffers,
//! checked when an op is recorded; scratch and tape buffers are the engine workspace's typed
//! [`Slot`]s. The engine samples and runs guidance's input VJP; it takes no weight gradients
//! ([`NoGrads`]) and no per-row steps ([`Never`]).

use crate::error::Result;
use crate::nn::kernels::{ConvShape, NormShape};
use crate::nn::ops::{
    self, Attend, Bias, ConvOp, EmbRows, KvGrads, Never, NoGrads, Ops, Resid, RowMap, Shift, Slot, StepVec,
    Tensor,
};

use super::buffer::GBuf;
use super::engine::Workspace;
use super::ops::{
    Act, ConvParams, GemmParams, GnBwdParams, GroupNormParams, LayerNormParams, LnBwdParams,
    Resid as GemmResid, RowCopy, RowsParams,
};
use super::recorder::Recorder;
use super::weights::{Cnv, Gpu, Lin, Ln};

/// The step tables of a walk: the uploaded buffer, the element offset of this step's row, and
/// the hidden width its vectors have.
#[derive(Clone, Debug)]
pub(super) struct StepRow {
    pub(super) tables: GBuf,
    pub(super) t0: usize,
    pub(super) width: usize,
}

/// The GPU engine's ops: one recorder, the engine's workspace, its weights, this walk's step
/// row, the chunk's labels, key mask and scene.
pub struct GpuOps<'a> {
    pub(super) rec: &'a mut Recorder,
    pub(super) ws: &'a mut Workspace,
    /// f32 parameters.
    pub(super) wb: GBuf,
    /// GEMM weights (f32 or f16).
    pub(super) mb: GBuf,
    pub(super) step: Option<StepRow>,
    pub(super) labels: Option<GBuf>,
    /// The call's key padding mask (u32, nonzero for a real key), where an attention is masked.
    pub(super) mask: Option<GBuf>,
    /// The scene's cross-attention keys and values `[layers, M, 2W]` and its `M` tokens.
    pub(super) scene: Option<(GBuf, usize)>,
}

fn act(a: ops::Act) -> Act {
    match a {
        ops::Act::None => Act::None,
        ops::Act::Silu => Act::Silu,
        ops::Act::Gelu => Act::Gelu,
        ops::Act::Mish => unreachable!("Mish has its own kernel, not a GEMM's or an activation's"),
    }
}

/// A dense tensor's buffer, which holds f32 activations (f16 buffers hold GEMM weights only).
pub(super) fn f32_of(t: &Tensor<GBuf>) -> &GBuf {
    assert!(t.is_dense(), "a column view where an op takes a dense tensor");
    f32_view(t)
}

/// [`f32_of`] of a tensor that may be a column view (the attention kernels take row strides).
pub(super) fn f32_view(t: &Tensor<GBuf>) -> &GBuf {
    assert!(!t.buf.f16, "activations are f32 buffers");
    assert!(
        t.off + t.extent() <= t.buf.len,
        "a tensor of {} at {} overruns its buffer of {}",
        t.extent(),
        t.off,
        t.buf.len
    );
    &t.buf
}

impl GpuOps<'_> {
    /// The table buffer and the element offset of step vector `v`.
    fn step_vec(&self, v: StepVec) -> (GBuf, u32) {
        let s = self.step.as_ref().expect("a walk at the step table was given one");
        let off = match v {
            StepVec::Input => s.t0,
            StepVec::Shift(i) => s.t0 + (1 + i) * s.width,
            StepVec::Temb => s.t0,
        };
        (s.tables.clone(), off as u32)
    }
}

impl Ops for GpuOps<'_> {
    type Buf = GBuf;
    type P = Gpu;
    type G = NoGrads;
    type RowSteps = Never;

    fn scratch(&mut self, slot: Slot, rows: usize, cols: usize, len: usize) -> Result<Tensor<GBuf>> {
        Ok(Tensor::new(self.ws.slot(slot, rows * cols * len)?, rows, cols))
    }

    fn linear(
        &mut self,
        x: &Tensor<GBuf>,
        l: &Lin,
        out: &Tensor<GBuf>,
        bias: Bias,
        resid: Resid<GBuf>,
        a: ops::Act,
    ) {
        assert!(x.cols == l.inp && out.cols == l.out && x.rows == out.rows, "linear: shapes");
        let (xb, ob) = (f32_of(x), f32_of(out));
        let mut p = GemmParams::linear(x.rows, l.out, l.inp, l.w, l.b);
        p.a_off = x.off as u32;
        p.out_off = out.off as u32;
        let bias_buf = match bias {
            Bias::None => {
                p = p.no_bias();
                self.wb.clone()
            }
            Bias::Layer => self.wb.clone(),
            Bias::Step(v) => {
                let (b, off) = self.step_vec(v);
                p.bias_off = off;
                b
            }
        };
        let resid_buf = match &resid {
            Resid::None => self.wb.clone(),
            Resid::Accumulate => {
                p = p.resid(GemmResid::Accumulate);
                self.wb.clone()
            }
            Resid::Add(r) => {
                assert!(r.rows == out.rows && r.cols == out.cols, "linear: residual shape");
                p = p.resid(GemmResid::Buffer);
                p.resid_off = r.off as u32;
                f32_of(r).clone()
            }
        };
        let p = p.act(act(a));
        self.rec.gemm(xb, &self.mb, &bias_buf, &resid_buf, ob, p);
    }

    /// One GEMM whose bias is the position table's row `r % n`: the packed table holds
    /// `tok_in.bias + pos_emb` ([`super::weights::Net::Tf`]), so the layer's own bias is in it.
    fn linear_pos(
        &mut self,
        x: &Tensor<GBuf>,
        l: &Lin,
        pos: &u32,
        n: usize,
        out: &Tensor<GBuf>,
    ) -> Result<()> {
        assert!(x.cols == l.inp && out.cols == l.out && x.rows == out.rows, "linear_pos: shapes");
        assert!(n > 0 && out.rows % n == 0, "linear_pos: whole sequences of {n} positions");
        let mut p = GemmParams { bias_rows: n as u32, ..GemmParams::linear(x.rows, l.out, l.inp, l.w, *pos) };
        p.a_off = x.off as u32;
        p.out_off = out.off as u32;
        self.rec.gemm(f32_of(x), &self.mb, &self.wb, &self.wb, f32_of(out), p);
        Ok(())
    }

    fn layer_norm(&mut self, x: &Tensor<GBuf>, n: &Ln, shift: Shift<GBuf>, out: &Tensor<GBuf>) {
        assert!(x.cols == out.cols && x.rows == out.rows, "layer_norm: shapes");
        let (shift_buf, shift_off) = match shift {
            Shift::Bias => (self.wb.clone(), n.b),
            Shift::Step(v) => self.step_vec(v),
            Shift::Rows(_) => {
                unreachable!("per-row shifts come with per-row steps, which this engine has none of")
            }
        };
        let p = LayerNormParams {
            x_off: x.off as u32,
            y_off: out.off as u32,
            ..LayerNormParams::new(x.rows, x.cols, n.g, shift_off)
        };
        self.rec.layer_norm(f32_of(x), &self.wb, &shift_buf, f32_of(out), p);
    }

    fn act(&mut self, z: &Tensor<GBuf>, out: &Tensor<GBuf>, a: ops::Act) {
        assert_eq!(z.len(), out.len(), "act: shapes");
        if a == ops::Act::Mish {
            return self.rec.mish(f32_of(z), z.off, f32_of(out), out.off, z.len());
        }
        self.rec.act_fwd(f32_of(z), z.off, f32_of(out), out.off, z.len(), act(a));
    }

    fn fill(&mut self, t: &Tensor<GBuf>, value: f32) {
        self.rec.fill(&self.wb, f32_of(t), t.off, t.len(), value);
    }

    fn copy(&mut self, src: &Tensor<GBuf>, dst: &Tensor<GBuf>) {
        assert_eq!(src.len(), dst.len(), "copy: shapes");
        if src.buf.id == dst.buf.id {
            return self.rec.copy_within(&self.wb, f32_of(dst), src.off, dst.off, src.len());
        }
        self.rec.act_fwd(f32_of(src), src.off, f32_of(dst), dst.off, src.len(), Act::None);
    }

    fn add(&mut self, a: &Tensor<GBuf>, b: &Tensor<GBuf>, out: &Tensor<GBuf>) {
        assert!(a.len() == out.len() && b.len() == out.len(), "add: shapes");
        self.copy(a, out);
        self.rec.add_scaled(f32_of(b), b.off, &out.buf, out.off, b.len(), 1.0);
    }

    fn emb_rows(&mut self, emb: &u32, rows: EmbRows, out: &Tensor<GBuf>, accumulate: bool) {
        let (o, w) = (f32_of(out), out.cols);
        let n = match rows {
            EmbRows::Cycle(n) => n,
            EmbRows::Labels => {
                let labels =
                    self.labels.clone().expect("a model with labels has the chunk's labels uploaded");
                let p = RowsParams {
                    rows: out.rows as u32,
                    width: w as u32,
                    use_emb: 1,
                    e_off: *emb,
                    accumulate: accumulate as u32,
                    out_off: out.off as u32,
                    out_stride: 1,
                    ldo: w as u32,
                    ..Default::default()
                };
                return self.rec.rows(&self.wb, &self.wb, &labels, o, p);
            }
        };
        // the table's n rows over each group of n rows of out
        assert!(n > 0 && out.rows % n == 0, "emb_rows: whole sequences of {n} rows");
        let (groups, e) = (out.rows / n, *emb as usize);
        if accumulate {
            self.rec.add_channels(&self.wb, e, 0, o, out.off, n * w, groups, n * w, 1);
        } else {
            let c = RowCopy { rows: groups, width: n * w, x_off: e, ldx: 0, y_off: out.off, ldy: n * w };
            self.rec.copy_rows(&self.wb, o, c);
        }
    }

    fn step_rows(&mut self, v: StepVec, out: &Tensor<GBuf>) {
        let (table, t_off) = self.step_vec(v);
        let p = RowsParams {
            rows: out.rows as u32,
            width: out.cols as u32,
            use_table: 1,
            t_off,
            out_off: out.off as u32,
            out_stride: 1,
            ldo: out.cols as u32,
            ..Default::default()
        };
        self.rec.rows(&table, &self.wb, &self.wb, f32_of(out), p);
    }

    fn scatter_rows(&mut self, src: &Tensor<GBuf>, map: RowMap, dst: &Tensor<GBuf>) {
        let (c, _) = row_map(src, map, dst);
        self.rec.copy_rows(f32_of(src), f32_of(dst), c);
    }

    fn gather_rows(&mut self, src: &Tensor<GBuf>, map: RowMap, dst: &Tensor<GBuf>) {
        let (_, c) = row_map(dst, map, src);
        self.rec.copy_rows(f32_of(src), f32_of(dst), c);
    }

    fn attention(&mut self, a: &Attend<GBuf>, out: &Tensor<GBuf>, _record: Option<usize>) {
        self.attend(a, out).expect("the workspace allocates an attention's buffers")
    }

    fn attention_dx(
        &mut self,
        a: &Attend<GBuf>,
        d_out: &Tensor<GBuf>,
        dq: &Tensor<GBuf>,
        dkv: Option<KvGrads<GBuf>>,
        _record: usize,
    ) {
        self.attend_dx(a, d_out, dq, dkv).expect("the workspace allocates an attention's buffers")
    }

    fn sinusoid(&mut self, steps: &Never, _out: &Tensor<GBuf>) {
        match *steps {}
    }

    fn linear_dx(
        &mut self,
        dy: &Tensor<GBuf>,
        l: &Lin,
        dx: &Tensor<GBuf>,
        act_grad: Option<(ops::Act, &Tensor<GBuf>)>,
        accumulate: bool,
    ) {
        assert!(dy.cols == l.out && dx.cols == l.inp && dy.rows == dx.rows, "linear_dx: shapes");
        assert!(!(accumulate && act_grad.is_some()), "linear_dx: an activation's derivative writes");
        let mut p = GemmParams::linear(dy.rows, l.inp, l.out, l.w, 0).no_bias();
        p.a_off = dy.off as u32;
        p.out_off = dx.off as u32;
        if accumulate {
            p = p.resid(GemmResid::Accumulate);
        }
        let z = match act_grad {
            Some((a, z)) => {
                assert_eq!(z.len(), dx.len(), "linear_dx: pre-activation shape");
                p.resid_off = z.off as u32;
                p = p.act_grad(act(a));
                f32_of(z).clone()
            }
            None => f32_of(dy).clone(),
        };
        self.rec.gemm_t(f32_of(dy), &self.mb, &z, f32_of(dx), p);
    }

    fn linear_dw(&mut self, g: &mut Never, _x: &Tensor<GBuf>, _dy: &Tensor<GBuf>) {
        match *g {}
    }

    fn layer_norm_dx(
        &mut self,
        x: &Tensor<GBuf>,
        n: &Ln,
        dy: &Tensor<GBuf>,
        dx: &Tensor<GBuf>,
        accumulate: bool,
        _grad: Option<&mut Never>,
    ) {
        assert!(x.cols == dy.cols && dx.cols == dy.cols && x.rows == dy.rows, "layer_norm_dx: shapes");
        let p = LnBwdParams {
            x_off: x.off as u32,
            dy_off: dy.off as u32,
            dx_off: dx.off as u32,
            ..LnBwdParams::new(x.rows, x.cols, n.g, accumulate)
        };
        self.rec.layer_norm_bwd(f32_of(x), &self.wb, f32_of(dy), f32_of(dx), p);
    }

    fn emb_rows_dw(&mut self, g: &mut Never, _rows: EmbRows, _dy: &Tensor<GBuf>) {
        match *g {}
    }

    fn add_act_grad(
        &mut self,
        _a: &Tensor<GBuf>,
        _b: &Tensor<GBuf>,
        _z: &Tensor<GBuf>,
        _act: ops::Act,
        _out: &Tensor<GBuf>,
    ) {
        unreachable!("the time path's gradient comes with per-row steps, which this engine has none of")
    }

    // The unet1d's ops, on its WGSL kernels (`conv1d.wgsl`, `group_norm*.wgsl`, `channels.wgsl`).

    fn step_tensor(&mut self, v: StepVec, cols: usize) -> Tensor<GBuf> {
        let (buf, off) = self.step_vec(v);
        Tensor::at(buf, off as usize, 1, cols)
    }

    fn unet_sinusoid(&mut self, steps: &Never, _out: &Tensor<GBuf>) {
        match *steps {}
    }

    fn conv(&mut self, x: &Tensor<GBuf>, c: &Cnv, op: ConvOp, out: &Tensor<GBuf>, accumulate: bool) {
        let mut p = ConvParams {
            x_off: x.off as u32,
            y_off: out.off as u32,
            ..ConvParams::new(&conv_shape(x, c, op, out), c.w, c.b)
        }
        .with_bias();
        if accumulate {
            p = p.accumulating();
        }
        let (xb, ob) = (f32_of(x), f32_of(out));
        if op.transposed {
            self.rec.conv_transpose1d(xb, &self.wb, &self.wb, ob, p);
        } else {
            self.rec.conv1d(xb, &self.wb, &self.wb, ob, p);
        }
    }

    fn conv_dx(&mut self, dy: &Tensor<GBuf>, c: &Cnv, op: ConvOp, dx: &Tensor<GBuf>, accumulate: bool) {
        let mut p = ConvParams {
            x_off: dx.off as u32,
            y_off: dy.off as u32,
            ..ConvParams::new(&conv_shape(dx, c, op, dy), c.w, c.b)
        };
        if accumulate {
            p = p.accumulating();
        }
        let (dyb, dxb) = (f32_of(dy), f32_of(dx));
        if op.transposed {
            self.rec.conv_transpose1d_bwd(&self.wb, dyb, dxb, p);
        } else {
            self.rec.conv1d_bwd(&self.wb, dyb, dxb, p);
        }
    }

    fn conv_dw(&mut self, g: &mut Never, _x: &Tensor<GBuf>, _op: ConvOp, _dy: &Tensor<GBuf>) {
        match *g {}
    }

    fn group_norm(&mut self, x: &Tensor<GBuf>, n: &Ln, channels: usize, groups: usize, out: &Tensor<GBuf>) {
        let s = norm_shape(x, channels, groups, out);
        let p = GroupNormParams {
            x_off: x.off as u32,
            y_off: out.off as u32,
            ..GroupNormParams::new(&s, n.g, n.b, false)
        };
        self.rec.group_norm(f32_of(x), &self.wb, &self.wb, f32_of(out), p);
    }

    fn group_norm_dx(
        &mut self,
        x: &Tensor<GBuf>,
        n: &Ln,
        channels: usize,
        groups: usize,
        dy: &Tensor<GBuf>,
        dx: &Tensor<GBuf>,
        accumulate: bool,
        _grad: Option<&mut Never>,
    ) {
        let s = norm_shape(x, channels, groups, dy);
        assert_eq!((dx.rows, dx.cols), (x.rows, x.cols), "group_norm_dx: dx shape");
        let p = GnBwdParams {
            x_off: x.off as u32,
            dy_off: dy.off as u32,
            dx_off: dx.off as u32,
            ..GnBwdParams::new(&s, n.g, accumulate)
        };
        self.rec.group_norm_bwd(f32_of(x), &self.wb, f32_of(dy), f32_of(dx), p);
    }

    fn act_dx(
        &mut self,
        z: &Tensor<GBuf>,
        dy: &Tensor<GBuf>,
        dx: &Tensor<GBuf>,
        a: ops::Act,
        accumulate: bool,
    ) {
        assert!(z.len() == dx.len() && dy.len() == dx.len(), "act_dx: shapes");
        match (a, accumulate) {
            (ops::Act::Mish, _) => {
                let n = dx.len();
                self.rec.mish_bwd(f32_of(z), z.off, f32_of(dy), dy.off, f32_of(dx), dx.off, n, accumulate)
            }
            (ops::Act::None, true) => {
                self.rec.add_scaled(f32_of(dy), dy.off, f32_of(dx), dx.off, dx.len(), 1.0)
            }
            (ops::Act::None, false) => self.copy(dy, dx),
            (a, _) => unreachable!("the derivative of {a:?} is fused into a GEMM on this engine"),
        }
    }

    fn add_channels(&mut self, v: &Tensor<GBuf>, y: &Tensor<GBuf>) {
        assert!(y.cols % v.cols == 0 && (v.rows == y.rows || v.rows == 1), "add_channels: shapes");
        let ldv = if v.rows == 1 { 0 } else { v.cols };
        let len = y.cols / v.cols;
        self.rec.add_channels(f32_of(v), v.off, ldv, f32_of(y), y.off, y.cols, y.rows, v.cols, len);
    }

    fn add_channels_dv(&mut self, _dy: &Tensor<GBuf>, _dv: &Tensor<GBuf>) {
        unreachable!(
            "a time projection's gradient comes with weight gradients, which this engine takes none of"
        )
    }

    fn cat(&mut self, a: &Tensor<GBuf>, b: &Tensor<GBuf>, out: &Tensor<GBuf>) {
        assert!(a.rows == out.rows && b.rows == out.rows && a.cols + b.cols == out.cols, "cat: shapes");
        self.fill(out, 0.0);
        for (part, lo) in [(a, 0), (b, a.cols)] {
            // out[r, lo + c] += part[r, c]: a per-channel add of length 1
            let (rows, w) = (part.rows, part.cols);
            self.rec.add_channels(f32_of(part), part.off, w, f32_of(out), out.off + lo, out.cols, rows, w, 1);
        }
    }

    fn cat_dx(&mut self, d: &Tensor<GBuf>, da: &Tensor<GBuf>, db: &Tensor<GBuf>) {
        assert!(da.rows == d.rows && db.rows == d.rows && da.cols + db.cols == d.cols, "cat_dx: shapes");
        for (part, lo) in [(da, 0), (db, da.cols)] {
            let (rows, w) = (part.rows, part.cols);
            self.rec.add_channels(f32_of(d), d.off + lo, d.cols, f32_of(part), part.off, w, rows, w, 1);
        }
    }

    fn transpose(&mut self, x: &Tensor<GBuf>, out: &Tensor<GBuf>, a: usize, b: usize) {
        assert!(x.rows == out.rows && x.cols == a * b && out.cols == a * b, "transpose: shapes");
        self.rec.transpose(f32_of(x), x.off, f32_of(out), out.off, x.rows, a, b);
    }
}

/// The strided copies between the dense `dense` and the strided `strided` that `map` relates:
/// (dense to strided, strided to dense), one copy of each group's `n` rows.
fn row_map(dense: &Tensor<GBuf>, map: RowMap, strided: &Tensor<GBuf>) -> (RowCopy, RowCopy) {
    let w = dense.cols;
    assert!(strided.cols == w && map.n > 0 && dense.rows % map.n == 0, "rows: shapes");
    assert!(dense.buf.id != strided.buf.id, "rows: distinct buffers");
    let groups = dense.rows / map.n;
    assert!(
        groups == 0 || (groups - 1) * map.stride + map.off + map.n <= strided.rows,
        "rows: the strided tensor holds every group"
    );
    let (d, s) = ((dense.off, map.n * w), (strided.off + map.off * w, map.stride * w));
    let width = map.n * w;
    (
        RowCopy { rows: groups, width, x_off: d.0, ldx: d.1, y_off: s.0, ldy: s.1 },
        RowCopy { rows: groups, width, x_off: s.0, ldx: s.1, y_off: d.0, ldy: d.1 },
    )
}

/// The kernels' shape of `op` on `c` from `x [rows, in L]` to `y [rows, out L']`, checked.
fn conv_shape(x: &Tensor<GBuf>, c: &Cnv, op: ConvOp, y: &Tensor<GBuf>) -> ConvShape {
    assert!(x.cols % c.inp == 0 && x.rows == y.rows, "conv: shapes");
    let s = op.shape(c, x.rows, x.cols / c.inp);
    assert_eq!(y.cols, c.out * s.lout(), "conv: output shape");
    s
}

/// The kernels' shape of a GroupNorm over `x [rows, channels L]` into `y` of its shape.
fn norm_shape(x: &Tensor<GBuf>, channels: usize, groups: usize, y: &Tensor<GBuf>) -> NormShape {
    assert!(x.cols % channels == 0 && (x.rows, x.cols) == (y.rows, y.cols), "group_norm: shapes");
    NormShape::new(x.rows, channels, x.cols / channels, groups)
}
