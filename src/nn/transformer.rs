//! The `transformer` of docs/formats.md, "Model files": sequence `[temb (+ label_emb[L]) (+ cond_proj(c))] ++
//! [tok_in(chunk_j) + pos_emb[j]]`;
//! per layer `S += self_attn(ln1(S))`, `S += cross_attn(ln2(S), e)` (with context),
//! `S += mlp.l2(gelu(mlp.l1(ln3(S))))`; output `tok_out(out_ln(S[1+j]))` concatenated.
//! The context `e = ctx_layers(ctx_in(ctx))` is encoded once per scene by pre-LN blocks with a
//! key padding mask and no final norm.

use crate::error::{Error, Result};
use crate::tensor::Weights;

use super::attention::{Attention, AttnScratch, AttnTape, CachedKv};
use super::backward::TimeTape;
use super::call::{Extra, SceneContext, StepTable, Workspace};
use super::config::TransformerConfig;
use super::layers::{gelu_inplace, load_tensor, scratch, LayerNorm, Linear, TimeEmbed};
use super::record::{keep, Recorder, TimeIn};
use super::scalar::Scalar;
use super::transformer_backward::TfScratch;

/// A position-wise MLP `l2(gelu(l1(x)))` (`mlp.{l1,l2}`).
#[derive(Clone, Debug)]
pub struct FeedForward<F> {
    /// `mlp.l1 [rW, W]`.
    pub l1: Linear<F>,
    /// `mlp.l2 [W, rW]`.
    pub l2: Linear<F>,
}

impl<F: Scalar> FeedForward<F> {
    fn load(w: &Weights, prefix: &str, width: usize, ratio: usize) -> Result<Self> {
        Ok(Self {
            l1: Linear::load(w, &format!("{prefix}.l1"), ratio * width, width)?,
            l2: Linear::load(w, &format!("{prefix}.l2"), width, ratio * width)?,
        })
    }

    /// `y += l2(gelu(l1(x)))` over `n` tokens working in `hid`; with `z`, keeps `l1(x)` there.
    fn run(&self, x: &[F], n: usize, hid: &mut Vec<F>, z: Option<&mut Vec<F>>, y: &mut [F]) {
        let hid = scratch(hid, n * self.l1.out);
        self.l1.forward(x, n, hid);
        if let Some(z) = z {
            keep(z, hid);
        }
        gelu_inplace(hid);
        self.l2.forward_residual(hid, n, y);
    }
}

/// A context encoder block `ctx_layers.i` (pre-LN).
#[derive(Clone, Debug)]
pub struct EncoderLayer<F> {
    /// `ctx_layers.i.attn`: self-attention over the scene's tokens.
    pub attn: Attention<F>,
    /// `ctx_layers.i.ln1`, before the attention.
    pub ln1: LayerNorm<F>,
    /// `ctx_layers.i.ln2`, before the feed-forward.
    pub ln2: LayerNorm<F>,
    /// `ctx_layers.i.mlp`.
    pub mlp: FeedForward<F>,
}

/// Cross-attention of a denoiser layer to the scene.
#[derive(Clone, Debug)]
pub struct CrossAttention<F> {
    /// `layers.i.cross_attn`.
    pub attn: Attention<F>,
    /// `layers.i.ln2`, before the cross-attention.
    pub ln2: LayerNorm<F>,
}

/// A denoiser layer `layers.i`.
#[derive(Clone, Debug)]
pub struct DecoderLayer<F> {
    /// `layers.i.self_attn`.
    pub self_attn: Attention<F>,
    /// `layers.i.ln1`, before the self-attention.
    pub ln1: LayerNorm<F>,
    /// Cross-attention to the scene, when the model has context.
    pub cross: Option<CrossAttention<F>>,
    /// `layers.i.ln3`, before the feed-forward.
    pub ln3: LayerNorm<F>,
    /// `layers.i.mlp`.
    pub mlp: FeedForward<F>,
}

/// The context path: `ctx_in` and the encoder blocks.
#[derive(Clone, Debug)]
pub struct ContextEncoder<F> {
    /// `ctx_in [W, C]`.
    pub ctx_in: Linear<F>,
    /// The encoder blocks `ctx_layers.i`.
    pub layers: Vec<EncoderLayer<F>>,
}

impl<F: Scalar> ContextEncoder<F> {
    /// The encoder's one walk: `e [seqs*m, W] = ctx_layers(ctx_in(ctx))` for `seqs` scenes of
    /// `m` tokens (`ctx [seqs*m, C]`, key padding `mask [seqs*m]`), working in `n`, `hid` and
    /// `attn`; with `tape`, also keeps each layer's record.
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn run(
        &self,
        ctx: &[F],
        m: usize,
        seqs: usize,
        mask: &[bool],
        (n, hid, attn): (&mut Vec<F>, &mut Vec<F>, &mut AttnScratch<F>),
        mut tape: Option<&mut Vec<EncTape<F>>>,
        e: &mut Vec<F>,
    ) {
        let (nm, wd) = (seqs * m, self.ctx_in.out);
        let e = scratch(e, nm * wd);
        let n = scratch(n, nm * wd);
        self.ctx_in.forward(ctx, nm, e);
        if let Some(t) = tape.as_deref_mut() {
            t.resize_with(self.layers.len(), Default::default);
        }
        for (i, layer) in self.layers.iter().enumerate() {
            let mut lt = tape.as_deref_mut().map(|t| &mut t[i]);
            layer.ln1.forward(e, nm, n);
            if let Some(lt) = lt.as_deref_mut() {
                keep(&mut lt.ea, e);
                keep(&mut lt.n1, n);
            }
            layer.attn.run(
                n,
                m,
                n,
                m,
                seqs,
                Some(mask),
                attn,
                lt.as_deref_mut().map(|t| &mut t.attn),
                e,
                true,
            );
            layer.ln2.forward(e, nm, n);
            if let Some(lt) = lt.as_deref_mut() {
                keep(&mut lt.eb, e);
                keep(&mut lt.n2, n);
            }
            layer.mlp.run(n, nm, hid, lt.map(|t| &mut t.z), e);
        }
    }
}

/// The context of a forward.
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

/// One context encoder block's record: the stream entering each sub-block, its normalised
/// input, the attention record and the MLP's pre-activation.
#[derive(Clone, Debug, Default)]
pub(crate) struct EncTape<F> {
    pub(super) ea: Vec<F>,
    pub(super) n1: Vec<F>,
    pub(super) attn: AttnTape<F>,
    pub(super) eb: Vec<F>,
    pub(super) n2: Vec<F>,
    pub(super) z: Vec<F>,
}

/// One denoiser layer's record, as [`EncTape`] with the cross-attention sub-block.
#[derive(Clone, Debug, Default)]
pub(crate) struct DecTape<F> {
    pub(super) sa: Vec<F>,
    pub(super) n1: Vec<F>,
    pub(super) self_attn: AttnTape<F>,
    pub(super) sb: Vec<F>,
    pub(super) n2: Vec<F>,
    pub(super) cross: AttnTape<F>,
    pub(super) sc: Vec<F>,
    pub(super) n3: Vec<F>,
    pub(super) z: Vec<F>,
}

/// What the transformer's forward records for its backward, plus the backward's scratch.
#[derive(Clone, Debug, Default)]
pub(crate) struct TfTape<F> {
    pub(super) rows: usize,
    pub(super) per_row: bool,
    pub(super) x: Vec<F>,
    pub(super) labels: Vec<usize>,
    /// The global condition `[rows, C]` (models with `cond_proj`).
    pub(super) cond: Vec<F>,
    pub(super) time: TimeTape<F>,
    pub(super) mode: CtxMode,
    /// Context tokens per row (per-row scenes).
    pub(super) m: usize,
    /// Per-row scene features with masked tokens zeroed (they cannot matter, and must not turn
    /// a zero gradient into NaN in `dW = dY^T X`), and the mask.
    pub(super) ctx: Vec<F>,
    pub(super) mask: Vec<bool>,
    /// A shared scene's cross-attention keys and values (copied, so the tape owns its inputs).
    pub(super) kv: Vec<CachedKv<F>>,
    pub(super) enc: Vec<EncTape<F>>,
    /// Encoder output `[rows*m, W]` (per-row scenes).
    pub(super) e: Vec<F>,
    pub(super) dec: Vec<DecTape<F>>,
    /// The input of `out_ln`, `S [rows*(P+1), W]`.
    pub(super) s: Vec<F>,
    /// `out_ln` of the data tokens `[rows*P, W]`.
    pub(super) nout: Vec<F>,
    pub(super) scratch: TfScratch<F>,
}

/// The transformer denoiser's layers.
#[derive(Clone, Debug)]
pub struct Transformer<F> {
    /// The sizes.
    pub cfg: TransformerConfig,
    /// The time path.
    pub time: TimeEmbed<F>,
    /// `label_emb.weight [K+1, W]`, row K the null label.
    pub label_emb: Option<Vec<F>>,
    /// `cond_proj [W, C]`: a global condition added to the time token.
    pub cond_proj: Option<Linear<F>>,
    /// `tok_in [W, p]`.
    pub tok_in: Linear<F>,
    /// `pos_emb [P, W]`.
    pub pos_emb: Vec<F>,
    /// The context encoder, when the model has context.
    pub ctx: Option<ContextEncoder<F>>,
    /// The denoiser layers `layers.i`.
    pub layers: Vec<DecoderLayer<F>>,
    /// `out_ln`.
    pub out_ln: LayerNorm<F>,
    /// `tok_out [p, W]`.
    pub tok_out: Linear<F>,
}

impl<F: Scalar> Transformer<F> {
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
            time: TimeEmbed::load(w, cfg.time_dim, wd)?,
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
        let (mut e, mut n, mut hid) = (Vec::new(), Vec::new(), Vec::new());
        enc.run(ctx, m, 1, mask, (&mut n, &mut hid, &mut AttnScratch::default()), None, &mut e);
        let kv =
            self.layers.iter().map(|l| l.cross.as_ref().expect("context model").attn.cache_kv(&e, m, mask));
        Ok(SceneContext { tokens: m, mask: mask.to_vec(), kv: kv.collect(), encoded: e })
    }

    /// `out [rows, D] = xhat_0` at the step of `table`: `Transformer::run` recording nothing.
    pub fn forward(
        &self,
        x: &[F],
        rows: usize,
        table: &StepTable<F>,
        extra: &Extra<F>,
        ws: &mut Workspace<F>,
        out: &mut [F],
    ) {
        let ctx = extra.ctx.map_or(CtxIn::None, CtxIn::Scene);
        self.run(x, rows, TimeIn::Table(table), extra.labels, extra.cond, ctx, ws, (), out)
    }

    /// The transformer's one forward walk, `out [rows, D] = xhat_0` with the working buffers in
    /// `ws`. With a tape, also keeps what [`Transformer::backward`] reads (copies, and each
    /// attention layer works in its own record; the arithmetic is the same either way). Per-row
    /// steps and per-row scenes (training) need a tape. `cond [rows, C]` is required exactly when
    /// the model has `cond_proj` (checked by the callers).
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn run<R: Recorder<TfTape<F>>>(
        &self,
        x: &[F],
        rows: usize,
        time: TimeIn<F>,
        labels: Option<&[u32]>,
        cond: Option<&[F]>,
        ctx: CtxIn<F>,
        ws: &mut Workspace<F>,
        mut rec: R,
        out: &mut [F],
    ) {
        let (pn, wd) = (self.cfg.tokens, self.cfg.width);
        let l = pn + 1;
        let nt = rows * l;
        let null = self.cfg.labels.unwrap_or(0);
        let label = |r: usize| labels.map_or(null, |lb| lb[r] as usize);
        let Workspace { a, b, hid, tok, attn, .. } = ws;
        if let Some(tp) = rec.tape() {
            (tp.rows, tp.per_row) = (rows, time.per_row());
            keep(&mut tp.x, &x[..rows * self.cfg.dim]);
            tp.labels.clear();
            if self.label_emb.is_some() {
                tp.labels.extend((0..rows).map(label));
            }
            tp.cond.clear();
            if let (Some(cp), Some(c)) = (&self.cond_proj, cond) {
                tp.cond.extend_from_slice(&c[..rows * cp.inp]);
            }
            tp.dec.resize_with(self.layers.len(), Default::default);
            tp.mode = match ctx {
                CtxIn::None => CtxMode::None,
                CtxIn::Scene(_) => CtxMode::Scene,
                CtxIn::Rows { .. } => CtxMode::Rows,
            };
        }
        match ctx {
            CtxIn::None => {}
            CtxIn::Scene(scene) => {
                if let Some(tp) = rec.tape() {
                    tp.kv.resize_with(scene.kv.len(), || CachedKv { len: 0, k: Vec::new(), v: Vec::new() });
                    for (d, s) in tp.kv.iter_mut().zip(&scene.kv) {
                        d.len = s.len;
                        keep(&mut d.k, &s.k);
                        keep(&mut d.v, &s.v);
                    }
                }
            }
            CtxIn::Rows { ctx, mask, tokens } => {
                // each row's own scene, encoded inside the pass so that the encoder gets gradients
                let tp = rec.tape().expect("per-row scenes are recorded");
                let enc = self.ctx.as_ref().expect("context model");
                let (c, nm) = (enc.ctx_in.inp, rows * tokens);
                tp.m = tokens;
                keep(&mut tp.mask, &mask[..nm]);
                let cx = scratch(&mut tp.ctx, nm * c);
                for ((d, sr), &real) in cx.chunks_exact_mut(c).zip(ctx.chunks_exact(c)).zip(mask) {
                    if real {
                        d.copy_from_slice(sr);
                    } else {
                        d.fill(F::zero());
                    }
                }
                let TfTape { ctx: cx, mask, enc: et, e, .. } = tp;
                enc.run(&cx[..nm * c], tokens, rows, mask, (&mut *b, &mut *hid, &mut *attn), Some(et), e);
            }
        }
        let s = scratch(a, nt * wd);
        let n = scratch(b, nt * wd);
        let tok = scratch(tok, rows * pn * wd);

        // data tokens: x viewed as [rows*P, p], tok_in with bias and pos_emb pre-filled
        for (i, tr) in tok.chunks_exact_mut(wd).enumerate() {
            let pe = &self.pos_emb[(i % pn) * wd..(i % pn + 1) * wd];
            for ((v, &bb), &e) in tr.iter_mut().zip(&self.tok_in.bias).zip(pe) {
                *v = bb + e;
            }
        }
        self.tok_in.accumulate(x, rows * pn, tok);
        if let TimeIn::Rows(ts) = time {
            self.time.forward_rows(ts, &mut rec.tape().expect("per-row steps are recorded").time);
        }
        // the sequence: [temb (+ label)] ++ [tok_in(chunk_j) + pos_emb[j]]
        for r in 0..rows {
            let seq = &mut s[r * l * wd..(r + 1) * l * wd];
            let (t0, rest) = seq.split_at_mut(wd);
            match time {
                TimeIn::Table(tb) => t0.copy_from_slice(&tb.temb),
                TimeIn::Rows(_) => {
                    let tt = &rec.tape().expect("per-row steps are recorded").time;
                    t0.copy_from_slice(&tt.temb[r * wd..(r + 1) * wd])
                }
            }
            if let Some(emb) = &self.label_emb {
                let lab = label(r);
                for (v, &e) in t0.iter_mut().zip(&emb[lab * wd..(lab + 1) * wd]) {
                    *v = *v + e;
                }
            }
            if let Some(cp) = &self.cond_proj {
                let c = cond.expect("a conditioned transformer needs its condition");
                for (v, &b) in t0.iter_mut().zip(&cp.bias) {
                    *v = *v + b;
                }
                cp.accumulate(&c[r * cp.inp..(r + 1) * cp.inp], 1, t0);
            }
            rest.copy_from_slice(&tok[r * pn * wd..(r + 1) * pn * wd]);
        }

        for (i, layer) in self.layers.iter().enumerate() {
            layer.ln1.forward(s, nt, n);
            if let Some(tp) = rec.tape() {
                keep(&mut tp.dec[i].sa, s);
                keep(&mut tp.dec[i].n1, n);
            }
            let at = rec.tape().map(|tp| &mut tp.dec[i].self_attn);
            layer.self_attn.run(n, l, n, l, rows, None, attn, at, s, true);
            if let Some(cross) = &layer.cross {
                cross.ln2.forward(s, nt, n);
                if let Some(tp) = rec.tape() {
                    keep(&mut tp.dec[i].sb, s);
                    keep(&mut tp.dec[i].n2, n);
                }
                match ctx {
                    CtxIn::Scene(scene) => {
                        let at = rec.tape().map(|tp| &mut tp.dec[i].cross);
                        cross.attn.run_cached(n, nt, &scene.kv[i], attn, at, s)
                    }
                    CtxIn::Rows { tokens, .. } => {
                        let TfTape { e, mask, dec, .. } = rec.tape().expect("per-row scenes are recorded");
                        let at = Some(&mut dec[i].cross);
                        cross.attn.run(n, l, e, tokens, rows, Some(&mask[..]), attn, at, s, true)
                    }
                    CtxIn::None => panic!("context model needs a scene"),
                }
            }
            layer.ln3.forward(s, nt, n);
            if let Some(tp) = rec.tape() {
                keep(&mut tp.dec[i].sc, s);
                keep(&mut tp.dec[i].n3, n);
            }
            layer.mlp.run(n, nt, hid, rec.tape().map(|tp| &mut tp.dec[i].z), s);
        }

        // output tokens 1..=P of each row, out_ln then tok_out straight into out [rows*P, p]
        for r in 0..rows {
            for j in 0..pn {
                let src = &s[(r * l + 1 + j) * wd..(r * l + 2 + j) * wd];
                let dst = &mut tok[(r * pn + j) * wd..(r * pn + j + 1) * wd];
                self.out_ln.normalize_row(src, &self.out_ln.bias, dst);
            }
        }
        if let Some(tp) = rec.tape() {
            keep(&mut tp.s, s);
            keep(&mut tp.nout, tok);
        }
        self.tok_out.forward(tok, rows * pn, out);
    }
}
