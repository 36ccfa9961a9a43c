//! The op interface a network is written over once (docs/architecture.md, "Networks over one op
//! interface"): each architecture's forward and backward is one generic walk over [`Ops`], and
//! each engine implements the ops once — the CPU eagerly with its own kernels
//! ([`super::cpu_ops::CpuOps`]), the GPU by recording its WGSL kernels into the command stream
//! (`gpu::net_ops::GpuOps`). What an engine does not do (the GPU does not train) is absent from
//! its types ([`NoGrads`]), not a run-time failure.
//!
//! Tensors are [`Tensor`] handles: an engine's buffer, an element offset and a row-major
//! `[rows, cols]` shape, checked by every op when it is called (recorded, on the GPU). Scratch
//! and tape buffers are named by [`Slot`], an enum, so the walks and the engines agree on them
//! by type.

use crate::error::Result;

/// An activation applied by an op.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Act {
    /// The identity.
    None,
    /// `x sigmoid(x)` ([`super::layers::silu`]).
    Silu,
    /// GELU, tanh approximation ([`super::layers::gelu`]).
    Gelu,
    /// `x tanh(softplus(x))` ([`super::kernels::mish`]), the unet1d's activation.
    Mish,
}

mod tensor;
pub use tensor::Tensor;

mod slot;
pub use slot::Slot;

/// A vector of the current step's table (shared by every row; [`super::StepTable`] on the CPU,
/// the uploaded time tables on the GPU).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum StepVec {
    /// The mlp's input bias `in_proj.bias + temb`.
    Input,
    /// Block `i`'s LayerNorm shift `ln.bias + t(silu(temb))`.
    Shift(usize),
    /// The step's `temb` itself (the transformer's time token, the unet1d's time vector).
    Temb,
}

/// Which row of an embedding table each row of a tensor takes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum EmbRows {
    /// Row `label_r` for the call's labels (the null label K where it has none).
    Labels,
    /// Row `r % n` (a position embedding of `n` positions over sequences of `n` rows).
    Cycle(usize),
}

/// Rows in groups: row `g * n + j` (`j < n`) of a dense tensor is row `g * stride + off + j` of
/// a strided one (the transformer's data tokens in their sequences: `n = P`, `stride = P + 1`,
/// `off = 1`; its time tokens: `n = 1`, `off = 0`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct RowMap {
    /// Rows of a group.
    pub n: usize,
    /// Rows between groups of the strided tensor.
    pub stride: usize,
    /// The group's first row in the strided tensor.
    pub off: usize,
}

/// The keys and values an [`Ops::attention`] attends to.
#[derive(Clone, Debug, PartialEq)]
pub enum Keys<B> {
    /// `k, v [seqs * lk, W]`: `seqs` sequences of `lk` keys, the queries `[seqs * lq, W]` split
    /// alike; with `masked`, only the keys the call's key padding mask marks real.
    Seq {
        /// The keys.
        k: Tensor<B>,
        /// The values.
        v: Tensor<B>,
        /// Keys per sequence.
        lk: usize,
        /// Whether the call's key padding mask applies.
        masked: bool,
    },
    /// Denoiser layer `i`'s cross-attention keys and values of the call's scene (projected once
    /// per scene, its real tokens only), shared by every query.
    Scene(usize),
}

/// One multi-head attention: `softmax(q k^T / sqrt(W / heads)) v` per head (the heads split the
/// width evenly), the heads' results side by side. Masked keys are skipped (never multiplied, so
/// not even a non-finite value of theirs reaches the output); a query with no real key gets
/// zeros.
#[derive(Clone, Debug, PartialEq)]
pub struct Attend<'a, B> {
    /// The queries `[nq, W]`.
    pub q: &'a Tensor<B>,
    /// What they attend to.
    pub keys: &'a Keys<B>,
    /// Heads.
    pub heads: usize,
}

/// Where an [`Ops::attention_dx`] writes the gradients of a sequence's keys and values.
#[derive(Clone, Copy, Debug)]
pub struct KvGrads<'a, B> {
    /// Of the keys.
    pub dk: &'a Tensor<B>,
    /// Of the values.
    pub dv: &'a Tensor<B>,
}

/// The bias of a [`Ops::linear`].
#[derive(Clone, Debug, PartialEq)]
pub enum Bias {
    /// None.
    None,
    /// The layer's own bias.
    Layer,
    /// A vector of the step table, in place of the layer's bias.
    Step(StepVec),
}

/// What a [`Ops::linear`] does with what its output held.
#[derive(Clone, Debug, PartialEq)]
pub enum Resid<B> {
    /// `out = f(x)`.
    None,
    /// `out += f(x)` (a residual stream updated in place).
    Accumulate,
    /// `out = f(x) + r` for a separate tensor `r` of the output's shape.
    Add(Tensor<B>),
}

/// The shift of a [`Ops::layer_norm`]: `y = (x - mean) rstd gamma + shift`.
#[derive(Clone, Debug, PartialEq)]
pub enum Shift<B> {
    /// The norm's own bias.
    Bias,
    /// A vector of the step table (the bias with a per-step term folded in).
    Step(StepVec),
    /// One shift per row, a tensor of the input's shape.
    Rows(Tensor<B>),
}

/// The parameter types of a network on one engine: what a Linear layer, a LayerNorm and an
/// embedding table are there (the CPU's weights, the GPU's offsets into its packed buffers).
pub trait Params {
    /// A Linear layer `y = x W^T + b`.
    type Lin: Linear;
    /// A LayerNorm.
    type Norm;
    /// An embedding table `[K + 1, H]`.
    type Emb;
    /// A Conv1d or ConvTranspose1d (the unet1d).
    type Conv: Conv;
}

/// What every engine's convolution tells a walk: its sizes. A Conv1d's weight is `[out, in, k]`,
/// a ConvTranspose1d's `[in, out, k]` (PyTorch's layouts); `inp` and `out` are the channels the
/// op reads and writes either way.
pub trait Conv {
    /// Input channels.
    fn inp(&self) -> usize;
    /// Output channels.
    fn out(&self) -> usize;
    /// Kernel size.
    fn kernel(&self) -> usize;
}

/// How a convolution op moves along positions: Conv1d or ConvTranspose1d with stride and zero
/// padding (docs/formats.md, "unet1d", *Layers*).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ConvOp {
    /// Stride.
    pub stride: usize,
    /// Zero padding on each side.
    pub pad: usize,
    /// ConvTranspose1d rather than Conv1d.
    pub transposed: bool,
}

impl ConvOp {
    /// A Conv1d of stride 1 with `pad` on each side.
    pub fn same(pad: usize) -> Self {
        Self { stride: 1, pad, transposed: false }
    }

    /// The output length of this op on `c` for an input of `lin` positions.
    pub fn lout(&self, c: &impl Conv, lin: usize) -> usize {
        self.shape(c, 1, lin).lout()
    }

    /// The kernels' shape of this op on `c` over `rows` rows of `lin` positions.
    pub fn shape(&self, c: &impl Conv, rows: usize, lin: usize) -> super::kernels::ConvShape {
        let make = if self.transposed {
            super::kernels::ConvShape::transposed
        } else {
            super::kernels::ConvShape::conv
        };
        make(rows, c.inp(), c.out(), lin, c.kernel(), self.stride, self.pad)
    }
}

/// What every engine's Linear layer tells a walk: its sizes.
pub trait Linear {
    /// Input width.
    fn inp(&self) -> usize;
    /// Output width.
    fn out(&self) -> usize;

    /// The layers `parts` (of one input width) as one layer whose outputs are theirs side by
    /// side, where the engine stores them so (the GPU packs an attention's q|k|v as one matrix
    /// and runs it as one GEMM); `None` where it does not, and a walk runs them one by one.
    fn stacked(parts: &[&Self]) -> Option<Self>
    where
        Self: Sized,
    {
        let _ = parts;
        None
    }
}

/// An uninhabited type: the parameters of an engine that takes no weight gradients, so that a
/// walk's gradient arguments are `None` there by type.
#[derive(Clone, Copy, Debug)]
pub enum Never {}

impl Linear for Never {
    fn inp(&self) -> usize {
        match *self {}
    }
    fn out(&self) -> usize {
        match *self {}
    }
}

impl Conv for Never {
    fn inp(&self) -> usize {
        match *self {}
    }
    fn out(&self) -> usize {
        match *self {}
    }
    fn kernel(&self) -> usize {
        match *self {}
    }
}

/// The gradients of an engine that does not train.
#[derive(Clone, Copy, Debug)]
pub struct NoGrads;

impl Params for NoGrads {
    type Lin = Never;
    type Norm = Never;
    type Emb = Never;
    type Conv = Never;
}

/// The step of a walk: the engine's step table shared by every row (sampling, guidance), or one
/// step per row (training; only engines whose `RowSteps` type is inhabited).
#[derive(Clone, Copy, Debug)]
pub enum Steps<'a, S: ?Sized> {
    /// The table the engine was given for this call.
    Table,
    /// One step per row.
    Rows(&'a S),
}

/// The operations networks are written over. Every op checks the shapes it is given (a
/// mismatch is a bug in a walk and panics); all tensors are f32 on the GPU and `F` on the CPU.
pub trait Ops {
    /// An engine buffer.
    type Buf: Clone;
    /// The network's parameters on this engine.
    type P: Params;
    /// Weight gradients ([`NoGrads`] where the engine does not train).
    type G: Params;
    /// Per-row steps (training): `[usize]` on the CPU, [`Never`] where there are none.
    type RowSteps: ?Sized;

    /// The buffer of `slot` holding at least `len * rows * cols` elements, as a `[rows, cols]`
    /// tensor (the first of `len`, see [`Tensor::nth`]).
    fn scratch(&mut self, slot: Slot, rows: usize, cols: usize, len: usize) -> Result<Tensor<Self::Buf>>;

    /// `out = act(x W^T + bias) (+ resid)`.
    fn linear(
        &mut self,
        x: &Tensor<Self::Buf>,
        l: &<Self::P as Params>::Lin,
        out: &Tensor<Self::Buf>,
        bias: Bias,
        resid: Resid<Self::Buf>,
        act: Act,
    );

    /// `out_r = x_r W^T + b + pos[r % n]`: a Linear layer plus row `r % n` of a position table
    /// `[n, W]` (the transformer's data tokens). This body adds the bias, then the table's row
    /// (in [`Slot::Positions`]); an engine may add the two as one vector (the GPU packs its
    /// position table with the layer's bias folded in, and adds it as the GEMM's bias).
    fn linear_pos(
        &mut self,
        x: &Tensor<Self::Buf>,
        l: &<Self::P as Params>::Lin,
        pos: &<Self::P as Params>::Emb,
        n: usize,
        out: &Tensor<Self::Buf>,
    ) -> Result<()> {
        let p = self.scratch(Slot::Positions, out.rows, out.cols, 1)?;
        self.emb_rows(pos, EmbRows::Cycle(n), &p, false);
        self.linear(x, l, out, Bias::Layer, Resid::Add(p), Act::None);
        Ok(())
    }

    /// `out = (x - mean) rstd gamma + shift` per row (biased variance, eps 1e-5).
    fn layer_norm(
        &mut self,
        x: &Tensor<Self::Buf>,
        n: &<Self::P as Params>::Norm,
        shift: Shift<Self::Buf>,
        out: &Tensor<Self::Buf>,
    );

    /// `out = act(z)` elementwise (`out` may be `z`).
    fn act(&mut self, z: &Tensor<Self::Buf>, out: &Tensor<Self::Buf>, act: Act);

    /// Every element of `t` set to `value`.
    fn fill(&mut self, t: &Tensor<Self::Buf>, value: f32);

    /// `dst = src`.
    fn copy(&mut self, src: &Tensor<Self::Buf>, dst: &Tensor<Self::Buf>);

    /// `out = a + b` elementwise.
    fn add(&mut self, a: &Tensor<Self::Buf>, b: &Tensor<Self::Buf>, out: &Tensor<Self::Buf>);

    /// `out_r (=, or += with accumulate) emb[i_r]` with the rows `i_r` that `rows` says.
    fn emb_rows(
        &mut self,
        emb: &<Self::P as Params>::Emb,
        rows: EmbRows,
        out: &Tensor<Self::Buf>,
        accumulate: bool,
    );

    /// Every row of `out` set to the step table's vector `v`.
    fn step_rows(&mut self, v: StepVec, out: &Tensor<Self::Buf>);

    /// Each row of the dense `src` into its row of the strided `dst` (see [`RowMap`]); the other
    /// rows of `dst` stay.
    fn scatter_rows(&mut self, src: &Tensor<Self::Buf>, map: RowMap, dst: &Tensor<Self::Buf>);

    /// The rows of the strided `src` that `map` names into the dense `dst`.
    fn gather_rows(&mut self, src: &Tensor<Self::Buf>, map: RowMap, dst: &Tensor<Self::Buf>);

    /// Multi-head attention of `a` into `out [q.rows, W]`. With `record = Some(i)` the engine
    /// keeps what [`Ops::attention_dx`] of the same `i` reads besides its arguments.
    fn attention(&mut self, a: &Attend<Self::Buf>, out: &Tensor<Self::Buf>, record: Option<usize>);

    /// The backward of the [`Ops::attention`] of `a` recorded as `record`, for `d_out`: writes
    /// `dq`, and for keys of a [`Keys::Seq`] the keys' and values' gradients into `dkv` (a
    /// scene's are constants).
    fn attention_dx(
        &mut self,
        a: &Attend<Self::Buf>,
        d_out: &Tensor<Self::Buf>,
        dq: &Tensor<Self::Buf>,
        dkv: Option<KvGrads<Self::Buf>>,
        record: usize,
    );

    /// The sinusoidal embedding of each row's step into `out [rows, E]`.
    fn sinusoid(&mut self, steps: &Self::RowSteps, out: &Tensor<Self::Buf>);

    /// `dx (=, or += with accumulate) dy W`, the input gradient of `y = x W^T + b`; with
    /// `act_grad = (act, z)` the product is multiplied by `act'(z)` first (then `accumulate` is
    /// false).
    fn linear_dx(
        &mut self,
        dy: &Tensor<Self::Buf>,
        l: &<Self::P as Params>::Lin,
        dx: &Tensor<Self::Buf>,
        act_grad: Option<(Act, &Tensor<Self::Buf>)>,
        accumulate: bool,
    );

    /// On a gradient: `W += dy^T x`, `b += sum_rows dy`.
    fn linear_dw(&mut self, g: &mut <Self::G as Params>::Lin, x: &Tensor<Self::Buf>, dy: &Tensor<Self::Buf>);

    /// The input gradient of [`Ops::layer_norm`] at its input `x` for `dy`, written or added
    /// into `dx`, and with `grad` the norm's weight gradients added (any shift's gradient is
    /// `dy` itself).
    fn layer_norm_dx(
        &mut self,
        x: &Tensor<Self::Buf>,
        n: &<Self::P as Params>::Norm,
        dy: &Tensor<Self::Buf>,
        dx: &Tensor<Self::Buf>,
        accumulate: bool,
        grad: Option<&mut <Self::G as Params>::Norm>,
    );

    /// On a gradient: `emb[i_r] += dy_r` with the rows `i_r` that `rows` says (in row order).
    fn emb_rows_dw(&mut self, g: &mut <Self::G as Params>::Emb, rows: EmbRows, dy: &Tensor<Self::Buf>);

    /// `out = a + b act'(z)` elementwise.
    fn add_act_grad(
        &mut self,
        a: &Tensor<Self::Buf>,
        b: &Tensor<Self::Buf>,
        z: &Tensor<Self::Buf>,
        act: Act,
        out: &Tensor<Self::Buf>,
    );

    // The unet1d's ops. Its activations are channel-major per row: a `[rows, c L]` tensor holds
    // row r's channel c at position l in column `c L + l` (docs/formats.md, "unet1d").

    /// The step table's vector `v` as a `[1, cols]` tensor (read only).
    fn step_tensor(&mut self, v: StepVec, cols: usize) -> Tensor<Self::Buf>;

    /// The unet1d's sinusoidal embedding of each row's step (diffusers' `k = t - 1`) into
    /// `out [rows, E]` ([`super::kernels::unet_time_embedding`]).
    fn unet_sinusoid(&mut self, steps: &Self::RowSteps, out: &Tensor<Self::Buf>);

    /// `out (=, or += with accumulate) conv(x) + bias`: `x [rows, in L]` to `out [rows, out L']`.
    fn conv(
        &mut self,
        x: &Tensor<Self::Buf>,
        c: &<Self::P as Params>::Conv,
        op: ConvOp,
        out: &Tensor<Self::Buf>,
        accumulate: bool,
    );

    /// `dx (+)= conv'^T dy`, the input gradient of [`Ops::conv`].
    fn conv_dx(
        &mut self,
        dy: &Tensor<Self::Buf>,
        c: &<Self::P as Params>::Conv,
        op: ConvOp,
        dx: &Tensor<Self::Buf>,
        accumulate: bool,
    );

    /// On a gradient: the weight and bias gradients of [`Ops::conv`] at input `x` for `dy`.
    fn conv_dw(
        &mut self,
        g: &mut <Self::G as Params>::Conv,
        x: &Tensor<Self::Buf>,
        op: ConvOp,
        dy: &Tensor<Self::Buf>,
    );

    /// GroupNorm of `channels` channels in `groups` groups over each row `x [rows, channels L]`
    /// (eps 1e-5, biased variance), with the norm's weight and bias.
    fn group_norm(
        &mut self,
        x: &Tensor<Self::Buf>,
        n: &<Self::P as Params>::Norm,
        channels: usize,
        groups: usize,
        out: &Tensor<Self::Buf>,
    );

    /// The input gradient of [`Ops::group_norm`] at `x` for `dy`, written or added into `dx`,
    /// and with `grad` the norm's weight gradients added.
    #[allow(clippy::too_many_arguments)]
    fn group_norm_dx(
        &mut self,
        x: &Tensor<Self::Buf>,
        n: &<Self::P as Params>::Norm,
        channels: usize,
        groups: usize,
        dy: &Tensor<Self::Buf>,
        dx: &Tensor<Self::Buf>,
        accumulate: bool,
        grad: Option<&mut <Self::G as Params>::Norm>,
    );

    /// `dx (=, or += with accumulate) dy act'(z)` elementwise.
    fn act_dx(
        &mut self,
        z: &Tensor<Self::Buf>,
        dy: &Tensor<Self::Buf>,
        dx: &Tensor<Self::Buf>,
        act: Act,
        accumulate: bool,
    );

    /// `y[r, c, l] += v[r, c]` for `v [rows, C]` (or `[1, C]`: one vector for every row) and
    /// `y [rows, C L]`: a vector per channel added at every position.
    fn add_channels(&mut self, v: &Tensor<Self::Buf>, y: &Tensor<Self::Buf>);

    /// On a gradient: `dv[r, c] += sum_l dy[r, c, l]`, the vector's gradient of
    /// [`Ops::add_channels`] (`dv [rows, C]`).
    fn add_channels_dv(&mut self, dy: &Tensor<Self::Buf>, dv: &Tensor<Self::Buf>);

    /// Per row, `out = a ++ b` (`[rows, ca] ++ [rows, cb]`: the channel concatenation of
    /// channel-major rows of equal length).
    fn cat(&mut self, a: &Tensor<Self::Buf>, b: &Tensor<Self::Buf>, out: &Tensor<Self::Buf>);

    /// The gradient of [`Ops::cat`]: `da += d[:, ..ca]`, `db += d[:, ca..]`.
    fn cat_dx(&mut self, d: &Tensor<Self::Buf>, da: &Tensor<Self::Buf>, db: &Tensor<Self::Buf>);

    /// Per row, `x [a, b]` to `out [b, a]` (`out[r, j, i] = x[r, i, j]`): `(a, b) = (H, C)` turns
    /// dmc's time-major sample channel-major, `(C, H)` back; each is the other's gradient.
    fn transpose(&mut self, x: &Tensor<Self::Buf>, out: &Tensor<Self::Buf>, a: usize, b: usize);
}

/// `Clone` and `Debug` for a struct generic over [`Params`], where its parameter types have them
/// (derive would ask them of the marker type instead).
macro_rules! params_struct_impls {
    ($name:ident { $($f:ident),* $(,)? }) => {
        impl<P: $crate::nn::ops::Params> Clone for $name<P>
        where
            P::Lin: Clone,
            P::Norm: Clone,
            P::Emb: Clone,
            P::Conv: Clone,
        {
            fn clone(&self) -> Self {
                Self { $($f: self.$f.clone()),* }
            }
        }
        impl<P: $crate::nn::ops::Params> std::fmt::Debug for $name<P>
        where
            P::Lin: std::fmt::Debug,
            P::Norm: std::fmt::Debug,
            P::Emb: std::fmt::Debug,
            P::Conv: std::fmt::Debug,
        {
            fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
                f.debug_struct(stringify!($name))$(.field(stringify!($f), &self.$f))*.finish()
            }
        }
    };
}
pub(crate) use params_struct_impls;
