//! Timing probes (ignored by default): the GEMM rate per tile and variant, and the VJP's cost
//! against one forward.

use dmc::backend::{Chunk, SceneRef};
use dmc::gpu::ops::GemmParams;
use dmc::gpu::recorder::{BindCache, Recorder};
use dmc::gpu::{GpuBackend, Precision};
use dmc::nn::{ArchConfig, MlpConfig, TransformerConfig};

use crate::parity::engine::*;

/// GEMM rate per tile and variant on a 256^3 product (`cargo test --test it
/// gemm_speed_probe -- --ignored --nocapture`).
#[test]
#[ignore = "timing probe"]
fn gemm_speed_probe() {
    let Some(ctx) = crate::common::gpu::gpu_or_skip() else { return };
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

/// Wall time of one forward (`denoise`) against `forward_tape` + `vjp_tape` on the drive-like
/// transformer and the toy mlp (`cargo test --test it vjp_speed_probe -- --ignored
/// --nocapture`).
#[test]
#[ignore = "timing probe"]
fn vjp_speed_probe() {
    let Some(ctx) = crate::common::gpu::gpu_or_skip() else { return };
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
        cond_dim: None,
        labels: Some(9),
    });
    let mut r = Rand::new(1);
    for (name, arch, rows, m) in [("toy mlp", &toy, 256usize, 0usize), ("drive transformer", &drive, 64, 32)]
    {
        let w = random_weights(arch, 2);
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
