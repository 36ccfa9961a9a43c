//! What one call of a network takes besides its weights and `x`: the step's time table, the
//! per-row inputs and the reusable scratch. Every architecture and both engines' callers use
//! these, so they live apart from the architectures and from [`super::Denoiser`] that dispatches
//! to them.

use super::attention::{AttnScratch, CachedKv};
use super::ops::Slot;
use super::scalar::Scalar;

/// The time path of one step `t`, shared by every row (docs/formats.md, "Model files": a per-step table, not
/// per-trajectory work). Built by [`super::Denoiser::step_table`].
#[derive(Clone, Debug)]
pub struct StepTable<F> {
    /// The step it was built for.
    pub t: usize,
    /// `temb = time.l2(silu(time.l1(emb(t))))`, `[H]` (mlp) or `[W]` (transformer).
    pub temb: Vec<F>,
    /// mlp: `blocks.i.t(silu(temb))` for each block i; empty for the transformer.
    pub block_t: Vec<Vec<F>>,
    /// mlp: `in_proj.bias + temb`, the input layer's bias at this step.
    pub(crate) h_bias: Vec<F>,
    /// mlp: `blocks.i.ln.bias + block_t[i]`, folded into the LayerNorm pass.
    pub(crate) block_shift: Vec<Vec<F>>,
}

/// Per-row inputs besides `x` and `t`. Rows are those of the `x` passed to the same call.
#[derive(Clone, Copy, Debug)]
pub struct Extra<'a, F> {
    /// Global condition `[rows, C]` (mlp with `cond_dim`); required exactly when the model has one.
    pub cond: Option<&'a [F]>,
    /// Label per row, `0..=K`, where `K` is the null label (classifier-free guidance's
    /// unconditional pass). `None` on a conditional model means the null label for every row;
    /// must be `None` on a model without labels.
    pub labels: Option<&'a [u32]>,
    /// The scene every row of the call belongs to (transformer with `ctx_dim`); required exactly
    /// when the model has context. Rows of different scenes go in different calls.
    pub ctx: Option<&'a SceneContext<F>>,
}

impl<F> Default for Extra<'_, F> {
    fn default() -> Self {
        Self { cond: None, labels: None, ctx: None }
    }
}

/// Reusable scratch of [`super::Denoiser::forward`]: grows to the largest call and then allocates
/// nothing (matrixmultiply's own packing buffers aside).
#[derive(Clone, Debug, Default)]
pub struct Workspace<F> {
    /// The slots of walks over the op interface.
    pub(crate) slots: Slots<F>,
}

impl<F: Scalar> Workspace<F> {
    /// An empty workspace.
    pub fn new() -> Self {
        Self::default()
    }
}

/// One encoded scene: the encoder output and every layer's cross-attention keys and values of
/// its real tokens, computed once by [`super::Denoiser::encode_context`] and shared by every row
/// and step of that scene.
#[derive(Clone, Debug)]
pub struct SceneContext<F> {
    /// Number of context tokens M, masked ones included.
    pub tokens: usize,
    /// Key padding mask `[M]`, true = a real token.
    pub mask: Vec<bool>,
    /// Encoder output `e [M, W]` (rows of masked tokens are not meaningful).
    pub encoded: Vec<F>,
    /// Per denoiser layer, `cross_attn.{k,v}(e)` of the real tokens only.
    pub(crate) kv: Vec<CachedKv<F>>,
}

impl<F> SceneContext<F> {
    /// Number of real (unmasked) tokens.
    pub fn real_tokens(&self) -> usize {
        self.mask.iter().filter(|&&m| m).count()
    }
}

/// One growable buffer per [`Slot`]: a walk's scratch and tape. Grows to the largest call and
/// then allocates nothing.
#[derive(Clone, Debug)]
pub struct Slots<F> {
    pub(super) bufs: [Vec<F>; Slot::COUNT],
    /// One row of a per-row LayerNorm shift.
    pub(super) row: Vec<F>,
    /// The attention kernels' scratch.
    pub(super) attn: AttnScratch<F>,
    /// What each recorded attention keeps for its backward (its weights), by record.
    pub(super) records: Vec<Vec<F>>,
}

impl<F> Default for Slots<F> {
    fn default() -> Self {
        Self {
            bufs: std::array::from_fn(|_| Vec::new()),
            row: Vec::new(),
            attn: AttnScratch::default(),
            records: Vec::new(),
        }
    }
}
