//! SPEC §2 `transformer`: sequence `[temb (+ label_emb[L])] ++ [tok_in(chunk_j) + pos_emb[j]]`;
//! per layer `S += self_attn(ln1(S))`, `S += cross_attn(ln2(S), e)` (with context),
//! `S += mlp.l2(gelu(mlp.l1(ln3(S))))`; output `tok_out(out_ln(S[1+j]))` concatenated.
//! The context `e = ctx_layers(ctx_in(ctx))` is encoded once per scene by pre-LN blocks with a
//! key padding mask and no final norm.

use crate::error::{Error, Result};
use crate::tensor::Weights;

use super::attention::{Attention, AttnScratch, CachedKv};
use super::config::TransformerConfig;
use super::denoiser::{Extra, StepTable, Workspace};
use super::layers::{gelu_inplace, load_tensor, scratch, LayerNorm, Linear, TimeEmbed};
use super::scalar::Scalar;

/// A position-wise MLP `l2(gelu(l1(x)))` (`mlp.{l1,l2}`).
#[derive(Clone, Debug)]
pub struct FeedForward<F> {
    pub l1: Linear<F>,
    pub l2: Linear<F>,
}

impl<F: Scalar> FeedForward<F> {
    fn load(w: &Weights, prefix: &str, width: usize, ratio: usize) -> Result<Self> {
        Ok(Self {
            l1: Linear::load(w, &format!("{prefix}.l1"), ratio * width, width)?,
            l2: Linear::load(w, &format!("{prefix}.l2"), width, ratio * width)?,
        })
    }

    /// `y += l2(gelu(l1(x)))` over `n` tokens, `hid` scratch of `n * rW`.
    fn forward_residual(&self, x: &[F], n: usize, hid: &mut [F], y: &mut [F]) {
        let hid = &mut hid[..n * self.l1.out];
        self.l1.forward(x, n, hid);
        gelu_inplace(hid);
        self.l2.forward_residual(hid, n, y);
    }
}

/// A context encoder block `ctx_layers.i` (pre-LN).
#[derive(Clone, Debug)]
pub struct EncoderLayer<F> {
    pub attn: Attention<F>,
    pub ln1: LayerNorm<F>,
    pub ln2: LayerNorm<F>,
    pub mlp: FeedForward<F>,
}

/// Cross-attention of a denoiser layer to the scene.
#[derive(Clone, Debug)]
pub struct CrossAttention<F> {
    pub attn: Attention<F>,
    pub ln2: LayerNorm<F>,
}

/// A denoiser layer `layers.i`.
#[derive(Clone, Debug)]
pub struct DecoderLayer<F> {
    pub self_attn: Attention<F>,
    pub ln1: LayerNorm<F>,
    pub cross: Option<CrossAttention<F>>,
    pub ln3: LayerNorm<F>,
    pub mlp: FeedForward<F>,
}

/// The context path: `ctx_in` and the encoder blocks.
#[derive(Clone, Debug)]
pub struct ContextEncoder<F> {
    pub ctx_in: Linear<F>,
    pub layers: Vec<EncoderLayer<F>>,
}

/// One encoded scene: the encoder output and every layer's cross-attention keys and values of
/// its real tokens, computed once by [`super::Denoiser::encode_context`] and shared by every row
/// and step of that scene.
#[derive(Clone, Debug)]
pub struct SceneContext<F> {
    /// Number of context tokens M, masked ones included.
    pub tokens: usize,
    /// Key padding mask `[M]`, true = a real token.
    pub mask: Vec<bool>,
    /// Encoder output `e [M, W]` (rows of masked tokens are not meaningful).
    pub encoded: Vec<F>,
    /// Per denoiser layer, `cross_attn.{k,v}(e)` of the real tokens only.
    pub(crate) kv: Vec<CachedKv<F>>,
}

impl<F> SceneContext<F> {
    /// Number of real (unmasked) tokens.
    pub fn real_tokens(&self) -> usize {
        self.mask.iter().filter(|&&m| m).count()
    }
}

/// The transformer denoiser's layers.
#[derive(Clone, Debug)]
pub struct Transformer<F> {
    pub cfg: TransformerConfig,
    pub time: TimeEmbed<F>,
    /// `label_emb.weight [K+1, W]`, row K the null label.
    pub label_emb: Option<Vec<F>>,
    pub tok_in: Linear<F>,
    /// `pos_emb [P, W]`.
    pub pos_emb: Vec<F>,
    pub ctx: Option<ContextEncoder<F>>,
    pub layers: Vec<DecoderLayer<F>>,
    pub out_ln: LayerNorm<F>,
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
            tok_in: Linear::load(w, "tok_in", wd, p)?,
            pos_emb: load_tensor(w, "pos_emb", &[cfg.tokens, wd])?,
            ctx,
            layers,
            out_ln: LayerNorm::load(w, "out_ln", wd)?,
            tok_out: Linear::load(w, "tok_out", p, wd)?,
        })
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
        let (c, wd) = (enc.ctx_in.inp, self.cfg.width);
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
        let mut e = vec![F::zero(); m * wd];
        enc.ctx_in.forward(ctx, m, &mut e);
        let mut n = vec![F::zero(); m * wd];
        let mut hid = vec![F::zero(); m * self.cfg.ratio * wd];
        let mut s = AttnScratch::default();
        for l in &enc.layers {
            l.ln1.forward(&e, m, &mut n);
            l.attn.forward_residual(&n, m, &n, m, 1, Some(mask), &mut s, &mut e);
            l.ln2.forward(&e, m, &mut n);
            l.mlp.forward_residual(&n, m, &mut hid, &mut e);
        }
        let kv =
            self.layers.iter().map(|l| l.cross.as_ref().expect("context model").attn.cache_kv(&e, m, mask));
        Ok(SceneContext { tokens: m, mask: mask.to_vec(), kv: kv.collect(), encoded: e })
    }

    /// `out [rows, D] = xhat_0`.
    pub fn forward(
        &self,
        x: &[F],
        rows: usize,
        table: &StepTable<F>,
        extra: &Extra<F>,
        ws: &mut Workspace<F>,
        out: &mut [F],
    ) {
        let (pn, wd) = (self.cfg.tokens, self.cfg.width);
        let l = pn + 1;
        let nt = rows * l;
        let Workspace { a, b, hid, tok, attn } = ws;
        let s = scratch(a, nt * wd);
        let n = scratch(b, nt * wd);
        let hid = scratch(hid, nt * self.cfg.ratio * wd);
        let tok = scratch(tok, rows * pn * wd);

        // data tokens: x viewed as [rows*P, p], tok_in with bias and pos_emb pre-filled
        for (i, tr) in tok.chunks_exact_mut(wd).enumerate() {
            let pe = &self.pos_emb[(i % pn) * wd..(i % pn + 1) * wd];
            for ((v, &bb), &e) in tr.iter_mut().zip(&self.tok_in.bias).zip(pe) {
                *v = bb + e;
            }
        }
        self.tok_in.accumulate(x, rows * pn, tok);
        for r in 0..rows {
            let seq = &mut s[r * l * wd..(r + 1) * l * wd];
            let (t0, rest) = seq.split_at_mut(wd);
            t0.copy_from_slice(&table.temb);
            if let Some(emb) = &self.label_emb {
                let lab = extra.labels.map_or(self.cfg.labels.unwrap_or(0), |lb| lb[r] as usize);
                for (v, &e) in t0.iter_mut().zip(&emb[lab * wd..(lab + 1) * wd]) {
                    *v = *v + e;
                }
            }
            rest.copy_from_slice(&tok[r * pn * wd..(r + 1) * pn * wd]);
        }

        for (i, layer) in self.layers.iter().enumerate() {
            layer.ln1.forward(s, nt, n);
            layer.self_attn.forward_residual(n, l, n, l, rows, None, attn, s);
            if let Some(cross) = &layer.cross {
                let scene = extra.ctx.expect("context model needs a scene");
                cross.ln2.forward(s, nt, n);
                cross.attn.forward_cached_residual(n, nt, &scene.kv[i], attn, s);
            }
            layer.ln3.forward(s, nt, n);
            layer.mlp.forward_residual(n, nt, hid, s);
        }

        // output tokens 1..=P of each row, out_ln then tok_out straight into out [rows*P, p]
        for r in 0..rows {
            for j in 0..pn {
                let src = &s[(r * l + 1 + j) * wd..(r * l + 2 + j) * wd];
                let dst = &mut tok[(r * pn + j) * wd..(r * pn + j + 1) * wd];
                self.out_ln.normalize_row(src, &self.out_ln.bias, dst);
            }
        }
        self.tok_out.forward(tok, rows * pn, out);
    }
}
