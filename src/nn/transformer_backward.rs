//! The transformer denoiser's recorded forward and its backward (SPEC §2 `transformer`, SPEC §3
//! VJP and weight gradients). Context comes either as one encoded scene shared by every row
//! (guidance: its keys and values are constants) or as one scene per row (training: the scene is
//! encoded inside the recorded pass, and `ctx_in`, `ctx_layers.*` and every `cross_attn.{k,v}`
//! get gradients).

use super::attention::CachedKv;
use super::attention_backward::{AttnGradScratch, AttnTape};
use super::backward::{gelu_backward, TimeTape};
use super::layers::{gelu_inplace, scratch};
use super::mlp_backward::TimeIn;
use super::scalar::Scalar;
use super::transformer::{FeedForward, SceneContext, Transformer};

/// The context of a recorded forward.
#[derive(Clone, Copy, Debug)]
pub(crate) enum CtxIn<'a, F> {
    None,
    /// One encoded scene for every row (frozen).
    Scene(&'a SceneContext<F>),
    /// One scene per row: features `[rows, tokens, C]`, key padding mask `[rows, tokens]`.
    Rows {
        ctx: &'a [F],
        mask: &'a [bool],
        tokens: usize,
    },
}

#[derive(Clone, Debug, PartialEq, Eq, Default)]
enum CtxMode {
    #[default]
    None,
    Scene,
    Rows,
}

/// One context encoder block's record.
#[derive(Clone, Debug, Default)]
struct EncTape<F> {
    ea: Vec<F>,
    n1: Vec<F>,
    attn: AttnTape<F>,
    eb: Vec<F>,
    n2: Vec<F>,
    z: Vec<F>,
}

/// One denoiser layer's record: the stream entering each sub-block, its normalised input, the
/// attention records and the MLP's pre-activation.
#[derive(Clone, Debug, Default)]
struct DecTape<F> {
    sa: Vec<F>,
    n1: Vec<F>,
    self_attn: AttnTape<F>,
    sb: Vec<F>,
    n2: Vec<F>,
    cross: AttnTape<F>,
    sc: Vec<F>,
    n3: Vec<F>,
    z: Vec<F>,
}

/// What the transformer's recorded forward keeps, plus backward scratch.
#[derive(Clone, Debug, Default)]
pub(crate) struct TfTape<F> {
    pub rows: usize,
    pub per_row: bool,
    x: Vec<F>,
    labels: Vec<usize>,
    time: TimeTape<F>,
    mode: CtxMode,
    /// Context tokens per row (per-row scenes).
    m: usize,
    /// Per-row scene features with masked tokens zeroed (they cannot matter, and must not turn
    /// a zero gradient into NaN in `dW = dY^T X`), and the mask.
    ctx: Vec<F>,
    mask: Vec<bool>,
    /// A shared scene's cross-attention keys and values (copied, so the tape owns its inputs).
    kv: Vec<CachedKv<F>>,
    enc: Vec<EncTape<F>>,
    /// Encoder output `[rows*m, W]` (per-row scenes).
    e: Vec<F>,
    dec: Vec<DecTape<F>>,
    /// The stream `S [rows*(P+1), W]`; after the forward, the input of `out_ln`.
    s: Vec<F>,
    /// `out_ln` of the data tokens `[rows*P, W]`.
    nout: Vec<F>,
    hid: Vec<F>,
    ds: Vec<F>,
    dn: Vec<F>,
    dz: Vec<F>,
    de: Vec<F>,
    gs: AttnGradScratch<F>,
}

fn keep<F: Copy>(dst: &mut Vec<F>, src: &[F]) {
    dst.clear();
    dst.extend_from_slice(src);
}

impl<F: Scalar> FeedForward<F> {
    /// `y += l2(gelu(l1(x)))` over `n` tokens as `forward_residual`, keeping `z = l1(x)`.
    fn forward_record(&self, x: &[F], n: usize, z: &mut Vec<F>, a: &mut Vec<F>, y: &mut [F]) {
        let z = scratch(z, n * self.l1.out);
        self.l1.forward(x, n, z);
        let a = scratch(a, n * self.l1.out);
        a.copy_from_slice(z);
        gelu_inplace(a);
        self.l2.forward_residual(a, n, y);
    }

    /// Backward of `y += l2(gelu(l1(x)))`: writes `dx` for `dy`, and with `grad` adds the weight
    /// gradients (`a` and `dz` are scratch).
    #[allow(clippy::too_many_arguments)]
    fn backward(
        &self,
        x: &[F],
        z: &[F],
        n: usize,
        dy: &[F],
        a: &mut Vec<F>,
        dz: &mut Vec<F>,
        dx: &mut [F],
        grad: Option<&mut FeedForward<F>>,
    ) {
        let hn = n * self.l1.out;
        let z = &z[..hn];
        let dz = scratch(dz, hn);
        self.l2.backward_input(dy, n, dz, false);
        gelu_backward(z, dz);
        self.l1.backward_input(dz, n, dx, false);
        if let Some(g) = grad {
            let a = scratch(a, hn);
            a.copy_from_slice(z);
            gelu_inplace(a);
            g.l2.accumulate_grad(a, dy, n);
            g.l1.accumulate_grad(x, dz, n);
        }
    }
}

impl<F: Scalar> Transformer<F> {
    /// `out [rows, D] = xhat_0`, recorded into `tp`. With a table and a shared scene it computes
    /// exactly the bits of [`Transformer::forward`].
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn forward_record(
        &self,
        x: &[F],
        rows: usize,
        time: TimeIn<F>,
        labels: Option<&[u32]>,
        ctx: CtxIn<F>,
        tp: &mut TfTape<F>,
        out: &mut [F],
    ) {
        let (pn, wd) = (self.cfg.tokens, self.cfg.width);
        let (l, p) = (pn + 1, self.cfg.dim / pn);
        let nt = rows * l;
        tp.rows = rows;
        tp.per_row = matches!(time, TimeIn::Rows(_));
        keep(&mut tp.x, &x[..rows * pn * p]);
        tp.labels.clear();
        if let Some(k) = self.cfg.labels {
            tp.labels.extend((0..rows).map(|r| labels.map_or(k, |lb| lb[r] as usize)));
        }
        tp.dec.resize_with(self.layers.len(), Default::default);
        let TfTape {
            labels: tlab,
            time: tt,
            mode,
            m,
            ctx: tctx,
            mask: tmask,
            kv,
            enc: etapes,
            e,
            dec,
            s,
            nout,
            hid,
            ..
        } = tp;

        match ctx {
            CtxIn::None => *mode = CtxMode::None,
            CtxIn::Scene(scene) => {
                *mode = CtxMode::Scene;
                kv.resize_with(scene.kv.len(), || CachedKv { len: 0, k: Vec::new(), v: Vec::new() });
                for (d, s) in kv.iter_mut().zip(&scene.kv) {
                    d.len = s.len;
                    keep(&mut d.k, &s.k);
                    keep(&mut d.v, &s.v);
                }
            }
            CtxIn::Rows { ctx, mask, tokens } => {
                *mode = CtxMode::Rows;
                *m = tokens;
                let enc = self.ctx.as_ref().expect("context model");
                let (c, nm) = (enc.ctx_in.inp, rows * tokens);
                keep(tmask, &mask[..nm]);
                let cx = scratch(tctx, nm * c);
                for ((d, sr), &real) in cx.chunks_exact_mut(c).zip(ctx.chunks_exact(c)).zip(mask) {
                    if real {
                        d.copy_from_slice(sr);
                    } else {
                        d.fill(F::zero());
                    }
                }
                let e = scratch(e, nm * wd);
                enc.ctx_in.forward(cx, nm, e);
                etapes.resize_with(enc.layers.len(), Default::default);
                for (layer, et) in enc.layers.iter().zip(etapes.iter_mut()) {
                    keep(&mut et.ea, e);
                    let n1 = scratch(&mut et.n1, nm * wd);
                    layer.ln1.forward(e, nm, n1);
                    layer.attn.forward_record(
                        n1,
                        tokens,
                        n1,
                        tokens,
                        rows,
                        Some(&tmask[..]),
                        &mut et.attn,
                        e,
                    );
                    keep(&mut et.eb, e);
                    let n2 = scratch(&mut et.n2, nm * wd);
                    layer.ln2.forward(e, nm, n2);
                    layer.mlp.forward_record(n2, nm, &mut et.z, hid, e);
                }
            }
        }

        // the sequence: [temb (+ label)] ++ [tok_in(chunk_j) + pos_emb[j]]
        let tok = scratch(nout, rows * pn * wd);
        for (i, tr) in tok.chunks_exact_mut(wd).enumerate() {
            let pe = &self.pos_emb[(i % pn) * wd..(i % pn + 1) * wd];
            for ((v, &bb), &pv) in tr.iter_mut().zip(&self.tok_in.bias).zip(pe) {
                *v = bb + pv;
            }
        }
        self.tok_in.accumulate(x, rows * pn, tok);
        if let TimeIn::Rows(ts) = time {
            self.time.forward_rows(ts, tt);
        }
        let s = scratch(s, nt * wd);
        for r in 0..rows {
            let seq = &mut s[r * l * wd..(r + 1) * l * wd];
            let (t0, rest) = seq.split_at_mut(wd);
            match time {
                TimeIn::Table(tb) => t0.copy_from_slice(&tb.temb),
                TimeIn::Rows(_) => t0.copy_from_slice(&tt.temb[r * wd..(r + 1) * wd]),
            }
            if let Some(emb) = &self.label_emb {
                let lab = tlab[r];
                for (v, &ev) in t0.iter_mut().zip(&emb[lab * wd..(lab + 1) * wd]) {
                    *v = *v + ev;
                }
            }
            rest.copy_from_slice(&tok[r * pn * wd..(r + 1) * pn * wd]);
        }

        for (i, (layer, dt)) in self.layers.iter().zip(dec.iter_mut()).enumerate() {
            keep(&mut dt.sa, s);
            let n1 = scratch(&mut dt.n1, nt * wd);
            layer.ln1.forward(s, nt, n1);
            layer.self_attn.forward_record(n1, l, n1, l, rows, None, &mut dt.self_attn, s);
            if let Some(cross) = &layer.cross {
                keep(&mut dt.sb, s);
                let n2 = scratch(&mut dt.n2, nt * wd);
                cross.ln2.forward(s, nt, n2);
                match *mode {
                    CtxMode::Scene => cross.attn.forward_cached_record(n2, nt, &kv[i], &mut dt.cross, s),
                    CtxMode::Rows => {
                        cross.attn.forward_record(n2, l, e, *m, rows, Some(&tmask[..]), &mut dt.cross, s)
                    }
                    CtxMode::None => panic!("context model needs a scene"),
                }
            }
            keep(&mut dt.sc, s);
            let n3 = scratch(&mut dt.n3, nt * wd);
            layer.ln3.forward(s, nt, n3);
            layer.mlp.forward_record(n3, nt, &mut dt.z, hid, s);
        }

        let nout = scratch(nout, rows * pn * wd);
        for r in 0..rows {
            for j in 0..pn {
                let src = &s[(r * l + 1 + j) * wd..(r * l + 2 + j) * wd];
                let dst = &mut nout[(r * pn + j) * wd..(r * pn + j + 1) * wd];
                self.out_ln.normalize_row(src, &self.out_ln.bias, dst);
            }
        }
        self.tok_out.forward(nout, rows * pn, out);
    }

    /// Backward of the last [`Transformer::forward_record`] for `d_out [rows, D]`: writes
    /// `d_x [rows, D]` when given, and with `grad` adds every weight gradient (the time path's only
    /// for per-row steps, the context path's only for per-row scenes).
    pub(crate) fn backward(
        &self,
        tp: &mut TfTape<F>,
        d_out: &[F],
        mut grad: Option<&mut Transformer<F>>,
        d_x: Option<&mut [F]>,
    ) {
        let (pn, wd) = (self.cfg.tokens, self.cfg.width);
        let l = pn + 1;
        let rows = tp.rows;
        let (nt, np) = (rows * l, rows * pn);
        let per_row = tp.per_row;
        let TfTape {
            x,
            labels,
            time: tt,
            mode,
            m,
            ctx,
            mask,
            kv,
            enc: etapes,
            e,
            dec,
            s,
            nout,
            hid,
            ds,
            dn,
            dz,
            de,
            gs,
            ..
        } = tp;
        let (m, nm) = (*m, rows * *m);

        let dn_tok = scratch(dn, np * wd);
        if let Some(g) = grad.as_deref_mut() {
            g.tok_out.accumulate_grad(nout, d_out, np);
        }
        self.tok_out.backward_input(d_out, np, dn_tok, false);
        let ds = scratch(ds, nt * wd);
        ds.fill(F::zero());
        for r in 0..rows {
            for j in 0..pn {
                let (si, ti) = ((r * l + 1 + j) * wd, (r * pn + j) * wd);
                self.out_ln.backward_row(
                    &s[si..si + wd],
                    &dn_tok[ti..ti + wd],
                    &mut ds[si..si + wd],
                    grad.as_deref_mut().map(|g| &mut g.out_ln),
                );
            }
        }
        let rows_ctx = *mode == CtxMode::Rows;
        if rows_ctx {
            scratch(de, nm * wd).fill(F::zero());
        }

        for (i, (layer, dt)) in self.layers.iter().zip(dec.iter()).enumerate().rev() {
            let mut gl = grad.as_deref_mut().map(|g| &mut g.layers[i]);
            let dn = scratch(dn, nt * wd);
            layer.mlp.backward(&dt.n3, &dt.z, nt, ds, hid, dz, dn, gl.as_deref_mut().map(|g| &mut g.mlp));
            layer.ln3.backward(&dt.sc, nt, dn, ds, gl.as_deref_mut().map(|g| &mut g.ln3));
            if let Some(cross) = &layer.cross {
                let mut gc = gl.as_deref_mut().and_then(|g| g.cross.as_mut());
                dn.fill(F::zero());
                match mode {
                    CtxMode::Scene => cross.attn.backward_cached(&dt.cross, &kv[i], nt, ds, gs, dn),
                    CtxMode::Rows => cross.attn.backward(
                        &dt.cross,
                        &dt.n2,
                        l,
                        Some((&e[..nm * wd], &mut de[..nm * wd])),
                        m,
                        rows,
                        Some(&mask[..]),
                        ds,
                        gs,
                        gc.as_deref_mut().map(|g| &mut g.attn),
                        dn,
                    ),
                    CtxMode::None => unreachable!("context model recorded without context"),
                }
                cross.ln2.backward(&dt.sb, nt, dn, ds, gc.map(|g| &mut g.ln2));
            }
            dn.fill(F::zero());
            layer.self_attn.backward(
                &dt.self_attn,
                &dt.n1,
                l,
                None,
                l,
                rows,
                None,
                ds,
                gs,
                gl.as_deref_mut().map(|g| &mut g.self_attn),
                dn,
            );
            layer.ln1.backward(&dt.sa, nt, dn, ds, gl.map(|g| &mut g.ln1));
        }

        // ds is now the gradient of the initial sequence
        let dtok = scratch(dn, np * wd);
        for r in 0..rows {
            dtok[r * pn * wd..(r + 1) * pn * wd].copy_from_slice(&ds[(r * l + 1) * wd..(r + 1) * l * wd]);
        }
        if let Some(dx) = d_x {
            self.tok_in.backward_input(dtok, np, dx, false);
        }
        let Some(g) = grad else { return };
        g.tok_in.accumulate_grad(x, dtok, np);
        for (i, dr) in dtok.chunks_exact(wd).enumerate() {
            let j = i % pn;
            for (v, &d) in g.pos_emb[j * wd..(j + 1) * wd].iter_mut().zip(dr) {
                *v = *v + d;
            }
        }
        if let Some(ge) = &mut g.label_emb {
            for (r, &lab) in labels.iter().enumerate() {
                for (v, &d) in ge[lab * wd..(lab + 1) * wd].iter_mut().zip(&ds[r * l * wd..(r * l + 1) * wd])
                {
                    *v = *v + d;
                }
            }
        }
        if per_row {
            let dtemb = scratch(dz, rows * wd);
            for r in 0..rows {
                dtemb[r * wd..(r + 1) * wd].copy_from_slice(&ds[r * l * wd..(r * l + 1) * wd]);
            }
            self.time.backward_rows(tt, dtemb, &mut g.time);
        }
        if rows_ctx {
            let enc = self.ctx.as_ref().expect("context model");
            let genc = g.ctx.as_mut().expect("context model");
            let de = &mut de[..nm * wd];
            for ((layer, et), gl) in enc.layers.iter().zip(etapes.iter()).zip(genc.layers.iter_mut()).rev() {
                let dn = scratch(dn, nm * wd);
                layer.mlp.backward(&et.n2, &et.z, nm, de, hid, dz, dn, Some(&mut gl.mlp));
                layer.ln2.backward(&et.eb, nm, dn, de, Some(&mut gl.ln2));
                dn.fill(F::zero());
                layer.attn.backward(
                    &et.attn,
                    &et.n1,
                    m,
                    None,
                    m,
                    rows,
                    Some(&mask[..]),
                    de,
                    gs,
                    Some(&mut gl.attn),
                    dn,
                );
                layer.ln1.backward(&et.ea, nm, dn, de, Some(&mut gl.ln1));
            }
            genc.ctx_in.accumulate_grad(ctx, de, nm);
        }
    }
}
