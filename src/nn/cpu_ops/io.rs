//! The CPU engine's tensors and the slices of one call ([`CpuBuf`], [`CpuIo`]), the [`CpuOps`]
//! that hold them, and the helpers its ops share.

use super::super::attention::{CachedKv, Seqs};
use super::super::backward::{gelu_grad, silu_grad};
use super::super::call::{Slots, StepTable};
use super::super::kernels::{self, ConvShape, NormShape};
use super::super::layers::{gelu, silu, Conv1d};
use super::super::ops::{Act, Attend, ConvOp, EmbRows, Keys, Slot, StepVec, Tensor};
use super::super::scalar::Scalar;

/// Where a CPU tensor lives: a slot of the walk's [`Slots`], or one of the call's own slices.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum CpuBuf {
    /// A scratch or tape slot.
    Slot(Slot),
    /// The call's input `x`.
    X,
    /// The call's global condition.
    Cond,
    /// The call's scene features (one scene per row, training).
    Ctx,
    /// The call's output.
    Out,
    /// The cotangent of the output (backward).
    DOut,
    /// The input gradient (backward).
    DX,
    /// A vector of the call's step table (read only).
    Step(StepVec),
}

/// The slices of one call: `x`, the condition, the scenes and the output (forward), the
/// cotangent and the input gradient (backward). Absent ones are empty.
#[derive(Debug)]
pub struct CpuIo<'a, F> {
    /// The input `x`.
    pub x: &'a [F],
    /// The global condition.
    pub cond: &'a [F],
    /// Scene features `[rows * M, C]` (one scene per row).
    pub ctx: &'a [F],
    /// The key padding mask of the scenes' tokens (true = a real token).
    pub mask: &'a [bool],
    /// The scene's cached cross-attention keys and values, per denoiser layer.
    pub kv: &'a [CachedKv<F>],
    /// The output.
    pub out: Option<&'a mut [F]>,
    /// The output's cotangent.
    pub d_out: &'a [F],
    /// The input gradient.
    pub dx: Option<&'a mut [F]>,
}

impl<F> Default for CpuIo<'_, F> {
    fn default() -> Self {
        Self { x: &[], cond: &[], ctx: &[], mask: &[], kv: &[], out: None, d_out: &[], dx: None }
    }
}

/// The CPU engine's ops over one call's slices, its step table and labels, and the walk's
/// [`Slots`].
pub struct CpuOps<'a, F> {
    pub(super) slots: &'a mut Slots<F>,
    pub(super) io: CpuIo<'a, F>,
    pub(super) table: Option<&'a StepTable<F>>,
    /// The call's labels; `None`: the null label `null` for every row.
    pub(super) labels: Option<&'a [u32]>,
    pub(super) null: usize,
}

impl<'a, F: Scalar> CpuOps<'a, F> {
    /// Ops over `io` with the step table `table` (sampling, guidance) and the labels of the rows
    /// (`None`: the null label `null`, K, for every row).
    pub fn new(
        slots: &'a mut Slots<F>,
        io: CpuIo<'a, F>,
        table: Option<&'a StepTable<F>>,
        labels: Option<&'a [u32]>,
        null: usize,
    ) -> Self {
        Self { slots, io, table, labels, null }
    }

    pub(super) fn label(&self, r: usize) -> usize {
        self.labels.map_or(self.null, |l| l[r] as usize)
    }

    pub(super) fn step(&self, v: StepVec) -> &'a [F] {
        let t = self.table.expect("a walk at the step table was given one");
        match v {
            StepVec::Input => &t.h_bias,
            StepVec::Shift(i) => &t.block_shift[i],
            StepVec::Temb => &t.temb,
        }
    }

    pub(super) fn emb_row(&self, rows: EmbRows, r: usize) -> usize {
        match rows {
            EmbRows::Labels => self.label(r),
            EmbRows::Cycle(n) => r % n,
        }
    }

    /// A slot's buffer taken out of `self` (for an op with several outputs).
    pub(super) fn take(&mut self, t: &Tensor<CpuBuf>) -> Vec<F> {
        let CpuBuf::Slot(s) = t.buf else { panic!("{:?} is not a slot", t.buf) };
        std::mem::take(&mut self.slots.bufs[s.index()])
    }

    pub(super) fn put(&mut self, t: &Tensor<CpuBuf>, v: Vec<F>) {
        let CpuBuf::Slot(s) = t.buf else { unreachable!() };
        self.slots.bufs[s.index()] = v;
    }

    /// The sequences of a [`Keys::Seq`] attention, read from `self`.
    pub(super) fn seqs<'s>(&'s self, a: &Attend<CpuBuf>) -> Seqs<'s, F> {
        let Keys::Seq { k, v, lk, masked } = a.keys else { unreachable!() };
        // no keys at all: one sequence, every query gets zeros
        let (w, seqs) = (a.q.cols, if *lk == 0 { 1 } else { k.rows / lk });
        assert!(
            k.cols == w && v.cols == w && v.rows == k.rows && a.q.rows % seqs.max(1) == 0,
            "attention: shapes"
        );
        Seqs {
            q: self.read(a.q),
            k: self.read(k),
            v: self.read(v),
            lq: a.q.rows / seqs.max(1),
            lk: *lk,
            seqs,
            w,
            heads: a.heads,
            mask: masked.then(|| &self.io.mask[..k.rows]),
        }
    }

    /// Record `i`'s buffer, taken out of `self`.
    pub(super) fn take_record(&mut self, i: usize) -> Vec<F> {
        if self.slots.records.len() <= i {
            self.slots.records.resize_with(i + 1, Vec::new);
        }
        std::mem::take(&mut self.slots.records[i])
    }

    /// The elements of `t`.
    pub(super) fn read(&self, t: &Tensor<CpuBuf>) -> &[F] {
        assert!(t.is_dense(), "the CPU's ops take dense tensors");
        let all: &[F] = match t.buf {
            CpuBuf::Slot(s) => &self.slots.bufs[s.index()],
            CpuBuf::X => self.io.x,
            CpuBuf::Cond => self.io.cond,
            CpuBuf::Ctx => self.io.ctx,
            CpuBuf::DOut => self.io.d_out,
            CpuBuf::Step(v) => self.step(v),
            CpuBuf::Out | CpuBuf::DX => panic!("{:?} is written, not read, by a walk", t.buf),
        };
        &all[t.off..t.off + t.len()]
    }

    /// Run `f` with `out`'s elements taken out of `self` (so `f` may read every other tensor).
    pub(super) fn with_out<R>(&mut self, out: &Tensor<CpuBuf>, f: impl FnOnce(&Self, &mut [F]) -> R) -> R {
        assert!(out.is_dense(), "the CPU's ops take dense tensors");
        let range = out.off..out.off + out.len();
        match out.buf {
            CpuBuf::Slot(s) => {
                let mut v = std::mem::take(&mut self.slots.bufs[s.index()]);
                let r = f(self, &mut v[range]);
                self.slots.bufs[s.index()] = v;
                r
            }
            CpuBuf::Out | CpuBuf::DX => {
                let field =
                    |s: &mut Self| if out.buf == CpuBuf::Out { s.io.out.take() } else { s.io.dx.take() };
                let o = field(self).expect("the call has this output");
                let r = f(self, &mut o[range]);
                match out.buf {
                    CpuBuf::Out => self.io.out = Some(o),
                    _ => self.io.dx = Some(o),
                }
                r
            }
            b => panic!("{b:?} is an input of the call"),
        }
    }
}

pub(super) fn act_inplace<F: Scalar>(x: &mut [F], act: Act) {
    match act {
        Act::None => {}
        Act::Silu => x.iter_mut().for_each(|v| *v = silu(*v)),
        Act::Gelu => x.iter_mut().for_each(|v| *v = gelu(*v)),
        Act::Mish => x.iter_mut().for_each(|v| *v = kernels::mish(*v)),
    }
}

pub(super) fn act_grad<F: Scalar>(z: F, act: Act) -> F {
    match act {
        Act::None => F::one(),
        Act::Silu => silu_grad(z),
        Act::Gelu => gelu_grad(z),
        Act::Mish => kernels::mish_grad(z),
    }
}

/// The kernels' shape of `op` on `c` from `x [rows, in L]` to `y [rows, out L']`, checked.
pub(super) fn conv_shape<F>(x: &Tensor<CpuBuf>, c: &Conv1d<F>, op: ConvOp, y: &Tensor<CpuBuf>) -> ConvShape {
    assert!(x.cols % c.inp == 0 && x.rows == y.rows, "conv: shapes");
    let s = op.shape(c, x.rows, x.cols / c.inp);
    assert_eq!(y.cols, c.out * s.lout(), "conv: output shape");
    s
}

/// The kernels' shape of a GroupNorm over `x [rows, channels L]` into `y` of its shape.
pub(super) fn norm_shape(
    x: &Tensor<CpuBuf>,
    channels: usize,
    groups: usize,
    y: &Tensor<CpuBuf>,
) -> NormShape {
    assert!(x.cols % channels == 0 && (x.rows, x.cols) == (y.rows, y.cols), "group_norm: shapes");
    NormShape::new(x.rows, channels, x.cols / channels, groups)
}

/// The row stride of a per-channel vector `v [rows or 1, C]` over `y [rows, C L]`, and L.
pub(super) fn channel_vec(v: &Tensor<CpuBuf>, y: &Tensor<CpuBuf>) -> (usize, usize) {
    assert!(y.cols % v.cols == 0 && (v.rows == y.rows || v.rows == 1), "add_channels: shapes");
    (if v.rows == 1 { 0 } else { v.cols }, y.cols / v.cols)
}
