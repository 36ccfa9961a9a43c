//! What a recorded forward keeps on the device for the backward of guidance's VJP
//! ([`super::vjp`]), written by [`super::forward`] and held by the engine between the two.

use super::buffer::GBuf;
use super::weights::Net;

/// What a recorded forward keeps on the device for `GpuBackend::record_backward`: one buffer
/// per saved activation, allocated by the forward from `Net::tape_lens` (the one place their
/// sizes are derived), read by the backward through these fields.
#[derive(Clone, Debug)]
pub struct Tape {
    /// Rows of the forward.
    pub(super) rows: usize,
    pub(super) net: NetTape,
}

/// The saved activations per architecture.
#[derive(Clone, Debug)]
pub(super) enum NetTape {
    /// The mlp's tape is in the workspace's slots ([`Slot::Stream`], [`Slot::PreAct`]).
    Mlp,
    Tf(Box<TfTape>),
    /// The unet1d's tape is its activations in the workspace's `Slot::Unet*` slots.
    Unet,
}

/// The transformer's tape (`rows L` sequence rows, `L = P + 1`).
#[derive(Clone, Debug)]
pub(super) struct TfTape {
    /// The residual stream entering each LayerNorm, `[slots, rows L, W]`, `slots = 1 + layers (2 +
    /// cross)`: ln1, (ln2,) ln3 of every layer, then `out_ln`.
    pub(super) s: GBuf,
    /// The number of those states (as the forward walked them).
    pub(super) slots: usize,
    /// Each layer's fused self-attention projection q|k|v, `[layers, rows L, 3W]`.
    pub(super) qkv: GBuf,
    /// Each layer's cross-attention queries, `[layers, rows L, W]` (context models).
    pub(super) q: Option<GBuf>,
    /// Each layer's MLP pre-activation, `[layers, rows L, R W]`.
    pub(super) z: GBuf,
    /// The chunk's scene: the per-layer K|V table, its key mask and its tokens (context models;
    /// frozen inputs the cross-attention backward reads).
    pub(super) scene: Option<(GBuf, GBuf, usize)>,
}

/// Tape buffer lengths (see [`Net::tape_lens`]).
#[derive(Clone, Copy, Debug)]
pub(super) enum TapeLens {
    /// `(h, z)` of [`MlpTape`].
    Mlp { h: usize, z: usize },
    /// `(s, qkv, q, z)` of [`TfTape`] (`q` 0 without context).
    Tf { s: usize, qkv: usize, q: usize, z: usize },
    /// The unet1d's largest slot.
    Unet { largest: usize },
}

impl TapeLens {
    /// The largest buffer.
    pub(super) fn largest(self) -> usize {
        match self {
            TapeLens::Mlp { h, z } => h.max(z),
            TapeLens::Tf { s, qkv, q, z } => s.max(qkv).max(q).max(z),
            TapeLens::Unet { largest } => largest,
        }
    }
}

impl Net {
    /// The lengths of the tape buffers of a forward of `rows` rows.
    pub(super) fn tape_lens(&self, rows: usize) -> TapeLens {
        match self {
            Net::Mlp(m) => {
                let (c, nb) = (&m.net.cfg, m.net.blocks.len());
                TapeLens::Mlp { h: (nb + 1) * rows * c.hidden, z: nb * rows * c.ratio * c.hidden }
            }
            Net::Tf(t) => {
                let nl = t.layers.len();
                let sl = rows * (t.cfg.tokens + 1) * t.cfg.width;
                let cross = t.ctx_in.is_some() as usize;
                TapeLens::Tf {
                    s: (1 + nl * (2 + cross)) * sl,
                    qkv: nl * 3 * sl,
                    q: cross * nl * sl,
                    z: nl * t.cfg.ratio * sl,
                }
            }
            Net::Unet(u) => TapeLens::Unet { largest: rows * u.net.largest_slot_per_row() },
        }
    }
}
