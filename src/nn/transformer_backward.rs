//! The transformer denoiser's backward (`transformer` of docs/formats.md, "Model files"; the VJP and weight
//! gradients of docs/architecture.md, "Engines") of a forward recorded by [`Transformer::run`]. Context came
//! either as one encoded scene shared by every row (guidance: its keys and values are constants) or as one
//! scene per row (training: the scene was encoded inside the recorded pass, and `ctx_in`, `ctx_layers.*` and
//! every `cross_attn.{k,v}` get gradients).

use super::attention_backward::AttnGradScratch;
use super::backward::gelu_backward;
use super::layers::{gelu_inplace, scratch};
use super::scalar::Scalar;
use super::transformer::{CtxMode, FeedForward, TfTape, Transformer};

/// The transformer backward's scratch, kept on the tape so that it grows once.
#[derive(Clone, Debug, Default)]
pub(crate) struct TfScratch<F> {
    hid: Vec<F>,
    ds: Vec<F>,
    dn: Vec<F>,
    dz: Vec<F>,
    de: Vec<F>,
    gs: AttnGradScratch<F>,
}

impl<F: Scalar> FeedForward<F> {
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
    /// Backward of the last recorded [`Transformer::run`] for `d_out [rows, D]`: writes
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
            cond,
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
            scratch: TfScratch { hid, ds, dn, dz, de, gs },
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
        if let Some(gc) = &mut g.cond_proj {
            let dt0 = scratch(dz, rows * wd);
            for r in 0..rows {
                dt0[r * wd..(r + 1) * wd].copy_from_slice(&ds[r * l * wd..(r * l + 1) * wd]);
            }
            gc.accumulate_grad(cond, dt0, rows);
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
