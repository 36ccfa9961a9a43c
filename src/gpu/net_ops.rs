//! The GPU engine's implementation of the op interface ([`Ops`]): each op records its WGSL
//! kernel (the fused GEMM, LayerNorm, the elementwise and row kernels) into the command
//! recorder; nothing runs until the recorder is submitted. Tensors are f32 device buffers,
//! checked when an op is recorded; scratch and tape buffers are the engine workspace's typed
//! [`Slot`]s. The engine samples and runs guidance's input VJP; it takes no weight gradients
//! ([`NoGrads`]) and no per-row steps ([`Never`]).

use crate::error::Result;
use crate::nn::ops::{
    self, Attend, Bias, EmbRows, KvGrads, Never, NoGrads, Ops, Resid, RowMap, Shift, Slot, StepVec, Tensor,
};

use super::buffer::GBuf;
use super::engine::Workspace;
use super::ops::{Act, GemmParams, LayerNormParams, LnBwdParams, Resid as GemmResid, RowsParams};
use super::recorder::Recorder;
use super::weights::{Gpu, Lin, Ln};

/// The step tables of a walk: the uploaded buffer, the element offset of this step's row, and
/// the hidden width its vectors have.
#[derive(Clone, Debug)]
pub(super) struct StepRow {
    pub(super) tables: GBuf,
    pub(super) t0: usize,
    pub(super) width: usize,
}

/// The GPU engine's ops: one recorder, the engine's workspace, its weights, this walk's step
/// row and the chunk's labels.
pub(super) struct GpuOps<'a> {
    pub(super) rec: &'a mut Recorder,
    pub(super) ws: &'a mut Workspace,
    /// f32 parameters.
    pub(super) wb: GBuf,
    /// GEMM weights (f32 or f16).
    pub(super) mb: GBuf,
    pub(super) step: Option<StepRow>,
    pub(super) labels: Option<GBuf>,
}

fn act(a: ops::Act) -> Act {
    match a {
        ops::Act::None => Act::None,
        ops::Act::Silu => Act::Silu,
        ops::Act::Gelu => Act::Gelu,
    }
}

/// A tensor's buffer holds f32 activations (f16 buffers hold GEMM weights only).
fn f32_of(t: &Tensor<GBuf>) -> &GBuf {
    assert!(!t.buf.f16, "activations are f32 buffers");
    assert!(
        t.off + t.len() <= t.buf.len,
        "a tensor of {} at {} overruns its buffer of {}",
        t.len(),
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
        assert_eq!(rows, EmbRows::Labels, "the GPU's walks take label rows only");
        let labels = self.labels.clone().expect("a model with labels has the chunk's labels uploaded");
        let p = RowsParams {
            rows: out.rows as u32,
            width: out.cols as u32,
            use_emb: 1,
            e_off: *emb,
            accumulate: accumulate as u32,
            out_stride: 1,
            ldo: out.cols as u32,
            ..Default::default()
        };
        assert_eq!(out.off, 0, "label rows start a buffer");
        self.rec.rows(&self.wb, &self.wb, &labels, f32_of(out), p);
    }

    fn step_rows(&mut self, _v: StepVec, _out: &Tensor<GBuf>) {
        unimplemented!("the GPU's transformer does not walk the op interface yet")
    }

    fn scatter_rows(&mut self, _src: &Tensor<GBuf>, _map: RowMap, _dst: &Tensor<GBuf>) {
        unimplemented!("the GPU's transformer does not walk the op interface yet")
    }

    fn gather_rows(&mut self, _src: &Tensor<GBuf>, _map: RowMap, _dst: &Tensor<GBuf>) {
        unimplemented!("the GPU's transformer does not walk the op interface yet")
    }

    fn attention(&mut self, _a: &Attend<GBuf>, _out: &Tensor<GBuf>, _record: Option<usize>) {
        unimplemented!("the GPU's transformer does not walk the op interface yet")
    }

    fn attention_dx(
        &mut self,
        _a: &Attend<GBuf>,
        _d_out: &Tensor<GBuf>,
        _dq: &Tensor<GBuf>,
        _dkv: Option<KvGrads<GBuf>>,
        _record: usize,
    ) {
        unimplemented!("the GPU's transformer does not walk the op interface yet")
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
}
