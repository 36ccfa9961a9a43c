//! [`GpuBackend`]: the whole reverse chain of a chunk on the device (SPEC §3). Weights are
//! uploaded once; per chunk the scene context is encoded once and each layer's cross-attention
//! K/V projected once; every step (network, fused reverse move) is recorded up front and
//! submitted together, with one read-back at the end.

use std::collections::HashMap;
use std::sync::Arc;

use crate::backend::{Backend, Chunk, Counters, Job};
use crate::error::{Error, Result};
use crate::nn::config::ArchConfig;
use crate::nn::layers::{silu_inplace, TimeEmbed};
use crate::tensor::Weights;

use super::buffer::GBuf;
use super::context::{AdapterChoice, GpuContext};
use super::forward::Tape;
use super::ops::{Act, ReverseParams};
use super::recorder::{BindCache, Profile, Recorder};
use super::weights::{self, Net, Packed};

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
}

impl std::fmt::Debug for GpuBackend {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("GpuBackend").field("adapter", &self.ctx.adapter.name).finish()
    }
}

/// Named device buffers of the engine and the bind groups over them.
pub(super) struct Workspace {
    ctx: Arc<GpuContext>,
    bufs: HashMap<&'static str, GBuf>,
    pub(super) cache: BindCache,
}

impl Workspace {
    /// A named buffer of at least `len` elements (growing drops the bind groups).
    pub(super) fn buf(&mut self, name: &'static str, len: usize) -> Result<GBuf> {
        if let Some(b) = self.bufs.get(name) {
            if b.len >= len.max(1) {
                return Ok(b.clone());
            }
        }
        let b = self.ctx.buffer(len.max(1))?;
        self.bufs.insert(name, b.clone());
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
            Net::Mlp(m) => (4 * (m.cfg.ratio * m.cfg.hidden).max(m.cfg.hidden).max(m.cfg.dim), 1),
            Net::Tf(t) => {
                let l = t.cfg.tokens + 1;
                (4 * l * (3 * t.cfg.width).max(t.cfg.ratio * t.cfg.width), l)
            }
        };
        // the GEMM grid has at most 65535 row tiles of 64
        let max_rows = ((limit / per_row as u64) as usize).min(65535 * 64 / seq).max(1);
        Ok(Self {
            ws: Workspace { ctx: ctx.clone(), bufs: HashMap::new(), cache: BindCache::default() },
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
        })
    }

    /// The device context.
    pub fn context(&self) -> &Arc<GpuContext> {
        &self.ctx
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

    /// The per-step tables of steps `ts` (SPEC §2: the time path is per step, not per row),
    /// computed on the CPU with the CPU engine's layers and uploaded. Returns (buffer, row width).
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
                m.cfg.hidden * (1 + m.cfg.blocks)
            }
            Net::Tf(t) => {
                for &s in ts {
                    data.extend(self.time.temb(s));
                }
                t.cfg.width
            }
        };
        let b = self.ws.buf("tables", data.len())?;
        self.ctx.write_f32(&b, 0, &data);
        Ok((b, width))
    }

    /// Check and upload a chunk's per-row inputs and context; records the once-per-chunk work
    /// (mlp condition/label base, context encoder and cross-attention K/V).
    pub(super) fn prepare(&mut self, rec: &mut Recorder, chunk: &Chunk, rows: usize) -> Result<ChunkInputs> {
        let k_labels = self.arch.labels();
        let labels = match (k_labels, chunk.labels) {
            (Some(k), Some(l)) => {
                if l.len() != rows {
                    return Err(Error::data(format!("{} labels for {rows} rows", l.len())));
                }
                if let Some(&bad) = l.iter().find(|&&v| v as usize > k) {
                    return Err(Error::data(format!("label {bad} out of range 0..={k} ({k} = null label)")));
                }
                Some(l.to_vec())
            }
            (Some(k), None) => Some(vec![k as u32; rows]),
            (None, Some(_)) => return Err(Error::data("this model takes no labels")),
            (None, None) => None,
        };
        if let Some(l) = &labels {
            let b = self.ws.buf("labels", rows)?;
            self.ctx.write_u32(&b, 0, l);
        }
        match (self.arch.cond_dim(), chunk.cond) {
            (Some(c), Some(v)) if v.len() != rows * c => {
                return Err(Error::data(format!("cond has {} numbers, expected {rows} x {c}", v.len())))
            }
            (Some(_), None) => return Err(Error::data("this model needs a global condition (cond)")),
            (None, Some(_)) => return Err(Error::data("this model takes no global condition")),
            _ => {}
        }
        let mut ctx_tokens = 0;
        match (self.arch.ctx_dim(), chunk.context) {
            (Some(c), Some(s)) => {
                let m = s.tokens;
                if s.features.len() != m * c || s.mask.len() != m {
                    return Err(Error::data(format!(
                        "scene context has {} features and {} mask entries, expected {m} x {c} and {m}",
                        s.features.len(),
                        s.mask.len()
                    )));
                }
                if let Some(i) = (0..m)
                    .find(|&i| s.mask[i] && s.features[i * c..(i + 1) * c].iter().any(|v| !v.is_finite()))
                {
                    return Err(Error::data(format!("scene context token {i} has a non-finite feature")));
                }
                ctx_tokens = m;
                let f = self.ws.buf("ctx.features", m * c)?;
                self.ctx.write_f32(&f, 0, s.features);
                let mk: Vec<u32> = s.mask.iter().map(|&b| b as u32).collect();
                let mb = self.ws.buf("ctx.mask", m)?;
                self.ctx.write_u32(&mb, 0, &mk);
            }
            (Some(_), None) => return Err(Error::data("this model needs a scene context")),
            (None, Some(_)) => return Err(Error::data("this model takes no scene context")),
            (None, None) => {}
        }
        let inputs = ChunkInputs { rows, labels, ctx_tokens };
        if let Some(cv) = chunk.cond {
            let b = self.ws.buf("cond", cv.len())?;
            self.ctx.write_f32(&b, 0, cv);
        }
        self.record_once(rec, &inputs, chunk.cond.is_some())?;
        Ok(inputs)
    }

    /// One network evaluation on the device: `xhat_0 [rows, D]` for normalised `x [rows, D]` at
    /// integer step `t`, with the chunk's labels, condition and scene (the parity tests' entry).
    pub fn denoise(&mut self, x: &[f32], t: usize, chunk: &Chunk) -> Result<Vec<f32>> {
        let rows = chunk.rows();
        let d = self.arch.dim();
        if x.len() != rows * d {
            return Err(Error::data(format!("x has {} numbers, expected {rows} x {d}", x.len())));
        }
        self.tape = None;
        let mut rec = Recorder::new();
        let inp = self.prepare(&mut rec, chunk, rows)?;
        let (tables, tw) = self.time_tables(&[t])?;
        let xb = self.ws.buf("x", rows * d)?;
        self.ctx.write_f32(&xb, 0, x);
        let xhat = self.ws.buf("xhat", rows * d)?;
        self.ctx.poison(&xhat);
        self.record_forward(&mut rec, &inp, 0, &tables, tw)?;
        rec.submit(&self.ctx, &mut self.ws.cache, self.profile.as_mut())?;
        self.ctx.read_f32(&xhat, rows * d)
    }

    /// The whole chain of one chunk (`chunk.rows()` within [`Backend::max_rows`], and within
    /// [`GpuBackend::max_vjp_rows`] under classifier guidance). `scene` is the guidance scene of
    /// the caller's whole chunk.
    ///
    /// Unguided moves are recorded up front and submitted together. Classifier guidance is a
    /// host round trip per guided move and iteration, because the classifier runs on the host:
    /// the recorded forward is submitted and `xhat_0` read back, the cotangent computed per row
    /// on the host ([`crate::guidance::Guidance::cotangent`]) and uploaded, the backward
    /// submitted and `dx` read back, and the shift accumulated on the host in the CPU engine's
    /// order (`delta += eta (noise sigma_L)^2 dx` per row, in f32) before the fused reverse move
    /// adds it.
    fn run_chunk(&mut self, job: &Job, chunk: &Chunk, out: &mut [f32], scene: Option<usize>) -> Result<()> {
        self.tape = None;
        let rows = chunk.rows();
        let d = self.arch.dim();
        let pr = job.prior;
        if pr.dim != d || pr.means.len() != pr.k * d || pr.sigmas.len() != pr.k {
            return Err(Error::invalid(format!(
                "prior table is [{}, {}], the model has D = {d}",
                pr.k, pr.dim
            )));
        }
        if let Some(&bad) = chunk.modes.iter().find(|&&m| m as usize >= pr.k) {
            return Err(Error::data(format!("mode {bad} out of range 0..{}", pr.k)));
        }
        // classifier-free guidance (SPEC §1.7): rows [0, N) the conditional pass, [N, 2N) the
        // null-label pass, one network evaluation of 2N rows per step
        let null_labels: Vec<u32>;
        let cond2: Vec<f32>;
        let doubled;
        let net_chunk = match job.cfg_scale {
            None => chunk,
            Some(_) => {
                let (Some(k), Some(l)) = (self.arch.labels(), chunk.labels) else {
                    return Err(Error::invalid(
                        "classifier-free guidance needs a conditional model (--labels K) and labels",
                    ));
                };
                null_labels = l.iter().copied().chain(std::iter::repeat_n(k as u32, rows)).collect();
                cond2 = chunk.cond.map(|c| [c, c].concat()).unwrap_or_default();
                doubled =
                    Chunk { labels: Some(&null_labels), cond: chunk.cond.map(|_| &cond2[..]), ..*chunk };
                &doubled
            }
        };
        let net_rows = if job.cfg_scale.is_some() { 2 * rows } else { rows };
        let mut rec = Recorder::new();
        let inp = self.prepare(&mut rec, net_chunk, net_rows)?;
        let ts: Vec<usize> = job.plan.iter().map(|s| s.t).collect();
        let (tables, tw) = self.time_tables(&ts)?;
        let modes = self.ws.buf("modes", rows)?;
        self.ctx.write_u32(&modes, 0, chunk.modes);
        let mut prior: Vec<f32> = pr.means.clone();
        prior.extend_from_slice(&pr.sigmas);
        let prior_b = self.ws.buf("prior", prior.len())?;
        self.ctx.write_f32(&prior_b, 0, &prior);
        let coeffs: Vec<f32> = job
            .plan
            .iter()
            .flat_map(|c| [c.a_x0 as f32, c.a_xt as f32, c.a_mu as f32, c.noise as f32])
            .collect();
        let coeff_b = self.ws.buf("coeffs", coeffs.len())?;
        self.ctx.write_f32(&coeff_b, 0, &coeffs);
        let x = self.ws.buf("x", net_rows * d)?;
        let xhat = self.ws.buf("xhat", net_rows * d)?;
        let n = rows * d;
        // inpainting: the pinned values per row, computed once on the host with the CPU
        // engine's expression (the table: the coordinates, then [rows, pairs] values)
        let pins = match (job.inpaint, chunk.cond) {
            (Some(ip), Some(cv)) => {
                let cw = cv.len() / rows.max(1);
                // a coordinate pinned twice takes its last pair, as the CPU engine's loop
                let mut last: Vec<(usize, usize)> = Vec::new();
                for (p, &(j, _)) in ip.pairs.iter().enumerate() {
                    match last.iter_mut().find(|e| e.0 == j) {
                        Some(e) => e.1 = p,
                        None => last.push((j, p)),
                    }
                }
                let w = last.len();
                let mut table: Vec<f32> = last.iter().map(|&(j, _)| j as f32).collect();
                for r in 0..rows {
                    table.extend(
                        last.iter().map(|&(_, p)| (cv[r * cw + ip.pairs[p].1] - ip.shift[p]) / ip.scale[p]),
                    );
                }
                let b = self.ws.buf("inpaint", table.len())?;
                self.ctx.write_f32(&b, 0, &table);
                Some((b, w))
            }
            _ => None,
        };
        let pin = |rec: &mut Recorder| {
            if let Some((b, w)) = &pins {
                rec.pin(b, &x, rows, *w, d);
            }
        };
        let mut rp = ReverseParams::new(rows, d, job.seed, chunk.first_index, pr.k);
        if let Some(v) = job.clip_x0 {
            (rp.use_clip, rp.clip) = (1, v);
        }
        rp.stream = crate::rng::STREAM_PRIOR;
        rec.prior_draw(&x, &modes, &prior_b, rp);
        pin(&mut rec);
        if job.cfg_scale.is_some() {
            rec.copy_within(&coeff_b, &x, 0, n, n);
        }
        // classifier guidance: the tape's forward takes the conditional rows [0, N) of the
        // chunk's inputs (labels, condition, MLP base, scene K/V all lay them out first)
        let tape_inp = ChunkInputs { rows, labels: inp.labels.clone(), ctx_tokens: inp.ctx_tokens };
        let mut delta: Vec<f32> = Vec::new();
        let mut cot: Vec<f32> = Vec::new();
        for (i, c) in job.plan.iter().enumerate() {
            let guide = job.guidance.filter(|g| g.guides(c));
            if let Some(g) = guide {
                delta.clear();
                delta.resize(n, 0.0);
                cot.resize(n, 0.0);
                let delta_b = self.ws.buf("cg.delta", n)?;
                for it in 0..g.iters {
                    // it = 0 at x_t (its xhat_0 is the move's), then at x_t + delta
                    let (src, dst) = if it == 0 {
                        (x.clone(), xhat.clone())
                    } else {
                        let (xin, xh_it) = (self.ws.buf("cg.x", n)?, self.ws.buf("cg.xhat", n)?);
                        // everything reading cg.delta was submitted by the last iteration
                        self.ctx.write_f32(&delta_b, 0, &delta);
                        rec.act_fwd(&x, 0, &xin, 0, n, Act::None);
                        rec.add_scaled(&delta_b, 0, &xin, 0, n, 1.0);
                        (xin, xh_it)
                    };
                    let info = self.record_forward_tape(&mut rec, &tape_inp, i, &tables, tw, &src, &dst)?;
                    rec.submit(&self.ctx, &mut self.ws.cache, self.profile.as_mut())?;
                    let xh0 = self.ctx.read_f32(&dst, n)?;
                    for r in 0..rows {
                        let row = r * d..(r + 1) * d;
                        g.cotangent(&xh0[row.clone()], chunk.modes[r], scene, &mut cot[row]);
                    }
                    let (gb, dxb) = self.vjp_io(rows)?;
                    self.ctx.write_f32(&gb, 0, &cot);
                    self.record_backward(&mut rec, info)?;
                    rec.submit(&self.ctx, &mut self.ws.cache, self.profile.as_mut())?;
                    let dx = self.ctx.read_f32(&dxb, n)?;
                    for r in 0..rows {
                        let sd = c.noise * pr.sigmas[chunk.modes[r] as usize] as f64;
                        let w = (g.scale * sd * sd) as f32;
                        for j in r * d..(r + 1) * d {
                            delta[j] += w * dx[j];
                        }
                    }
                }
                self.ctx.write_f32(&delta_b, 0, &delta);
            } else {
                self.record_forward(&mut rec, &inp, i, &tables, tw)?;
                if let Some(lambda) = job.cfg_scale {
                    rec.mix(&coeff_b, &xhat, 0, n, n, lambda);
                }
            }
            rp.stream = (i + 1) as u32;
            rp.step = i as u32;
            rec.reverse_step(&x, &xhat, &modes, &prior_b, &coeff_b, rp);
            if guide.is_some() {
                let delta_b = self.ws.buf("cg.delta", n)?;
                rec.add_scaled(&delta_b, 0, &x, 0, n, 1.0);
            }
            pin(&mut rec);
            if job.cfg_scale.is_some() && i + 1 < job.plan.len() {
                rec.copy_within(&coeff_b, &x, 0, n, n);
            }
        }
        self.tape = None;
        rec.submit(&self.ctx, &mut self.ws.cache, self.profile.as_mut())?;
        let v = self.ctx.read_f32(&x, rows * d)?;
        out[..rows * d].copy_from_slice(&v);
        Ok(())
    }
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

    /// Runs the chain in sub-chunks of at most [`Backend::max_rows`] rows (half that under
    /// classifier-free guidance, at most [`GpuBackend::max_vjp_rows`] under classifier
    /// guidance). Classifier guidance costs a host round trip per guided move and iteration (the
    /// classifier runs on the host); unguided moves run without one.
    fn run(&mut self, job: &Job, chunk: &Chunk, out: &mut [f32]) -> Result<Counters> {
        let (rows, d) = (chunk.rows(), self.arch.dim());
        job.check(chunk, d, self.arch.labels())?;
        // classifier-free guidance evaluates 2 rows per trajectory
        let passes = if job.cfg_scale.is_some() { 2 } else { 1 };
        if out.len() < rows * d {
            return Err(Error::invalid(format!("output has {} numbers, expected {rows} x {d}", out.len())));
        }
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
            self.run_chunk(job, &sub, &mut out[start * d..(start + n) * d], scene)?;
            start += n;
        }
        let moves = job.plan.len() as u64;
        let (guided, iters) = match job.guidance {
            Some(g) => (job.plan.iter().filter(|c| g.guides(c)).count() as u64, g.iters as u64),
            None => (0, 0),
        };
        let rows = rows as u64;
        Ok(Counters {
            forward_rows: rows * (passes as u64 * (moves - guided) + iters * guided),
            backward_rows: rows * iters * guided,
        })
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
