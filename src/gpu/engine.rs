//! [`GpuBackend`]: the whole reverse chain of a chunk on the device (docs/architecture.md, "Engines").
//! Weights are uploaded once; per chunk the scene context is encoded once and each layer's cross-attention
//! K/V projected once; every step (network, fused reverse move) is recorded up front and
//! submitted together, with one read-back at the end.

use std::sync::Arc;

use crate::backend::{Backend, Chunk, Counters, Job};
use crate::error::{Error, Result};
use crate::nn::config::ArchConfig;
use crate::nn::layers::{silu_inplace, TimeEmbed};
use crate::nn::ops::Slot;
use crate::tensor::Weights;

use super::buffer::GBuf;
use super::context::{AdapterChoice, GpuContext};
use super::recorder::{BindCache, Profile, Recorder};
use super::tape::Tape;
use super::tiles::Tiles;
use super::tune::{self, TunePolicy, Tuned};
use super::weights::{self, Net, Packed};
use crate::sampler::chain::{self, NetShape};

// one chunk as the reverse chain's engine: src/gpu/engine/chunk.rs
mod chunk;
use chunk::GpuChunk;

/// Compute precision of the GPU engine.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Precision {
    /// f32 weights and arithmetic.
    #[default]
    F32,
    /// GEMM weights stored as f16 and GEMM operands rounded to f16, with f32 accumulation (needs
    /// `SHADER_F16`). Activations, biases, LayerNorm statistics, softmax, the reverse step and
    /// Philox stay f32.
    F16,
}

/// The GPU engine: one model's weights on one device.
pub struct GpuBackend {
    pub(super) ctx: Arc<GpuContext>,
    pub(super) arch: ArchConfig,
    pub(super) net: Net,
    pub(super) time: TimeEmbed<f32>,
    /// f32 parameters (biases, LayerNorm, embeddings).
    pub(super) weights: GBuf,
    /// GEMM weight matrices, f16 under [`Precision::F16`].
    pub(super) mats: GBuf,
    pub(super) precision: Precision,
    pub(super) ws: Workspace,
    pub(super) max_rows: usize,
    pub(super) profile: Option<Profile>,
    /// What the last [`GpuBackend::forward_tape`] left on the device for
    /// [`GpuBackend::vjp_tape`] (cleared by every other evaluation).
    pub(super) tape: Option<Tape>,
    /// The GEMM and attention tile shapes every recording takes ([`GpuBackend::tune`]).
    pub(super) tiles: Tiles,
}

impl std::fmt::Debug for GpuBackend {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("GpuBackend").field("adapter", &self.ctx.adapter.name).finish()
    }
}

/// The engine's own device buffers, by role (a network's scratch and tape are [`Slot`]s).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(super) enum Buf {
    /// The chunk's states `x_t`.
    X,
    /// The network's output.
    Xhat,
    /// The chunk's global condition.
    Cond,
    /// The chunk's labels (the null label where none).
    Labels,
    /// Each row's mode.
    Modes,
    /// The prior's means and sigmas.
    Prior,
    /// The reverse moves' coefficients.
    Coeffs,
    /// Multistep solvers: the previous move's `xhat_0`.
    Prev,
    /// Inpainting: the pinned values.
    Inpaint,
    /// The per-step time tables.
    Tables,
    /// The scene's context features.
    CtxFeatures,
    /// The scene's key mask.
    CtxMask,
    /// Each layer's cross-attention K|V of the scene.
    CtxKv,
    /// Backward: the cotangent.
    BwdG,
    /// Backward: the input gradient.
    BwdDx,
    /// Backward: attention's softmax statistics.
    BwdStats,
    /// An attention's keys and values side by side `[keys, 2W]`, where the walk holds them in
    /// separate buffers.
    AttnKv,
    /// An attention backward's `dq`, `dk` and `dv` one after another, where the walk wants them
    /// in separate buffers.
    AttnGrad,
    /// Classifier guidance: the accumulated shift.
    CgDelta,
    /// Classifier guidance: the shifted states.
    CgX,
    /// Classifier guidance: the converted clean prediction.
    CgX0,
    /// Classifier guidance: the taped forward's output.
    CgXhat,
}

impl Buf {
    /// How many there are.
    const COUNT: usize = Buf::CgXhat as usize + 1;
}

/// The engine's device buffers ([`Buf`]), the networks' slots and the bind groups over them.
pub(super) struct Workspace {
    ctx: Arc<GpuContext>,
    bufs: [Option<GBuf>; Buf::COUNT],
    /// The scratch and tape buffers of the walks over the op interface, one per [`Slot`].
    slots: [Option<GBuf>; Slot::COUNT],
    pub(super) cache: BindCache,
}

impl Workspace {
    /// An empty workspace on `ctx`.
    pub(super) fn new(ctx: &Arc<GpuContext>) -> Self {
        Self {
            ctx: ctx.clone(),
            bufs: std::array::from_fn(|_| None),
            slots: std::array::from_fn(|_| None),
            cache: BindCache::default(),
        }
    }

    /// The buffer of `slot`, at least `len` elements (growing drops the bind groups).
    pub(super) fn slot(&mut self, slot: Slot, len: usize) -> Result<GBuf> {
        if let Some(b) = &self.slots[slot.index()] {
            if b.len >= len.max(1) {
                return Ok(b.clone());
            }
        }
        let b = self.ctx.buffer(len.max(1))?;
        self.slots[slot.index()] = Some(b.clone());
        self.cache.clear();
        Ok(b)
    }

    /// The buffer `which`, at least `len` elements (growing drops the bind groups).
    pub(super) fn buf(&mut self, which: Buf, len: usize) -> Result<GBuf> {
        if let Some(b) = &self.bufs[which as usize] {
            if b.len >= len.max(1) {
                return Ok(b.clone());
            }
        }
        let b = self.ctx.buffer(len.max(1))?;
        self.bufs[which as usize] = Some(b.clone());
        self.cache.clear();
        Ok(b)
    }
}

/// Per-chunk inputs, already validated.
pub(super) struct ChunkInputs {
    pub(super) rows: usize,
    pub(super) labels: Option<Vec<u32>>,
    pub(super) ctx_tokens: usize,
}

impl GpuBackend {
    /// Open an adapter by `choice` and upload `weights` of `arch`. `Ok(None)` when `choice` is
    /// [`AdapterChoice::Auto`] and there is no real GPU.
    pub fn open(
        choice: &AdapterChoice,
        arch: &ArchConfig,
        weights: &Weights,
        precision: Precision,
    ) -> Result<Option<Self>> {
        match GpuContext::new(choice)? {
            Some(ctx) => Self::new(Arc::new(ctx), arch, weights, precision).map(Some),
            None => Ok(None),
        }
    }

    /// Upload `weights` of `arch` (validated: names, shapes) to `ctx`'s device.
    pub fn new(
        ctx: Arc<GpuContext>,
        arch: &ArchConfig,
        weights: &Weights,
        precision: Precision,
    ) -> Result<Self> {
        check_precision(&ctx.adapter.name, ctx.features, precision)?;
        arch.validate()?;
        let Packed { net, time, data, mats } = weights::pack(arch, weights)?;
        let weights = ctx.upload_f32(&data)?;
        let mats = match precision {
            Precision::F32 => ctx.upload_f32(&mats)?,
            Precision::F16 => ctx.upload_f16(&mats)?,
        };
        let limit = ctx.limits.max_storage_buffer_binding_size.min(ctx.limits.max_buffer_size);
        let (per_row, seq) = match &net {
            Net::Mlp(m) => {
                let c = &m.net.cfg;
                (4 * (c.ratio * c.hidden).max(c.hidden).max(c.dim), 1)
            }
            Net::Tf(t) => {
                let l = t.cfg.tokens + 1;
                (4 * l * (3 * t.cfg.width).max(t.cfg.ratio * t.cfg.width), l)
            }
            Net::Unet(u) => (4 * u.net.largest_slot_per_row().max(u.net.cfg.dim), 1),
        };
        // the GEMM grid has at most 65535 row tiles of 64
        let max_rows = ((limit / per_row as u64) as usize).min(65535 * 64 / seq).max(1);
        Ok(Self {
            ws: Workspace::new(&ctx),
            ctx,
            arch: arch.clone(),
            net,
            time,
            weights,
            mats,
            precision,
            max_rows,
            profile: None,
            tape: None,
            tiles: Tiles::default(),
        })
    }

    /// The device context.
    pub fn context(&self) -> &Arc<GpuContext> {
        &self.ctx
    }

    /// Choose the tile shapes by `policy` ([`tune::choose`]: the adapter's cached choice,
    /// measured where missing, or the fixed default) and use them from now on. Results do not
    /// depend on the choice; only speed does.
    pub fn tune(&mut self, policy: TunePolicy) -> Result<Tuned> {
        let t = tune::choose(&self.ctx, policy)?;
        self.tiles = t.tiles;
        Ok(t)
    }

    /// Use `tiles` from now on (tests run every tile of the set through the whole network).
    pub fn set_tiles(&mut self, tiles: Tiles) {
        self.tiles = tiles;
    }

    /// The tile shapes the engine records with.
    pub fn tiles(&self) -> Tiles {
        self.tiles
    }

    /// An empty recorder with the engine's tiles.
    pub(super) fn recorder(&self) -> Recorder {
        Recorder::with_tiles(self.tiles)
    }

    /// Cap the chunk size (tests use it to check that chunking does not change results).
    pub fn set_max_rows(&mut self, rows: usize) {
        self.max_rows = self.max_rows.min(rows.max(1));
    }

    /// Start (or stop) collecting per-kernel device times. Without `TIMESTAMP_QUERY` the table
    /// stays empty.
    pub fn set_profiling(&mut self, on: bool) {
        self.profile = if on { Some(Profile::default()) } else { None };
    }

    /// The per-kernel times collected since profiling was switched on (and reset them).
    pub fn take_profile(&mut self) -> Option<Profile> {
        self.profile.as_mut().map(std::mem::take)
    }

    /// The per-step tables of steps `ts` (docs/formats.md, "Model files": the time path is per step, not per
    /// row), computed on the CPU with the CPU engine's layers and uploaded. Returns (buffer, row width).
    pub(super) fn time_tables(&mut self, ts: &[usize]) -> Result<(GBuf, usize)> {
        let mut data = Vec::new();
        let width = match &self.net {
            Net::Mlp(m) => {
                // per step: [in_proj.bias + temb] then per block [ln.bias + t(silu(temb))]
                for &t in ts {
                    let temb = self.time.temb(t);
                    data.extend(m.in_bias.iter().zip(&temb).map(|(&b, &e)| b + e));
                    let mut st = temb;
                    silu_inplace(&mut st);
                    for (bt, lb) in m.block_t.iter().zip(&m.ln_bias) {
                        data.extend(lb.iter().zip(bt.apply(&st)).map(|(&b, v)| b + v));
                    }
                }
                m.net.cfg.hidden * (1 + m.net.cfg.blocks)
            }
            Net::Tf(t) => {
                for &s in ts {
                    data.extend(self.time.temb(s));
                }
                t.cfg.width
            }
            Net::Unet(u) => {
                // per step: the unet's temb (its residual blocks project it per call)
                for &s in ts {
                    data.extend(u.host.step_table(s).temb);
                }
                u.net.cfg.c0()
            }
        };
        let b = self.ws.buf(Buf::Tables, data.len())?;
        self.ctx.write_f32(&b, 0, &data);
        Ok((b, width))
    }

    /// Check and upload a chunk's per-row inputs and context; records the once-per-chunk work
    /// (mlp condition/label base, context encoder and cross-attention K/V).
    pub(super) fn prepare(&mut self, rec: &mut Recorder, chunk: &Chunk, rows: usize) -> Result<ChunkInputs> {
        chain::check_inputs(chunk, rows, &NetShape::of(&self.arch))?;
        let labels = match (self.arch.labels(), chunk.labels) {
            (Some(_), Some(l)) => Some(l.to_vec()),
            (Some(k), None) => Some(vec![k as u32; rows]),
            (None, _) => None,
        };
        if let Some(l) = &labels {
            let b = self.ws.buf(Buf::Labels, rows)?;
            self.ctx.write_u32(&b, 0, l);
        }
        let mut ctx_tokens = 0;
        if let (Some(c), Some(s)) = (self.arch.ctx_dim(), chunk.context) {
            let m = s.tokens;
            ctx_tokens = m;
            let f = self.ws.buf(Buf::CtxFeatures, m * c)?;
            self.ctx.write_f32(&f, 0, s.features);
            let mk: Vec<u32> = s.mask.iter().map(|&b| b as u32).collect();
            let mb = self.ws.buf(Buf::CtxMask, m)?;
            self.ctx.write_u32(&mb, 0, &mk);
        }
        let inputs = ChunkInputs { rows, labels, ctx_tokens };
        if let Some(cv) = chunk.cond {
            let b = self.ws.buf(Buf::Cond, cv.len())?;
            self.ctx.write_f32(&b, 0, cv);
        }
        self.record_once(rec, &inputs, chunk.cond.is_some())?;
        Ok(inputs)
    }

    /// The start of one evaluation at normalised `x [rows, D]`, step `t`, of `chunk`: `x`
    /// checked, any tape discarded, the chunk prepared (its once-per-chunk work recorded), the
    /// step's tables and `x` uploaded.
    pub(super) fn begin(&mut self, x: &[f32], t: usize, chunk: &Chunk) -> Result<Eval> {
        let rows = chunk.rows();
        let d = self.arch.dim();
        if x.len() != rows * d {
            return Err(Error::data(format!("x has {} numbers, expected {rows} x {d}", x.len())));
        }
        self.tape = None;
        let mut rec = self.recorder();
        let inp = self.prepare(&mut rec, chunk, rows)?;
        let (tables, tw) = self.time_tables(&[t])?;
        let xb = self.ws.buf(Buf::X, rows * d)?;
        self.ctx.write_f32(&xb, 0, x);
        let xhat = self.ws.buf(Buf::Xhat, rows * d)?;
        Ok(Eval { rec, inp, tables, tw, x: xb, xhat })
    }

    /// One network evaluation on the device: `xhat_0 [rows, D]` for normalised `x [rows, D]` at
    /// integer step `t`, with the chunk's labels, condition and scene (the parity tests' entry).
    pub fn denoise(&mut self, x: &[f32], t: usize, chunk: &Chunk) -> Result<Vec<f32>> {
        let Eval { mut rec, inp, tables, tw, xhat, .. } = self.begin(x, t, chunk)?;
        self.ctx.poison(&xhat);
        self.record_forward(&mut rec, &inp, TableRow { tables: &tables, step: 0, tw })?;
        rec.submit(&self.ctx, &mut self.ws.cache, self.profile.as_mut())?;
        self.ctx.read_f32(&xhat, chunk.rows() * self.arch.dim())
    }
}

/// Row `step` of the uploaded step tables `tables`, whose rows are `tw` wide.
#[derive(Clone, Copy, Debug)]
pub(super) struct TableRow<'a> {
    pub(super) tables: &'a GBuf,
    pub(super) step: usize,
    pub(super) tw: usize,
}

/// One evaluation begun ([`GpuBackend::begin`]): its recorder, the chunk's inputs, the step's
/// tables and their row width, the uploaded `x` and the output buffer.
pub(super) struct Eval {
    pub(super) rec: Recorder,
    pub(super) inp: ChunkInputs,
    pub(super) tables: GBuf,
    pub(super) tw: usize,
    pub(super) x: GBuf,
    pub(super) xhat: GBuf,
}

/// `--precision f16` needs the adapter's `SHADER_F16`; say so by name when it is missing.
fn check_precision(adapter: &str, features: wgpu::Features, precision: Precision) -> Result<()> {
    if precision == Precision::F16 && !features.contains(wgpu::Features::SHADER_F16) {
        return Err(Error::Gpu(format!(
            "--precision f16 needs the SHADER_F16 feature, which adapter `{adapter}` lacks; use --precision f32"
        )));
    }
    Ok(())
}

impl Backend for GpuBackend {
    fn set_profiling(&mut self, on: bool) {
        GpuBackend::set_profiling(self, on)
    }

    fn take_profile(&mut self) -> Option<Vec<(String, u64, f64)>> {
        GpuBackend::take_profile(self).map(|p| p.kernels)
    }

    fn describe(&self) -> String {
        let prec = match self.precision {
            Precision::F32 => "",
            Precision::F16 => ", f16",
        };
        format!("gpu: {} ({}{prec})", self.ctx.adapter.name, self.ctx.adapter.backend)
    }

    fn max_rows(&self) -> usize {
        self.max_rows
    }

    /// Runs the chain ([`chain::run`]) in sub-chunks of at most [`Backend::max_rows`] rows (half
    /// that under classifier-free guidance, at most [`GpuBackend::max_vjp_rows`] under classifier
    /// guidance). Classifier guidance costs a host round trip per guided move and iteration (the
    /// classifier runs on the host); unguided moves are recorded and submitted together.
    fn run(&mut self, job: &Job, chunk: &Chunk, out: &mut [f32]) -> Result<Counters> {
        let (rows, d) = (chunk.rows(), self.arch.dim());
        chain::check(job, chunk, &NetShape::of(&self.arch), out.len())?;
        // classifier-free guidance evaluates 2 rows per trajectory
        let passes = if job.cfg_scale.is_some() { 2 } else { 1 };
        let mut cap = (self.max_rows / passes).max(1);
        if job.guidance.is_some() {
            cap = cap.min(self.max_vjp_rows());
        }
        // the scene of the whole chunk (chunks never straddle scenes)
        let scene = job.guidance.and_then(|g| g.scene_of(chunk.first_index));
        let cw = chunk.cond.map_or(0, |c| c.len() / rows.max(1));
        let mut start = 0;
        while start < rows {
            let n = (rows - start).min(cap);
            let sub = Chunk {
                first_index: chunk.first_index + start as u64,
                modes: &chunk.modes[start..start + n],
                labels: chunk.labels.map(|l| &l[start..start + n]),
                cond: chunk.cond.map(|c| &c[start * cw..(start + n) * cw]),
                context: chunk.context,
            };
            let mut gc = GpuChunk::new(self, job, &sub)?;
            chain::run(&mut gc, job, sub.modes, scene, d)?;
            gc.finish(&mut out[start * d..(start + n) * d])?;
            start += n;
        }
        Ok(chain::counters(job, rows))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn f16_without_shader_f16_is_a_clear_error() {
        let e = check_precision("lavapipe", wgpu::Features::empty(), Precision::F16).unwrap_err().to_string();
        assert!(e.contains("SHADER_F16") && e.contains("lavapipe") && e.contains("--precision f16"), "{e}");
        check_precision("x", wgpu::Features::empty(), Precision::F32).unwrap();
        check_precision("x", wgpu::Features::SHADER_F16, Precision::F16).unwrap();
    }
}
