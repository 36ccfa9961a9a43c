//! Per-adapter tuning changes speed, never results: every GEMM tile and every attention query
//! block of the measured set (`dmc::gpu::tune`) against the CPU engine's op within the f32
//! tolerance and against the fixed default bit for bit, on awkward shapes, and whole network
//! evaluations (heads wider than 64 among them) under every tile choice.

use dmc::backend::{Chunk, SceneRef};
use dmc::gpu::ops::GemmParams;
use dmc::gpu::recorder::Recorder;
use dmc::gpu::tiles::{self, Tiles, GEMM_CANDIDATES, GEMM_CLASSES, HEAD_CLASSES};
use dmc::gpu::{Act, GpuBackend, Precision};
use dmc::nn::{ArchConfig, Denoiser, Extra, MlpConfig, TransformerConfig};
use dmc::testing::ops::{self, AttnLayout};
use dmc::testing::tol;

use crate::parity::engine::*;
use crate::parity::ops::{fused_attention, run};

/// The candidates the adapter can run.
fn gemm_tiles(e: &Engine) -> Vec<(u32, u32, u32)> {
    GEMM_CANDIDATES.into_iter().filter(|&t| tiles::gemm_fits(&e.ctx().limits, t)).collect()
}

fn every_gemm_tile_agrees(e: &Engine) {
    let ctx = e.ctx();
    let f16 = e.is_f16();
    let mut r = Rand::new(fresh_seed("gemm tiles"));
    for (m, n, k) in [(1, 1, 1), (7, 33, 5), (130, 131, 36), (3, 260, 9)] {
        let a = r.normals(m * k, 1.0);
        let w = r.normals(n * k, 1.0 / (k as f32).sqrt());
        let b = r.normals(n, 0.5);
        let round = |v: &[f32]| -> Vec<f32> {
            if f16 {
                v.iter().map(|&x| half::f16::from_f32(x).to_f32()).collect()
            } else {
                v.to_vec()
            }
        };
        let want = ops::linear(&round(&a), &round(&w), &b, m, n, k, Act::Silu);
        let abuf = ctx.upload_f32(&a).unwrap();
        let wbuf = if f16 { ctx.upload_f16(&w) } else { ctx.upload_f32(&w) }.unwrap();
        let bbuf = ctx.upload_f32(&b).unwrap();
        let out = ctx.buffer(m * n).unwrap();
        let p = GemmParams::linear(m, n, k, 0, 0).act(Act::Silu);
        let mut first: Option<Vec<f32>> = None;
        for cand in gemm_tiles(e) {
            // as the engine takes it: the class's tile narrowed to the shape
            let tiles = Tiles { gemm: [cand; GEMM_CLASSES], ..Tiles::default() };
            for tile in [cand, tiles.gemm_tile(m, n, k)] {
                ctx.poison(&out);
                let mut rec = Recorder::new();
                rec.gemm_tiled(&abuf, &wbuf, &bbuf, &bbuf, &out, p, tile);
                run(ctx, &mut rec);
                let got = ctx.read_f32(&out, m * n).unwrap();
                let err = rel_err(&got, &want);
                assert!(err <= tol::GPU_F32, "gemm f16 {f16} {m}x{n}x{k} tile {tile:?}: rel err {err}");
                match &first {
                    None => first = Some(got),
                    Some(f) => assert!(f == &got, "gemm {m}x{n}x{k}: tile {tile:?} changed the bits"),
                }
            }
        }
    }
}
engines!(every_gemm_tile_agrees: gpu_f32, gpu_f16);

fn every_attention_tile_agrees(e: &Engine) {
    let ctx = e.ctx();
    let mut r = Rand::new(fresh_seed("attention tiles"));
    for (seqs, l, heads, dh) in
        [(3, 21, 2, 24), (2, 9, 1, 64), (2, 40, 2, 96), (1, 7, 1, 128), (2, 5, 1, 200), (1, 3, 2, 256)]
    {
        let w = heads * dh;
        let nrow = seqs * l;
        let qkv = r.normals(nrow * 3 * w, 1.0);
        let mask: Vec<bool> = (0..l).map(|j| j % 4 != 3).collect();
        let keys: Vec<bool> = (0..nrow).map(|i| mask[i % l]).collect();
        let want = ops::attention(AttnLayout::fused(w, heads), &qkv, None, (seqs, l, l), Some(&keys));
        let qb = ctx.upload_f32(&qkv).unwrap();
        let mb = ctx.upload_u32(&mask.iter().map(|&b| b as u32).collect::<Vec<_>>()).unwrap();
        let out = ctx.buffer(nrow * w).unwrap();
        let p = fused_attention(seqs, l, heads, dh, true);
        let (_, kt, dhs) = Tiles::default().attention_tile(dh);
        let mut first: Option<Vec<f32>> = None;
        for q in tiles::attention_candidates(dhs) {
            ctx.poison(&out);
            let mut rec = Recorder::new();
            rec.attention_tiled(&qb, &qb, &mb, &out, p, (q, kt, dhs));
            run(ctx, &mut rec);
            let got = ctx.read_f32(&out, nrow * w).unwrap();
            let err = rel_err(&got, &want);
            assert!(err <= tol::GPU_F32, "attention dh {dh} tile {:?}: rel err {err}", (q, kt, dhs));
            match &first {
                None => first = Some(got),
                Some(f) => assert!(f == &got, "attention dh {dh}: query block {q} changed the bits"),
            }
        }
    }
}
engines!(every_attention_tile_agrees: gpu_f32);

/// The `j`-th choice of the set for every class (wrapping where a class has fewer).
fn choice(e: &Engine, j: usize) -> Tiles {
    let g = gemm_tiles(e);
    let mut t = Tiles { gemm: [g[j % g.len()]; GEMM_CLASSES], ..Tiles::default() };
    for (i, &dhs) in HEAD_CLASSES.iter().enumerate() {
        let c = tiles::attention_candidates(dhs);
        t.attention_qb[i] = c[j % c.len()];
    }
    t
}

fn every_tile_choice_through_the_network(e: &Engine) {
    let ctx = e.ctx();
    let mut r = Rand::new(fresh_seed("network tiles"));
    let mlp = ArchConfig::Mlp(MlpConfig {
        dim: 10,
        hidden: 80,
        blocks: 2,
        ratio: 2,
        time_dim: 16,
        cond_dim: None,
        labels: None,
    });
    // heads 96 wide (above the old limit of 64), with context
    let wide = ArchConfig::Transformer(TransformerConfig {
        dim: 12,
        tokens: 4,
        width: 192,
        heads: 2,
        layers: 1,
        ratio: 2,
        time_dim: 16,
        ctx_dim: Some(5),
        ctx_layers: 1,
        cond_dim: None,
        labels: None,
    });
    for arch in [mlp, wide] {
        let w = random_weights(&arch, r.word() as u64);
        let rows = 37;
        let x = r.normals(rows * arch.dim(), 1.0);
        let m = 6;
        let feats = r.normals(m * 5, 1.0);
        let mask: Vec<bool> = (0..m).map(|j| j != 2).collect();
        let modes = vec![0u32; rows];
        let scene = SceneRef { tokens: m, features: &feats, mask: &mask };
        let ch = Chunk {
            first_index: 0,
            modes: &modes,
            labels: None,
            cond: None,
            context: arch.ctx_dim().map(|_| scene),
        };
        let cpu = Denoiser::<f32>::new(&arch, &w).unwrap();
        let enc = arch.ctx_dim().map(|_| cpu.encode_context(&feats, &mask, m).unwrap());
        let extra = Extra { cond: None, labels: None, ctx: enc.as_ref() };
        let want: Vec<f64> = cpu.forward_batch(&x, rows, 321, &extra).iter().map(|&v| v as f64).collect();
        let mut gpu = GpuBackend::new(ctx.clone(), &arch, &w, Precision::F32).unwrap();
        let default = gpu.denoise(&x, 321, &ch).unwrap();
        let n = gemm_tiles(e).len().max(4);
        for j in 0..n {
            gpu.set_tiles(choice(e, j));
            let got = gpu.denoise(&x, 321, &ch).unwrap();
            let err = rel_err(&got, &want);
            assert!(err <= tol::GPU_F32, "{arch:?} tiles {:?}: rel err {err}", gpu.tiles());
            assert!(got == default, "tile choice {j} changed the network's bits");
        }
    }
}
engines!(every_tile_choice_through_the_network: gpu_f32);
