//! Every GPU kernel against a CPU reference on fresh random inputs and awkward shapes, with
//! outputs poisoned (NaN) before each run so that unwritten elements fail. Where the CPU engine
//! has the op (GEMM + bias + activation, LayerNorm) the reference is that op in f64; tolerances
//! come from `dmc::testing::tol`.

mod gpu_common;

use std::sync::Arc;

use dmc::gpu::kernels::{
    AttentionParams, AttnBwdParams, BindCache, GemmParams, LayerNormParams, LnBwdParams, Recorder, Resid,
    ReverseParams, RowsParams,
};
use dmc::gpu::{Act, GpuContext};
use dmc::nn::layers::{gelu_inplace, silu_inplace, LayerNorm, Linear};
use dmc::process::{reverse_step, StepCoeffs};
use dmc::rng;
use gpu_common::{fresh_seed, gpu_or_skip, rel_err, Rand, GPU_F16, GPU_F32};

fn run(ctx: &Arc<GpuContext>, rec: &mut Recorder) {
    let mut cache = BindCache::default();
    rec.submit(ctx, &mut cache, None).expect("submit");
}

fn f64s(v: &[f32]) -> Vec<f64> {
    v.iter().map(|&x| x as f64).collect()
}

#[test]
fn philox_known_answers_and_normals_on_the_device() {
    let Some(ctx) = gpu_or_skip() else { return };
    let mut r = Rand::new(fresh_seed("philox"));
    // the three known answers of SPEC §1.8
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
    run(&ctx, &mut rec);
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
    assert!(worst <= 1e-6, "normals differ from rng::normals4 by {worst}");
}

#[test]
fn normal_map_matches_cpu_on_extreme_words() {
    let Some(ctx) = gpu_or_skip() else { return };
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
    run(&ctx, &mut rec);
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
    assert!(worst.0 <= 1e-6, "normal map off by {} on words {:08x?}", worst.0, blocks[worst.1]);
}

/// `act(A W^T + b)` by the CPU engine's own ops in f64 (`nn::layers::Linear` and its
/// activations), the reference every GPU GEMM is held to.
fn gemm_ref(a: &[f32], w: &[f32], b: &[f32], m: usize, n: usize, k: usize, act: Act) -> Vec<f64> {
    let lin = Linear::<f64> { weight: f64s(w), bias: f64s(b), inp: k, out: n };
    let mut out = vec![0.0; m * n];
    lin.forward(&f64s(&a[..m * k]), m, &mut out);
    match act {
        Act::None => {}
        Act::Silu => silu_inplace(&mut out),
        Act::Gelu => gelu_inplace(&mut out),
    }
    out
}

/// Every fused GEMM variant on awkward shapes against the f64 reference; with `f16` the weights
/// are uploaded as f16 (bias in its own f32 buffer, as the engine packs them).
fn gemm_suite(ctx: &Arc<GpuContext>, r: &mut Rand, f16: bool, tol: f64) {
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
                let mut want = gemm_ref(&round(&a), &round(&w), &b, m, n, k, act);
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
                assert!(e <= tol, "gemm f16 {f16} {m}x{n}x{k} {act:?} {resid:?} tile {tile:?}: rel err {e}");
            }
        }
    }
}

#[test]
fn gemm_matches_naive_reference_on_awkward_shapes() {
    let Some(ctx) = gpu_or_skip() else { return };
    let mut r = Rand::new(fresh_seed("gemm"));
    gemm_suite(&ctx, &mut r, false, GPU_F32);
}

#[test]
fn gemm_f16_matches_naive_reference_on_awkward_shapes() {
    let Some(ctx) = gpu_or_skip() else { return };
    if !gpu_common::has_f16(&ctx) {
        return;
    }
    let mut r = Rand::new(fresh_seed("gemm f16"));
    gemm_suite(&ctx, &mut r, true, GPU_F32);
}

#[test]
fn gemm_row_maps_and_bias_tables() {
    let Some(ctx) = gpu_or_skip() else { return };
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
    run(&ctx, &mut rec);
    let got = ctx.read_f32(&s, rows * l * w).unwrap();
    for rr in 0..rows {
        assert!(got[rr * l * w..(rr * l + 1) * w].iter().all(|v| v.is_nan()), "time-token row was written");
        for j in 0..pn {
            let i = rr * pn + j;
            let want = gemm_ref(&x[i * p..(i + 1) * p], &wt, &table[j * w..(j + 1) * w], 1, w, p, Act::None);
            let e = rel_err(&got[(rr * l + 1 + j) * w..(rr * l + 2 + j) * w], &want);
            assert!(e <= GPU_F32, "row {rr} token {j}: {e}");
        }
    }
    // and reading them back: A rows mapped the same way, no bias
    let out = ctx.buffer(rows * pn * 2).unwrap();
    ctx.poison(&out);
    let w2 = r.normals(2 * w, 0.3);
    let w2b = ctx.upload_f32(&w2).unwrap();
    let mut rec = Recorder::new();
    rec.gemm(&s, &w2b, &w2b, &w2b, &out, GemmParams::linear(rows * pn, 2, w, 0, 0).no_bias().map_a(pn, l, 1));
    run(&ctx, &mut rec);
    let got2 = ctx.read_f32(&out, rows * pn * 2).unwrap();
    let mut src = Vec::new();
    for rr in 0..rows {
        src.extend_from_slice(&got[(rr * l + 1) * w..(rr * l + l) * w]);
    }
    let e = rel_err(&got2, &gemm_ref(&src, &w2, &[0.0, 0.0], rows * pn, 2, w, Act::None));
    assert!(e <= GPU_F32, "mapped A rows: {e}");
}

/// LayerNorm by the CPU engine's own op in f64 (`nn::layers::LayerNorm`, eps 1e-5).
fn layer_norm_ref(x: &[f32], g: &[f32], s: &[f32], rows: usize, w: usize) -> Vec<f64> {
    let ln = LayerNorm::<f64> { weight: f64s(g), bias: f64s(s) };
    let mut out = vec![0.0; rows * w];
    ln.forward(&f64s(&x[..rows * w]), rows, &mut out);
    out
}

#[test]
fn layer_norm_matches_reference() {
    let Some(ctx) = gpu_or_skip() else { return };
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
        run(&ctx, &mut rec);
        let got = ctx.read_f32(&y, rows * w).unwrap();
        let e = rel_err(&got, &layer_norm_ref(&x, &g, &s, rows, w));
        assert!(e <= GPU_F32, "layer norm {rows}x{w}: rel err {e}");
    }
}

/// Naive attention: q `[seqs*lq, W]`, k/v `[kv_seqs*lk, W]` (kv_seqs = 1: shared), mask per key.
#[allow(clippy::too_many_arguments)]
fn attention_ref(
    q: &[f32],
    k: &[f32],
    v: &[f32],
    seqs: usize,
    lq: usize,
    lk: usize,
    heads: usize,
    w: usize,
    shared: bool,
    mask: Option<&[bool]>,
) -> Vec<f64> {
    let dh = w / heads;
    let scale = 1.0 / (dh as f64).sqrt();
    let mut out = vec![0.0; seqs * lq * w];
    for b in 0..seqs {
        let kb = if shared { 0 } else { b };
        for h in 0..heads {
            for i in 0..lq {
                let qi = &q[(b * lq + i) * w + h * dh..][..dh];
                let real: Vec<usize> = (0..lk).filter(|&j| mask.is_none_or(|m| m[j])).collect();
                if real.is_empty() {
                    continue;
                }
                let s: Vec<f64> = real
                    .iter()
                    .map(|&j| {
                        let kj = &k[(kb * lk + j) * w + h * dh..][..dh];
                        qi.iter().zip(kj).map(|(&a, &c)| a as f64 * c as f64).sum::<f64>() * scale
                    })
                    .collect();
                let mx = s.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
                let e: Vec<f64> = s.iter().map(|&x| (x - mx).exp()).collect();
                let tot: f64 = e.iter().sum();
                for (jj, &j) in real.iter().enumerate() {
                    for d in 0..dh {
                        out[(b * lq + i) * w + h * dh + d] +=
                            e[jj] / tot * v[(kb * lk + j) * w + h * dh + d] as f64;
                    }
                }
            }
        }
    }
    out
}

#[test]
fn attention_matches_reference_with_masks() {
    let Some(ctx) = gpu_or_skip() else { return };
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
        let split = |c: usize| -> Vec<f32> {
            (0..n).flat_map(|i| qkv[i * 3 * w + c * w..i * 3 * w + (c + 1) * w].to_vec()).collect()
        };
        let (q, k, v) = (split(0), split(1), split(2));
        // masked keys' k and v are garbage that must not leak
        let mut qkv_dev = qkv.clone();
        if masked {
            for i in 0..n {
                if !mask[i % l] {
                    qkv_dev[i * 3 * w + w..i * 3 * w + 3 * w].iter_mut().for_each(|x| *x = f32::NAN);
                }
            }
        }
        let want = attention_ref(&q, &k, &v, seqs, l, l, heads, w, false, masked.then_some(&mask[..]));
        let qb = ctx.upload_f32(&qkv_dev).unwrap();
        let mb = ctx.upload_u32(&mask.iter().map(|&b| b as u32).collect::<Vec<_>>()).unwrap();
        let out = ctx.buffer(n * w).unwrap();
        ctx.poison(&out);
        let p = AttentionParams {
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
            out_ld: w as u32,
            ..Default::default()
        };
        let mut rec = Recorder::new();
        rec.attention(&qb, &qb, &mb, &out, p);
        run(&ctx, &mut rec);
        let got = ctx.read_f32(&out, n * w).unwrap();
        if masked && mask.iter().all(|m| !m) {
            assert!(got.iter().all(|&x| x == 0.0), "all keys masked must give zeros");
        } else {
            let e = rel_err(&got, &want);
            assert!(e <= GPU_F32, "self-attention seqs {seqs} l {l} heads {heads} dh {dh}: {e}");
        }
    }
    // cross-attention: every query row against one shared scene of m keys (0, 1, 100 tokens)
    for (nq, m, heads, dh) in [(40, 1, 4, 8), (33, 100, 2, 32), (5, 0, 1, 4), (64, 7, 4, 16)] {
        let w = heads * dh;
        let q = r.normals(nq * w, 1.0);
        let kv = r.normals(m.max(1) * 2 * w, 1.0);
        let mask: Vec<bool> = (0..m).map(|j| j % 3 != 1 || m == 1).collect();
        let k: Vec<f32> = (0..m).flat_map(|j| kv[j * 2 * w..j * 2 * w + w].to_vec()).collect();
        let v: Vec<f32> = (0..m).flat_map(|j| kv[j * 2 * w + w..(j + 1) * 2 * w].to_vec()).collect();
        let want = attention_ref(&q, &k, &v, 1, nq, m, heads, w, true, Some(&mask));
        let qb = ctx.upload_f32(&q).unwrap();
        let kb = ctx.upload_f32(&kv).unwrap();
        let mb = ctx.upload_u32(&mask.iter().map(|&b| b as u32).chain([0]).collect::<Vec<_>>()).unwrap();
        let out = ctx.buffer(nq * w).unwrap();
        ctx.poison(&out);
        let p = AttentionParams {
            seqs: 1,
            lq: nq as u32,
            lk: m as u32,
            heads: heads as u32,
            dh: dh as u32,
            scale: 1.0 / (dh as f32).sqrt(),
            q_ld: w as u32,
            k_off: 0,
            v_off: w as u32,
            kv_ld: 2 * w as u32,
            kv_seq_rows: 0,
            mask_mode: 1,
            out_ld: w as u32,
            ..Default::default()
        };
        let mut rec = Recorder::new();
        rec.attention(&qb, &kb, &mb, &out, p);
        run(&ctx, &mut rec);
        let got = ctx.read_f32(&out, nq * w).unwrap();
        if m == 0 {
            assert!(got.iter().all(|&x| x == 0.0), "no keys must give zeros");
        } else {
            let e = rel_err(&got, &want);
            assert!(e <= GPU_F32, "cross-attention nq {nq} m {m}: {e}");
        }
    }
}

#[test]
fn rows_gathers_and_time_token() {
    let Some(ctx) = gpu_or_skip() else { return };
    let mut r = Rand::new(fresh_seed("rows"));
    let (rows, w, k, l) = (9, 13, 4, 3);
    let emb = r.normals((k + 1) * w, 1.0);
    let table = r.normals(2 * w, 1.0);
    let idx: Vec<u32> = (0..rows).map(|_| r.below(k as u32 + 1)).collect();
    let mut wb = vec![1.0f32; 2];
    wb.extend_from_slice(&emb);
    let eb = ctx.upload_f32(&wb).unwrap();
    let tb = ctx.upload_f32(&table).unwrap();
    let ib = ctx.upload_u32(&idx).unwrap();
    let out = ctx.buffer(rows * l * w).unwrap();
    ctx.poison(&out);
    let p = RowsParams {
        rows: rows as u32,
        width: w as u32,
        use_table: 1,
        t_off: w as u32,
        use_emb: 1,
        e_off: 2,
        out_stride: l as u32,
        ldo: w as u32,
        ..Default::default()
    };
    let mut rec = Recorder::new();
    rec.rows(&tb, &eb, &ib, &out, p);
    // then accumulate the gather alone into row 1 of each sequence (after setting it)
    rec.rows(&tb, &eb, &ib, &out, RowsParams { out_row_off: 1, use_emb: 0, ..p });
    rec.rows(&tb, &eb, &ib, &out, RowsParams { out_row_off: 1, use_table: 0, accumulate: 1, ..p });
    run(&ctx, &mut rec);
    let got = ctx.read_f32(&out, rows * l * w).unwrap();
    for rr in 0..rows {
        let e = &emb[idx[rr] as usize * w..(idx[rr] as usize + 1) * w];
        for c in 0..w {
            let want = table[w + c] + e[c];
            assert_eq!(got[(rr * l) * w + c], want);
            assert_eq!(got[(rr * l + 1) * w + c], table[w + c] + e[c]);
            assert!(got[(rr * l + 2) * w + c].is_nan(), "row 2 must stay unwritten");
        }
    }
}

#[test]
fn prior_draw_and_reverse_step_match_process_reverse_step() {
    let Some(ctx) = gpu_or_skip() else { return };
    let mut r = Rand::new(fresh_seed("reverse step"));
    let sched = dmc::schedule::Schedule::new(dmc::schedule::ScheduleKind::Linear, 1000).unwrap();
    let steps = [
        StepCoeffs::ddpm(&sched, 1000, 999),
        StepCoeffs::ddpm(&sched, 10, 1),
        StepCoeffs::ddpm(&sched, 1, 0),
        StepCoeffs::ddim(&sched, 500, 400, 0.0),
        StepCoeffs::ddim(&sched, 500, 400, 0.7),
    ];
    // each case also runs with the network output read as eps and as v (SPEC §1.4a): the
    // kernel converts it to xhat_0 before the clamp, as `chain::convert_rows` does on the CPU
    let preds = [None, Some(dmc::process::Prediction::Eps), Some(dmc::process::Prediction::V)];
    for ((dim, rows, n0, clip), pred) in [
        (1usize, 5usize, 0u64, None),
        (5, 33, (1u64 << 32) - 7, Some(1.5f32)),
        (160, 70, 123_456_789_012, None),
        (2, 1, 42, Some(0.3)),
    ]
    .into_iter()
    .flat_map(|c| preds.map(|p| (c, p)))
    {
        let conv: Option<Vec<dmc::process::ToX0>> = pred.and_then(|p| p.plan_to_x0(&sched, &steps));
        let k = 3;
        let seed = r.word() as u64 | (r.word() as u64) << 32;
        let means = r.normals(k * dim, 2.0);
        let sigmas = vec![1.0f32, 0.5, 2.5];
        let modes: Vec<u32> = (0..rows).map(|_| r.below(k as u32)).collect();
        let xhat = r.normals(rows * dim, 1.5);
        let mut prior = means.clone();
        prior.extend_from_slice(&sigmas);
        let coeffs = dmc::gpu::ops::reverse::coeff_table(&steps, conv.as_deref());
        let key = rng::seed_key(seed);
        // prior draw on CPU: x_T = mu + sigma z (stream 0)
        let mut x_cpu = vec![0f32; rows * dim];
        let mut z = vec![0f32; dim];
        for rr in 0..rows {
            let l = modes[rr] as usize;
            rng::fill_normals(key, rng::STREAM_PRIOR, n0 + rr as u64, &mut z);
            for j in 0..dim {
                x_cpu[rr * dim + j] = means[l * dim + j] + sigmas[l] * z[j];
            }
        }
        let xb = ctx.buffer(rows * dim).unwrap();
        ctx.poison(&xb);
        let xhb = ctx.upload_f32(&xhat).unwrap();
        let mb = ctx.upload_u32(&modes).unwrap();
        let pb = ctx.upload_f32(&prior).unwrap();
        let cb = ctx.upload_f32(&coeffs).unwrap();
        let mut rp = ReverseParams::new(rows, dim, seed, n0, k);
        if let Some(v) = clip {
            (rp.use_clip, rp.clip) = (1, v);
        }
        rp.convert = conv.is_some() as u32;
        let mut rec = Recorder::new();
        rec.prior_draw(&xb, &mb, &pb, rp);
        run(&ctx, &mut rec);
        let x0 = ctx.read_f32(&xb, rows * dim).unwrap();
        let e = rel_err(&x0, &f64s(&x_cpu));
        assert!(e <= 1e-5, "prior draw D {dim}: {e}");
        let mut x_gpu = x0;
        for (i, c) in steps.iter().enumerate() {
            // both sides start from the same x so each move is compared on its own
            ctx.write_f32(&xb, 0, &x_gpu);
            let mut next_cpu = vec![0f32; rows * dim];
            for (rr, &mode) in modes.iter().enumerate() {
                let l = mode as usize;
                if c.noise > 0.0 {
                    rng::fill_normals(key, i as u32 + 1, n0 + rr as u64, &mut z);
                }
                let row = rr * dim..(rr + 1) * dim;
                let mut xh: Vec<f32> = xhat[row.clone()].to_vec();
                if let Some(cv) = &conv {
                    cv[i].apply(&x_gpu[row.clone()], &means[l * dim..(l + 1) * dim], sigmas[l], &mut xh);
                }
                if let Some(v) = clip {
                    xh.iter_mut().for_each(|e| *e = e.clamp(-v, v));
                }
                reverse_step(
                    c,
                    &x_gpu[row.clone()],
                    &xh,
                    &[],
                    &means[l * dim..(l + 1) * dim],
                    sigmas[l],
                    &z,
                    &mut next_cpu[row],
                );
            }
            let mut rp_i = rp;
            rp_i.stream = i as u32 + 1;
            rp_i.step = i as u32;
            let mut rec = Recorder::new();
            rec.reverse_step(&xb, &xhb, &mb, &pb, &cb, &xb, rp_i);
            run(&ctx, &mut rec);
            x_gpu = ctx.read_f32(&xb, rows * dim).unwrap();
            let e = rel_err(&x_gpu, &f64s(&next_cpu));
            assert!(e <= 1e-5, "reverse step {i} (t {} -> {}) D {dim} {pred:?}: rel err {e}", c.t, c.s);
        }
    }
}

/// GEMM rate per tile and variant on a 256^3 product (`cargo test --test gpu_kernels
/// gemm_speed_probe -- --ignored --nocapture`).
#[test]
#[ignore = "timing probe"]
fn gemm_speed_probe() {
    let Some(ctx) = gpu_or_skip() else { return };
    let n: usize = std::env::var("DMC_PROBE_N").ok().and_then(|s| s.parse().ok()).unwrap_or(256);
    let a = ctx.upload_f32(&vec![0.5; n * n]).unwrap();
    let w32 = ctx.upload_f32(&vec![0.25; n * n + n]).unwrap();
    let has_f16 = ctx.features.contains(wgpu::Features::SHADER_F16);
    let w16 = if has_f16 { Some(ctx.upload_f16(&vec![0.25; n * n + n]).unwrap()) } else { None };
    let out = ctx.buffer(n * n).unwrap();
    for tile in [(8, 8, 16), (8, 8, 32), (8, 8, 8), (4, 4, 16), (16, 16, 8), (4, 16, 16), (16, 4, 16)] {
        for (w, name) in [(Some(&w32), "f32"), (w16.as_ref(), "f16")] {
            let Some(w) = w else { continue };
            for off in [0u32, 1] {
                let mut cache = BindCache::default();
                let mut go = |reps: usize| {
                    let mut rec = Recorder::new();
                    for _ in 0..reps {
                        let p = GemmParams { w_off: off, ..GemmParams::linear(n, n, n, 0, 0) };
                        rec.gemm_tiled(&a, w, &w32, &w32, &out, p, tile);
                    }
                    rec.submit(&ctx, &mut cache, None).unwrap();
                    ctx.read_f32(&out, 1).unwrap();
                };
                go(1);
                let t = std::time::Instant::now();
                go(4);
                let s = t.elapsed().as_secs_f64();
                eprintln!(
                    "tile {tile:?} {name} vec4 {}: {:.2} GFLOP/s",
                    off == 0,
                    4.0 * 2.0 * (n * n * n) as f64 / s / 1e9
                );
            }
        }
    }
}

// ---- the vector-Jacobian product (backward kernels) against the CPU engine's Denoiser::vjp ----

use dmc::backend::{Chunk, SceneRef};
use dmc::gpu::{GpuBackend, Precision};
use dmc::nn::{ArchConfig, Denoiser, Extra, MlpConfig, TransformerConfig};

fn mlp(dim: usize, cond_dim: Option<usize>, labels: Option<usize>) -> ArchConfig {
    ArchConfig::Mlp(MlpConfig { dim, hidden: 24, blocks: 2, ratio: 2, time_dim: 8, cond_dim, labels })
}

fn tf(tokens: usize, p: usize, heads: usize, ctx_dim: Option<usize>, labels: Option<usize>) -> ArchConfig {
    ArchConfig::Transformer(TransformerConfig {
        dim: tokens * p,
        tokens,
        width: 8 * heads.max(2),
        heads,
        layers: 2,
        ratio: 2,
        time_dim: 8,
        ctx_dim,
        ctx_layers: if ctx_dim.is_some() { 1 } else { 0 },
        labels,
    })
}

/// One VJP case: GPU `forward_tape` + `vjp_tape` against `Denoiser::<f32>::vjp` (f64-free: the
/// CPU reference is f32 too, so the criterion is the forward parity tests' norm-relative one).
#[allow(clippy::too_many_arguments)]
fn vjp_case(
    ctx: &Arc<GpuContext>,
    r: &mut Rand,
    arch: &ArchConfig,
    rows: usize,
    t: usize,
    mask: &[bool],
    cpu: &Denoiser<f32>,
    gpu: &mut GpuBackend,
) {
    let _ = ctx;
    let d = arch.dim();
    let c = arch.ctx_dim().unwrap_or(0);
    let m = mask.len();
    let mut feats = r.normals(m * c, 1.0);
    for j in (0..m).filter(|&j| !mask[j]) {
        feats[j * c..(j + 1) * c].iter_mut().for_each(|v| *v = f32::NAN); // must not matter
    }
    let labels: Vec<u32> = (0..rows).map(|_| r.below(arch.labels().unwrap_or(0) as u32 + 1)).collect();
    let cond = r.normals(rows * arch.cond_dim().unwrap_or(0), 1.0);
    let modes = vec![0u32; rows];
    let x = r.normals(rows * d, 1.0);
    let g = r.normals(rows * d, 1.0);
    let chunk = Chunk {
        first_index: 0,
        modes: &modes,
        labels: arch.labels().map(|_| &labels[..]),
        cond: arch.cond_dim().map(|_| &cond[..]),
        context: arch.ctx_dim().map(|_| SceneRef { tokens: m, features: &feats, mask }),
    };
    let scene = arch.ctx_dim().map(|_| cpu.encode_context(&feats, mask, m).unwrap());
    let extra = Extra { cond: chunk.cond, labels: chunk.labels, ctx: scene.as_ref() };
    let want = cpu.vjp(&x, rows, &cpu.step_table(t), &extra, &g);
    let xhat = gpu.forward_tape(&x, t, &chunk).unwrap();
    assert_eq!(xhat, gpu.denoise(&x, t, &chunk).unwrap(), "the recorded forward differs from denoise");
    // denoise discarded the record
    assert!(gpu.vjp_tape(&g).is_err(), "a record survived another evaluation");
    gpu.forward_tape(&x, t, &chunk).unwrap();
    let got = gpu.vjp_tape(&g).unwrap();
    let e = rel_err(&got, &f64s(&want));
    eprintln!("vjp rows {rows} t {t} m {}: rel err {e:.2e}", mask.len());
    assert!(e <= GPU_F32, "vjp {arch:?} rows {rows} t {t} mask {mask:?}: rel err {e}");
    // a second cotangent on the same record
    let g2: Vec<f32> = g.iter().map(|v| -2.0 * v).collect();
    let got2 = gpu.vjp_tape(&g2).unwrap();
    let e2 = rel_err(&got2, &want.iter().map(|&v| -2.0 * v as f64).collect::<Vec<_>>());
    assert!(e2 <= GPU_F32, "second cotangent: rel err {e2}");
}

#[test]
fn vjp_matches_cpu_denoiser_vjp_mlp() {
    let Some(ctx) = gpu_or_skip() else { return };
    let mut r = Rand::new(fresh_seed("vjp mlp"));
    for arch in [mlp(3, None, None), mlp(13, Some(5), Some(4)), mlp(13, None, Some(3)), mlp(1, Some(2), None)]
    {
        let w = gpu_common::random_weights(&arch, r.word() as u64);
        let cpu = Denoiser::<f32>::new(&arch, &w).unwrap();
        let mut gpu = GpuBackend::new(ctx.clone(), &arch, &w, Precision::F32).unwrap();
        for (rows, t) in [(1, 1), (7, 500), (130, 1000)] {
            vjp_case(&ctx, &mut r, &arch, rows, t, &[], &cpu, &mut gpu);
        }
    }
}

#[test]
fn vjp_matches_cpu_denoiser_vjp_transformer() {
    let Some(ctx) = gpu_or_skip() else { return };
    let mut r = Rand::new(fresh_seed("vjp transformer"));
    let some_masked = [true, false, true, true, false, true, true];
    let cases: Vec<(ArchConfig, Vec<bool>)> = vec![
        (tf(3, 2, 1, None, None), vec![]),
        (tf(5, 3, 3, None, Some(4)), vec![]),
        (tf(3, 2, 3, Some(4), Some(2)), some_masked.to_vec()),
        (tf(3, 2, 1, Some(4), None), vec![false; 4]), // a fully masked scene
        (tf(6, 1, 3, Some(3), None), vec![true]),
    ];
    for (arch, mask) in cases {
        let w = gpu_common::random_weights(&arch, r.word() as u64);
        let cpu = Denoiser::<f32>::new(&arch, &w).unwrap();
        let mut gpu = GpuBackend::new(ctx.clone(), &arch, &w, Precision::F32).unwrap();
        for (rows, t) in [(1, 1000), (7, 1), (130, 321)] {
            vjp_case(&ctx, &mut r, &arch, rows, t, &mask, &cpu, &mut gpu);
        }
    }
}

#[test]
fn vjp_splits_rows_and_checks_inputs() {
    let Some(ctx) = gpu_or_skip() else { return };
    let mut r = Rand::new(fresh_seed("vjp split"));
    let arch = tf(3, 2, 3, Some(4), Some(2));
    let w = gpu_common::random_weights(&arch, 9);
    let cpu = Denoiser::<f32>::new(&arch, &w).unwrap();
    let mut gpu = GpuBackend::new(ctx.clone(), &arch, &w, Precision::F32).unwrap();
    let (rows, d, m) = (20, arch.dim(), 5);
    let mask = [true, true, false, true, true];
    let feats = r.normals(m * 4, 1.0);
    let labels: Vec<u32> = (0..rows as u32).map(|i| i % 3).collect();
    let modes = vec![0u32; rows];
    let x = r.normals(rows * d, 1.0);
    let g = r.normals(rows * d, 1.0);
    let chunk = Chunk {
        first_index: 0,
        modes: &modes,
        labels: Some(&labels),
        cond: None,
        context: Some(SceneRef { tokens: m, features: &feats, mask: &mask }),
    };
    let (xhat, whole) = gpu.vjp(&x, 200, &chunk, &g).unwrap();
    gpu.set_max_rows(6);
    assert_eq!(gpu.max_vjp_rows(), 6);
    let (xhat6, parts) = gpu.vjp(&x, 200, &chunk, &g).unwrap();
    assert_eq!(whole, parts, "rows split in sixes differ");
    assert_eq!(xhat, xhat6);
    let scene = cpu.encode_context(&feats, &mask, m).unwrap();
    let extra = Extra { cond: None, labels: Some(&labels), ctx: Some(&scene) };
    let e = rel_err(&whole, &f64s(&cpu.vjp(&x, rows, &cpu.step_table(200), &extra, &g)));
    assert!(e <= GPU_F32, "split vjp: rel err {e}");
    // wrong sizes are errors, not panics
    assert!(gpu.vjp(&x[1..], 200, &chunk, &g).is_err());
    assert!(gpu.forward_tape(&x, 200, &chunk).is_err(), "20 rows > max_vjp_rows 6");
    let small = Chunk { modes: &modes[..6], labels: Some(&labels[..6]), ..chunk };
    gpu.forward_tape(&x[..6 * d], 200, &small).unwrap();
    assert!(gpu.vjp_tape(&g).is_err(), "cotangent of 20 rows for a record of 6");
}

/// The backward kernels on their own: transposed GEMM with the activation derivative, the
/// LayerNorm input gradient and attention backward against finite-difference-free references.
#[test]
fn backward_kernels_match_references() {
    let Some(ctx) = gpu_or_skip() else { return };
    let mut r = Rand::new(fresh_seed("backward kernels"));
    // dX = (dY W) * act'(z), W [n_out, k_in] read transposed, accumulating or not
    for &(m, nout, kin) in &[(1usize, 1usize, 1usize), (7, 13, 3), (130, 48, 24), (65, 3, 67)] {
        for act in [Act::None, Act::Silu, Act::Gelu] {
            for acc in [false, true] {
                let dy = r.normals(m * nout, 1.0);
                let w = r.normals(nout * kin, 0.5);
                let z = r.normals(m * kin, 2.0);
                let prev = r.normals(m * kin, 1.0);
                let mut want = vec![0.0f64; m * kin];
                // the scale of dY W: near a root of the activation's derivative (GELU's at
                // z = -0.75) the product cancels, and a tensor of one element would be held to
                // a relative error of its own rounding residue (0.066 at seed
                // 1797590493172228209), so errors are measured against this scale at least
                let mut scale = 0.0f64;
                for i in 0..m {
                    for c in 0..kin {
                        let mut s = 0.0f64;
                        for j in 0..nout {
                            s += dy[i * nout + j] as f64 * w[j * kin + c] as f64;
                        }
                        scale = scale.max(s.abs());
                        let zz = z[i * kin + c] as f64;
                        let sg = 1.0 / (1.0 + (-zz).exp());
                        let k0 = (2.0 / std::f64::consts::PI).sqrt();
                        let u = k0 * (zz + 0.044715 * zz.powi(3));
                        let der = match act {
                            Act::None => 1.0,
                            Act::Silu => sg * (1.0 + zz * (1.0 - sg)),
                            Act::Gelu => {
                                0.5 * (1.0 + u.tanh())
                                    + 0.5
                                        * zz
                                        * (1.0 - u.tanh().powi(2))
                                        * k0
                                        * (1.0 + 3.0 * 0.044715 * zz * zz)
                            }
                        };
                        want[i * kin + c] = s * der + if acc { prev[i * kin + c] as f64 } else { 0.0 };
                    }
                }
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
                run(&ctx, &mut rec);
                let e = dmc::testing::rel_err_floor(&ctx.read_f32(&out, m * kin).unwrap(), &want, scale);
                assert!(e <= GPU_F32, "gemm_t {m}x{kin}x{nout} {act:?} acc {acc}: rel err {e}");
            }
        }
    }
    // LayerNorm input gradient
    for (rows, w) in [(1, 1), (3, 7), (130, 24), (5, 200)] {
        let x: Vec<f32> = r.normals(rows * w, 2.0).iter().map(|v| v + 1.0).collect();
        let g = r.normals(w, 1.0);
        let dy = r.normals(rows * w, 1.0);
        let mut want = vec![0.0f64; rows * w];
        for i in 0..rows {
            let row = &x[i * w..(i + 1) * w];
            let mean = row.iter().map(|&v| v as f64).sum::<f64>() / w as f64;
            let var = row.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>() / w as f64;
            let rstd = 1.0 / (var + 1e-5).sqrt();
            let xh: Vec<f64> = row.iter().map(|&v| (v as f64 - mean) * rstd).collect();
            let gg: Vec<f64> = (0..w).map(|c| dy[i * w + c] as f64 * g[c] as f64).collect();
            let mg = gg.iter().sum::<f64>() / w as f64;
            let mgx = gg.iter().zip(&xh).map(|(a, b)| a * b).sum::<f64>() / w as f64;
            for c in 0..w {
                want[i * w + c] = rstd * (gg[c] - mg - xh[c] * mgx);
            }
        }
        let (xb, gb, dyb) =
            (ctx.upload_f32(&x).unwrap(), ctx.upload_f32(&g).unwrap(), ctx.upload_f32(&dy).unwrap());
        let out = ctx.buffer(rows * w).unwrap();
        ctx.poison(&out);
        let mut rec = Recorder::new();
        rec.layer_norm_bwd(&xb, &gb, &dyb, &out, LnBwdParams::new(rows, w, 0, false));
        run(&ctx, &mut rec);
        let got = ctx.read_f32(&out, rows * w).unwrap();
        // a width-1 row has no input gradient (xh = 0): compare absolutely there
        let e = if w == 1 {
            got.iter().map(|v| v.abs() as f64).fold(0.0, f64::max)
        } else {
            rel_err(&got, &want)
        };
        assert!(e <= GPU_F32, "layer norm backward {rows}x{w}: {e}");
    }
}

/// Naive attention backward in f64: `(dq, dk, dv)` for q `[seqs*lq, W]`, k/v `[kv_seqs*lk, W]`
/// (shared keys when `shared`), output gradient `da [seqs*lq, W]`, key mask.
#[allow(clippy::too_many_arguments)]
fn attention_bwd_ref(
    q: &[f32],
    k: &[f32],
    v: &[f32],
    da: &[f32],
    seqs: usize,
    lq: usize,
    lk: usize,
    heads: usize,
    w: usize,
    shared: bool,
    mask: Option<&[bool]>,
) -> (Vec<f64>, Vec<f64>, Vec<f64>) {
    let dh = w / heads;
    let scale = 1.0 / (dh as f64).sqrt();
    let kseqs = if shared { 1 } else { seqs };
    let (mut dq, mut dk, mut dv) =
        (vec![0.0; seqs * lq * w], vec![0.0; kseqs * lk * w], vec![0.0; kseqs * lk * w]);
    for b in 0..seqs {
        let kb = if shared { 0 } else { b };
        for h in 0..heads {
            for i in 0..lq {
                let qi = (b * lq + i) * w + h * dh;
                let real: Vec<usize> = (0..lk).filter(|&j| mask.is_none_or(|m| m[j])).collect();
                if real.is_empty() {
                    continue;
                }
                let kj = |j: usize| (kb * lk + j) * w + h * dh;
                let s: Vec<f64> = real
                    .iter()
                    .map(|&j| (0..dh).map(|d| q[qi + d] as f64 * k[kj(j) + d] as f64).sum::<f64>() * scale)
                    .collect();
                let mx = s.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
                let e: Vec<f64> = s.iter().map(|&x| (x - mx).exp()).collect();
                let tot: f64 = e.iter().sum();
                let pr: Vec<f64> = e.iter().map(|x| x / tot).collect();
                let dp: Vec<f64> = real
                    .iter()
                    .map(|&j| (0..dh).map(|d| da[qi + d] as f64 * v[kj(j) + d] as f64).sum::<f64>())
                    .collect();
                let dsum: f64 = pr.iter().zip(&dp).map(|(a, b)| a * b).sum();
                for (jj, &j) in real.iter().enumerate() {
                    let ds = pr[jj] * (dp[jj] - dsum) * scale;
                    for d in 0..dh {
                        dq[qi + d] += ds * k[kj(j) + d] as f64;
                        dk[kj(j) + d] += ds * q[qi + d] as f64;
                        dv[kj(j) + d] += pr[jj] * da[qi + d] as f64;
                    }
                }
            }
        }
    }
    (dq, dk, dv)
}

#[test]
fn attention_backward_matches_reference_with_masks() {
    let Some(ctx) = gpu_or_skip() else { return };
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
        let split = |c: usize| -> Vec<f32> {
            (0..n).flat_map(|i| qkv[i * 3 * w + c * w..i * 3 * w + (c + 1) * w].to_vec()).collect()
        };
        let (q, k, v) = (split(0), split(1), split(2));
        let (dq, dk, dv) =
            attention_bwd_ref(&q, &k, &v, &da, seqs, l, l, heads, w, false, masked.then_some(&mask));
        let mut want = vec![0.0f64; n * 3 * w];
        for i in 0..n {
            for c in 0..w {
                want[i * 3 * w + c] = dq[i * w + c];
                want[i * 3 * w + w + c] = dk[i * w + c];
                want[i * 3 * w + 2 * w + c] = dv[i * w + c];
            }
        }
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
        let fwd = AttentionParams {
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
            out_ld: w as u32,
            ..Default::default()
        };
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
        run(&ctx, &mut rec);
        let got = ctx.read_f32(&grad, n * 3 * w).unwrap();
        if masked && mask.iter().all(|m| !m) {
            assert!(got.iter().all(|&x| x == 0.0), "all keys masked: no gradient");
        } else {
            let e = rel_err(&got, &want);
            assert!(e <= GPU_F32, "self-attention backward seqs {seqs} l {l} heads {heads} dh {dh}: {e}");
        }
    }
    // cross-attention against one shared scene: dq only
    for (nq, m, heads, dh) in [(40, 1, 4, 8), (33, 9, 3, 7), (5, 0, 1, 4), (130, 6, 1, 64)] {
        let w = heads * dh;
        let q = r.normals(nq * w, 1.0);
        let da = r.normals(nq * w, 1.0);
        let mut kv = r.normals(m.max(1) * 2 * w, 1.0);
        let mask: Vec<bool> = (0..m).map(|j| j % 3 != 1 || m == 1).collect();
        let k: Vec<f32> = (0..m).flat_map(|j| kv[j * 2 * w..j * 2 * w + w].to_vec()).collect();
        let v: Vec<f32> = (0..m).flat_map(|j| kv[j * 2 * w + w..(j + 1) * 2 * w].to_vec()).collect();
        let (want, _, _) = attention_bwd_ref(&q, &k, &v, &da, 1, nq, m, heads, w, true, Some(&mask));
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
        let fwd = AttentionParams {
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
        };
        let bp = AttnBwdParams { do_ld: w as u32, dq_ld: w as u32, ..AttnBwdParams::from_forward(&fwd) };
        let mut rec = Recorder::new();
        rec.attention_bwd(&qb, &kb, &mb, &dab, &grad, &stats, bp, false);
        run(&ctx, &mut rec);
        let got = ctx.read_f32(&grad, nq * w).unwrap();
        if m == 0 {
            assert!(got.iter().all(|&x| x == 0.0), "no keys: no gradient");
        } else {
            let e = rel_err(&got, &want);
            assert!(e <= GPU_F32, "cross-attention backward nq {nq} m {m} heads {heads} dh {dh}: {e}");
        }
    }
}

#[test]
fn elementwise_kernels() {
    let Some(ctx) = gpu_or_skip() else { return };
    let mut r = Rand::new(fresh_seed("elementwise"));
    let n = 1000;
    let x = r.normals(n + 5, 3.0);
    let xb = ctx.upload_f32(&x).unwrap();
    let y = ctx.buffer(3 * n).unwrap();
    ctx.poison(&y);
    let mut rec = Recorder::new();
    rec.act_fwd(&xb, 5, &y, 0, n, Act::Silu);
    rec.act_fwd(&xb, 5, &y, n, n, Act::Gelu);
    rec.fill(&xb, &y, 2 * n, n, 0.25);
    run(&ctx, &mut rec);
    let got = ctx.read_f32(&y, 3 * n).unwrap();
    let silu: Vec<f64> = x[5..].iter().map(|&v| v as f64 / (1.0 + (-v as f64).exp())).collect();
    let gelu: Vec<f64> = x[5..]
        .iter()
        .map(|&v| {
            let s = v as f64;
            0.5 * s * (1.0 + ((2.0 / std::f64::consts::PI).sqrt() * (s + 0.044715 * s * s * s)).tanh())
        })
        .collect();
    assert!(rel_err(&got[..n], &silu) <= GPU_F32);
    assert!(rel_err(&got[n..2 * n], &gelu) <= GPU_F32);
    assert!(got[2 * n..].iter().all(|&v| v == 0.25));
    // the guidance mix in place, then copy_within and add_scaled
    for lambda in [0.0f32, 1.0, 2.5, -0.5] {
        let c = r.normals(n, 1.0);
        let u = r.normals(n, 1.0);
        let buf = ctx.upload_f32(&[c.clone(), u.clone()].concat()).unwrap();
        let mut rec = Recorder::new();
        rec.mix(&xb, &buf, 0, n, n, lambda);
        run(&ctx, &mut rec);
        let got = ctx.read_f32(&buf, n).unwrap();
        if lambda == 0.0 {
            assert_eq!(got, u, "lambda 0 is the null-label pass exactly");
        } else if lambda == 1.0 {
            assert_eq!(got, c, "lambda 1 is the conditional pass exactly");
        } else {
            let want: Vec<f64> = c
                .iter()
                .zip(&u)
                .map(|(&c, &u)| (1.0 - lambda as f64) * u as f64 + lambda as f64 * c as f64)
                .collect();
            assert!(rel_err(&got, &want) <= GPU_F32, "mix lambda {lambda}");
        }
        let mut rec = Recorder::new();
        rec.copy_within(&xb, &buf, 0, n, n);
        rec.add_scaled(&xb, 5, &buf, 0, n, -2.0);
        run(&ctx, &mut rec);
        let all = ctx.read_f32(&buf, 2 * n).unwrap();
        assert_eq!(&all[n..], &got[..], "copy_within");
        let want: Vec<f64> = got.iter().zip(&x[5..]).map(|(&g, &v)| g as f64 - 2.0 * v as f64).collect();
        assert!(rel_err(&all[..n], &want) <= GPU_F32, "add_scaled");
    }
    // inpainting pins: coordinates [3, 0, 10] of rows of 11 (the last coordinate of a row, and
    // rows past 64 invocations), the rest untouched
    let (rows, d, cols) = (70, 11, [3usize, 0, 10]);
    let vals = r.normals(rows * cols.len(), 1.0);
    let table: Vec<f32> = cols.iter().map(|&j| j as f32).chain(vals.iter().copied()).collect();
    let tb = ctx.upload_f32(&table).unwrap();
    let before = r.normals(rows * d, 1.0);
    let xs = ctx.upload_f32(&before).unwrap();
    let mut rec = Recorder::new();
    rec.pin(&tb, &xs, rows, cols.len(), d);
    run(&ctx, &mut rec);
    let got = ctx.read_f32(&xs, rows * d).unwrap();
    for row in 0..rows {
        for j in 0..d {
            let want = match cols.iter().position(|&c| c == j) {
                Some(q) => vals[row * cols.len() + q],
                None => before[row * d + j],
            };
            assert_eq!(got[row * d + j].to_bits(), want.to_bits(), "pin row {row} x[{j}]");
        }
    }
}

#[test]
fn vjp_f16_matches_cpu_within_f16_tolerance() {
    let Some(ctx) = gpu_or_skip() else { return };
    if !gpu_common::has_f16(&ctx) {
        return;
    }
    let mut r = Rand::new(fresh_seed("vjp f16"));
    for (arch, m) in [(mlp(13, Some(5), Some(4)), 0usize), (tf(3, 2, 3, Some(4), Some(2)), 5)] {
        let w = gpu_common::random_weights(&arch, r.word() as u64);
        let cpu = Denoiser::<f32>::new(&arch, &w).unwrap();
        let mut gpu = GpuBackend::new(ctx.clone(), &arch, &w, Precision::F16).unwrap();
        let (rows, d) = (37, arch.dim());
        let mask: Vec<bool> = (0..m).map(|j| j != 2).collect();
        let feats = r.normals(m * arch.ctx_dim().unwrap_or(0), 1.0);
        let labels: Vec<u32> = (0..rows).map(|_| r.below(arch.labels().unwrap() as u32 + 1)).collect();
        let cond = r.normals(rows * arch.cond_dim().unwrap_or(0), 1.0);
        let modes = vec![0u32; rows];
        let x = r.normals(rows * d, 1.0);
        let g = r.normals(rows * d, 1.0);
        let chunk = Chunk {
            first_index: 0,
            modes: &modes,
            labels: Some(&labels),
            cond: arch.cond_dim().map(|_| &cond[..]),
            context: arch.ctx_dim().map(|_| SceneRef { tokens: m, features: &feats, mask: &mask }),
        };
        let scene = arch.ctx_dim().map(|_| cpu.encode_context(&feats, &mask, m).unwrap());
        let extra = Extra { cond: chunk.cond, labels: chunk.labels, ctx: scene.as_ref() };
        let want = cpu.vjp(&x, rows, &cpu.step_table(400), &extra, &g);
        let (_, got) = gpu.vjp(&x, 400, &chunk, &g).unwrap();
        let e = rel_err(&got, &f64s(&want));
        eprintln!("f16 vjp {arch:?}: rel err {e:.2e}");
        assert!(e <= GPU_F16, "f16 vjp {arch:?}: rel err {e}");
    }
}

/// Wall time of one forward (`denoise`) against `forward_tape` + `vjp_tape` on the drive-like
/// transformer and the toy mlp (`cargo test --test gpu_kernels vjp_speed_probe -- --ignored
/// --nocapture`).
#[test]
#[ignore = "timing probe"]
fn vjp_speed_probe() {
    let Some(ctx) = gpu_or_skip() else { return };
    let toy = ArchConfig::Mlp(MlpConfig {
        dim: 2,
        hidden: 128,
        blocks: 3,
        ratio: 2,
        time_dim: 64,
        cond_dim: None,
        labels: Some(4),
    });
    let drive = ArchConfig::Transformer(TransformerConfig {
        dim: 160,
        tokens: 20,
        width: 128,
        heads: 4,
        layers: 4,
        ratio: 4,
        time_dim: 64,
        ctx_dim: Some(8),
        ctx_layers: 2,
        labels: Some(9),
    });
    let mut r = Rand::new(1);
    for (name, arch, rows, m) in [("toy mlp", &toy, 256usize, 0usize), ("drive transformer", &drive, 64, 32)]
    {
        let w = gpu_common::random_weights(arch, 2);
        let mut gpu = GpuBackend::new(ctx.clone(), arch, &w, Precision::F32).unwrap();
        let d = arch.dim();
        let mask: Vec<bool> = (0..m).map(|j| j % 7 != 3).collect();
        let feats = r.normals(m * arch.ctx_dim().unwrap_or(0), 1.0);
        let labels = vec![1u32; rows];
        let modes = vec![0u32; rows];
        let chunk = Chunk {
            first_index: 0,
            modes: &modes,
            labels: Some(&labels),
            cond: None,
            context: arch.ctx_dim().map(|_| SceneRef { tokens: m, features: &feats, mask: &mask }),
        };
        let x = r.normals(rows * d, 1.0);
        let g = r.normals(rows * d, 1.0);
        let best = |f: &mut dyn FnMut()| {
            f();
            (0..3)
                .map(|_| {
                    let t = std::time::Instant::now();
                    f();
                    t.elapsed().as_secs_f64()
                })
                .fold(f64::INFINITY, f64::min)
        };
        let fwd = best(&mut || {
            gpu.denoise(&x, 500, &chunk).unwrap();
        });
        let tape = best(&mut || {
            gpu.forward_tape(&x, 500, &chunk).unwrap();
        });
        let bwd = best(&mut || {
            gpu.vjp_tape(&g).unwrap();
        });
        eprintln!(
            "{name}, {rows} rows on {}: denoise {:.1} ms, forward_tape {:.1} ms, vjp_tape {:.1} ms",
            ctx.adapter.name,
            fwd * 1e3,
            tape * 1e3,
            bwd * 1e3
        );
    }
}
