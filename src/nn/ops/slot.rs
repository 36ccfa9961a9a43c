//! The scratch and tape buffers of the walks, by role ([`Slot`]).

/// The scratch and tape buffers of a walk, by role. An engine keeps one buffer per slot, grown to
/// the largest request; a walk asks [`super::Ops::scratch`] for the shape it needs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Slot {
    /// The residual stream `[rows, H]`; on a tape, one state per LayerNorm input.
    Stream,
    /// A LayerNorm's output.
    Normed,
    /// The hidden layer of an MLP block (after its activation).
    Hidden,
    /// Tape: each block's pre-activation.
    PreAct,
    /// Tape (weight gradients): each block's LayerNorm output.
    NormedKept,
    /// The once-per-chunk part of the mlp's input: `cond_proj(c) + label_emb[l]`.
    Base,
    /// Per-row steps: the sinusoidal embedding `[rows, E]`.
    TimeSin,
    /// Per-row steps: `time.l1(emb)` before its activation.
    TimeZ,
    /// Per-row steps: `silu(time.l1(emb))`.
    TimeS,
    /// Per-row steps: `temb`.
    Temb,
    /// Per-row steps: `temb + base`, the input's residual.
    TembBase,
    /// Per-row steps: `silu(temb)`.
    TembSilu,
    /// Per-row steps: a block's LayerNorm shift `ln.bias + t(silu(temb))`.
    Shift,
    /// Backward: the gradient of the residual stream.
    GradStream,
    /// Backward: the gradient of a LayerNorm's output.
    GradNormed,
    /// Backward: the gradient of a block's pre-activation.
    GradPreAct,
    /// Backward: the recomputed activation of a block (weight gradients).
    Recomputed,
    /// Backward: the gradient of `silu(temb)` summed over blocks.
    GradTembSilu,
    /// Backward: the gradient of `temb`.
    GradTemb,
    /// Backward: the gradient of `silu(time.l1(emb))`.
    GradTimeS,
    /// Attention: the queries; on a tape, one per attention layer.
    Q,
    /// Attention: the keys (self-attention; on a tape, one per layer).
    K,
    /// Attention: the values (self-attention; on a tape, one per layer).
    V,
    /// Attention: a fused q|k|v projection `[rows, 3W]` (engines that stack the three layers);
    /// on a tape, one per layer.
    Qkv,
    /// Tape: a cross-attention's keys of per-row scenes, one per layer.
    CrossK,
    /// Tape: a cross-attention's values of per-row scenes, one per layer.
    CrossV,
    /// Attention: the result before the output projection; on a tape, one per attention layer.
    AttnOut,
    /// The transformer's data tokens `[rows * P, W]` (and the rows `out_ln` reads).
    Tokens,
    /// The transformer's data tokens after `out_ln`.
    TokensNormed,
    /// `pos_emb` of each data token, `[rows * P, W]`.
    Positions,
    /// The transformer's time token of each row `[rows, W]`.
    TimeToken,
    /// The context encoder's stream `[rows * M, W]`; on a tape, one state per LayerNorm input.
    EncStream,
    /// Tape: each context encoder LayerNorm's output.
    EncNormedKept,
    /// Tape: each context encoder MLP's pre-activation.
    EncPreAct,
    /// Tape: the context encoder's queries, keys, values and attention results, one per layer.
    EncQ,
    /// See [`Slot::EncQ`].
    EncK,
    /// See [`Slot::EncQ`].
    EncV,
    /// See [`Slot::EncQ`].
    EncAttnOut,
    /// Tape: the context encoder's fused q|k|v projections, one per layer ([`Slot::Qkv`]).
    EncQkv,
    /// Backward: the gradient of an attention result (before its output projection).
    GradAttn,
    /// Backward: the gradient of the queries.
    GradQ,
    /// Backward: the gradient of the keys.
    GradK,
    /// Backward: the gradient of the values.
    GradV,
    /// Backward: the gradient of a fused q|k|v projection ([`Slot::Qkv`]).
    GradQkv,
    /// Backward: the gradient of the context encoder's stream.
    GradEnc,
    /// Backward: the gradient of the data tokens.
    GradTokens,
    /// Backward: the gradient of the time token.
    GradTimeToken,
    // The unet1d's slots (`nn::unet1d`): each holds every activation of its role at its own
    // offset, laid out once per call, so that no op reads and writes the same buffer.
    /// unet1d: the stream between layers, even positions.
    UnetStreamA,
    /// unet1d: the stream between layers, odd positions.
    UnetStreamB,
    /// unet1d: each up block's `cat(h, skip)`.
    UnetCat,
    /// unet1d: each first convolution's output.
    UnetConvIn,
    /// unet1d: each first GroupNorm's output.
    UnetNormIn,
    /// unet1d: `mish(norm) + time projection`, the second convolution's input.
    UnetMid,
    /// unet1d: each second convolution's output.
    UnetConvOut,
    /// unet1d: each second GroupNorm's output.
    UnetNormOut,
    /// unet1d: each residual block's time projection `time_emb(mish(temb))`.
    UnetTproj,
    /// unet1d per-row steps: the sinusoidal embedding.
    UnetEmb,
    /// unet1d per-row steps: `time_mlp.linear_1(emb)`.
    UnetTimeZ,
    /// unet1d per-row steps: `mish(time_mlp.linear_1(emb))`.
    UnetTimeS,
    /// unet1d per-row steps: `temb`.
    UnetTemb,
    /// unet1d: `temb + cond_proj(c) + label_emb[l]` (models with either).
    UnetTembBase,
    /// unet1d: `mish` of the time vector every residual block projects.
    UnetTembMish,
    /// unet1d backward: the gradient of [`Slot::UnetStreamA`].
    UnetGradA,
    /// unet1d backward: the gradient of [`Slot::UnetStreamB`].
    UnetGradB,
    /// unet1d backward: the gradient of [`Slot::UnetCat`].
    UnetGradCat,
    /// unet1d backward: a GroupNorm output's gradient.
    UnetGradNorm,
    /// unet1d backward: a convolution output's gradient.
    UnetGradConv,
    /// unet1d backward: the gradient of a [`Slot::UnetMid`].
    UnetGradMid,
    /// unet1d backward: a time projection's gradient.
    UnetGradTproj,
    /// unet1d backward: the gradient of [`Slot::UnetTembMish`].
    UnetGradTembMish,
    /// unet1d backward: the gradient of the time vector before its Mish.
    UnetGradTemb,
    /// unet1d backward: the gradient of [`Slot::UnetTimeS`].
    UnetGradTimeS,
}

impl Slot {
    /// How many slots there are (engines keep an array of this length).
    pub const COUNT: usize = Slot::UnetGradTimeS as usize + 1;

    /// Its index in such an array.
    pub fn index(self) -> usize {
        self as usize
    }
}
