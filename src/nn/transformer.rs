//! The `transformer` of docs/formats.md, "Model files", written once over the op interface
//! ([`super::ops::Ops`]) for every engine: sequence `[temb (+ label_emb[L]) (+ cond_proj(c))] ++
//! [tok_in(chunk_j) + pos_emb[j]]`; per layer `S += self_attn(ln1(S))`, `S += cross_attn(ln2(S),
//! e)` (with context), `S += mlp.l2(gelu(mlp.l1(ln3(S))))`; output `tok_out(out_ln(S[1+j]))`
//! concatenated. The context `e = ctx_layers(ctx_in(ctx))` is encoded by pre-LN blocks with a key
//! padding mask and no final norm: once per scene (its cross-attention keys and values cached),
//! or inside the walk for one scene per row (training, where the encoder gets gradients). The
//! backward (the input VJP of guidance, and the weight gradients of training on engines that
//! train) is the same walk in reverse. Its blocks (attention, feed-forward, the context encoder)
//! are in `tf_blocks.rs`, the CPU engine's loading and entry points in `transformer_cpu.rs`.

use crate::error::Result;

use super::config::TransformerConfig;
use super::layers::Time;
use super::mlp::Keep;
use super::ops::{Act, Bias, EmbRows, Ops, Params, Resid, RowMap, Shift, Slot, StepVec, Steps, Tensor};
pub use super::tf_blocks::{Attention, ContextEncoder, EncoderLayer, FeedForward};
use super::tf_blocks::{AttnBufs, KvFrom, Stream};

/// Cross-attention of a denoiser layer to the scene.
pub struct CrossAttention<P: Params> {
    /// `layers.i.cross_attn`.
    pub attn: Attention<P>,
    /// `layers.i.ln2`, before the cross-attention.
    pub ln2: P::Norm,
}

super::ops::params_struct_impls!(CrossAttention { attn, ln2 });

/// A denoiser layer `layers.i`.
pub struct DecoderLayer<P: Params> {
    /// `layers.i.self_attn`.
    pub self_attn: Attention<P>,
    /// `layers.i.ln1`, before the self-attention.
    pub ln1: P::Norm,
    /// Cross-attention to the scene, when the model has context.
    pub cross: Option<CrossAttention<P>>,
    /// `layers.i.ln3`, before the feed-forward.
    pub ln3: P::Norm,
    /// `layers.i.mlp`.
    pub mlp: FeedForward<P>,
}

super::ops::params_struct_impls!(DecoderLayer { self_attn, ln1, cross, ln3, mlp });

/// The transformer denoiser's layers on one engine (`P`: its parameter types).
pub struct Transformer<P: Params> {
    /// The sizes.
    pub cfg: TransformerConfig,
    /// The time path.
    pub time: Time<P>,
    /// `label_emb.weight [K+1, W]`, row K the null label.
    pub label_emb: Option<P::Emb>,
    /// `cond_proj [W, C]`: a global condition added to the time token.
    pub cond_proj: Option<P::Lin>,
    /// `tok_in [W, p]`.
    pub tok_in: P::Lin,
    /// `pos_emb [P, W]`.
    pub pos_emb: P::Emb,
    /// The context encoder, when the model has context.
    pub ctx: Option<ContextEncoder<P>>,
    /// The denoiser layers `layers.i`.
    pub layers: Vec<DecoderLayer<P>>,
    /// `out_ln`.
    pub out_ln: P::Norm,
    /// `tok_out [p, W]`.
    pub tok_out: P::Lin,
}

super::ops::params_struct_impls!(Transformer {
    cfg,
    time,
    label_emb,
    cond_proj,
    tok_in,
    pos_emb,
    ctx,
    layers,
    out_ln,
    tok_out
});

/// The context of a walk.
#[derive(Clone, Debug)]
pub enum Ctx<'a, B> {
    /// None (a model without context).
    None,
    /// The call's scene, its cross-attention keys and values projected once ([`super::ops::Keys::Scene`]).
    Scene,
    /// One scene of `m` tokens per row, encoded inside the walk: features `feats [rows * m, C]`
    /// under the call's key padding mask.
    Rows {
        /// The features.
        feats: &'a Tensor<B>,
        /// Tokens per scene.
        m: usize,
    },
}

/// The inputs of one walk: `x [rows, D]`, the global condition `[rows, C]` when the model has
/// one, and the context.
#[derive(Clone, Debug)]
pub struct TfIn<'a, B> {
    /// The noisy sample.
    pub x: &'a Tensor<B>,
    /// The global condition.
    pub cond: Option<&'a Tensor<B>>,
    /// The context.
    pub ctx: Ctx<'a, B>,
}

/// The data tokens in their sequences of `P + 1` rows.
fn data_rows(pn: usize) -> RowMap {
    RowMap { n: pn, stride: pn + 1, off: 1 }
}

/// The time token at the start of each sequence.
fn time_rows(pn: usize) -> RowMap {
    RowMap { n: 1, stride: pn + 1, off: 0 }
}

/// The decoder's tensors of one walk (see [`Transformer::tensors`]).
struct DecTensors<B> {
    s: Tensor<B>,
    n: Tensor<B>,
    kept: bool,
    hid: Tensor<B>,
    z: Option<Tensor<B>>,
    /// The queries (of the cross-attention only, where the self-attention's are fused).
    q: Option<Tensor<B>>,
    /// The self-attention's keys and values, or its fused projection `qkv`.
    k: Option<Tensor<B>>,
    v: Option<Tensor<B>>,
    qkv: Option<Tensor<B>>,
    ck: Option<Tensor<B>>,
    cv: Option<Tensor<B>>,
    att: Tensor<B>,
    tape: bool,
    /// Attentions per layer (the tape's queries and results: self-attention at `a * i`, the
    /// cross-attention after it).
    a: usize,
}

impl<B: Clone> DecTensors<B> {
    fn normed(&self, i: usize) -> Tensor<B> {
        if self.kept {
            self.n.nth(i)
        } else {
            self.n.clone()
        }
    }

    fn nth(&self, t: &Tensor<B>, i: usize) -> Tensor<B> {
        if self.tape {
            t.nth(i)
        } else {
            t.clone()
        }
    }

    fn self_attn(&self, i: usize) -> AttnBufs<B> {
        let att = self.nth(&self.att, self.a * i);
        if let Some(qkv) = &self.qkv {
            return AttnBufs::fused(self.nth(qkv, i), att);
        }
        let some = |t: &Option<Tensor<B>>| t.clone().expect("the self-attention's own projections");
        AttnBufs {
            q: self.nth(&some(&self.q), self.a * i),
            k: self.nth(&some(&self.k), i),
            v: self.nth(&some(&self.v), i),
            att,
            qkv: None,
        }
    }

    fn cross(&self, i: usize) -> AttnBufs<B> {
        let q = self.nth(self.q.as_ref().expect("a context model's queries"), self.a * i + 1);
        let (k, v) = match (&self.ck, &self.cv) {
            (Some(k), Some(v)) => (k.nth(i), v.nth(i)),
            // a cached scene's keys and values are the engine's own: these are never read
            _ => (q.clone(), q.clone()),
        };
        AttnBufs { q, k, v, att: self.nth(&self.att, self.a * i + 1), qkv: None }
    }
}

impl<P: Params> Transformer<P> {
    /// The elements one row takes in the largest slot of a forward that keeps the input
    /// gradient's tape and its backward, at the step table with a cached scene (an engine's
    /// bound on the rows of one recorded forward): the stream's states, the per-layer
    /// pre-activations, projections and attention results, the widest scratch.
    pub fn largest_slot_per_row(&self) -> usize {
        let (l, wd, nl) = (self.cfg.tokens + 1, self.cfg.width, self.layers.len());
        let (a, rw) = (1 + self.ctx.is_some() as usize, self.cfg.ratio * wd);
        [(nl * self.per_layer() + 1) * wd, nl * rw, nl * 3 * wd, a * nl * wd, rw, 3 * wd]
            .into_iter()
            .max()
            .unwrap_or(0)
            * l
    }

    /// Residual-stream states per layer (before each LayerNorm).
    fn per_layer(&self) -> usize {
        2 + self.ctx.is_some() as usize
    }

    /// The attention record of layer `i`'s self- (`cross = false`) or cross-attention (after the
    /// encoder's).
    fn record(&self, i: usize, cross: bool) -> usize {
        self.ctx.as_ref().map_or(0, |c| c.layers.len()) + 2 * i + cross as usize
    }

    fn tensors<O: Ops<P = P>>(
        &self,
        o: &mut O,
        rows: usize,
        keep: Keep,
        scene_m: Option<usize>,
    ) -> Result<DecTensors<O::Buf>> {
        let (l, wd, nl) = (self.cfg.tokens + 1, self.cfg.width, self.layers.len());
        let (nt, rw) = (rows * l, self.cfg.ratio * self.cfg.width);
        let tape = keep != Keep::Nothing;
        let kept = keep == Keep::Weights;
        let a = 1 + self.ctx.is_some() as usize;
        let len = if tape { a * nl } else { 1 };
        let kv_len = if tape { nl } else { 1 };
        let fused = self.layers.first().is_some_and(|l| l.self_attn.fused().is_some());
        let (q, k, v, qkv) = match fused {
            true => (
                match self.ctx.is_some() {
                    true => Some(o.scratch(Slot::Q, nt, wd, len)?),
                    false => None,
                },
                None,
                None,
                Some(o.scratch(Slot::Qkv, nt, 3 * wd, kv_len)?),
            ),
            false => (
                Some(o.scratch(Slot::Q, nt, wd, len)?),
                Some(o.scratch(Slot::K, nt, wd, kv_len)?),
                Some(o.scratch(Slot::V, nt, wd, kv_len)?),
                None,
            ),
        };
        let (ck, cv) = match scene_m {
            Some(m) => (
                Some(o.scratch(Slot::CrossK, rows * m, wd, nl)?),
                Some(o.scratch(Slot::CrossV, rows * m, wd, nl)?),
            ),
            None => (None, None),
        };
        Ok(DecTensors {
            s: o.scratch(Slot::Stream, nt, wd, if tape { nl * self.per_layer() + 1 } else { 1 })?,
            n: match kept {
                true => o.scratch(Slot::NormedKept, nt, wd, self.per_layer() * nl)?,
                false => o.scratch(Slot::Normed, nt, wd, 1)?,
            },
            kept,
            hid: o.scratch(Slot::Hidden, nt, rw, 1)?,
            z: if tape { Some(o.scratch(Slot::PreAct, nt, rw, nl)?) } else { None },
            q,
            k,
            v,
            qkv,
            ck,
            cv,
            att: o.scratch(Slot::AttnOut, nt, wd, len)?,
            tape,
            a,
        })
    }

    /// The time token of each row `[rows, W]` in [`Slot::TimeToken`]: `temb (+ label_emb[L])
    /// (+ cond_proj(c))`.
    fn time_token<O: Ops<P = P>>(
        &self,
        o: &mut O,
        time: Steps<O::RowSteps>,
        inp: &TfIn<O::Buf>,
    ) -> Result<Tensor<O::Buf>> {
        let rows = inp.x.rows;
        let t0 = o.scratch(Slot::TimeToken, rows, self.cfg.width, 1)?;
        match time {
            Steps::Table => o.step_rows(StepVec::Temb, &t0),
            Steps::Rows(ts) => {
                let temb = self.time.rows(o, ts, rows)?;
                o.copy(&temb, &t0);
            }
        }
        if let Some(e) = &self.label_emb {
            o.emb_rows(e, EmbRows::Labels, &t0, true);
        }
        if let Some(cp) = &self.cond_proj {
            let c = inp.cond.expect("a conditioned transformer needs its condition");
            o.linear(c, cp, &t0, Bias::Layer, Resid::Accumulate, Act::None);
        }
        Ok(t0)
    }

    /// The forward, `out [rows, D] = xhat_0`, at the engine's step table or with one step per
    /// row (which must keep [`Keep::Weights`], as must per-row scenes: the time path and the
    /// encoder then get gradients), keeping what `keep` says in the engine's tape slots.
    pub fn forward<O: Ops<P = P>>(
        &self,
        o: &mut O,
        time: Steps<O::RowSteps>,
        inp: &TfIn<O::Buf>,
        out: &Tensor<O::Buf>,
        keep: Keep,
    ) -> Result<()> {
        let (pn, wd) = (self.cfg.tokens, self.cfg.width);
        let (rows, p) = (inp.x.rows, self.cfg.dim / pn);
        let np = rows * pn;
        let tape = keep != Keep::Nothing;
        let e = match &inp.ctx {
            Ctx::Rows { feats, m } => {
                let enc = self.ctx.as_ref().expect("a context model");
                Some((enc.forward(o, feats, *m, true)?, *m))
            }
            _ => None,
        };
        let t = self.tensors(o, rows, keep, e.as_ref().map(|e| e.1))?;

        // the sequence: [time token] ++ [tok_in(chunk_j) + pos_emb[j]]
        let tok = o.scratch(Slot::Tokens, np, wd, 1)?;
        o.linear_pos(&inp.x.reshaped(np, p), &self.tok_in, &self.pos_emb, pn, &tok)?;
        let t0 = self.time_token(o, time, inp)?;
        let mut st = Stream { t: t.s.clone(), state: 0, tape };
        o.scatter_rows(&t0, time_rows(pn), &st.cur());
        o.scatter_rows(&tok, data_rows(pn), &st.cur());

        let own = KvFrom::Own { l: pn + 1, masked: false };
        for (i, ly) in self.layers.iter().enumerate() {
            // the LayerNorms' outputs are kept by the index of their input's state
            let k = self.per_layer() * i;
            let n1 = t.normed(k);
            o.layer_norm(&st.cur(), &ly.ln1, Shift::Bias, &n1);
            let s = st.next(o);
            let rec = tape.then(|| self.record(i, false));
            ly.self_attn.forward(o, &n1, &own, &t.self_attn(i), rec, &s);
            if let Some(c) = &ly.cross {
                let n2 = t.normed(k + 1);
                o.layer_norm(&st.cur(), &c.ln2, Shift::Bias, &n2);
                let kv = match (&inp.ctx, &e) {
                    (Ctx::Scene, _) => KvFrom::Scene(i),
                    (Ctx::Rows { .. }, Some((e, m))) => KvFrom::Other { x: e, dx: None, lk: *m },
                    _ => panic!("a context model needs its scene"),
                };
                let s = st.next(o);
                c.attn.forward(o, &n2, &kv, &t.cross(i), tape.then(|| self.record(i, true)), &s);
            }
            let n3 = t.normed(k + self.per_layer() - 1);
            o.layer_norm(&st.cur(), &ly.ln3, Shift::Bias, &n3);
            let s = st.next(o);
            ly.mlp.forward(o, &n3, &t.hid, t.z.as_ref().map(|z| z.nth(i)).as_ref(), &s);
        }

        // output tokens 1..=P of each row, out_ln then tok_out
        o.gather_rows(&st.cur(), data_rows(pn), &tok);
        let nout = o.scratch(Slot::TokensNormed, np, wd, 1)?;
        o.layer_norm(&tok, &self.out_ln, Shift::Bias, &nout);
        let ot = out.reshaped(np, p);
        o.linear(&nout, &self.tok_out, &ot, Bias::Layer, Resid::None, Act::None);
        Ok(())
    }

    /// The backward of the last [`Transformer::forward`] that kept a tape (the same `time` and
    /// inputs), for `d_out [rows, D]`: writes `dx` when given, and with `grad` (a forward that
    /// kept [`Keep::Weights`]) adds every weight gradient — the time path's only for per-row
    /// steps, the context path's only for per-row scenes (a table and a cached scene are
    /// constants).
    pub fn backward<O: Ops<P = P>>(
        &self,
        o: &mut O,
        time: Steps<O::RowSteps>,
        inp: &TfIn<O::Buf>,
        d_out: &Tensor<O::Buf>,
        dx: Option<&Tensor<O::Buf>>,
        mut grad: Option<&mut Transformer<O::G>>,
    ) -> Result<()> {
        let (pn, wd) = (self.cfg.tokens, self.cfg.width);
        let (rows, p) = (d_out.rows, self.cfg.dim / pn);
        let (nt, np) = (rows * (pn + 1), rows * pn);
        let keep = if grad.is_some() { Keep::Weights } else { Keep::InputGrad };
        let rows_ctx = match &inp.ctx {
            Ctx::Rows { feats, m } => Some((*feats, *m)),
            _ => None,
        };
        let e = match rows_ctx {
            Some((feats, m)) => {
                let ne = self.ctx.as_ref().expect("a context model").layers.len();
                let e = o.scratch(Slot::EncStream, feats.rows, wd, 2 * ne + 1)?.nth(2 * ne);
                let de = o.scratch(Slot::GradEnc, feats.rows, wd, 1)?;
                o.fill(&de, 0.0);
                Some((e, de, m))
            }
            None => None,
        };
        let t = self.tensors(o, rows, keep, rows_ctx.map(|c| c.1))?;
        let ds = o.scratch(Slot::GradStream, nt, wd, 1)?;
        let dn = o.scratch(Slot::GradNormed, nt, wd, 1)?;

        // tok_out, then out_ln of the data tokens into their rows of the stream's gradient
        let dot = d_out.reshaped(np, p);
        if let Some(g) = grad.as_deref_mut() {
            let nout = o.scratch(Slot::TokensNormed, np, wd, 1)?;
            o.linear_dw(&mut g.tok_out, &nout, &dot);
        }
        let dtok = o.scratch(Slot::GradTokens, np, wd, 1)?;
        o.linear_dx(&dot, &self.tok_out, &dtok, None, false);
        let tok = o.scratch(Slot::Tokens, np, wd, 1)?;
        let dln = dn.first_rows(np);
        o.layer_norm_dx(&tok, &self.out_ln, &dtok, &dln, false, grad.as_deref_mut().map(|g| &mut g.out_ln));
        o.fill(&ds, 0.0);
        o.scatter_rows(&dln, data_rows(pn), &ds);

        let per = self.per_layer();
        let own = KvFrom::Own { l: pn + 1, masked: false };
        for (i, ly) in self.layers.iter().enumerate().rev() {
            // LayerNorm j of the layer read state si + j and its output is kept at the same index
            let si = i * per;
            let mut gl = grad.as_deref_mut().map(|g| &mut g.layers[i]);
            let z = t.z.as_ref().expect("a tape").nth(i);
            ly.mlp.backward(
                o,
                (&t.normed(si + per - 1), &z),
                &ds,
                &dn,
                gl.as_deref_mut().map(|g| &mut g.mlp),
            )?;
            o.layer_norm_dx(
                &t.s.nth(si + per - 1),
                &ly.ln3,
                &dn,
                &ds,
                true,
                gl.as_deref_mut().map(|g| &mut g.ln3),
            );
            if let Some(c) = &ly.cross {
                let mut gc = gl.as_deref_mut().and_then(|g| g.cross.as_mut());
                o.fill(&dn, 0.0);
                let kv = match &e {
                    None => KvFrom::Scene(i),
                    Some((e, de, m)) => KvFrom::Other { x: e, dx: Some(de), lk: *m },
                };
                let at = (&t.cross(i), self.record(i, true));
                c.attn.backward(
                    o,
                    &t.normed(si + 1),
                    &kv,
                    at,
                    (&ds, &dn),
                    gc.as_deref_mut().map(|g| &mut g.attn),
                )?;
                o.layer_norm_dx(&t.s.nth(si + 1), &c.ln2, &dn, &ds, true, gc.map(|g| &mut g.ln2));
            }
            o.fill(&dn, 0.0);
            let at = (&t.self_attn(i), self.record(i, false));
            ly.self_attn.backward(
                o,
                &t.normed(si),
                &own,
                at,
                (&ds, &dn),
                gl.as_deref_mut().map(|g| &mut g.self_attn),
            )?;
            o.layer_norm_dx(&t.s.nth(si), &ly.ln1, &dn, &ds, true, gl.map(|g| &mut g.ln1));
        }

        // ds is now the gradient of the initial sequence
        o.gather_rows(&ds, data_rows(pn), &dtok);
        let xt = inp.x.reshaped(np, p);
        if let Some(dx) = dx {
            o.linear_dx(&dtok, &self.tok_in, &dx.reshaped(np, p), None, false);
        }
        let Some(g) = grad else { return Ok(()) };
        o.linear_dw(&mut g.tok_in, &xt, &dtok);
        o.emb_rows_dw(&mut g.pos_emb, EmbRows::Cycle(pn), &dtok);
        let dt0 = o.scratch(Slot::GradTimeToken, rows, wd, 1)?;
        o.gather_rows(&ds, time_rows(pn), &dt0);
        if let Some(ge) = &mut g.label_emb {
            o.emb_rows_dw(ge, EmbRows::Labels, &dt0);
        }
        if let (Some(gc), Some(c)) = (&mut g.cond_proj, inp.cond) {
            o.linear_dw(gc, c, &dt0);
        }
        if let Steps::Rows(_) = time {
            self.time.rows_backward(o, &dt0, &mut g.time)?;
        }
        if let (Some((feats, m)), Some((_, de, _))) = (rows_ctx, &e) {
            let enc = self.ctx.as_ref().expect("a context model");
            enc.backward(o, feats, m, de, g.ctx.as_mut().expect("a context model"))?;
        }
        Ok(())
    }
}
