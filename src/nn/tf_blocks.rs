//! The transformer's blocks written once over the op interface ([`super::ops::Ops`]): multi-head
//! attention with its projections, the position-wise feed-forward MLP, the residual stream (one
//! state per LayerNorm input on a tape), and the context encoder built from them
//! (`e = ctx_layers(ctx_in(ctx))`, pre-LN blocks with a key padding mask and no final norm).

use crate::error::Result;

use super::ops::{Act, Attend, Bias, Keys, KvGrads, Linear, Ops, Params, Resid, Shift, Slot, Tensor};

/// A position-wise MLP `l2(gelu(l1(x)))` (`mlp.{l1,l2}`).
pub struct FeedForward<P: Params> {
    /// `mlp.l1 [rW, W]`.
    pub l1: P::Lin,
    /// `mlp.l2 [W, rW]`.
    pub l2: P::Lin,
}

super::ops::params_struct_impls!(FeedForward { l1, l2 });

/// Multi-head attention, `q, k, v, o` Linear layers with bias, heads split evenly
/// (docs/formats.md, "Model files"): `o(softmax(q k^T / sqrt(W/h) + mask) v)` per head,
/// concatenated over heads before `o` ([`Ops::attention`]).
pub struct Attention<P: Params> {
    /// Query projection `q`.
    pub q: P::Lin,
    /// Key projection `k`.
    pub k: P::Lin,
    /// Value projection `v`.
    pub v: P::Lin,
    /// Output projection `o`.
    pub o: P::Lin,
    /// Number of heads (the width splits evenly among them).
    pub heads: usize,
}

super::ops::params_struct_impls!(Attention { q, k, v, o, heads });

/// A context encoder block `ctx_layers.i` (pre-LN).
pub struct EncoderLayer<P: Params> {
    /// `ctx_layers.i.attn`: self-attention over the scene's tokens.
    pub attn: Attention<P>,
    /// `ctx_layers.i.ln1`, before the attention.
    pub ln1: P::Norm,
    /// `ctx_layers.i.ln2`, before the feed-forward.
    pub ln2: P::Norm,
    /// `ctx_layers.i.mlp`.
    pub mlp: FeedForward<P>,
}

super::ops::params_struct_impls!(EncoderLayer { attn, ln1, ln2, mlp });

/// The context path: `ctx_in` and the encoder blocks.
pub struct ContextEncoder<P: Params> {
    /// `ctx_in [W, C]`.
    pub ctx_in: P::Lin,
    /// The encoder blocks `ctx_layers.i`.
    pub layers: Vec<EncoderLayer<P>>,
}

super::ops::params_struct_impls!(ContextEncoder { ctx_in, layers });

/// Where an attention's keys and values come from.
#[derive(Clone, Debug)]
pub(super) enum KvFrom<'a, B> {
    /// Its own input, in sequences of `l` (self-attention).
    Own { l: usize, masked: bool },
    /// Another tensor `x`, in sequences of `lk` (cross-attention to per-row scenes), whose
    /// gradient goes to `dx`.
    Other { x: &'a Tensor<B>, dx: Option<&'a Tensor<B>>, lk: usize },
    /// The scene's cached keys and values of denoiser layer `i`.
    Scene(usize),
}

/// An attention's working tensors (on a tape, its own): queries, keys, values, result; for a
/// self-attention whose projections the engine stacks ([`Attention::fused`]), the fused `q|k|v
/// [rows, 3W]` whose columns the queries, keys and values are.
#[derive(Clone, Debug)]
pub(super) struct AttnBufs<B> {
    pub(super) q: Tensor<B>,
    pub(super) k: Tensor<B>,
    pub(super) v: Tensor<B>,
    pub(super) att: Tensor<B>,
    pub(super) qkv: Option<Tensor<B>>,
}

impl<B: Clone> AttnBufs<B> {
    /// The working tensors of a fused projection `qkv [rows, 3W]` and the result `att`.
    pub(super) fn fused(qkv: Tensor<B>, att: Tensor<B>) -> Self {
        let w = att.cols;
        assert_eq!(qkv.cols, 3 * w, "a fused q|k|v is three times the width");
        Self { q: qkv.columns(0, w), k: qkv.columns(w, w), v: qkv.columns(2 * w, w), att, qkv: Some(qkv) }
    }

    pub(super) fn keys(&self, kv: &KvFrom<B>) -> Keys<B> {
        match *kv {
            KvFrom::Own { l, masked } => Keys::Seq { k: self.k.clone(), v: self.v.clone(), lk: l, masked },
            KvFrom::Other { lk, .. } => Keys::Seq { k: self.k.clone(), v: self.v.clone(), lk, masked: true },
            KvFrom::Scene(i) => Keys::Scene(i),
        }
    }
}

/// The residual stream: one tensor updated in place, or (on a tape) one state per LayerNorm
/// input, each residual add working on a copy of the state before it.
pub(super) struct Stream<B> {
    pub(super) t: Tensor<B>,
    pub(super) state: usize,
    pub(super) tape: bool,
}

impl<B: Clone> Stream<B> {
    pub(super) fn cur(&self) -> Tensor<B> {
        if self.tape {
            self.t.nth(self.state)
        } else {
            self.t.clone()
        }
    }

    /// The state a residual add updates.
    pub(super) fn next<O: Ops<Buf = B>>(&mut self, o: &mut O) -> Tensor<B> {
        if self.tape {
            o.copy(&self.t.nth(self.state), &self.t.nth(self.state + 1));
            self.state += 1;
        }
        self.cur()
    }
}

impl<P: Params> FeedForward<P> {
    /// `s += l2(gelu(l1(x)))` with the hidden layer in `hid`; with `z`, keeps `l1(x)` there.
    pub(super) fn forward<O: Ops<P = P>>(
        &self,
        o: &mut O,
        x: &Tensor<O::Buf>,
        hid: &Tensor<O::Buf>,
        z: Option<&Tensor<O::Buf>>,
        s: &Tensor<O::Buf>,
    ) {
        match z {
            None => o.linear(x, &self.l1, hid, Bias::Layer, Resid::None, Act::Gelu),
            Some(z) => {
                o.linear(x, &self.l1, z, Bias::Layer, Resid::None, Act::None);
                o.act(z, hid, Act::Gelu);
            }
        }
        o.linear(hid, &self.l2, s, Bias::Layer, Resid::Accumulate, Act::None);
    }

    /// Backward for `ds`: writes the input's gradient `dn`; with `grad`, adds the weight gradients
    /// (`x` the kept input, `z` the kept pre-activation).
    pub(super) fn backward<O: Ops<P = P>>(
        &self,
        o: &mut O,
        (x, z): (&Tensor<O::Buf>, &Tensor<O::Buf>),
        ds: &Tensor<O::Buf>,
        dn: &Tensor<O::Buf>,
        grad: Option<&mut FeedForward<O::G>>,
    ) -> Result<()> {
        let dz = o.scratch(Slot::GradPreAct, z.rows, z.cols, 1)?;
        o.linear_dx(ds, &self.l2, &dz, Some((Act::Gelu, z)), false);
        o.linear_dx(&dz, &self.l1, dn, None, false);
        if let Some(g) = grad {
            let a = o.scratch(Slot::Recomputed, z.rows, z.cols, 1)?;
            o.act(z, &a, Act::Gelu);
            o.linear_dw(&mut g.l2, &a, ds);
            o.linear_dw(&mut g.l1, x, &dz);
        }
        Ok(())
    }
}

impl<P: Params> Attention<P> {
    /// The q, k and v projections as one layer, where the engine stores them stacked
    /// ([`Linear::stacked`]): a self-attention then projects its input with one GEMM into a fused
    /// `q|k|v` ([`AttnBufs::fused`]) and takes the input's gradient with one.
    pub(super) fn fused(&self) -> Option<P::Lin> {
        P::Lin::stacked(&[&self.q, &self.k, &self.v])
    }

    /// `s += o(attention(q(x), keys))`, working in `t`; with `record`, the engine keeps the
    /// attention's record for [`Attention::backward`].
    pub(super) fn forward<O: Ops<P = P>>(
        &self,
        o: &mut O,
        x: &Tensor<O::Buf>,
        kv: &KvFrom<O::Buf>,
        t: &AttnBufs<O::Buf>,
        record: Option<usize>,
        s: &Tensor<O::Buf>,
    ) {
        let xkv = match kv {
            KvFrom::Own { .. } => Some(x),
            KvFrom::Other { x, .. } => Some(*x),
            KvFrom::Scene(_) => None,
        };
        if let (Some(qkv), KvFrom::Own { .. }) = (&t.qkv, kv) {
            let l = self.fused().expect("a fused q|k|v tensor for stacked projections");
            o.linear(x, &l, qkv, Bias::Layer, Resid::None, Act::None);
        } else {
            o.linear(x, &self.q, &t.q, Bias::Layer, Resid::None, Act::None);
        }
        if let (Some(xkv), None) = (xkv, &t.qkv) {
            o.linear(xkv, &self.k, &t.k, Bias::Layer, Resid::None, Act::None);
            o.linear(xkv, &self.v, &t.v, Bias::Layer, Resid::None, Act::None);
        }
        let keys = t.keys(kv);
        o.attention(&Attend { q: &t.q, keys: &keys, heads: self.heads }, &t.att, record);
        o.linear(&t.att, &self.o, s, Bias::Layer, Resid::Accumulate, Act::None);
    }

    /// Backward of the [`Attention::forward`] recorded as `record` for `ds`: adds the input's
    /// gradient into `dn` (with self-attention the keys' and values' too; a sequence of another
    /// tensor's go to its `dx`), and with `grad` adds the weight gradients.
    pub(super) fn backward<O: Ops<P = P>>(
        &self,
        o: &mut O,
        x: &Tensor<O::Buf>,
        kv: &KvFrom<O::Buf>,
        (t, record): (&AttnBufs<O::Buf>, usize),
        (ds, dn): (&Tensor<O::Buf>, &Tensor<O::Buf>),
        grad: Option<&mut Attention<O::G>>,
    ) -> Result<()> {
        let (nq, w) = (t.q.rows, t.q.cols);
        let datt = o.scratch(Slot::GradAttn, nq, w, 1)?;
        o.linear_dx(ds, &self.o, &datt, None, false);
        let keys = t.keys(kv);
        let a = Attend { q: &t.q, keys: &keys, heads: self.heads };
        let (xkv, dxkv) = match kv {
            KvFrom::Own { .. } => (x, Some(dn)),
            KvFrom::Other { x, dx, .. } => (*x, *dx),
            KvFrom::Scene(_) => {
                let dq = o.scratch(Slot::GradQ, nq, w, 1)?;
                o.attention_dx(&a, &datt, &dq, None, record);
                o.linear_dx(&dq, &self.q, dn, None, true);
                return Ok(());
            }
        };
        if let (Some(_), KvFrom::Own { .. }) = (&t.qkv, kv) {
            // one GEMM over the fused gradient dq|dk|dv (an engine that stacks the projections
            // takes no weight gradients: its gradient types have no values)
            let l = self.fused().expect("a fused q|k|v tensor for stacked projections");
            let dqkv = o.scratch(Slot::GradQkv, nq, 3 * w, 1)?;
            let g = AttnBufs::fused(dqkv.clone(), datt.clone());
            o.attention_dx(&a, &datt, &g.q, Some(KvGrads { dk: &g.k, dv: &g.v }), record);
            o.linear_dx(&dqkv, &l, dn, None, true);
            return Ok(());
        }
        let nk = t.k.rows;
        let dq = o.scratch(Slot::GradQ, nq, w, 1)?;
        let dk = o.scratch(Slot::GradK, nk, w, 1)?;
        let dv = o.scratch(Slot::GradV, nk, w, 1)?;
        o.attention_dx(&a, &datt, &dq, Some(KvGrads { dk: &dk, dv: &dv }), record);
        if let Some(g) = grad {
            o.linear_dw(&mut g.o, &t.att, ds);
            o.linear_dw(&mut g.q, x, &dq);
            o.linear_dw(&mut g.k, xkv, &dk);
            o.linear_dw(&mut g.v, xkv, &dv);
        }
        o.linear_dx(&dq, &self.q, dn, None, true);
        if let Some(d) = dxkv {
            o.linear_dx(&dk, &self.k, d, None, true);
            o.linear_dx(&dv, &self.v, d, None, true);
        }
        Ok(())
    }
}

/// The context encoder's tensors: the stream's states, each LayerNorm's output, each MLP's
/// pre-activation and each attention's working tensors (their own on a tape).
struct EncTensors<B> {
    e: Tensor<B>,
    n: Tensor<B>,
    hid: Tensor<B>,
    z: Option<Tensor<B>>,
    attn: Projections<B>,
    tape: bool,
}

impl<B: Clone> EncTensors<B> {
    fn normed(&self, i: usize) -> Tensor<B> {
        if self.tape {
            self.n.nth(i)
        } else {
            self.n.clone()
        }
    }

    fn attn(&self, j: usize) -> AttnBufs<B> {
        let nth = |t: &Tensor<B>| if self.tape { t.nth(j) } else { t.clone() };
        match &self.attn {
            Projections::Fused { qkv, att } => AttnBufs::fused(nth(qkv), nth(att)),
            Projections::Apart(a) => {
                AttnBufs { q: nth(&a.q), k: nth(&a.k), v: nth(&a.v), att: nth(&a.att), qkv: None }
            }
        }
    }
}

/// Where a self-attention's projections live: a fused `q|k|v` per layer ([`Attention::fused`])
/// or three tensors.
pub(super) enum Projections<B> {
    Fused { qkv: Tensor<B>, att: Tensor<B> },
    Apart(AttnBufs<B>),
}

impl<P: Params> ContextEncoder<P> {
    fn tensors<O: Ops<P = P>>(&self, o: &mut O, nm: usize, tape: bool) -> Result<EncTensors<O::Buf>> {
        let (w, ne) = (self.ctx_in.out(), self.layers.len());
        let rw = self.layers.first().map_or(w, |l| l.mlp.l1.out());
        let (len, slots) = match tape {
            true => (
                ne,
                [Slot::EncNormedKept, Slot::EncQ, Slot::EncK, Slot::EncV, Slot::EncAttnOut, Slot::EncQkv],
            ),
            false => (1, [Slot::Normed, Slot::Q, Slot::K, Slot::V, Slot::AttnOut, Slot::Qkv]),
        };
        let [sn, sq, sk, sv, sa, sqkv] = slots;
        let fused = self.layers.first().is_some_and(|l| l.attn.fused().is_some());
        let attn = match fused {
            true => {
                Projections::Fused { qkv: o.scratch(sqkv, nm, 3 * w, len)?, att: o.scratch(sa, nm, w, len)? }
            }
            false => Projections::Apart(AttnBufs {
                q: o.scratch(sq, nm, w, len)?,
                k: o.scratch(sk, nm, w, len)?,
                v: o.scratch(sv, nm, w, len)?,
                att: o.scratch(sa, nm, w, len)?,
                qkv: None,
            }),
        };
        Ok(EncTensors {
            e: o.scratch(Slot::EncStream, nm, w, if tape { 2 * ne + 1 } else { 1 })?,
            n: o.scratch(sn, nm, w, if tape { 2 * ne } else { 1 })?,
            hid: o.scratch(Slot::Hidden, nm, rw, 1)?,
            z: if tape { Some(o.scratch(Slot::EncPreAct, nm, rw, ne)?) } else { None },
            attn,
            tape,
        })
    }

    /// `e [rows * m, W] = ctx_layers(ctx_in(feats))` for scenes of `m` tokens under the call's
    /// key padding mask, in [`Slot::EncStream`] (on a tape, its last state); with `tape`, keeps
    /// what its backward reads (the attentions as records `0..layers`).
    pub fn forward<O: Ops<P = P>>(
        &self,
        o: &mut O,
        feats: &Tensor<O::Buf>,
        m: usize,
        tape: bool,
    ) -> Result<Tensor<O::Buf>> {
        let t = self.tensors(o, feats.rows, tape)?;
        let mut st = Stream { t: t.e.clone(), state: 0, tape };
        o.linear(feats, &self.ctx_in, &st.cur(), Bias::Layer, Resid::None, Act::None);
        let own = KvFrom::Own { l: m, masked: true };
        for (j, layer) in self.layers.iter().enumerate() {
            let n1 = t.normed(2 * j);
            o.layer_norm(&st.cur(), &layer.ln1, Shift::Bias, &n1);
            let s = st.next(o);
            layer.attn.forward(o, &n1, &own, &t.attn(j), tape.then_some(j), &s);
            let n2 = t.normed(2 * j + 1);
            o.layer_norm(&st.cur(), &layer.ln2, Shift::Bias, &n2);
            let s = st.next(o);
            layer.mlp.forward(o, &n2, &t.hid, t.z.as_ref().map(|z| z.nth(j)).as_ref(), &s);
        }
        Ok(st.cur())
    }

    /// The weight gradients of the last taped [`ContextEncoder::forward`] (the same `feats`) for
    /// `de`, the gradient of its output (which this overwrites).
    pub(super) fn backward<O: Ops<P = P>>(
        &self,
        o: &mut O,
        feats: &Tensor<O::Buf>,
        m: usize,
        de: &Tensor<O::Buf>,
        g: &mut ContextEncoder<O::G>,
    ) -> Result<()> {
        let t = self.tensors(o, feats.rows, true)?;
        let dn = o.scratch(Slot::GradNormed, de.rows, de.cols, 1)?;
        let own = KvFrom::Own { l: m, masked: true };
        for (j, (layer, gl)) in self.layers.iter().zip(g.layers.iter_mut()).enumerate().rev() {
            let z = t.z.as_ref().expect("a tape").nth(j);
            layer.mlp.backward(o, (&t.normed(2 * j + 1), &z), de, &dn, Some(&mut gl.mlp))?;
            o.layer_norm_dx(&t.e.nth(2 * j + 1), &layer.ln2, &dn, de, true, Some(&mut gl.ln2));
            o.fill(&dn, 0.0);
            layer.attn.backward(o, &t.normed(2 * j), &own, (&t.attn(j), j), (de, &dn), Some(&mut gl.attn))?;
            o.layer_norm_dx(&t.e.nth(2 * j), &layer.ln1, &dn, de, true, Some(&mut gl.ln1));
        }
        o.linear_dw(&mut g.ctx_in, feats, de);
        Ok(())
    }
}
