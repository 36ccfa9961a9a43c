//! `attention.wgsl` and `attention_backward.wgsl`: multi-head attention with online softmax and
//! key padding masks (docs/formats.md, "Model files"), and its backward. The two WGSL parameter structs share
//! their leading members through `attention_layout.wgsl`.

use super::super::buffer::GBuf;
use super::super::recorder::{grid, Recorder};
use super::super::shaders::Kernel;
use super::{read, write, Interface};

/// The storage bindings of `attention.wgsl`.
pub(crate) const INTERFACE: Interface = Interface {
    storage: &[read("qbuf"), read("kvbuf"), read("mask"), write("out")],
    params: AttentionParams::LAYOUT,
};

/// The storage bindings of `attention_backward.wgsl`.
pub(crate) const BWD_INTERFACE: Interface = Interface {
    storage: &[read("qbuf"), read("kvbuf"), read("mask"), read("dout"), write("grad"), write("stats")],
    params: AttnBwdParams::LAYOUT,
};

/// A parameter struct that starts with the members of `attention_layout.wgsl` (one attention's
/// shape and layout), then `rest`: `attention_params! { "Wgsl" pub struct Name { rest } }`.
macro_rules! attention_params {
    ($wgsl:literal $(#[$m:meta])* pub struct $name:ident { $($rest:tt)* }) => {
        params! {
            $wgsl
            $(#[$m])*
            pub struct $name {
                /// Number of sequences.
                pub seqs: u32,
                /// Queries per sequence.
                pub lq: u32,
                /// Keys per sequence.
                pub lk: u32,
                /// Heads.
                pub heads: u32,
                /// Head width.
                pub dh: u32,
                /// Score scale, `1 / sqrt(dh)`.
                pub scale: f32,
                /// Offset of the queries.
                pub q_off: u32,
                /// Row stride of the queries.
                pub q_ld: u32,
                /// Offset of the keys.
                pub k_off: u32,
                /// Offset of the values.
                pub v_off: u32,
                /// Row stride of the keys and values.
                pub kv_ld: u32,
                /// Rows of the k/v buffer per sequence (0: every sequence shares the same keys).
                pub kv_seq_rows: u32,
                /// 0: no mask; 1: `mask[b * mask_seq_stride + j] != 0` means key j is real.
                pub mask_mode: u32,
                /// Mask entries per sequence.
                pub mask_seq_stride: u32,
                $($rest)*
            }
        }
    };
}

attention_params! {
"AttentionParams"
/// `attention.wgsl` AttentionParams.
pub struct AttentionParams {
    /// Offset of the output.
    pub out_off: u32,
    /// Row stride of the output.
    pub out_ld: u32,
    /// Workgroups in x of the dispatch grid (`grid.wgsl`).
    pub grid_x: u32,
    /// Padding to the WGSL struct's size.
    pub _pad: [u32; 3],
}
}

/// The widest head `attention.wgsl` holds in workgroup memory.
pub const ATTENTION_MAX_HEAD: usize = super::super::tiles::MAX_HEAD;

attention_params! {
"AttnBwdParams"
/// `attention_backward.wgsl` AttnBwdParams: the forward's [`AttentionParams`] layout plus the
/// output gradient `dout` (`do_off`, `do_ld`), the gradients' places in `grad` and the per-query
/// statistics `[seqs, heads, lq, 2]` at `stats_off`.
pub struct AttnBwdParams {
    /// Offset of the output gradient.
    pub do_off: u32,
    /// Row stride of the output gradient.
    pub do_ld: u32,
    /// Offset of the query gradient.
    pub dq_off: u32,
    /// Row stride of the query gradient.
    pub dq_ld: u32,
    /// Offset of the key gradient.
    pub dk_off: u32,
    /// Offset of the value gradient.
    pub dv_off: u32,
    /// Row stride of the key and value gradients.
    pub dkv_ld: u32,
    /// Offset of the per-query statistics.
    pub stats_off: u32,
    /// Workgroups in x of the dispatch grid (`grid.wgsl`).
    pub grid_x: u32,
    /// Padding to the WGSL struct's size.
    pub _pad: u32,
}
}

impl AttnBwdParams {
    /// The forward's layout `f` (the leading members both structs share); gradients still to be
    /// placed.
    pub fn from_forward(f: &AttentionParams) -> Self {
        let shared = std::mem::offset_of!(AttentionParams, out_off);
        let mut b = Self::default();
        bytemuck::bytes_of_mut(&mut b)[..shared].copy_from_slice(&bytemuck::bytes_of(f)[..shared]);
        b
    }
}

/// Cross-attention of layer `i`: `nt` query rows against the scene's `m` keys in the per-layer
/// K|V table `[layers, m, 2W]` (forward and VJP).
pub fn cross_attention(i: usize, nt: usize, m: usize, w: usize, heads: usize) -> AttentionParams {
    let base = (i * m * 2 * w) as u32;
    let dh = w / heads;
    AttentionParams {
        seqs: 1,
        lq: nt as u32,
        lk: m as u32,
        heads: heads as u32,
        dh: dh as u32,
        scale: 1.0 / (dh as f32).sqrt(),
        q_ld: w as u32,
        k_off: base,
        v_off: base + w as u32,
        kv_ld: 2 * w as u32,
        mask_mode: 1,
        out_ld: w as u32,
        ..Default::default()
    }
}

/// Self-attention over `seqs` sequences of `l` tokens from a fused q|k|v buffer `[seqs*l, 3W]`.
pub fn self_attention(seqs: usize, l: usize, w: usize, heads: usize, masked: bool) -> AttentionParams {
    let dh = w / heads;
    AttentionParams {
        seqs: seqs as u32,
        lq: l as u32,
        lk: l as u32,
        heads: heads as u32,
        dh: dh as u32,
        scale: 1.0 / (dh as f32).sqrt(),
        q_ld: 3 * w as u32,
        k_off: w as u32,
        v_off: 2 * w as u32,
        kv_ld: 3 * w as u32,
        kv_seq_rows: l as u32,
        mask_mode: masked as u32,
        mask_seq_stride: 0,
        out_ld: w as u32,
        ..Default::default()
    }
}

impl Recorder {
    /// Multi-head attention (`p.dh <=` [`ATTENTION_MAX_HEAD`]), with the recorder's tile for
    /// the head width ([`Recorder::with_tiles`]).
    pub fn attention(&mut self, q: &GBuf, kv: &GBuf, mask: &GBuf, out: &GBuf, p: AttentionParams) {
        let tile = self.tiles().attention_tile(p.dh as usize);
        self.attention_tiled(q, kv, mask, out, p, tile)
    }

    /// [`Recorder::attention`] with an explicit tile `(QB, KT, DHS)`: `QB` queries per
    /// workgroup, `KT` keys per stage, head stride `DHS >= dh` (`QB * DHS`, `KT * DHS` at most
    /// 1024, `QB * KT` at most 512, `QB <= 32`, `KT <= 16`).
    pub fn attention_tiled(
        &mut self,
        q: &GBuf,
        kv: &GBuf,
        mask: &GBuf,
        out: &GBuf,
        mut p: AttentionParams,
        tile: (u32, u32, u32),
    ) {
        let (qb, kt, dhs) = tile;
        assert!(p.dh as usize <= ATTENTION_MAX_HEAD && p.dh > 0, "attention head width {} unsupported", p.dh);
        assert!(
            p.dh <= dhs
                && qb * dhs <= 1024
                && kt * dhs <= 1024
                && qb * kt <= 512
                && qb <= 32
                && kt <= 16
                && qb * kt > 0,
            "attention tile {tile:?} unsupported for heads {} wide",
            p.dh
        );
        let n = (p.seqs * p.heads) as usize * (p.lq as usize).div_ceil(qb as usize);
        if n == 0 {
            return;
        }
        let g = grid(n);
        p.grid_x = g[0];
        self.push(Kernel::Attention, "attention", tile, &[q, kv, mask, out], &p, g);
    }

    /// Attention backward: dq into `grad` (and the row statistics into `stats`), then, with
    /// `kv_grad`, dk and dv (self-attention: `p.kv_seq_rows = p.lk` and `p.seqs` sequences of
    /// keys). `stats` holds at least `stats_off + 2 seqs heads lq` numbers.
    #[allow(clippy::too_many_arguments)]
    pub fn attention_bwd(
        &mut self,
        q: &GBuf,
        kv: &GBuf,
        mask: &GBuf,
        dout: &GBuf,
        grad: &GBuf,
        stats: &GBuf,
        mut p: AttnBwdParams,
        kv_grad: bool,
    ) {
        let nq = (p.seqs * p.heads * p.lq) as usize;
        if nq == 0 {
            return;
        }
        let g = grid(nq.div_ceil(64));
        p.grid_x = g[0];
        self.push(Kernel::AttentionBwd, "attn_bwd_q", (0, 0, 0), &[q, kv, mask, dout, grad, stats], &p, g);
        if kv_grad {
            assert!(p.kv_seq_rows > 0, "dk and dv need per-sequence keys");
            let nk = (p.seqs * p.heads * p.lk) as usize;
            if nk == 0 {
                return;
            }
            let g = grid(nk.div_ceil(64));
            p.grid_x = g[0];
            self.push(
                Kernel::AttentionBwd,
                "attn_bwd_kv",
                (0, 0, 0),
                &[q, kv, mask, dout, grad, stats],
                &p,
                g,
            );
        }
    }
}
