//! `gemm.wgsl`: fused GEMM + bias + activation (+ residual), and the transposed GEMM of the
//! backward (`WT`) with the activation's derivative fused. The activation codes are defined once,
//! in `activation.wgsl`, and [`Act`] is checked against them.

use super::super::buffer::GBuf;
use super::super::recorder::Recorder;
use super::super::shaders::Kernel;
use super::{read, write, Interface};

/// The storage bindings of `gemm.wgsl` (every variant).
pub(crate) const INTERFACE: Interface = Interface {
    storage: &[read("a"), read("w"), read("bias"), read("resid"), write("out")],
    params: GemmParams::LAYOUT,
};

params! {
"GemmParams"
/// `gemm.wgsl` GemmParams: `out = act(A W^T + bias) (+ residual)`.
pub struct GemmParams {
    /// Rows M of A and out.
    pub m: u32,
    /// Columns N of out (rows of W).
    pub n: u32,
    /// Depth K.
    pub k: u32,
    /// Row stride of A.
    pub lda: u32,
    /// Row stride of out.
    pub ldo: u32,
    /// Offset of A.
    pub a_off: u32,
    /// Offset of W.
    pub w_off: u32,
    /// Offset of the bias.
    pub bias_off: u32,
    /// 0: no bias; else row `i % bias_rows` of a `[bias_rows, N]` table.
    pub bias_rows: u32,
    /// Offset of the residual.
    pub resid_off: u32,
    /// [`Act`] as u32.
    pub act: u32,
    /// [`Resid`] as u32.
    pub resid_mode: u32,
    /// A's row groups: rows per group.
    pub a_group: u32,
    /// A's row groups: stride between groups.
    pub a_gstride: u32,
    /// A's row groups: offset of the first.
    pub a_goff: u32,
    /// out's row groups: rows per group.
    pub o_group: u32,
    /// out's row groups: stride between groups.
    pub o_gstride: u32,
    /// out's row groups: offset of the first.
    pub o_goff: u32,
    /// Row stride of the residual.
    pub ldr: u32,
    /// Offset of out.
    pub out_off: u32,
}
}

/// The activation fused into a GEMM (`activation.wgsl`'s `ACT_*` codes).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Act {
    /// The identity (`ACT_NONE`).
    None = 0,
    /// `x sigmoid(x)` (`ACT_SILU`).
    Silu = 1,
    /// GELU, tanh approximation (`ACT_GELU`).
    Gelu = 2,
}

impl Act {
    /// Every activation.
    pub const ALL: [Act; 3] = [Act::None, Act::Silu, Act::Gelu];

    /// The WGSL code of the activation (`ACT_NONE`, `ACT_SILU`, `ACT_GELU`).
    pub const fn code(self) -> u32 {
        self as u32
    }

    /// The WGSL code of "times the derivative at the pre-activation" (`ACT_NONE`,
    /// `ACT_SILU_GRAD`, `ACT_GELU_GRAD`): the backward epilogue of [`Recorder::gemm_t`].
    pub const fn grad_code(self) -> u32 {
        match self {
            Act::None => 0,
            Act::Silu => 3,
            Act::Gelu => 4,
        }
    }

    /// The name of its WGSL constant without `ACT_` (`NONE`, `SILU`, `GELU`).
    pub const fn wgsl_name(self) -> &'static str {
        match self {
            Act::None => "NONE",
            Act::Silu => "SILU",
            Act::Gelu => "GELU",
        }
    }
}

/// The residual fused into a GEMM.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Resid {
    /// `out = f(x)`.
    None = 0,
    /// `out += f(x)` (the residual stream is the output buffer itself).
    Accumulate = 1,
    /// `out = resid + f(x)` from a separate buffer.
    Buffer = 2,
}

impl GemmParams {
    /// A plain `[m, k] x [n, k]^T -> [m, n]` with contiguous rows, weights at `w_off`, bias at
    /// `bias_off` (one row), no activation or residual.
    pub fn linear(m: usize, n: usize, k: usize, w_off: u32, bias_off: u32) -> Self {
        let (m, n, k) = (m as u32, n as u32, k as u32);
        Self {
            m,
            n,
            k,
            lda: k,
            ldo: n,
            w_off,
            bias_off,
            bias_rows: 1,
            a_group: m.max(1),
            o_group: m.max(1),
            ldr: n,
            ..Default::default()
        }
    }
    /// The activation `a` fused into the epilogue.
    pub fn act(mut self, a: Act) -> Self {
        self.act = a.code();
        self
    }
    /// The residual `r` fused into the epilogue.
    pub fn resid(mut self, r: Resid) -> Self {
        self.resid_mode = r as u32;
        self
    }
    /// Backward epilogue (with [`Recorder::gemm_t`]): multiply by `a`'s derivative at the
    /// pre-activation `z` read from the `resid` binding at `resid_off + i * ldr + j`.
    pub fn act_grad(mut self, a: Act) -> Self {
        self.act = a.grad_code();
        self
    }
    /// No bias.
    pub fn no_bias(mut self) -> Self {
        self.bias_rows = 0;
        self
    }
    /// Read A row `(i / group) * stride + off + i % group`.
    pub fn map_a(mut self, group: usize, stride: usize, off: usize) -> Self {
        (self.a_group, self.a_gstride, self.a_goff) = (group as u32, stride as u32, off as u32);
        self
    }
    /// Write output row `(i / group) * stride + off + i % group`.
    pub fn map_out(mut self, group: usize, stride: usize, off: usize) -> Self {
        (self.o_group, self.o_gstride, self.o_goff) = (group as u32, stride as u32, off as u32);
        self
    }
}

/// The fixed default GEMM tile `(TM, TN, BK)` for an `m x n` output (`--no-tune`): 8 x 8
/// invocations (64 x 64 tiles) unless the output is short or narrow, so few rows or columns of a
/// tile are wasted. Measured on lavapipe (256^3, f32, same process): 1.1-1.2 GFLOP/s for
/// (8, 8, 16) with the 8 x 8 register block against 0.37 for the earlier (16, 16, 16) with 4 x 4
/// private-array blocks. The per-adapter choice is [`super::super::tiles::Tiles::gemm_tile`].
pub fn gemm_tile(m: usize, n: usize) -> (u32, u32, u32) {
    super::super::tiles::Tiles::default().gemm_tile(m, n, 0)
}

impl Recorder {
    /// `out = act(A W^T + bias) (+ residual)`; unused `bias`/`resid` may be any buffer but `out`.
    /// The tile is the recorder's choice for the shape ([`Recorder::with_tiles`]).
    pub fn gemm(&mut self, a: &GBuf, w: &GBuf, bias: &GBuf, resid: &GBuf, out: &GBuf, p: GemmParams) {
        let tile = self.tiles().gemm_tile(p.m as usize, p.n as usize, p.k as usize);
        self.gemm_tiled(a, w, bias, resid, out, p, tile)
    }

    /// [`Recorder::gemm`] with an explicit tile `(TM, TN, BK)` (BM = 8 TM, BN = 8 TN; BM*BK and
    /// BN*BK at most 2048). An f16 `w` ([`GBuf::f16`]) takes the f16 variant; `w_off` then counts
    /// f16 elements.
    #[allow(clippy::too_many_arguments)]
    pub fn gemm_tiled(
        &mut self,
        a: &GBuf,
        w: &GBuf,
        bias: &GBuf,
        resid: &GBuf,
        out: &GBuf,
        p: GemmParams,
        tile: (u32, u32, u32),
    ) {
        if p.m == 0 || p.n == 0 {
            return;
        }
        let (tm, tn, bk) = tile;
        assert!(8 * tm * bk <= 2048 && 8 * tn * bk <= 2048, "gemm tile too large");
        let gy = (p.m as usize).div_ceil(8 * tm as usize);
        let gx = (p.n as usize).div_ceil(8 * tn as usize);
        assert!(gy <= 65535 && gx <= 65535, "gemm grid too large");
        // vec4 loads when every A and W row starts 16-byte aligned
        let vec4 = bk % 4 == 0 && p.k % 4 == 0 && p.lda % 4 == 0 && p.a_off % 4 == 0 && p.w_off % 4 == 0;
        let kernel = Kernel::Gemm { vec4, f16: w.f16 };
        self.push(kernel, "gemm", tile, &[a, w, bias, resid, out], &p, [gx as u32, gy as u32, 1]);
    }

    /// `out = A W (* act'(z)) (+ out)` with `W` a Linear weight `[p.k, p.n]` read transposed:
    /// the input gradient `dX = dY W` of `y = x W^T + b` (bias ignored; `p.resid_mode` 0 or 1).
    /// With [`GemmParams::act_grad`] the product is multiplied by the activation's derivative at
    /// `z` (the forward's pre-activation). Unused `z` may be any buffer but `out`.
    pub fn gemm_t(&mut self, a: &GBuf, w: &GBuf, z: &GBuf, out: &GBuf, p: GemmParams) {
        if p.m == 0 || p.n == 0 {
            return;
        }
        assert!(p.resid_mode != Resid::Buffer as u32, "gemm_t takes no residual buffer");
        assert!(p.bias_rows == 0, "gemm_t takes no bias");
        let tile = gemm_tile(p.m as usize, p.n as usize);
        let gy = (p.m as usize).div_ceil(8 * tile.0 as usize);
        let gx = (p.n as usize).div_ceil(8 * tile.1 as usize);
        assert!(gy <= 65535 && gx <= 65535, "gemm grid too large");
        let kernel = Kernel::GemmT { f16: w.f16 };
        self.push(kernel, "gemm", tile, &[a, w, z, z, out], &p, [gx as u32, gy as u32, 1]);
    }
}
