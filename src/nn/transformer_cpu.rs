//! The transformer on the CPU engine: its layers loaded from a model file, the scene encoder's
//! cache, and the entry points of sampling, guidance's VJP and training, each one call of the
//! walk of `transformer.rs` over [`CpuOps`].

use crate::error::{Error, Result};
use crate::tensor::Weights;

use super::attention::{cache_kv, CachedKv};
use super::call::{SceneContext, Slots, StepTable, Workspace};
use super::config::TransformerConfig;
use super::cpu_ops::{Cpu, CpuBuf, CpuIo, CpuOps};
use super::layers::{load_tensor, LayerNorm, Linear, Time};
use super::mlp::Keep;
use super::ops::{Slot, Steps, Tensor};
use super::record::{call_tensors, grad_tensors, keep as keep_copy, CallTape, TimeIn};
use super::scalar::Scalar;
use super::transformer::{
    Attention, ContextEncoder, CrossAttention, Ctx, DecoderLayer, EncoderLayer, FeedForward, TfIn,
    Transformer,
};

impl<F: Scalar> FeedForward<Cpu<F>> {
    fn load(w: &Weights, prefix: &str, width: usize, ratio: usize) -> Result<Self> {
        Ok(Self {
            l1: Linear::load(w, &format!("{prefix}.l1"), ratio * width, width)?,
            l2: Linear::load(w, &format!("{prefix}.l2"), width, ratio * width)?,
        })
    }
}

impl<F: Scalar> Attention<Cpu<F>> {
    /// `prefix.{q,k,v,o}` from `w`, each `[width, width]`.
    pub fn load(w: &Weights, prefix: &str, width: usize, heads: usize) -> Result<Self> {
        let lin = |n: &str| Linear::load(w, &format!("{prefix}.{n}"), width, width);
        Ok(Self { q: lin("q")?, k: lin("k")?, v: lin("v")?, o: lin("o")?, heads })
    }

    /// The four projections, `q, k, v, o`.
    pub(crate) fn gemm_layers_mut(&mut self, f: &mut dyn FnMut(&mut Linear<F>)) {
        for l in [&mut self.q, &mut self.k, &mut self.v, &mut self.o] {
            f(l);
        }
    }
}

/// The context of a CPU call.
#[derive(Clone, Copy, Debug)]
pub(crate) enum CtxIn<'a, F> {
    None,
    /// One encoded scene for every row (frozen).
    Scene(&'a SceneContext<F>),
    /// One scene per row (training, recorded only): features `[rows, tokens, C]`, key padding
    /// mask `[rows, tokens]`.
    Rows {
        ctx: &'a [F],
        mask: &'a [bool],
        tokens: usize,
    },
}

/// Which context a tape was recorded with.
#[derive(Clone, Debug, PartialEq, Eq, Default)]
pub(crate) enum CtxMode {
    #[default]
    None,
    Scene,
    Rows,
}

/// What the CPU engine keeps of a recorded call besides its slots (which hold the tape): the
/// inputs the backward reads again.
#[derive(Clone, Debug, Default)]
pub(crate) struct TfTape<F> {
    call: CallTape<F>,
    mode: CtxMode,
    /// Context tokens per row (per-row scenes).
    m: usize,
    /// Per-row scene features with masked tokens zeroed (they cannot matter, and must not turn
    /// a zero gradient into NaN in `dW = dY^T X`), and the mask.
    ctx: Vec<F>,
    mask: Vec<bool>,
    /// A shared scene's cross-attention keys and values (copied, so the tape owns its inputs).
    kv: Vec<CachedKv<F>>,
}

impl<F: Scalar> Transformer<Cpu<F>> {
    /// Every tensor of `cfg` from `w`.
    pub fn load(cfg: &TransformerConfig, w: &Weights) -> Result<Self> {
        let (wd, h, r) = (cfg.width, cfg.heads, cfg.ratio);
        let p = cfg.dim / cfg.tokens;
        let ctx = match cfg.ctx_dim {
            Some(c) => Some(ContextEncoder {
                ctx_in: Linear::load(w, "ctx_in", wd, c)?,
                layers: (0..cfg.ctx_layers)
                    .map(|i| {
                        let n = |s: &str| format!("ctx_layers.{i}.{s}");
                        Ok(EncoderLayer {
                            attn: Attention::load(w, &n("attn"), wd, h)?,
                            ln1: LayerNorm::load(w, &n("ln1"), wd)?,
                            ln2: LayerNorm::load(w, &n("ln2"), wd)?,
                            mlp: FeedForward::load(w, &n("mlp"), wd, r)?,
                        })
                    })
                    .collect::<Result<Vec<_>>>()?,
            }),
            None => None,
        };
        let layers = (0..cfg.layers)
            .map(|i| {
                let n = |s: &str| format!("layers.{i}.{s}");
                let cross = match cfg.ctx_dim {
                    Some(_) => Some(CrossAttention {
                        attn: Attention::load(w, &n("cross_attn"), wd, h)?,
                        ln2: LayerNorm::load(w, &n("ln2"), wd)?,
                    }),
                    None => None,
                };
                Ok(DecoderLayer {
                    self_attn: Attention::load(w, &n("self_attn"), wd, h)?,
                    ln1: LayerNorm::load(w, &n("ln1"), wd)?,
                    cross,
                    ln3: LayerNorm::load(w, &n("ln3"), wd)?,
                    mlp: FeedForward::load(w, &n("mlp"), wd, r)?,
                })
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(Self {
            cfg: cfg.clone(),
            time: Time::load(w, cfg.time_dim, wd)?,
            label_emb: cfg.labels.map(|k| load_tensor(w, "label_emb.weight", &[k + 1, wd])).transpose()?,
            cond_proj: cfg.cond_dim.map(|c| Linear::load(w, "cond_proj", wd, c)).transpose()?,
            tok_in: Linear::load(w, "tok_in", wd, p)?,
            pos_emb: load_tensor(w, "pos_emb", &[cfg.tokens, wd])?,
            ctx,
            layers,
            out_ln: LayerNorm::load(w, "out_ln", wd)?,
            tok_out: Linear::load(w, "tok_out", p, wd)?,
        })
    }

    /// Every GEMM layer of the network (docs/method.md, "Reduced precision"): the time path
    /// (`time.l1`, `time.l2`), a per-step table, is not one; attention's score and weighted-sum
    /// products (activations by activations) are not Linear layers and stay f32.
    pub(crate) fn gemm_layers_mut(&mut self, f: &mut dyn FnMut(&mut Linear<F>)) {
        f(&mut self.tok_in);
        if let Some(c) = &mut self.cond_proj {
            f(c);
        }
        if let Some(c) = &mut self.ctx {
            f(&mut c.ctx_in);
            for l in &mut c.layers {
                l.attn.gemm_layers_mut(f);
                f(&mut l.mlp.l1);
                f(&mut l.mlp.l2);
            }
        }
        for l in &mut self.layers {
            l.self_attn.gemm_layers_mut(f);
            if let Some(c) = &mut l.cross {
                c.attn.gemm_layers_mut(f);
            }
            f(&mut l.mlp.l1);
            f(&mut l.mlp.l2);
        }
        f(&mut self.tok_out);
    }

    /// The time token's `temb` for step `t`.
    pub fn step_table(&self, t: usize) -> StepTable<F> {
        let temb = self.time.temb(t);
        StepTable { t, temb, block_t: Vec::new(), h_bias: Vec::new(), block_shift: Vec::new() }
    }

    /// Whether `s` has the shape this model's scenes have.
    pub(crate) fn owns(&self, s: &SceneContext<F>) -> bool {
        s.kv.len() == self.layers.len() && s.encoded.len() == s.tokens * self.cfg.width
    }

    /// Encode one scene `ctx [m, C]`, `mask [m]`, and cache each layer's cross-attention K and V.
    pub fn encode_context(&self, ctx: &[F], mask: &[bool], m: usize) -> Result<SceneContext<F>> {
        let enc = self.ctx.as_ref().ok_or_else(|| Error::invalid("this model takes no scene context"))?;
        let c = enc.ctx_in.inp;
        if ctx.len() != m * c || mask.len() != m {
            return Err(Error::data(format!(
                "scene context has {} features and {} mask entries, expected {m} x {c} and {m}",
                ctx.len(),
                mask.len()
            )));
        }
        if let Some(i) = (0..m).find(|&i| mask[i] && ctx[i * c..(i + 1) * c].iter().any(|v| !v.is_finite())) {
            return Err(Error::data(format!("scene context token {i} has a non-finite feature")));
        }
        let mut slots = Slots::default();
        let io = CpuIo { ctx, mask, ..Default::default() };
        let mut o = CpuOps::new(&mut slots, io, None, None, 0);
        let e = enc.forward(&mut o, &Tensor::new(CpuBuf::Ctx, m, c), m, false)?;
        assert_eq!((e.buf, e.off), (CpuBuf::Slot(Slot::EncStream), 0), "the encoder's output");
        let e = slots.bufs[Slot::EncStream.index()][..m * self.cfg.width].to_vec();
        let kv = self.layers.iter().map(|l| {
            let a = &l.cross.as_ref().expect("context model").attn;
            cache_kv(&a.k, &a.v, &e, m, mask)
        });
        Ok(SceneContext { tokens: m, mask: mask.to_vec(), kv: kv.collect(), encoded: e })
    }

    /// The CPU engine's walk: `out [rows, D] = xhat_0` with the working buffers in `ws`. With a
    /// tape, also keeps what [`Transformer::run_backward`] reads (the arithmetic is the same
    /// either way). Per-row steps and per-row scenes (training) need a tape, which then holds
    /// what the weight gradients read. `cond [rows, C]` is required exactly when the model has
    /// `cond_proj` (checked by the callers).
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn run(
        &self,
        x: &[F],
        rows: usize,
        time: TimeIn<F>,
        labels: Option<&[u32]>,
        cond: Option<&[F]>,
        ctx: CtxIn<F>,
        ws: &mut Workspace<F>,
        mut tape: Option<&mut TfTape<F>>,
        out: &mut [F],
    ) {
        let d = self.cfg.dim;
        let per_row = time.per_row() || matches!(ctx, CtxIn::Rows { .. });
        let keep = match (&tape, per_row) {
            (None, true) => panic!("per-row steps and scenes are recorded"),
            (None, false) => Keep::Nothing,
            (Some(_), false) => Keep::InputGrad,
            (Some(_), true) => Keep::Weights,
        };
        let cw = self.cond_proj.as_ref().map_or(0, |c| c.inp);
        if let Some(tp) = tape.as_deref_mut() {
            tp.call.keep(&x[..rows * d], rows, time, cond.map_or(&[][..], |c| &c[..rows * cw]), labels);
            tp.mode = match ctx {
                CtxIn::None => CtxMode::None,
                CtxIn::Scene(_) => CtxMode::Scene,
                CtxIn::Rows { .. } => CtxMode::Rows,
            };
            match ctx {
                CtxIn::None => {}
                CtxIn::Scene(scene) => {
                    tp.kv.resize_with(scene.kv.len(), || CachedKv { len: 0, k: Vec::new(), v: Vec::new() });
                    for (d, s) in tp.kv.iter_mut().zip(&scene.kv) {
                        d.len = s.len;
                        keep_copy(&mut d.k, &s.k);
                        keep_copy(&mut d.v, &s.v);
                    }
                }
                CtxIn::Rows { ctx, mask, tokens } => {
                    let c = self.ctx.as_ref().expect("context model").ctx_in.inp;
                    let nm = rows * tokens;
                    tp.m = tokens;
                    keep_copy(&mut tp.mask, &mask[..nm]);
                    tp.ctx.clear();
                    for (sr, &real) in ctx[..nm * c].chunks_exact(c).zip(mask) {
                        match real {
                            true => tp.ctx.extend_from_slice(sr),
                            false => tp.ctx.extend(std::iter::repeat_n(F::zero(), c)),
                        }
                    }
                }
            }
        }
        let tp = tape.as_deref();
        let (table, steps) = match time {
            TimeIn::Table(t) => (Some(t), Steps::Table),
            TimeIn::Rows(ts) => (None, Steps::Rows(ts)),
        };
        let mut io = CpuIo {
            x: &x[..rows * d],
            cond: cond.unwrap_or(&[]),
            out: Some(&mut out[..rows * d]),
            ..Default::default()
        };
        match (ctx, tp) {
            (CtxIn::Scene(s), _) => io.kv = &s.kv,
            (CtxIn::Rows { .. }, Some(tp)) => (io.ctx, io.mask) = (&tp.ctx, &tp.mask),
            _ => {}
        }
        let mut o = CpuOps::new(&mut ws.slots, io, table, labels, self.cfg.labels.unwrap_or(0));
        let m = tp.map_or(0, |t| t.m);
        let feats = self.ctx.as_ref().map(|e| Tensor::new(CpuBuf::Ctx, rows * m, e.ctx_in.inp));
        let tctx = match ctx {
            CtxIn::None => Ctx::None,
            CtxIn::Scene(_) => Ctx::Scene,
            CtxIn::Rows { .. } => Ctx::Rows { feats: feats.as_ref().expect("context model"), m },
        };
        let (xt, ct) = call_tensors(rows, d, cond.and(self.cond_proj.as_ref()).map(|_| cw));
        let inp = TfIn { x: &xt, cond: ct.as_ref(), ctx: tctx };
        self.forward(&mut o, steps, &inp, &Tensor::new(CpuBuf::Out, rows, d), keep)
            .expect("the CPU's scratch does not fail");
    }

    /// Backward of the last recorded [`Transformer::run`] for `d_out [rows, D]`: writes
    /// `d_x [rows, D]` when given, and with `grad` adds every weight gradient (the time path's
    /// only for per-row steps, the context path's only for per-row scenes).
    pub(crate) fn run_backward(
        &self,
        tp: &TfTape<F>,
        ws: &mut Workspace<F>,
        d_out: &[F],
        grad: Option<&mut Transformer<Cpu<F>>>,
        d_x: Option<&mut [F]>,
    ) {
        let (call, d) = (&tp.call, self.cfg.dim);
        let rows = call.rows;
        let io = CpuIo { ctx: &tp.ctx, mask: &tp.mask, kv: &tp.kv, ..call.backward_io(d, d_out, d_x) };
        let has_dx = io.dx.is_some();
        let mut o = CpuOps::new(&mut ws.slots, io, None, call.labels(), self.cfg.labels.unwrap_or(0));
        let feats = self.ctx.as_ref().map(|e| Tensor::new(CpuBuf::Ctx, rows * tp.m, e.ctx_in.inp));
        let tctx = match tp.mode {
            CtxMode::None => Ctx::None,
            CtxMode::Scene => Ctx::Scene,
            CtxMode::Rows => Ctx::Rows { feats: feats.as_ref().expect("context model"), m: tp.m },
        };
        let cw = self.cond_proj.as_ref().map(|c| c.inp).filter(|_| !call.cond.is_empty());
        let (xt, ct) = call_tensors(rows, d, cw);
        let inp = TfIn { x: &xt, cond: ct.as_ref(), ctx: tctx };
        let (dot, dx) = grad_tensors(rows, d, has_dx);
        self.backward(&mut o, call.steps(), &inp, &dot, dx.as_ref(), grad)
            .expect("the CPU's scratch does not fail");
    }
}
