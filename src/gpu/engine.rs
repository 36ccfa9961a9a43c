//! [`GpuBackend`]: the whole reverse chain of a chunk on the device (SPEC §3). Weights are
//! uploaded once; per chunk the scene context is encoded once and each layer's cross-attention
//! K/V projected once; every step (network, fused reverse move) is recorded up front and
//! submitted together, with one read-back at the end.

use std::collections::HashMap;
use std::sync::Arc;

use crate::backend::{Backend, Chunk, Counters, Job};
use crate::error::{Error, Result};
use crate::nn::config::{ArchConfig, MlpConfig, TransformerConfig};
use crate::nn::layers::{silu_inplace, Linear, TimeEmbed};
use crate::tensor::Weights;

use super::context::{AdapterChoice, GpuContext};

// the vector-Jacobian product (backward kernels, device-side tape): src/gpu/vjp.rs
#[path = "vjp.rs"]
mod vjp;
// one chunk as the reverse chain's engine: src/gpu/engine/chunk.rs
mod chunk;
use super::kernels::{
    Act, AttentionParams, BindCache, GBuf, GemmParams, LayerNormParams, Profile, Recorder, Resid, RowsParams,
    ATTENTION_MAX_HEAD,
};
use crate::sampler::chain::{self, NetShape};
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

/// A Linear layer: `w` an element offset into the GEMM weight buffer (f32 or f16 by precision),
/// `b` into the f32 parameter buffer.
#[derive(Clone, Copy, Debug)]
struct Lin {
    w: u32,
    b: u32,
    out: usize,
    inp: usize,
}

/// A LayerNorm in the packed weight buffer.
#[derive(Clone, Copy, Debug)]
struct Ln {
    g: u32,
    b: u32,
}

struct Packer<'a> {
    w: &'a Weights,
    /// Biases, LayerNorm parameters, embeddings and tables (always f32).
    data: Vec<f32>,
    /// GEMM weight matrices (uploaded as f32 or f16).
    mats: Vec<f32>,
}

/// Append `v` to `buf` at a 4-element boundary (so the GEMM can read weight rows as vec4).
fn put_aligned(buf: &mut Vec<f32>, v: &[f32]) -> u32 {
    buf.resize(buf.len().next_multiple_of(4), 0.0);
    let off = buf.len() as u32;
    buf.extend_from_slice(v);
    off
}

impl Packer<'_> {
    fn put(&mut self, v: &[f32]) -> u32 {
        put_aligned(&mut self.data, v)
    }
    fn put_mat(&mut self, v: &[f32]) -> u32 {
        put_aligned(&mut self.mats, v)
    }
    fn get(&self, name: &str, shape: &[usize]) -> Result<&[f32]> {
        let t = self
            .w
            .get(name)
            .ok_or_else(|| Error::model(format!("tensor `{name}` is missing (expected shape {shape:?})")))?;
        if t.shape != shape {
            return Err(Error::model(format!("tensor `{name}` has shape {:?}, expected {shape:?}", t.shape)));
        }
        Ok(&t.data)
    }
    fn tensor(&mut self, name: &str, shape: &[usize]) -> Result<u32> {
        let v = self.get(name, shape)?.to_vec();
        Ok(self.put(&v))
    }
    fn lin(&mut self, name: &str, out: usize, inp: usize) -> Result<Lin> {
        let v = self.get(&format!("{name}.weight"), &[out, inp])?.to_vec();
        let w = self.put_mat(&v);
        let b = self.tensor(&format!("{name}.bias"), &[out])?;
        Ok(Lin { w, b, out, inp })
    }
    /// Several Linear layers of the same input stacked into one (fused q|k|v, k|v).
    fn stacked(&mut self, names: &[String], out: usize, inp: usize) -> Result<Lin> {
        let mut w = Vec::new();
        let mut b = Vec::new();
        for n in names {
            w.extend_from_slice(self.get(&format!("{n}.weight"), &[out, inp])?);
        }
        for n in names {
            b.extend_from_slice(self.get(&format!("{n}.bias"), &[out])?);
        }
        Ok(Lin { w: self.put_mat(&w), b: self.put(&b), out: out * names.len(), inp })
    }
    fn ln(&mut self, name: &str, dim: usize) -> Result<Ln> {
        Ok(Ln {
            g: self.tensor(&format!("{name}.weight"), &[dim])?,
            b: self.tensor(&format!("{name}.bias"), &[dim])?,
        })
    }
}

struct MlpBlockW {
    ln: Ln,
    l1: Lin,
    l2: Lin,
}

struct MlpNet {
    cfg: MlpConfig,
    in_proj: Lin,
    cond: Option<Lin>,
    label_emb: Option<u32>,
    blocks: Vec<MlpBlockW>,
    out_ln: Ln,
    out_proj: Lin,
    /// CPU time path: `blocks.i.t` and the biases folded into the per-step tables.
    block_t: Vec<Linear<f32>>,
    in_bias: Vec<f32>,
    ln_bias: Vec<Vec<f32>>,
}

struct AttnW {
    qkv: Lin,
    o: Lin,
}

struct CrossW {
    ln2: Ln,
    q: Lin,
    kv: Lin,
    o: Lin,
}

struct EncLayerW {
    ln1: Ln,
    attn: AttnW,
    ln2: Ln,
    l1: Lin,
    l2: Lin,
}

struct DecLayerW {
    ln1: Ln,
    attn: AttnW,
    cross: Option<CrossW>,
    ln3: Ln,
    l1: Lin,
    l2: Lin,
}

struct TfNet {
    cfg: TransformerConfig,
    /// `tok_in`, its bias replaced by the `[P, W]` table `tok_in.bias + pos_emb[j]`.
    tok_in: Lin,
    label_emb: Option<u32>,
    ctx_in: Option<Lin>,
    enc: Vec<EncLayerW>,
    layers: Vec<DecLayerW>,
    out_ln: Ln,
    tok_out: Lin,
}

enum Net {
    Mlp(MlpNet),
    Tf(TfNet),
}

/// The GPU engine: one model's weights on one device.
pub struct GpuBackend {
    ctx: Arc<GpuContext>,
    arch: ArchConfig,
    net: Net,
    time: TimeEmbed<f32>,
    /// f32 parameters (biases, LayerNorm, embeddings).
    weights: GBuf,
    /// GEMM weight matrices, f16 under [`Precision::F16`].
    mats: GBuf,
    precision: Precision,
    ws: Workspace,
    max_rows: usize,
    profile: Option<Profile>,
    /// What the last [`GpuBackend::forward_tape`] left on the device for
    /// [`GpuBackend::vjp_tape`] (cleared by every other evaluation).
    tape: Option<vjp::TapeInfo>,
}

impl std::fmt::Debug for GpuBackend {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("GpuBackend").field("adapter", &self.ctx.adapter.name).finish()
    }
}

/// Named device buffers of the engine and the bind groups over them.
struct Workspace {
    ctx: Arc<GpuContext>,
    bufs: HashMap<&'static str, GBuf>,
    cache: BindCache,
}

impl Workspace {
    /// A named buffer of at least `len` elements (growing drops the bind groups).
    fn buf(&mut self, name: &'static str, len: usize) -> Result<GBuf> {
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
struct ChunkInputs {
    rows: usize,
    labels: Option<Vec<u32>>,
    ctx_tokens: usize,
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
        let mut pk = Packer { w: weights, data: Vec::new(), mats: Vec::new() };
        let (net, time) = match arch {
            ArchConfig::Mlp(c) => {
                let h = c.hidden;
                let rh = c.ratio * h;
                let mut blocks = Vec::new();
                let mut block_t = Vec::new();
                let mut ln_bias = Vec::new();
                for i in 0..c.blocks {
                    let n = |s: &str| format!("blocks.{i}.{s}");
                    blocks.push(MlpBlockW {
                        ln: pk.ln(&n("ln"), h)?,
                        l1: pk.lin(&n("l1"), rh, h)?,
                        l2: pk.lin(&n("l2"), h, rh)?,
                    });
                    block_t.push(Linear::load(weights, &n("t"), h, h)?);
                    ln_bias.push(pk.get(&format!("{}.bias", n("ln")), &[h])?.to_vec());
                }
                let net = MlpNet {
                    cfg: c.clone(),
                    in_proj: pk.lin("in_proj", h, c.dim)?,
                    cond: c.cond_dim.map(|cd| pk.lin("cond_proj", h, cd)).transpose()?,
                    label_emb: c.labels.map(|k| pk.tensor("label_emb.weight", &[k + 1, h])).transpose()?,
                    blocks,
                    out_ln: pk.ln("out_ln", h)?,
                    out_proj: pk.lin("out_proj", c.dim, h)?,
                    block_t,
                    in_bias: pk.get("in_proj.bias", &[h])?.to_vec(),
                    ln_bias,
                };
                (Net::Mlp(net), TimeEmbed::load(weights, c.time_dim, h)?)
            }
            ArchConfig::Transformer(c) => {
                let (w, r, p) = (c.width, c.ratio, c.dim / c.tokens);
                if w / c.heads > ATTENTION_MAX_HEAD {
                    return Err(Error::Gpu(format!(
                        "attention heads of width {} exceed the GPU kernel's {ATTENTION_MAX_HEAD}",
                        w / c.heads
                    )));
                }
                let attn = |pk: &mut Packer, pre: &str| -> Result<AttnW> {
                    let names: Vec<String> = ["q", "k", "v"].iter().map(|n| format!("{pre}.{n}")).collect();
                    Ok(AttnW { qkv: pk.stacked(&names, w, w)?, o: pk.lin(&format!("{pre}.o"), w, w)? })
                };
                let mut tok_in = pk.lin("tok_in", w, p)?;
                let tb = pk.get("tok_in.bias", &[w])?.to_vec();
                let pe = pk.get("pos_emb", &[c.tokens, w])?.to_vec();
                let table: Vec<f32> = (0..c.tokens * w).map(|i| tb[i % w] + pe[i]).collect();
                tok_in.b = pk.put(&table);
                let label_emb = c.labels.map(|k| pk.tensor("label_emb.weight", &[k + 1, w])).transpose()?;
                let ctx_in = c.ctx_dim.map(|cd| pk.lin("ctx_in", w, cd)).transpose()?;
                let mut enc = Vec::new();
                if c.ctx_dim.is_some() {
                    for i in 0..c.ctx_layers {
                        let n = |s: &str| format!("ctx_layers.{i}.{s}");
                        enc.push(EncLayerW {
                            ln1: pk.ln(&n("ln1"), w)?,
                            attn: attn(&mut pk, &n("attn"))?,
                            ln2: pk.ln(&n("ln2"), w)?,
                            l1: pk.lin(&n("mlp.l1"), r * w, w)?,
                            l2: pk.lin(&n("mlp.l2"), w, r * w)?,
                        });
                    }
                }
                let mut layers = Vec::new();
                for i in 0..c.layers {
                    let n = |s: &str| format!("layers.{i}.{s}");
                    let cross = match c.ctx_dim {
                        Some(_) => Some(CrossW {
                            ln2: pk.ln(&n("ln2"), w)?,
                            q: pk.lin(&n("cross_attn.q"), w, w)?,
                            kv: pk.stacked(&[n("cross_attn.k"), n("cross_attn.v")], w, w)?,
                            o: pk.lin(&n("cross_attn.o"), w, w)?,
                        }),
                        None => None,
                    };
                    layers.push(DecLayerW {
                        ln1: pk.ln(&n("ln1"), w)?,
                        attn: attn(&mut pk, &n("self_attn"))?,
                        cross,
                        ln3: pk.ln(&n("ln3"), w)?,
                        l1: pk.lin(&n("mlp.l1"), r * w, w)?,
                        l2: pk.lin(&n("mlp.l2"), w, r * w)?,
                    });
                }
                let net = TfNet {
                    cfg: c.clone(),
                    tok_in,
                    label_emb,
                    ctx_in,
                    enc,
                    layers,
                    out_ln: pk.ln("out_ln", w)?,
                    tok_out: pk.lin("tok_out", p, w)?,
                };
                (Net::Tf(net), TimeEmbed::load(weights, c.time_dim, w)?)
            }
        };
        let weights = ctx.upload_f32(&pk.data)?;
        let mats = match precision {
            Precision::F32 => ctx.upload_f32(&pk.mats)?,
            Precision::F16 => ctx.upload_f16(&pk.mats)?,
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
    fn time_tables(&mut self, ts: &[usize]) -> Result<(GBuf, usize)> {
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
    fn prepare(&mut self, rec: &mut Recorder, chunk: &Chunk, rows: usize) -> Result<ChunkInputs> {
        chain::check_inputs(chunk, rows, &NetShape::of(&self.arch))?;
        let labels = match (self.arch.labels(), chunk.labels) {
            (Some(_), Some(l)) => Some(l.to_vec()),
            (Some(k), None) => Some(vec![k as u32; rows]),
            (None, _) => None,
        };
        if let Some(l) = &labels {
            let b = self.ws.buf("labels", rows)?;
            self.ctx.write_u32(&b, 0, l);
        }
        let mut ctx_tokens = 0;
        if let (Some(c), Some(s)) = (self.arch.ctx_dim(), chunk.context) {
            let m = s.tokens;
            ctx_tokens = m;
            let f = self.ws.buf("ctx.features", m * c)?;
            self.ctx.write_f32(&f, 0, s.features);
            let mk: Vec<u32> = s.mask.iter().map(|&b| b as u32).collect();
            let mb = self.ws.buf("ctx.mask", m)?;
            self.ctx.write_u32(&mb, 0, &mk);
        }
        let inputs = ChunkInputs { rows, labels, ctx_tokens };
        if let Some(cv) = chunk.cond {
            let b = self.ws.buf("cond", cv.len())?;
            self.ctx.write_f32(&b, 0, cv);
        }
        self.record_once(rec, &inputs, chunk.cond.is_some())?;
        Ok(inputs)
    }

    /// The once-per-chunk dispatches.
    fn record_once(&mut self, rec: &mut Recorder, inp: &ChunkInputs, has_cond: bool) -> Result<()> {
        let wb = self.weights.clone();
        let mb = self.mats.clone();
        let rows = inp.rows;
        match &self.net {
            Net::Mlp(m) => {
                let h = m.cfg.hidden;
                let (cond, label_emb) = (m.cond, m.label_emb);
                if cond.is_none() && label_emb.is_none() {
                    return Ok(());
                }
                let base = self.ws.buf("base", rows * h)?;
                if let (Some(cp), true) = (cond, has_cond) {
                    let c = self.ws.buf("cond", rows * cp.inp)?;
                    rec.gemm(&c, &mb, &wb, &wb, &base, GemmParams::linear(rows, h, cp.inp, cp.w, cp.b));
                }
                if let Some(e_off) = label_emb {
                    let lb = self.ws.buf("labels", rows)?;
                    let p = RowsParams {
                        rows: rows as u32,
                        width: h as u32,
                        use_emb: 1,
                        e_off,
                        accumulate: cond.is_some() as u32,
                        out_stride: 1,
                        ldo: h as u32,
                        ..Default::default()
                    };
                    rec.rows(&wb, &wb, &lb, &base, p);
                }
            }
            Net::Tf(t) => {
                let Some(ci) = t.ctx_in else { return Ok(()) };
                let (w, r, m) = (t.cfg.width, t.cfg.ratio, inp.ctx_tokens);
                let heads = t.cfg.heads;
                let nl = t.layers.len();
                let feats = self.ws.buf("ctx.features", m * ci.inp)?;
                let mask = self.ws.buf("ctx.mask", m)?;
                let e = self.ws.buf("ctx.e", m * w)?;
                let en = self.ws.buf("ctx.n", m * w)?;
                let qkv = self.ws.buf("ctx.qkv", m * 3 * w)?;
                let att = self.ws.buf("ctx.att", m * w)?;
                let hid = self.ws.buf("ctx.hid", m * r * w)?;
                let kv = self.ws.buf("ctx.kv", nl * m * 2 * w)?;
                rec.gemm(&feats, &mb, &wb, &wb, &e, GemmParams::linear(m, w, ci.inp, ci.w, ci.b));
                for l in &t.enc {
                    rec.layer_norm(&e, &wb, &wb, &en, LayerNormParams::new(m, w, l.ln1.g, l.ln1.b));
                    let q = l.attn.qkv;
                    rec.gemm(&en, &mb, &wb, &wb, &qkv, GemmParams::linear(m, q.out, w, q.w, q.b));
                    rec.attention(&qkv, &qkv, &mask, &att, self_attention(1, m, w, heads, true));
                    let o = l.attn.o;
                    rec.gemm(
                        &att,
                        &mb,
                        &wb,
                        &wb,
                        &e,
                        GemmParams::linear(m, w, w, o.w, o.b).resid(Resid::Accumulate),
                    );
                    rec.layer_norm(&e, &wb, &wb, &en, LayerNormParams::new(m, w, l.ln2.g, l.ln2.b));
                    rec.gemm(
                        &en,
                        &mb,
                        &wb,
                        &wb,
                        &hid,
                        GemmParams::linear(m, r * w, w, l.l1.w, l.l1.b).act(Act::Gelu),
                    );
                    rec.gemm(
                        &hid,
                        &mb,
                        &wb,
                        &wb,
                        &e,
                        GemmParams::linear(m, w, r * w, l.l2.w, l.l2.b).resid(Resid::Accumulate),
                    );
                }
                for (i, l) in t.layers.iter().enumerate() {
                    let c = l.cross.as_ref().expect("context model has cross-attention");
                    let mut p = GemmParams::linear(m, 2 * w, w, c.kv.w, c.kv.b);
                    p.out_off = (i * m * 2 * w) as u32;
                    rec.gemm(&e, &mb, &wb, &wb, &kv, p);
                }
            }
        }
        Ok(())
    }

    /// One network evaluation `xhat = f(x, t_i)` for step row `step` of the tables.
    fn record_forward(
        &mut self,
        rec: &mut Recorder,
        inp: &ChunkInputs,
        step: usize,
        tables: &GBuf,
        tw: usize,
    ) -> Result<()> {
        let wb = self.weights.clone();
        let mb = self.mats.clone();
        let rows = inp.rows;
        let d = self.arch.dim();
        let x = self.ws.buf("x", rows * d)?;
        let xhat = self.ws.buf("xhat", rows * d)?;
        match &self.net {
            Net::Mlp(m) => {
                let (h, rh) = (m.cfg.hidden, m.cfg.ratio * m.cfg.hidden);
                let has_base = m.cond.is_some() || m.label_emb.is_some();
                let hb = self.ws.buf("h", rows * h)?;
                let ub = self.ws.buf("u", rows * h)?;
                let ab = self.ws.buf("a", rows * rh)?;
                let base = if has_base { self.ws.buf("base", rows * h)? } else { wb.clone() };
                let t0 = (step * tw) as u32;
                let ip = m.in_proj;
                let mut p = GemmParams::linear(rows, h, d, ip.w, t0);
                if has_base {
                    p = p.resid(Resid::Buffer);
                }
                rec.gemm(&x, &mb, tables, &base, &hb, p);
                for (i, b) in m.blocks.iter().enumerate() {
                    let shift = t0 + ((1 + i) * h) as u32;
                    rec.layer_norm(&hb, &wb, tables, &ub, LayerNormParams::new(rows, h, b.ln.g, shift));
                    rec.gemm(
                        &ub,
                        &mb,
                        &wb,
                        &wb,
                        &ab,
                        GemmParams::linear(rows, rh, h, b.l1.w, b.l1.b).act(Act::Silu),
                    );
                    rec.gemm(
                        &ab,
                        &mb,
                        &wb,
                        &wb,
                        &hb,
                        GemmParams::linear(rows, h, rh, b.l2.w, b.l2.b).resid(Resid::Accumulate),
                    );
                }
                rec.layer_norm(&hb, &wb, &wb, &ub, LayerNormParams::new(rows, h, m.out_ln.g, m.out_ln.b));
                let op = m.out_proj;
                rec.gemm(&ub, &mb, &wb, &wb, &xhat, GemmParams::linear(rows, d, h, op.w, op.b));
            }
            Net::Tf(t) => {
                let (pn, w, r, heads) = (t.cfg.tokens, t.cfg.width, t.cfg.ratio, t.cfg.heads);
                let (l, p) = (pn + 1, d / pn);
                let nt = rows * l;
                let sb = self.ws.buf("s", nt * w)?;
                let nb = self.ws.buf("n", nt * w)?;
                let qkv = self.ws.buf("qkv", nt * 3 * w)?;
                let att = self.ws.buf("att", nt * w)?;
                let hid = self.ws.buf("hid", nt * r * w)?;
                let labels = if inp.labels.is_some() { self.ws.buf("labels", rows)? } else { wb.clone() };
                let (kv, mask) = if t.ctx_in.is_some() {
                    (
                        self.ws.buf("ctx.kv", t.layers.len() * inp.ctx_tokens * 2 * w)?,
                        self.ws.buf("ctx.mask", inp.ctx_tokens)?,
                    )
                } else {
                    (wb.clone(), labels.clone())
                };
                // data tokens straight into sequence rows 1..=P, time token into row 0
                let ti = t.tok_in;
                let pt =
                    GemmParams { bias_rows: pn as u32, ..GemmParams::linear(rows * pn, w, p, ti.w, ti.b) }
                        .map_out(pn, l, 1);
                rec.gemm(&x, &mb, &wb, &wb, &sb, pt);
                let tp = RowsParams {
                    rows: rows as u32,
                    width: w as u32,
                    use_table: 1,
                    t_off: (step * tw) as u32,
                    use_emb: t.label_emb.is_some() as u32,
                    e_off: t.label_emb.unwrap_or(0),
                    out_stride: l as u32,
                    ldo: w as u32,
                    ..Default::default()
                };
                rec.rows(tables, &wb, &labels, &sb, tp);
                for (i, ly) in t.layers.iter().enumerate() {
                    rec.layer_norm(&sb, &wb, &wb, &nb, LayerNormParams::new(nt, w, ly.ln1.g, ly.ln1.b));
                    let q = ly.attn.qkv;
                    rec.gemm(&nb, &mb, &wb, &wb, &qkv, GemmParams::linear(nt, q.out, w, q.w, q.b));
                    rec.attention(&qkv, &qkv, &mask, &att, self_attention(rows, l, w, heads, false));
                    let o = ly.attn.o;
                    rec.gemm(
                        &att,
                        &mb,
                        &wb,
                        &wb,
                        &sb,
                        GemmParams::linear(nt, w, w, o.w, o.b).resid(Resid::Accumulate),
                    );
                    if let Some(c) = &ly.cross {
                        let m = inp.ctx_tokens;
                        rec.layer_norm(&sb, &wb, &wb, &nb, LayerNormParams::new(nt, w, c.ln2.g, c.ln2.b));
                        rec.gemm(&nb, &mb, &wb, &wb, &qkv, GemmParams::linear(nt, w, w, c.q.w, c.q.b));
                        rec.attention(&qkv, &kv, &mask, &att, cross_attention(i, nt, m, w, heads));
                        let o = c.o;
                        rec.gemm(
                            &att,
                            &mb,
                            &wb,
                            &wb,
                            &sb,
                            GemmParams::linear(nt, w, w, o.w, o.b).resid(Resid::Accumulate),
                        );
                    }
                    rec.layer_norm(&sb, &wb, &wb, &nb, LayerNormParams::new(nt, w, ly.ln3.g, ly.ln3.b));
                    rec.gemm(
                        &nb,
                        &mb,
                        &wb,
                        &wb,
                        &hid,
                        GemmParams::linear(nt, r * w, w, ly.l1.w, ly.l1.b).act(Act::Gelu),
                    );
                    rec.gemm(
                        &hid,
                        &mb,
                        &wb,
                        &wb,
                        &sb,
                        GemmParams::linear(nt, w, r * w, ly.l2.w, ly.l2.b).resid(Resid::Accumulate),
                    );
                }
                rec.layer_norm(&sb, &wb, &wb, &nb, LayerNormParams::new(nt, w, t.out_ln.g, t.out_ln.b));
                let to = t.tok_out;
                rec.gemm(
                    &nb,
                    &mb,
                    &wb,
                    &wb,
                    &xhat,
                    GemmParams::linear(rows * pn, p, w, to.w, to.b).map_a(pn, l, 1),
                );
            }
        }
        Ok(())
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

/// Cross-attention of layer `i`: `nt` query rows against the scene's `m` keys in the per-layer
/// K|V table `[layers, m, 2W]` (forward and VJP).
fn cross_attention(i: usize, nt: usize, m: usize, w: usize, heads: usize) -> AttentionParams {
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
fn self_attention(seqs: usize, l: usize, w: usize, heads: usize, masked: bool) -> AttentionParams {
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
