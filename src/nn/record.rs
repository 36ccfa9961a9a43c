//! One forward walk per network (docs/architecture.md, "Engines": the engine's forward, and the recorded
//! forward its VJP and weight gradients read): each walk takes a [`Recorder`] that is either nothing (`()`,
//! the inference forward) or a tape, so the plain and the recorded forward cannot drift apart.

use super::call::StepTable;

/// What a forward walk keeps for its backward: nothing or a tape `T`.
pub(crate) trait Recorder<T> {
    /// The tape to write into, `None` when nothing is recorded.
    fn tape(&mut self) -> Option<&mut T>;
}

/// Record nothing: every `tape()` is a constant `None`, so the walk compiles to the plain forward.
impl<T> Recorder<T> for () {
    #[inline(always)]
    fn tape(&mut self) -> Option<&mut T> {
        None
    }
}

impl<T> Recorder<T> for &mut T {
    #[inline(always)]
    fn tape(&mut self) -> Option<&mut T> {
        Some(&mut **self)
    }
}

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
