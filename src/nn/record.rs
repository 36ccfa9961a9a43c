//! What the CPU engine's entry points of a walk take: the step of a forward (one table or one
//! step per row) and the copies a tape keeps of a call's inputs.

use super::call::StepTable;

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
