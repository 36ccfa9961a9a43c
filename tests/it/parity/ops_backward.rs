//! Every backward GPU kernel against the CPU engine's own backward in f64
//! (`dmc::testing::ops`): the transposed GEMM with the activation derivative
//! (`Linear::backward_input` and the activations' backward), the LayerNorm input gradient
//! (`LayerNorm::backward`) and attention backward (the CPU's attention kernel), masked or not.

use dmc::gpu::ops::{AttnBwdParams, GemmParams, LnBwdParams, Resid};
use dmc::gpu::recorder::Recorder;
use dmc::gpu::Act;
use dmc::testing::ops::{self, AttnLayout};
use dmc::testing::tol;

use crate::parity::engine::*;
use crate::parity::ops::{cross_attention, fused_attention, run};

/// `dX = (dY W) * act'(z)`, W `[n_out, k_in]` read transposed, accumulating or not.
fn transposed_gemm_backward(e: &Engine) {
    let ctx = e.ctx();
    let mut r = Rand::new(fresh_seed("gemm_t"));
    for &(m, nout, kin) in &[(1usize, 1usize, 1usize), (7, 13, 3), (130, 48, 24), (65, 3, 67)] {
        for act in [Act::None, Act::Silu, Act::Gelu] {
            for acc in [false, true] {
                let dy = r.normals(m * nout, 1.0);
                let w = r.normals(nout * kin, 0.5);
                let z = r.normals(m * kin, 2.0);
                let prev = r.normals(m * kin, 1.0);
                // measured against the scale of dY W at least: near a root of the activation's
                // derivative (GELU's at z = -0.75) the product cancels, and a tensor of one
                // element would be held to a relative error of its own rounding residue (0.066
                // at seed 1797590493172228209)
                let (want, scale) =
                    ops::linear_backward_input(&dy, &w, &z, (m, nout, kin), act, acc.then_some(&prev[..]));
                let mut wpad = vec![9.0f32; 3];
                wpad.extend_from_slice(&w);
                let wb = ctx.upload_f32(&wpad).unwrap();
                let (dyb, zb) = (ctx.upload_f32(&dy).unwrap(), ctx.upload_f32(&z).unwrap());
                let out = ctx.upload_f32(&prev).unwrap();
                if !acc {
                    ctx.poison(&out);
                }
                let mut p = GemmParams::linear(m, kin, nout, 3, 0).no_bias().act_grad(act);
                if acc {
                    p = p.resid(Resid::Accumulate);
                }
                let mut rec = Recorder::new();
                rec.gemm_t(&dyb, &wb, &zb, &out, p);
                run(ctx, &mut rec);
                let e = dmc::testing::rel_err_floor(&ctx.read_f32(&out, m * kin).unwrap(), &want, scale);
                assert!(e <= tol::GPU_F32, "gemm_t {m}x{kin}x{nout} {act:?} acc {acc}: rel err {e}");
            }
        }
    }
}
engines!(transposed_gemm_backward: gpu_f32);

/// The LayerNorm input gradient.
fn layer_norm_backward(e: &Engine) {
    let ctx = e.ctx();
    let mut r = Rand::new(fresh_seed("layer norm backward"));
    for (rows, w) in [(1, 1), (3, 7), (130, 24), (5, 200)] {
        let x: Vec<f32> = r.normals(rows * w, 2.0).iter().map(|v| v + 1.0).collect();
        let g = r.normals(w, 1.0);
        let dy = r.normals(rows * w, 1.0);
        let (xb, gb, dyb) =
            (ctx.upload_f32(&x).unwrap(), ctx.upload_f32(&g).unwrap(), ctx.upload_f32(&dy).unwrap());
        let out = ctx.buffer(rows * w).unwrap();
        ctx.poison(&out);
        let mut rec = Recorder::new();
        rec.layer_norm_bwd(&xb, &gb, &dyb, &out, LnBwdParams::new(rows, w, 0, false));
        run(ctx, &mut rec);
        let got = ctx.read_f32(&out, rows * w).unwrap();
        // a width-1 row has no input gradient (xh = 0): compare absolutely there
        let e = if w == 1 {
            dmc::testing::worst(got.iter().map(|v| v.abs() as f64))
        } else {
            rel_err(&got, &ops::layer_norm_backward(&x, &g, &dy, rows, w))
        };
        assert!(e <= tol::GPU_F32, "layer norm backward {rows}x{w}: {e}");
    }
}
engines!(layer_norm_backward: gpu_f32);

/// Attention backward, self-attention through fused `q|k|v` (gradients into a fused buffer)
/// and cross-attention against one shared scene (`dq` only).
fn attention_backward(e: &Engine) {
    let ctx = e.ctx();
    let mut r = Rand::new(fresh_seed("attention backward"));
    // self-attention through fused q|k|v (dq, dk, dv into a fused gradient), masked or not
    for (seqs, l, heads, dh, masked) in [
        (1, 1, 1, 2, false),
        (3, 7, 3, 5, false),
        (2, 13, 1, 16, true),
        (2, 5, 3, 4, true),
        (4, 21, 2, 64, true),
    ] {
        let w = heads * dh;
        let n = seqs * l;
        let qkv = r.normals(n * 3 * w, 1.0);
        let da = r.normals(n * w, 1.0);
        let mut mask: Vec<bool> = (0..l).map(|_| r.below(3) != 0).collect();
        if masked && l == 5 {
            mask = vec![false; l];
        }
        // the CPU layer's mask is per sequence's key; its gradient of the fused rows is dq|dk|dv
        let keys: Vec<bool> = (0..n).map(|i| mask[i % l]).collect();
        let lay = AttnLayout::fused(w, heads);
        let (want, _) =
            ops::attention_backward(lay, &qkv, None, (seqs, l, l), masked.then_some(&keys[..]), &da);
        let mut dev = qkv.clone();
        if masked {
            for i in (0..n).filter(|&i| !mask[i % l]) {
                dev[i * 3 * w + w..i * 3 * w + 3 * w].iter_mut().for_each(|x| *x = f32::NAN);
            }
        }
        let qb = ctx.upload_f32(&dev).unwrap();
        let dab = ctx.upload_f32(&da).unwrap();
        let mb = ctx.upload_u32(&mask.iter().map(|&b| b as u32).collect::<Vec<_>>()).unwrap();
        let grad = ctx.buffer(n * 3 * w).unwrap();
        let stats = ctx.buffer(2 * n * heads + 3).unwrap();
        ctx.poison(&grad);
        let fwd = fused_attention(seqs, l, heads, dh, masked);
        let bp = AttnBwdParams {
            do_ld: w as u32,
            dq_ld: 3 * w as u32,
            dk_off: w as u32,
            dv_off: 2 * w as u32,
            dkv_ld: 3 * w as u32,
            stats_off: 3,
            ..AttnBwdParams::from_forward(&fwd)
        };
        let mut rec = Recorder::new();
        rec.attention_bwd(&qb, &qb, &mb, &dab, &grad, &stats, bp, true);
        run(ctx, &mut rec);
        let got = ctx.read_f32(&grad, n * 3 * w).unwrap();
        if masked && mask.iter().all(|m| !m) {
            assert!(got.iter().all(|&x| x == 0.0), "all keys masked: no gradient");
        } else {
            let e = rel_err(&got, &want);
            assert!(
                e <= tol::GPU_F32,
                "self-attention backward seqs {seqs} l {l} heads {heads} dh {dh}: {e}"
            );
        }
    }
    // cross-attention against one shared scene: dq only
    for (nq, m, heads, dh) in [(40, 1, 4, 8), (33, 9, 3, 7), (5, 0, 1, 4), (130, 6, 1, 64)] {
        let w = heads * dh;
        let q = r.normals(nq * w, 1.0);
        let da = r.normals(nq * w, 1.0);
        let mut kv = r.normals(m.max(1) * 2 * w, 1.0);
        let mask: Vec<bool> = (0..m).map(|j| j % 3 != 1 || m == 1).collect();
        let lay = AttnLayout::cross(w, heads);
        let (want, _) =
            ops::attention_backward(lay, &q, Some(&kv[..m * 2 * w]), (1, nq, m), Some(&mask), &da);
        for j in (0..m).filter(|&j| !mask[j]) {
            kv[j * 2 * w..(j + 1) * 2 * w].iter_mut().for_each(|x| *x = f32::NAN);
        }
        let qb = ctx.upload_f32(&q).unwrap();
        let kb = ctx.upload_f32(&kv).unwrap();
        let dab = ctx.upload_f32(&da).unwrap();
        let mb = ctx.upload_u32(&mask.iter().map(|&b| b as u32).chain([0]).collect::<Vec<_>>()).unwrap();
        let grad = ctx.buffer(nq * w).unwrap();
        let stats = ctx.buffer(2 * nq * heads).unwrap();
        ctx.poison(&grad);
        let fwd = cross_attention(nq, m, heads, dh);
        let bp = AttnBwdParams { do_ld: w as u32, dq_ld: w as u32, ..AttnBwdParams::from_forward(&fwd) };
        let mut rec = Recorder::new();
        rec.attention_bwd(&qb, &kb, &mb, &dab, &grad, &stats, bp, false);
        run(ctx, &mut rec);
        let got = ctx.read_f32(&grad, nq * w).unwrap();
        if m == 0 {
            assert!(got.iter().all(|&x| x == 0.0), "no keys: no gradient");
        } else {
            let e = rel_err(&got, &want);
            assert!(e <= tol::GPU_F32, "cross-attention backward nq {nq} m {m} heads {heads} dh {dh}: {e}");
        }
    }
}
engines!(attention_backward: gpu_f32);
