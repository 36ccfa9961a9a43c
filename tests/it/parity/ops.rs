//! Every forward GPU kernel against the CPU engine's own op on fresh random inputs and awkward
//! shapes, with outputs poisoned (NaN) before each run so that unwritten elements fail: Philox
//! and its normals against `rng`, GEMM + bias + activation, LayerNorm and attention against
//! `dmc::testing::ops` (the `nn` layers in f64), the gathers, the guidance mix and the pins, the
//! prior draw against the CPU engine's and the reverse move against `process::reverse_step`.

use std::sync::Arc;

use dmc::gpu::ops::{AttentionParams, GemmParams, LayerNormParams, Resid};
use dmc::gpu::recorder::{BindCache, Recorder};
use dmc::gpu::{Act, GpuContext};
use dmc::rng;
use dmc::testing::ops::{self, AttnLayout};
use dmc::testing::tol;

use crate::parity::engine::*;

/// Submit a recording and wait for it.
pub fn run(ctx: &Arc<GpuContext>, rec: &mut Recorder) {
    let mut cache = BindCache::default();
    rec.submit(ctx, &mut cache, None).expect("submit");
}

fn philox_known_answers_and_normals_on_the_device(e: &Engine) {
    let ctx = e.ctx();
    let mut r = Rand::new(fresh_seed("philox"));
    // the three known answers of docs/method.md, "Determinism"
    let mut probes: Vec<([u32; 2], [u32; 4])> = vec![
        ([0, 0], [0; 4]),
        ([!0, !0], [!0; 4]),
        ([0xa4093822, 0x299f31d0], [0x243f6a88, 0x85a308d3, 0x13198a2e, 0x03707344]),
    ];
    for _ in 0..20000 {
        probes.push(([r.word(), r.word()], [r.word() % 64, r.word() % 200, r.word(), r.word() % 3]));
    }
    let input: Vec<u32> =
        probes.iter().flat_map(|(k, c)| [k[0], k[1], c[0], c[1], c[2], c[3], 0, 0]).collect();
    let n = probes.len();
    let inb = ctx.upload_u32(&input).unwrap();
    let words = ctx.buffer(4 * n).unwrap();
    let normals = ctx.buffer(4 * n).unwrap();
    ctx.poison(&normals);
    let mut rec = Recorder::new();
    rec.philox_probe(&inb, &words, &normals, n, false);
    run(ctx, &mut rec);
    let w = ctx.read_u32(&words, 4 * n).unwrap();
    let z = ctx.read_f32(&normals, 4 * n).unwrap();
    assert_eq!(&w[0..4], &[0x6627e8d5, 0xe169c58d, 0xbc57ac4c, 0x9b00dbd8]);
    assert_eq!(&w[4..8], &[0x408f276d, 0x41c83b0e, 0xa20bc7c6, 0x6d5451fd]);
    assert_eq!(&w[8..12], &[0xd16cfe09, 0x94fdcceb, 0x5001e420, 0x24126ea1]);
    let mut errs = Vec::with_capacity(4 * n);
    for (i, (k, c)) in probes.iter().enumerate() {
        assert_eq!(&w[4 * i..4 * i + 4], &rng::philox4x32_10(*k, *c), "probe {i}");
        let n64 = c[2] as u64 | (c[3] as u64) << 32;
        let want = rng::normals4(*k, c[0], c[1], n64);
        for j in 0..4 {
            errs.push((z[4 * i + j] as f64 - want[j]).abs());
        }
    }
    // NaN-aware (an unwritten, still-poisoned normal makes this infinite)
    let worst = dmc::testing::worst(errs);
    eprintln!("philox normals: max |gpu - cpu| = {worst:.3e}");
    assert!(worst <= tol::GPU_NORMALS_ABS, "normals differ from rng::normals4 by {worst}");
}
engines!(philox_known_answers_and_normals_on_the_device: gpu_f32);

fn normal_map_matches_cpu_on_extreme_words(e: &Engine) {
    let ctx = e.ctx();
    let mut r = Rand::new(fresh_seed("extreme words"));
    // word edges of the uniform map and of the quadrant / octant reduction
    let mut edges: Vec<u32> =
        vec![0, 0xff, 0x100, 0x1ff, 0xffff_ffff, 0xffff_ff00, 0xfeff_ffff, 0x7fff_ffff, 0x8000_0000];
    for m in [
        0x1f_ffffu32,
        0x20_0000,
        0x3f_ffff,
        0x40_0000,
        0x5f_ffff,
        0x60_0000,
        0x7f_ffff,
        0x80_0000,
        0xbf_ffff,
        0xc0_0000,
        0xff_fffe,
        1,
        2,
        3,
    ] {
        edges.push(m << 8);
        edges.push((m << 8) | 0xff);
    }
    let mut blocks: Vec<[u32; 4]> = Vec::new();
    for &a in &edges {
        for &b in &edges {
            blocks.push([a, b, b, a]);
        }
    }
    for _ in 0..20000 {
        blocks.push([r.word(), r.word(), r.word(), r.word()]);
    }
    let n = blocks.len();
    let input: Vec<u32> = blocks.iter().flat_map(|w| [0, 0, w[0], w[1], w[2], w[3], 0, 0]).collect();
    let inb = ctx.upload_u32(&input).unwrap();
    let words = ctx.buffer(4 * n).unwrap();
    let normals = ctx.buffer(4 * n).unwrap();
    ctx.poison(&normals);
    let mut rec = Recorder::new();
    rec.philox_probe(&inb, &words, &normals, n, true);
    run(ctx, &mut rec);
    let z = ctx.read_f32(&normals, 4 * n).unwrap();
    let mut worst = (0.0f64, 0usize);
    for (i, w) in blocks.iter().enumerate() {
        let (a, b) = rng::box_muller(rng::uniform(w[0]), rng::uniform(w[1]));
        let (c, d) = rng::box_muller(rng::uniform(w[2]), rng::uniform(w[3]));
        for (j, want) in [a, b, c, d].into_iter().enumerate() {
            let e = (z[4 * i + j] as f64 - want).abs();
            if e > worst.0 || e.is_nan() {
                worst = (e, i);
            }
        }
    }
    eprintln!("extreme words: max |gpu - cpu| = {:.3e}", worst.0);
    assert!(
        worst.0 <= tol::GPU_NORMALS_ABS,
        "normal map off by {} on words {:08x?}",
        worst.0,
        blocks[worst.1]
    );
}
engines!(normal_map_matches_cpu_on_extreme_words: gpu_f32);

/// Every fused GEMM variant on awkward shapes against `Linear` in f64; on the f16 engine the
/// weights are uploaded as f16 (bias in its own f32 buffer, as the engine packs them).
fn gemm(e: &Engine) {
    let (ctx, f16) = (e.ctx(), e.is_f16());
    let mut r = Rand::new(fresh_seed(if f16 { "gemm f16" } else { "gemm" }));
    let shapes = [
        (1, 1, 1),
        (1, 2, 128),
        (37, 2, 128),
        (5, 7, 3),
        (130, 67, 45),
        (64, 64, 64),
        (65, 65, 17),
        (3, 1920, 33),
        (200, 160, 512),
        (17, 5, 1920),
    ];
    let tiles = [None, Some((4, 4, 8)), Some((8, 16, 16)), Some((8, 2, 32)), Some((2, 8, 32))];
    for (si, &(m, n, k)) in shapes.iter().enumerate() {
        for act in [Act::None, Act::Silu, Act::Gelu] {
            for resid in [Resid::None, Resid::Accumulate, Resid::Buffer] {
                let a = r.normals(m * k, 1.0);
                let w = r.normals(n * k, 1.0 / (k as f32).sqrt());
                let b = r.normals(n, 0.5);
                let res = r.normals(m * n, 1.0);
                // the reference multiplies what the kernel multiplies: with f16 the weights are
                // stored as f16 and A is rounded to f16 on its way in (products exact in f32,
                // f32 accumulation), so the f16 path is held to the f32 tolerance; comparing with
                // unrounded inputs made a 1x1x1 GELU near its zero fail now and then
                let round = |v: &[f32]| -> Vec<f32> {
                    if f16 {
                        v.iter().map(|&x| half::f16::from_f32(x).to_f32()).collect()
                    } else {
                        v.to_vec()
                    }
                };
                let mut want = ops::linear(&round(&a), &round(&w), &b, m, n, k, act);
                if resid != Resid::None {
                    want.iter_mut().zip(&res).for_each(|(o, &v)| *o += v as f64);
                }
                // weights and bias at offsets in one buffer, as the engine packs them
                // an offset of 4 lets the vec4 variant run (when k allows), 3 forces the scalar one
                let pad = 3 + (si + resid as usize) % 2;
                let mut wb = vec![7.0f32; pad];
                wb.extend_from_slice(&w);
                let (wbuf, bbuf, b_off) = if f16 {
                    let bias: Vec<f32> = vec![7.0; pad].into_iter().chain(b.iter().copied()).collect();
                    (ctx.upload_f16(&wb).unwrap(), ctx.upload_f32(&bias).unwrap(), pad)
                } else {
                    wb.extend_from_slice(&b);
                    let buf = ctx.upload_f32(&wb).unwrap();
                    (buf.clone(), buf, pad + n * k)
                };
                let abuf = ctx.upload_f32(&a).unwrap();
                let rbuf = ctx.upload_f32(&res).unwrap();
                let out = ctx.buffer(m * n).unwrap();
                if resid == Resid::Accumulate {
                    ctx.write_f32(&out, 0, &res);
                } else {
                    ctx.poison(&out);
                }
                let p = GemmParams::linear(m, n, k, pad as u32, b_off as u32).act(act).resid(resid);
                let mut rec = Recorder::new();
                let tile = tiles[(si + act as usize) % tiles.len()];
                match tile {
                    Some(t) => rec.gemm_tiled(&abuf, &wbuf, &bbuf, &rbuf, &out, p, t),
                    None => rec.gemm(&abuf, &wbuf, &bbuf, &rbuf, &out, p),
                }
                run(ctx, &mut rec);
                let got = ctx.read_f32(&out, m * n).unwrap();
                let e = rel_err(&got, &want);
                assert!(
                    e <= tol::GPU_F32,
                    "gemm f16 {f16} {m}x{n}x{k} {act:?} {resid:?} tile {tile:?}: rel err {e}"
                );
            }
        }
    }
}
engines!(gemm: gpu_f32, gpu_f16);

fn gemm_row_maps_and_bias_tables(e: &Engine) {
    let ctx = e.ctx();
    let mut r = Rand::new(fresh_seed("gemm maps"));
    // the transformer's token GEMMs: rows*P data tokens in, sequence rows (P+1 per row) out
    let (rows, pn, p, w) = (3, 5, 4, 24);
    let l = pn + 1;
    let x = r.normals(rows * pn * p, 1.0);
    let wt = r.normals(w * p, 0.5);
    let table = r.normals(pn * w, 1.0);
    let mut wb = wt.clone();
    wb.extend_from_slice(&table);
    let wbuf = ctx.upload_f32(&wb).unwrap();
    let xb = ctx.upload_f32(&x).unwrap();
    let s = ctx.buffer(rows * l * w).unwrap();
    ctx.poison(&s);
    let pt = GemmParams { bias_rows: pn as u32, ..GemmParams::linear(rows * pn, w, p, 0, (w * p) as u32) }
        .map_out(pn, l, 1);
    let mut rec = Recorder::new();
    rec.gemm(&xb, &wbuf, &wbuf, &wbuf, &s, pt);
    run(ctx, &mut rec);
    let got = ctx.read_f32(&s, rows * l * w).unwrap();
    for rr in 0..rows {
        assert!(got[rr * l * w..(rr * l + 1) * w].iter().all(|v| v.is_nan()), "time-token row was written");
        for j in 0..pn {
            let i = rr * pn + j;
            let want =
                ops::linear(&x[i * p..(i + 1) * p], &wt, &table[j * w..(j + 1) * w], 1, w, p, Act::None);
            let e = rel_err(&got[(rr * l + 1 + j) * w..(rr * l + 2 + j) * w], &want);
            assert!(e <= tol::GPU_F32, "row {rr} token {j}: {e}");
        }
    }
    // and reading them back: A rows mapped the same way, no bias
    let out = ctx.buffer(rows * pn * 2).unwrap();
    ctx.poison(&out);
    let w2 = r.normals(2 * w, 0.3);
    let w2b = ctx.upload_f32(&w2).unwrap();
    let mut rec = Recorder::new();
    rec.gemm(&s, &w2b, &w2b, &w2b, &out, GemmParams::linear(rows * pn, 2, w, 0, 0).no_bias().map_a(pn, l, 1));
    run(ctx, &mut rec);
    let got2 = ctx.read_f32(&out, rows * pn * 2).unwrap();
    let mut src = Vec::new();
    for rr in 0..rows {
        src.extend_from_slice(&got[(rr * l + 1) * w..(rr * l + l) * w]);
    }
    let e = rel_err(&got2, &ops::linear(&src, &w2, &[0.0, 0.0], rows * pn, 2, w, Act::None));
    assert!(e <= tol::GPU_F32, "mapped A rows: {e}");
}
engines!(gemm_row_maps_and_bias_tables: gpu_f32);

fn layer_norm_matches_reference(e: &Engine) {
    let ctx = e.ctx();
    let mut r = Rand::new(fresh_seed("layer norm"));
    for (rows, w) in [(1, 1), (1, 2), (3, 7), (100, 64), (37, 160), (5, 1920), (70000, 3)] {
        let x: Vec<f32> = r.normals(rows * w, 2.0).iter().map(|v| v + 3.0).collect();
        let g = r.normals(w, 1.0);
        let s = r.normals(w, 1.0);
        let mut params = vec![0.5f32; 5];
        params.extend_from_slice(&g);
        let xb = ctx.upload_f32(&x).unwrap();
        let gb = ctx.upload_f32(&params).unwrap();
        let sb = ctx.upload_f32(&s).unwrap();
        let y = ctx.buffer(rows * w).unwrap();
        ctx.poison(&y);
        let mut rec = Recorder::new();
        rec.layer_norm(&xb, &gb, &sb, &y, LayerNormParams::new(rows, w, 5, 0));
        run(ctx, &mut rec);
        let got = ctx.read_f32(&y, rows * w).unwrap();
        let e = rel_err(&got, &ops::layer_norm(&x, &g, &s, rows, w));
        assert!(e <= tol::GPU_F32, "layer norm {rows}x{w}: rel err {e}");
    }
}
engines!(layer_norm_matches_reference: gpu_f32);

/// The attention kernel's parameters for self-attention over `seqs` sequences of `l` fused
/// `q|k|v` rows (the key mask shared by the sequences).
pub fn fused_attention(seqs: usize, l: usize, heads: usize, dh: usize, masked: bool) -> AttentionParams {
    dmc::gpu::ops::attention::self_attention(seqs, l, heads * dh, heads, masked)
}

/// The attention kernel's parameters for `nq` query rows against one scene of `m` `k|v` rows.
pub fn cross_attention(nq: usize, m: usize, heads: usize, dh: usize) -> AttentionParams {
    let w = heads * dh;
    AttentionParams {
        seqs: 1,
        lq: nq as u32,
        lk: m as u32,
        heads: heads as u32,
        dh: dh as u32,
        scale: 1.0 / (dh as f32).sqrt(),
        q_ld: w as u32,
        v_off: w as u32,
        kv_ld: 2 * w as u32,
        mask_mode: 1,
        out_ld: w as u32,
        ..Default::default()
    }
}

fn attention_matches_reference_with_masks(e: &Engine) {
    let ctx = e.ctx();
    let mut r = Rand::new(fresh_seed("attention"));
    // (seqs, lq, lk, heads, dh, masked) self-attention through a fused q|k|v buffer
    for (seqs, l, heads, dh, masked) in [
        (1, 1, 1, 2, false),
        (3, 21, 4, 32, false),
        (1, 100, 2, 64, true),
        (2, 5, 3, 1, true),
        (7, 17, 1, 16, false),
    ] {
        let w = heads * dh;
        let n = seqs * l;
        let qkv = r.normals(n * 3 * w, 1.0);
        let mut mask: Vec<bool> = (0..l).map(|_| r.below(3) != 0).collect();
        if masked && l == 5 {
            mask = vec![false; l]; // every key masked: zeros
        }
        // masked keys' k and v are garbage that must not leak
        let mut qkv_dev = qkv.clone();
        if masked {
            for i in 0..n {
                if !mask[i % l] {
                    qkv_dev[i * 3 * w + w..i * 3 * w + 3 * w].iter_mut().for_each(|x| *x = f32::NAN);
                }
            }
        }
        let qb = ctx.upload_f32(&qkv_dev).unwrap();
        let mb = ctx.upload_u32(&mask.iter().map(|&b| b as u32).collect::<Vec<_>>()).unwrap();
        let out = ctx.buffer(n * w).unwrap();
        ctx.poison(&out);
        let p = fused_attention(seqs, l, heads, dh, masked);
        let mut rec = Recorder::new();
        rec.attention(&qb, &qb, &mb, &out, p);
        run(ctx, &mut rec);
        let got = ctx.read_f32(&out, n * w).unwrap();
        if masked && mask.iter().all(|m| !m) {
            assert!(got.iter().all(|&x| x == 0.0), "all keys masked must give zeros");
        } else {
            // the CPU layer's mask is per sequence's key
            let keys: Vec<bool> = (0..n).map(|i| mask[i % l]).collect();
            let lay = AttnLayout::fused(w, heads);
            let want = ops::attention(lay, &qkv, None, (seqs, l, l), masked.then_some(&keys[..]));
            let e = rel_err(&got, &want);
            assert!(e <= tol::GPU_F32, "self-attention seqs {seqs} l {l} heads {heads} dh {dh}: {e}");
        }
    }
    // cross-attention: every query row against one shared scene of m keys (0, 1, 100 tokens)
    for (nq, m, heads, dh) in [(40, 1, 4, 8), (33, 100, 2, 32), (5, 0, 1, 4), (64, 7, 4, 16)] {
        let w = heads * dh;
        let q = r.normals(nq * w, 1.0);
        let kv = r.normals(m.max(1) * 2 * w, 1.0);
        let mask: Vec<bool> = (0..m).map(|j| j % 3 != 1 || m == 1).collect();
        let qb = ctx.upload_f32(&q).unwrap();
        let kb = ctx.upload_f32(&kv).unwrap();
        let mb = ctx.upload_u32(&mask.iter().map(|&b| b as u32).chain([0]).collect::<Vec<_>>()).unwrap();
        let out = ctx.buffer(nq * w).unwrap();
        ctx.poison(&out);
        let p = cross_attention(nq, m, heads, dh);
        let mut rec = Recorder::new();
        rec.attention(&qb, &kb, &mb, &out, p);
        run(ctx, &mut rec);
        let got = ctx.read_f32(&out, nq * w).unwrap();
        if m == 0 {
            assert!(got.iter().all(|&x| x == 0.0), "no keys must give zeros");
        } else {
            let want = ops::attention(AttnLayout::cross(w, heads), &q, Some(&kv), (1, nq, m), Some(&mask));
            let e = rel_err(&got, &want);
            assert!(e <= tol::GPU_F32, "cross-attention nq {nq} m {m}: {e}");
        }
    }
}
engines!(attention_matches_reference_with_masks: gpu_f32);
