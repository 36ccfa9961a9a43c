//! Launchers: the uniform structs of every kernel (each the twin of the WGSL struct of the same
//! name), device buffers, and a [`Recorder`] that records dispatches and submits them in few
//! command buffers with one uniform upload (per-dispatch parameters at dynamic offsets).

use std::collections::HashMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;

use bytemuck::{Pod, Zeroable};
use serde::Serialize;

use crate::error::{Error, Result};

use super::context::{GpuContext, PipelineKey};
use super::shaders::Kernel;

/// `gemm.wgsl` GemmParams: `out = act(A W^T + bias) (+ residual)`.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Pod, Zeroable)]
pub struct GemmParams {
    pub m: u32,
    pub n: u32,
    pub k: u32,
    pub lda: u32,
    pub ldo: u32,
    pub a_off: u32,
    pub w_off: u32,
    pub bias_off: u32,
    /// 0: no bias; else row `i % bias_rows` of a `[bias_rows, N]` table.
    pub bias_rows: u32,
    pub resid_off: u32,
    /// [`Act`] as u32.
    pub act: u32,
    /// [`Resid`] as u32.
    pub resid_mode: u32,
    pub a_group: u32,
    pub a_gstride: u32,
    pub a_goff: u32,
    pub o_group: u32,
    pub o_gstride: u32,
    pub o_goff: u32,
    pub ldr: u32,
    pub out_off: u32,
}

/// The activation fused into a GEMM.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Act {
    None = 0,
    Silu = 1,
    Gelu = 2,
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
    pub fn act(mut self, a: Act) -> Self {
        self.act = a as u32;
        self
    }
    pub fn resid(mut self, r: Resid) -> Self {
        self.resid_mode = r as u32;
        self
    }
    /// Backward epilogue (with [`Recorder::gemm_t`]): multiply by `a`'s derivative at the
    /// pre-activation `z` read from the `resid` binding at `resid_off + i * ldr + j`.
    pub fn act_grad(mut self, a: Act) -> Self {
        self.act = match a {
            Act::None => 0,
            Act::Silu => 3,
            Act::Gelu => 4,
        };
        self
    }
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

/// `layer_norm.wgsl` LayerNormParams.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Pod, Zeroable)]
pub struct LayerNormParams {
    pub rows: u32,
    pub width: u32,
    pub x_off: u32,
    pub ldx: u32,
    pub y_off: u32,
    pub ldy: u32,
    pub gamma_off: u32,
    pub shift_off: u32,
    pub grid_x: u32,
    pub _pad: [u32; 3],
}

impl LayerNormParams {
    /// Contiguous `[rows, width]` in and out.
    pub fn new(rows: usize, width: usize, gamma_off: u32, shift_off: u32) -> Self {
        let w = width as u32;
        Self { rows: rows as u32, width: w, ldx: w, ldy: w, gamma_off, shift_off, ..Default::default() }
    }
}

/// `attention.wgsl` AttentionParams.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Pod, Zeroable)]
pub struct AttentionParams {
    pub seqs: u32,
    pub lq: u32,
    pub lk: u32,
    pub heads: u32,
    pub dh: u32,
    pub scale: f32,
    pub q_off: u32,
    pub q_ld: u32,
    pub k_off: u32,
    pub v_off: u32,
    pub kv_ld: u32,
    pub kv_seq_rows: u32,
    pub mask_mode: u32,
    pub mask_seq_stride: u32,
    pub out_off: u32,
    pub out_ld: u32,
    pub grid_x: u32,
    pub _pad: [u32; 3],
}

/// The widest head `attention.wgsl` holds in workgroup memory.
pub const ATTENTION_MAX_HEAD: usize = 64;

/// `rows.wgsl` RowsParams.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Pod, Zeroable)]
pub struct RowsParams {
    pub rows: u32,
    pub width: u32,
    pub use_table: u32,
    pub t_off: u32,
    pub use_emb: u32,
    pub e_off: u32,
    pub accumulate: u32,
    pub out_off: u32,
    pub out_stride: u32,
    pub out_row_off: u32,
    pub ldo: u32,
    pub _pad: u32,
}

/// `elementwise.wgsl` EwParams.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Pod, Zeroable)]
pub struct EwParams {
    pub n: u32,
    pub x_off: u32,
    pub y_off: u32,
    pub act: u32,
    pub value: f32,
    pub grid_x: u32,
    /// `pin`: pinned coordinates per row.
    pub width: u32,
    /// `pin`: the row stride of y.
    pub ld: u32,
}

/// `layer_norm_backward.wgsl` LnBwdParams.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Pod, Zeroable)]
pub struct LnBwdParams {
    pub rows: u32,
    pub width: u32,
    pub x_off: u32,
    pub ldx: u32,
    pub dy_off: u32,
    pub ldy: u32,
    pub dx_off: u32,
    pub lddx: u32,
    pub gamma_off: u32,
    /// Nonzero: `dx += ...`.
    pub accumulate: u32,
    pub grid_x: u32,
    pub _pad: u32,
}

impl LnBwdParams {
    /// Contiguous `[rows, width]` x, dy and dx; `accumulate` adds into dx.
    pub fn new(rows: usize, width: usize, gamma_off: u32, accumulate: bool) -> Self {
        let w = width as u32;
        Self {
            rows: rows as u32,
            width: w,
            ldx: w,
            ldy: w,
            lddx: w,
            gamma_off,
            accumulate: accumulate as u32,
            ..Default::default()
        }
    }
}

/// `attention_backward.wgsl` AttnBwdParams: the forward's [`AttentionParams`] layout plus the
/// output gradient `dout` (`do_off`, `do_ld`), the gradients' places in `grad` and the per-query
/// statistics `[seqs, heads, lq, 2]` at `stats_off`.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Pod, Zeroable)]
pub struct AttnBwdParams {
    pub seqs: u32,
    pub lq: u32,
    pub lk: u32,
    pub heads: u32,
    pub dh: u32,
    pub scale: f32,
    pub q_off: u32,
    pub q_ld: u32,
    pub k_off: u32,
    pub v_off: u32,
    pub kv_ld: u32,
    pub kv_seq_rows: u32,
    pub mask_mode: u32,
    pub mask_seq_stride: u32,
    pub do_off: u32,
    pub do_ld: u32,
    pub dq_off: u32,
    pub dq_ld: u32,
    pub dk_off: u32,
    pub dv_off: u32,
    pub dkv_ld: u32,
    pub stats_off: u32,
    pub grid_x: u32,
    pub _pad: u32,
}

impl AttnBwdParams {
    /// The forward's layout `f`; gradients still to be placed.
    pub fn from_forward(f: &AttentionParams) -> Self {
        Self {
            seqs: f.seqs,
            lq: f.lq,
            lk: f.lk,
            heads: f.heads,
            dh: f.dh,
            scale: f.scale,
            q_off: f.q_off,
            q_ld: f.q_ld,
            k_off: f.k_off,
            v_off: f.v_off,
            kv_ld: f.kv_ld,
            kv_seq_rows: f.kv_seq_rows,
            mask_mode: f.mask_mode,
            mask_seq_stride: f.mask_seq_stride,
            ..Default::default()
        }
    }
}

/// `reverse.wgsl` ReverseParams (prior draw and reverse step).
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Pod, Zeroable)]
pub struct ReverseParams {
    pub rows: u32,
    pub dim: u32,
    pub quads: u32,
    pub stream: u32,
    pub key: [u32; 2],
    pub n0: [u32; 2],
    pub step: u32,
    pub use_clip: u32,
    pub clip: f32,
    pub k: u32,
    pub grid_x: u32,
    pub _pad: [u32; 3],
}

impl ReverseParams {
    /// `rows` trajectories of `dim` numbers from global index `n0`, seed `seed`, `k` components.
    pub fn new(rows: usize, dim: usize, seed: u64, n0: u64, k: usize) -> Self {
        Self {
            rows: rows as u32,
            dim: dim as u32,
            quads: dim.div_ceil(4) as u32,
            key: crate::rng::seed_key(seed),
            n0: [n0 as u32, (n0 >> 32) as u32],
            k: k as u32,
            ..Default::default()
        }
    }
}

#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Pod, Zeroable)]
struct ProbeParams {
    count: u32,
    raw: u32,
    _pad: [u32; 2],
}

static NEXT_ID: AtomicU64 = AtomicU64::new(1);

/// A device storage buffer of `len` 32-bit words (f32 or u32 elements, or pairs of f16).
#[derive(Clone, Debug)]
pub struct GBuf {
    pub(crate) buf: Arc<wgpu::Buffer>,
    pub(crate) id: u64,
    /// Number of 32-bit words.
    pub len: usize,
    /// Whether it holds f16 elements (two per word; GEMM weights under [`crate::gpu::Precision::F16`]).
    pub f16: bool,
}

impl GpuContext {
    /// A storage buffer of `len` 32-bit elements (contents unspecified until written).
    pub fn buffer(&self, len: usize) -> Result<GBuf> {
        let bytes = (len.max(1) * 4) as u64;
        if bytes > self.limits.max_storage_buffer_binding_size || bytes > self.limits.max_buffer_size {
            return Err(Error::Gpu(format!(
                "a buffer of {bytes} bytes exceeds the adapter's limits (storage binding {} bytes)",
                self.limits.max_storage_buffer_binding_size
            )));
        }
        let buf = self.device.create_buffer(&wgpu::BufferDescriptor {
            label: None,
            size: bytes,
            usage: wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_SRC | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        Ok(GBuf { buf: Arc::new(buf), id: NEXT_ID.fetch_add(1, Ordering::Relaxed), len, f16: false })
    }

    /// A buffer holding `data` rounded to f16 (round to nearest even; element offsets into it
    /// count f16 elements). Needs `SHADER_F16` to be read by a kernel.
    pub fn upload_f16(&self, data: &[f32]) -> Result<GBuf> {
        let words: Vec<u32> = data
            .chunks(2)
            .map(|c| {
                let lo = half::f16::from_f32(c[0]).to_bits() as u32;
                let hi = c.get(1).map_or(0, |&v| half::f16::from_f32(v).to_bits() as u32);
                lo | hi << 16
            })
            .collect();
        let mut b = self.upload_u32(&words)?;
        b.f16 = true;
        Ok(b)
    }

    /// A buffer holding `data`.
    pub fn upload_f32(&self, data: &[f32]) -> Result<GBuf> {
        let b = self.buffer(data.len())?;
        self.write_f32(&b, 0, data);
        Ok(b)
    }

    /// A buffer holding `data`.
    pub fn upload_u32(&self, data: &[u32]) -> Result<GBuf> {
        let b = self.buffer(data.len())?;
        self.write_u32(&b, 0, data);
        Ok(b)
    }

    /// Write `data` at element `offset` (ordered before the next submission).
    pub fn write_f32(&self, b: &GBuf, offset: usize, data: &[f32]) {
        if !data.is_empty() {
            self.queue.write_buffer(&b.buf, (offset * 4) as u64, bytemuck::cast_slice(data));
        }
    }

    /// Write `data` at element `offset`.
    pub fn write_u32(&self, b: &GBuf, offset: usize, data: &[u32]) {
        if !data.is_empty() {
            self.queue.write_buffer(&b.buf, (offset * 4) as u64, bytemuck::cast_slice(data));
        }
    }

    /// Fill with NaN (tests poison outputs so unwritten elements show).
    pub fn poison(&self, b: &GBuf) {
        self.write_f32(b, 0, &vec![f32::NAN; b.len]);
    }

    /// Read the first `len` elements back (waits for all submitted work).
    pub fn read_f32(&self, b: &GBuf, len: usize) -> Result<Vec<f32>> {
        Ok(bytemuck::cast_slice(&self.read_bytes(&b.buf, (len * 4) as u64)?).to_vec())
    }

    /// Read the first `len` elements back as u32.
    pub fn read_u32(&self, b: &GBuf, len: usize) -> Result<Vec<u32>> {
        Ok(bytemuck::cast_slice(&self.read_bytes(&b.buf, (len * 4) as u64)?).to_vec())
    }

    pub(crate) fn read_bytes(&self, src: &wgpu::Buffer, bytes: u64) -> Result<Vec<u8>> {
        if bytes == 0 {
            return Ok(Vec::new());
        }
        let staging = self.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("readback"),
            size: bytes,
            usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let mut enc = self.device.create_command_encoder(&Default::default());
        enc.copy_buffer_to_buffer(src, 0, &staging, 0, bytes);
        let idx = self.queue.submit([enc.finish()]);
        self.map_and_read(&staging, idx)
    }

    fn map_and_read(&self, staging: &wgpu::Buffer, idx: wgpu::SubmissionIndex) -> Result<Vec<u8>> {
        let (tx, rx) = std::sync::mpsc::channel();
        staging.slice(..).map_async(wgpu::MapMode::Read, move |r| {
            let _ = tx.send(r);
        });
        self.wait(Some(idx))?;
        rx.recv_timeout(self.timeout)
            .map_err(|_| Error::Gpu("the read-back never completed".into()))?
            .map_err(|e| Error::Gpu(format!("read-back failed: {e}")))?;
        let data = staging.slice(..).get_mapped_range().map_err(|e| Error::Gpu(e.to_string()))?.to_vec();
        staging.unmap();
        Ok(data)
    }
}

/// One recorded dispatch.
#[derive(Clone, Debug)]
struct Op {
    key: PipelineKey,
    bufs: Vec<GBuf>,
    params: Vec<u8>,
    groups: [u32; 3],
}

/// Bind groups by (kernel, buffers) and the uniform buffer they share; owned by whoever owns
/// the buffers (an engine's workspace), cleared with them.
#[derive(Default)]
pub struct BindCache {
    groups: HashMap<(Kernel, Vec<u64>), Arc<wgpu::BindGroup>>,
    params: Option<(Arc<wgpu::Buffer>, u64)>,
}

impl std::fmt::Debug for BindCache {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "BindCache({} groups)", self.groups.len())
    }
}

impl BindCache {
    /// Forget every bind group (their buffers are about to be replaced).
    pub fn clear(&mut self) {
        self.groups.clear();
    }
}

/// Device time per kernel from timestamp queries (`--profile`).
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct Profile {
    /// `(kernel, calls, total ms)`, in first-use order.
    pub kernels: Vec<(String, u64, f64)>,
}

impl Profile {
    fn add(&mut self, name: &str, ms: f64) {
        match self.kernels.iter_mut().find(|k| k.0 == name) {
            Some(k) => {
                k.1 += 1;
                k.2 += ms;
            }
            None => self.kernels.push((name.to_string(), 1, ms)),
        }
    }
    /// Total device milliseconds.
    pub fn total_ms(&self) -> f64 {
        self.kernels.iter().map(|k| k.2).sum()
    }
}

/// Uniform binding window per dispatch (every params struct fits).
const PARAMS_WINDOW: u64 = 128;
/// Dispatches per command buffer.
const OPS_PER_SUBMIT: usize = 1024;
/// Timestamp queries per query set.
const QUERIES_PER_SET: usize = 4096;

/// Workgroup grid for `n` workgroups over x (and y beyond the per-dimension limit).
pub fn grid(n: usize) -> [u32; 3] {
    let x = n.clamp(1, 65535);
    [x as u32, n.div_ceil(x).max(1) as u32, 1]
}

/// GEMM tile `(TM, TN, BK)` for an `m x n` output: 8 x 8 invocations (64 x 64 tiles) unless the
/// output is short or narrow, so few rows or columns of a tile are wasted. Measured on lavapipe
/// (256^3, f32, same process): 1.1-1.2 GFLOP/s for (8, 8, 16) with the 8 x 8 register block
/// against 0.37 for the earlier (16, 16, 16) with 4 x 4 private-array blocks.
pub fn gemm_tile(m: usize, n: usize) -> (u32, u32, u32) {
    let side = |len: usize| -> u32 {
        match len {
            0..=8 => 1,
            9..=16 => 2,
            17..=32 => 4,
            _ => 8,
        }
    };
    (side(m), side(n), 16)
}

/// Dispatches recorded in order, then submitted together.
#[derive(Default, Debug)]
pub struct Recorder {
    ops: Vec<Op>,
}

impl Recorder {
    pub fn new() -> Self {
        Self::default()
    }

    /// Number of recorded dispatches.
    pub fn len(&self) -> usize {
        self.ops.len()
    }

    pub fn is_empty(&self) -> bool {
        self.ops.is_empty()
    }

    fn push<P: Pod>(
        &mut self,
        kernel: Kernel,
        entry: &'static str,
        tile: (u32, u32, u32),
        bufs: &[&GBuf],
        p: &P,
        groups: [u32; 3],
    ) {
        self.ops.push(Op {
            key: PipelineKey { kernel, entry, tile },
            bufs: bufs.iter().map(|b| (*b).clone()).collect(),
            params: bytemuck::bytes_of(p).to_vec(),
            groups,
        });
    }

    /// `out = act(A W^T + bias) (+ residual)`; unused `bias`/`resid` may be any buffer but `out`.
    pub fn gemm(&mut self, a: &GBuf, w: &GBuf, bias: &GBuf, resid: &GBuf, out: &GBuf, p: GemmParams) {
        self.gemm_tiled(a, w, bias, resid, out, p, gemm_tile(p.m as usize, p.n as usize))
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

    fn ew(&mut self, entry: &'static str, x: &GBuf, y: &GBuf, mut p: EwParams) {
        if p.n == 0 {
            return;
        }
        let g = grid((p.n as usize).div_ceil(64));
        p.grid_x = g[0];
        self.push(Kernel::Elementwise, entry, (0, 0, 0), &[x, y], &p, g);
    }

    /// `y[y_off + i] = act(x[x_off + i])`, `i < n` (x and y distinct buffers).
    pub fn act_fwd(&mut self, x: &GBuf, x_off: usize, y: &GBuf, y_off: usize, n: usize, act: Act) {
        let p = EwParams {
            n: n as u32,
            x_off: x_off as u32,
            y_off: y_off as u32,
            act: act as u32,
            ..Default::default()
        };
        self.ew("act_fwd", x, y, p);
    }

    /// `y[off .. off + n] = value`; `other` is any buffer but `y` (an unused binding).
    pub fn fill(&mut self, other: &GBuf, y: &GBuf, off: usize, n: usize, value: f32) {
        let p = EwParams { n: n as u32, y_off: off as u32, value, ..Default::default() };
        self.ew("fill", other, y, p);
    }

    /// Classifier-free guidance in place: `y[c_off + i] = (1 - lambda) y[u_off + i] + lambda
    /// y[c_off + i]`, `i < n`; `other` is any buffer but `y`.
    pub fn mix(&mut self, other: &GBuf, y: &GBuf, c_off: usize, u_off: usize, n: usize, lambda: f32) {
        let p = EwParams {
            n: n as u32,
            x_off: u_off as u32,
            y_off: c_off as u32,
            value: lambda,
            ..Default::default()
        };
        self.ew("mix", other, y, p);
    }

    /// `y[to + i] = y[from + i]`, `i < n` (non-overlapping); `other` is any buffer but `y`.
    pub fn copy_within(&mut self, other: &GBuf, y: &GBuf, from: usize, to: usize, n: usize) {
        let p = EwParams { n: n as u32, x_off: from as u32, y_off: to as u32, ..Default::default() };
        self.ew("copy_within", other, y, p);
    }

    /// `y[y_off + i] += value x[x_off + i]`, `i < n` (x and y distinct buffers).
    pub fn add_scaled(&mut self, x: &GBuf, x_off: usize, y: &GBuf, y_off: usize, n: usize, value: f32) {
        let p =
            EwParams { n: n as u32, x_off: x_off as u32, y_off: y_off as u32, value, ..Default::default() };
        self.ew("add_scaled", x, y, p);
    }

    /// Inpainting: `y[r ld + j_q] = table[width + r width + q]` for rows `r < rows` and `q <
    /// width`, where `table` starts with the `width` coordinates `j_q` (distinct, as exact f32
    /// integers) and then holds the pinned values `[rows, width]`.
    pub fn pin(&mut self, table: &GBuf, y: &GBuf, rows: usize, width: usize, ld: usize) {
        if width == 0 {
            return;
        }
        let p = EwParams {
            n: (rows * width) as u32,
            x_off: width as u32,
            width: width as u32,
            ld: ld as u32,
            ..Default::default()
        };
        self.ew("pin", table, y, p);
    }

    /// LayerNorm input gradient of `p.rows` rows: `dx (+)= LN'(x)^T dy`.
    pub fn layer_norm_bwd(&mut self, x: &GBuf, gamma: &GBuf, dy: &GBuf, dx: &GBuf, mut p: LnBwdParams) {
        if p.rows == 0 {
            return;
        }
        let g = grid(p.rows as usize);
        p.grid_x = g[0];
        self.push(Kernel::LayerNormBwd, "layer_norm_bwd", (0, 0, 0), &[x, gamma, dy, dx], &p, g);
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

    /// LayerNorm of `p.rows` rows.
    pub fn layer_norm(&mut self, x: &GBuf, gamma: &GBuf, shift: &GBuf, y: &GBuf, mut p: LayerNormParams) {
        if p.rows == 0 {
            return;
        }
        let g = grid(p.rows as usize);
        p.grid_x = g[0];
        self.push(Kernel::LayerNorm, "layer_norm", (0, 0, 0), &[x, gamma, shift, y], &p, g);
    }

    /// Multi-head attention (`p.dh <=` [`ATTENTION_MAX_HEAD`]).
    pub fn attention(&mut self, q: &GBuf, kv: &GBuf, mask: &GBuf, out: &GBuf, mut p: AttentionParams) {
        assert!(p.dh as usize <= ATTENTION_MAX_HEAD && p.dh > 0, "attention head width {} unsupported", p.dh);
        let n = (p.seqs * p.heads) as usize * (p.lq as usize).div_ceil(16);
        if n == 0 {
            return;
        }
        let g = grid(n);
        p.grid_x = g[0];
        self.push(Kernel::Attention, "attention", (0, 0, 0), &[q, kv, mask, out], &p, g);
    }

    /// Row gathers / the time token.
    pub fn rows(&mut self, table: &GBuf, emb: &GBuf, idx: &GBuf, out: &GBuf, p: RowsParams) {
        let n = (p.rows * p.width) as usize;
        if n == 0 {
            return;
        }
        self.push(Kernel::Rows, "rows", (0, 0, 0), &[table, emb, idx, out], &p, grid(n.div_ceil(64)));
    }

    /// `x = mu_L + sigma_L z` (stream `p.stream`, normally 0).
    pub fn prior_draw(&mut self, x: &GBuf, modes: &GBuf, prior: &GBuf, mut p: ReverseParams) {
        let n = (p.rows * p.quads) as usize;
        if n == 0 {
            return;
        }
        let g = grid(n.div_ceil(64));
        p.grid_x = g[0];
        self.push(Kernel::Reverse, "prior_draw", (0, 0, 0), &[x, prior, modes, prior, prior], &p, g);
    }

    /// One fused reverse move in place on `x`, coefficients row `p.step` of `coeffs [steps, 4]`.
    pub fn reverse_step(
        &mut self,
        x: &GBuf,
        xhat: &GBuf,
        modes: &GBuf,
        prior: &GBuf,
        coeffs: &GBuf,
        mut p: ReverseParams,
    ) {
        let n = (p.rows * p.quads) as usize;
        if n == 0 {
            return;
        }
        let g = grid(n.div_ceil(64));
        p.grid_x = g[0];
        self.push(Kernel::Reverse, "reverse_step", (0, 0, 0), &[x, xhat, modes, prior, coeffs], &p, g);
    }

    /// Philox words `[count, 4]` and normals `[count, 4]` of `input [count, 8]` = (key, counter,
    /// 2 unused words) per probe; with `raw` the counter words are used as the Philox output.
    pub fn philox_probe(&mut self, input: &GBuf, words: &GBuf, normals: &GBuf, count: usize, raw: bool) {
        let p = ProbeParams { count: count as u32, raw: raw as u32, _pad: [0; 2] };
        self.push(
            Kernel::PhiloxProbe,
            "philox_probe",
            (0, 0, 0),
            &[input, words, normals],
            &p,
            [count.div_ceil(64) as u32, 1, 1],
        );
    }

    /// Submit everything recorded (no waiting), clearing the recorder. With `profile`, every
    /// dispatch gets its own timestamped pass and this waits and adds the device times.
    pub fn submit(
        &mut self,
        ctx: &GpuContext,
        cache: &mut BindCache,
        profile: Option<&mut Profile>,
    ) -> Result<Option<wgpu::SubmissionIndex>> {
        let ops = std::mem::take(&mut self.ops);
        if ops.is_empty() {
            return Ok(None);
        }
        // one uniform blob, identical parameter blocks shared
        let align = (ctx.limits.min_uniform_buffer_offset_alignment as u64).max(PARAMS_WINDOW);
        let mut blob: Vec<u8> = Vec::new();
        let mut seen: HashMap<&[u8], u32> = HashMap::new();
        let mut offsets = Vec::with_capacity(ops.len());
        for op in &ops {
            let off = *seen.entry(&op.params).or_insert_with(|| {
                let o = blob.len() as u32;
                blob.extend_from_slice(&op.params);
                blob.resize(o as usize + align as usize, 0);
                o
            });
            offsets.push(off);
        }
        let need = blob.len() as u64;
        if cache.params.as_ref().is_none_or(|(_, cap)| *cap < need) {
            let cap = need.next_power_of_two().max(4096);
            let buf = ctx.device.create_buffer(&wgpu::BufferDescriptor {
                label: Some("params"),
                size: cap,
                usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
                mapped_at_creation: false,
            });
            cache.params = Some((Arc::new(buf), cap));
            cache.groups.clear();
        }
        let params = cache.params.as_ref().expect("params buffer").0.clone();
        ctx.queue.write_buffer(&params, 0, &blob);

        if let Some(op) = ops.iter().find(|op| op.key.kernel.needs_f16()) {
            if !ctx.features.contains(wgpu::Features::SHADER_F16) {
                return Err(Error::Gpu(format!(
                    "{} ({}) needs the SHADER_F16 feature, which {} lacks",
                    op.key.kernel.file(),
                    op.key.entry,
                    ctx.adapter.name
                )));
            }
        }
        let mut groups = Vec::with_capacity(ops.len());
        let mut pipes = Vec::with_capacity(ops.len());
        for op in &ops {
            let key = (op.key.kernel, op.bufs.iter().map(|b| b.id).collect::<Vec<_>>());
            let bg = cache
                .groups
                .entry(key)
                .or_insert_with(|| {
                    let layout = ctx.bind_group_layout(op.key.kernel);
                    let mut entries: Vec<wgpu::BindGroupEntry> = op
                        .bufs
                        .iter()
                        .enumerate()
                        .map(|(i, b)| wgpu::BindGroupEntry {
                            binding: i as u32,
                            resource: b.buf.as_entire_binding(),
                        })
                        .collect();
                    entries.push(wgpu::BindGroupEntry {
                        binding: op.bufs.len() as u32,
                        resource: wgpu::BindingResource::Buffer(wgpu::BufferBinding {
                            buffer: &params,
                            offset: 0,
                            size: wgpu::BufferSize::new(PARAMS_WINDOW),
                        }),
                    });
                    Arc::new(ctx.device.create_bind_group(&wgpu::BindGroupDescriptor {
                        label: None,
                        layout: &layout,
                        entries: &entries,
                    }))
                })
                .clone();
            groups.push(bg);
            pipes.push(ctx.pipeline(op.key));
        }

        let timed = profile.is_some() && ctx.has_timestamps();
        let mut last = None;
        let mut sets = Vec::new();
        for (c, chunk) in ops.chunks(OPS_PER_SUBMIT).enumerate() {
            let mut enc =
                ctx.device.create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some("dmc") });
            let base = c * OPS_PER_SUBMIT;
            if timed {
                for (j, op) in chunk.iter().enumerate() {
                    let i = base + j;
                    if (2 * i) % QUERIES_PER_SET == 0 {
                        let n = (2 * (ops.len() - i)).min(QUERIES_PER_SET);
                        sets.push((
                            ctx.device.create_query_set(&wgpu::QuerySetDescriptor {
                                label: Some("profile"),
                                ty: wgpu::QueryType::Timestamp,
                                count: n as u32,
                            }),
                            n,
                        ));
                    }
                    let q = ((2 * i) % QUERIES_PER_SET) as u32;
                    let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor {
                        label: Some(op.key.entry),
                        timestamp_writes: Some(wgpu::ComputePassTimestampWrites {
                            query_set: &sets.last().expect("query set").0,
                            beginning_of_pass_write_index: Some(q),
                            end_of_pass_write_index: Some(q + 1),
                        }),
                    });
                    pass.set_pipeline(&pipes[i]);
                    pass.set_bind_group(0, Some(&*groups[i]), &[offsets[i]]);
                    pass.dispatch_workgroups(op.groups[0], op.groups[1], op.groups[2]);
                }
            } else {
                let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor {
                    label: Some("dmc"),
                    timestamp_writes: None,
                });
                for (j, op) in chunk.iter().enumerate() {
                    let i = base + j;
                    pass.set_pipeline(&pipes[i]);
                    pass.set_bind_group(0, Some(&*groups[i]), &[offsets[i]]);
                    pass.dispatch_workgroups(op.groups[0], op.groups[1], op.groups[2]);
                }
            }
            last = Some(ctx.queue.submit([enc.finish()]));
        }
        if let (true, Some(prof)) = (timed, profile) {
            let total: usize = sets.iter().map(|s| s.1).sum();
            let resolve = ctx.device.create_buffer(&wgpu::BufferDescriptor {
                label: Some("timestamps"),
                size: (total * 8) as u64,
                usage: wgpu::BufferUsages::QUERY_RESOLVE | wgpu::BufferUsages::COPY_SRC,
                mapped_at_creation: false,
            });
            let mut enc = ctx.device.create_command_encoder(&Default::default());
            let mut at = 0u64;
            for (qs, n) in &sets {
                enc.resolve_query_set(qs, 0..*n as u32, &resolve, at);
                at += (*n * 8) as u64;
            }
            ctx.queue.submit([enc.finish()]);
            let raw = ctx.read_bytes(&resolve, (total * 8) as u64)?;
            let ticks: &[u64] = bytemuck::cast_slice(&raw);
            let period = ctx.queue.get_timestamp_period() as f64;
            for (i, op) in ops.iter().enumerate() {
                let ms = ticks[2 * i + 1].saturating_sub(ticks[2 * i]) as f64 * period * 1e-6;
                prof.add(op_name(op), ms);
            }
        }
        Ok(last)
    }
}

fn op_name(op: &Op) -> &'static str {
    if matches!(op.key.kernel, Kernel::GemmT { .. }) {
        let p: GemmParams = bytemuck::pod_read_unaligned(&op.params);
        return if p.act >= 3 { "gemm_t+act'" } else { "gemm_t" };
    }
    if matches!(op.key.kernel, Kernel::Gemm { .. }) {
        let p: GemmParams = bytemuck::pod_read_unaligned(&op.params);
        match (p.act, p.resid_mode) {
            (1, _) => "gemm+silu",
            (2, _) => "gemm+gelu",
            (_, 0) => "gemm",
            _ => "gemm+residual",
        }
    } else {
        op.key.entry
    }
}
