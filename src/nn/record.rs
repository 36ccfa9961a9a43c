//! What the CPU engine's entry points of a walk take: the step of a forward (one table or one
//! step per row) and the copies a tape keeps of a call's inputs.

use super::call::StepTable;
use super::cpu_ops::{CpuBuf, CpuIo};
use super::ops::{Steps, Tensor};

/// The step of a forward: one table for every row (inference, guidance), or one step per row
/// (training, recorded only: the time path then gets gradients).
#[derive(Clone, Copy, Debug)]
pub(crate) enum TimeIn<'a, F> {
    Table(&'a StepTable<F>),
    Rows(&'a [usize]),
}

impl<F> TimeIn<'_, F> {
    /// Whether each row has its own step.
    pub(crate) fn per_row(&self) -> bool {
        matches!(self, TimeIn::Rows(_))
    }
}

/// `dst = src`, reusing `dst`'s allocation.
pub(crate) fn keep<F: Copy>(dst: &mut Vec<F>, src: &[F]) {
    dst.clear();
    dst.extend_from_slice(src);
}

/// What every architecture's CPU tape keeps of a recorded call besides its slots: the rows, the
/// steps, the sample, the global condition and the labels, which its backward reads again.
#[derive(Clone, Debug, Default)]
pub(crate) struct CallTape<F> {
    pub(crate) rows: usize,
    /// One step per row (the time path was recorded and gets gradients).
    pub(crate) per_row: bool,
    pub(crate) ts: Vec<usize>,
    pub(crate) x: Vec<F>,
    /// The global condition `[rows, C]` (empty without one).
    pub(crate) cond: Vec<F>,
    /// The call's labels, when it had any (`labels` reused across calls).
    pub(crate) has_labels: bool,
    pub(crate) labels: Vec<u32>,
}

impl<F: Copy> CallTape<F> {
    /// Keep the inputs of a call of `rows` rows: `x [rows, D]` and the condition as given.
    pub(crate) fn keep(&mut self, x: &[F], rows: usize, time: TimeIn<F>, cond: &[F], labels: Option<&[u32]>) {
        (self.rows, self.per_row) = (rows, time.per_row());
        keep(&mut self.x, x);
        keep(&mut self.cond, cond);
        self.ts.clear();
        if let TimeIn::Rows(ts) = time {
            self.ts.extend_from_slice(ts);
        }
        self.has_labels = labels.is_some();
        keep(&mut self.labels, labels.unwrap_or(&[]));
    }

    /// The call's labels (`None`: the null label for every row).
    pub(crate) fn labels(&self) -> Option<&[u32]> {
        self.has_labels.then_some(&self.labels[..])
    }

    /// The steps the call was recorded at.
    pub(crate) fn steps(&self) -> Steps<'_, [usize]> {
        if self.per_row {
            Steps::Rows(&self.ts[..])
        } else {
            Steps::Table
        }
    }

    /// The slices of the backward: the kept sample and condition, the cotangent `d_out [rows,
    /// D]` and, where wanted, the input gradient `d_x`.
    pub(crate) fn backward_io<'a>(
        &'a self,
        d: usize,
        d_out: &'a [F],
        d_x: Option<&'a mut [F]>,
    ) -> CpuIo<'a, F> {
        let n = self.rows * d;
        CpuIo {
            x: &self.x,
            cond: &self.cond,
            d_out: &d_out[..n],
            dx: d_x.map(|v| &mut v[..n]),
            ..Default::default()
        }
    }
}

/// The call's tensors `x [rows, D]` and, where the model reads one (`cond_dim`) and the call
/// has one, its condition `[rows, C]`.
pub(crate) fn call_tensors(
    rows: usize,
    d: usize,
    cond: Option<usize>,
) -> (Tensor<CpuBuf>, Option<Tensor<CpuBuf>>) {
    (Tensor::new(CpuBuf::X, rows, d), cond.map(|c| Tensor::new(CpuBuf::Cond, rows, c)))
}

/// The backward's output tensors: `d_out [rows, D]` and, where wanted, `dx`.
pub(crate) fn grad_tensors(rows: usize, d: usize, has_dx: bool) -> (Tensor<CpuBuf>, Option<Tensor<CpuBuf>>) {
    (Tensor::new(CpuBuf::DOut, rows, d), has_dx.then(|| Tensor::new(CpuBuf::DX, rows, d)))
}
