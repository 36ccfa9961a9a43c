//! What a recorded forward keeps for the backward of guidance's VJP (`gpu::walks`): the
//! activations themselves stay in the workspace's slots, where the walk of the network put them
//! (`nn::ops::Slot`); the engine holds what binds the backward to that forward.

use super::weights::Net;

/// What a walk binds of its chunk: its rows, whether it has labels, its scene's tokens.
#[derive(Clone, Copy, Debug)]
pub(super) struct Bind {
    pub(super) rows: usize,
    pub(super) labels: bool,
    pub(super) ctx_tokens: usize,
}

/// A recorded forward, held by the engine for `GpuBackend::record_backward`.
#[derive(Clone, Debug)]
pub struct Tape {
    /// The chunk the forward bound (rows, labels, the scene's tokens).
    pub(super) at: Bind,
    pub(super) net: NetTape,
}

/// The architecture whose walk recorded it.
#[derive(Clone, Copy, Debug)]
pub(super) enum NetTape {
    Mlp,
    Tf,
    Unet,
}

impl Net {
    /// The elements one row takes in the largest slot of a forward that keeps a tape and its
    /// backward (an engine's bound on the rows of one recorded forward).
    pub(super) fn largest_slot_per_row(&self) -> usize {
        match self {
            Net::Mlp(m) => {
                let (c, nb) = (&m.net.cfg, m.net.blocks.len());
                ((nb + 1) * c.hidden).max(nb * c.ratio * c.hidden).max(c.ratio * c.hidden)
            }
            Net::Tf(t) => t.largest_slot_per_row(),
            Net::Unet(u) => u.net.largest_slot_per_row(),
        }
    }
}
