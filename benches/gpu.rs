//! GPU engine throughput on three model sizes, in f32 and (where the adapter has `SHADER_F16`)
//! f16: trajectories x steps per second and achieved GFLOP/s, beside the device's own GEMM rate
//! measured in the same run.
//!
//! On a software adapter (lavapipe) each config runs at a reduced batch and step count so the
//! bench finishes in a few minutes; `DMC_BENCH_FULL=1` runs the full sizes anyway.
//!
//! For the device check (`scripts/device-check.sh`): `DMC_BENCH_BATCHES=1024,16384` runs every
//! config at each of these batch sizes, `DMC_BENCH_STEPS=N` sets the steps, `DMC_BENCH_CONFIGS`
//! keeps the configs whose names contain one of its comma-separated words, `DMC_BENCH_JSON=FILE`
//! appends one JSON object per line measured, and `DMC_BENCH_NO_TUNE=1` takes the fixed tiles
//! (by default the adapter's tuned ones, as `dmc sample` does). A criterion filter that matches
//! nothing (`--bench none`) skips criterion's sampling and leaves the summary lines, each one
//! warm run timed after an untimed one.

use std::io::Write;
use std::sync::Arc;
use std::time::{Duration, Instant};

use criterion::{Criterion, SamplingMode, Throughput};
use dmc::backend::{Backend, Chunk, Job, PriorTable, SceneRef};
use dmc::gpu::ops::GemmParams;
use dmc::gpu::recorder::{BindCache, Recorder};
use dmc::gpu::tiles::Tiles;
use dmc::gpu::tune::{self, TunePolicy};
use dmc::gpu::{AdapterChoice, GpuBackend, GpuContext, Precision};
use dmc::nn::{init_weights, ArchConfig, Denoiser, MlpConfig, TransformerConfig};
use dmc::process::{reverse_plan, SamplerKind};
use dmc::schedule::{Schedule, ScheduleKind, Spacing};

struct Config {
    name: &'static str,
    arch: ArchConfig,
    batch: usize,
    steps: usize,
    ctx_tokens: usize,
    /// (batch, steps) on a software adapter.
    software: (usize, usize),
}

fn configs() -> Vec<Config> {
    let mlp = |dim, hidden, blocks| {
        ArchConfig::Mlp(MlpConfig {
            dim,
            hidden,
            blocks,
            ratio: 2,
            time_dim: 64,
            cond_dim: None,
            labels: None,
        })
    };
    vec![
        Config {
            name: "mlp_d2_h128_b3",
            arch: mlp(2, 128, 3),
            batch: 16384,
            steps: 100,
            ctx_tokens: 0,
            software: (64, 5),
        },
        Config {
            name: "mlp_d160_h512_b4",
            arch: mlp(160, 512, 4),
            batch: 4096,
            steps: 50,
            ctx_tokens: 0,
            software: (16, 3),
        },
        Config {
            name: "transformer_d160_p20_w128",
            arch: ArchConfig::Transformer(TransformerConfig {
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
                labels: None,
            }),
            batch: 1024,
            steps: 50,
            ctx_tokens: 32,
            software: (8, 2),
        },
    ]
}

/// The device's rate on one large GEMM (GFLOP/s), the yardstick for the model numbers: f32
/// weights, or f16 ones (`f16`) with f32 accumulation, with the engine's tiles.
fn gemm_peak(ctx: &Arc<GpuContext>, n: usize, tiles: Tiles, f16: bool) -> f64 {
    let a = ctx.upload_f32(&vec![0.5; n * n]).unwrap();
    let w = if f16 { ctx.upload_f16(&vec![0.25; n * n + n]) } else { ctx.upload_f32(&vec![0.25; n * n + n]) };
    let w = w.unwrap();
    let b = ctx.upload_f32(&vec![0.25; n]).unwrap();
    let out = ctx.buffer(n * n).unwrap();
    let mut cache = BindCache::default();
    let mut run = |reps: usize| {
        let mut rec = Recorder::with_tiles(tiles);
        for _ in 0..reps {
            rec.gemm(&a, &w, &b, &b, &out, GemmParams::linear(n, n, n, 0, 0));
        }
        rec.submit(ctx, &mut cache, None).unwrap();
        ctx.read_f32(&out, 1).unwrap();
    };
    run(1);
    let t = Instant::now();
    run(4);
    4.0 * 2.0 * (n * n * n) as f64 / t.elapsed().as_secs_f64() / 1e9
}

fn env_list(name: &str) -> Option<Vec<String>> {
    std::env::var(name)
        .ok()
        .filter(|v| !v.trim().is_empty())
        .map(|v| v.split(',').map(|s| s.trim().to_string()).collect())
}

fn main() {
    let ctx = match GpuContext::new(&AdapterChoice::Any) {
        Ok(Some(c)) => Arc::new(c),
        Ok(None) => return eprintln!("skipping gpu bench: no GPU adapter"),
        Err(e) => return eprintln!("skipping gpu bench: {e}"),
    };
    let full = std::env::var("DMC_BENCH_FULL").is_ok_and(|v| v == "1");
    let reduced = !(ctx.adapter.is_real_gpu || full);
    let has_f16 = ctx.features.contains(wgpu::Features::SHADER_F16);
    let no_tune = std::env::var("DMC_BENCH_NO_TUNE").is_ok_and(|v| v == "1");
    let tuned = tune::choose(&ctx, if no_tune { TunePolicy::Fixed } else { TunePolicy::Auto }).unwrap();
    for w in &tuned.warnings {
        eprintln!("{w}");
    }
    let tiles = tuned.tiles;
    let batches: Option<Vec<usize>> = env_list("DMC_BENCH_BATCHES")
        .map(|v| v.iter().map(|s| s.parse().expect("DMC_BENCH_BATCHES: integers")).collect());
    let steps_env: Option<usize> =
        std::env::var("DMC_BENCH_STEPS").ok().map(|s| s.parse().expect("DMC_BENCH_STEPS: an integer"));
    let keep = env_list("DMC_BENCH_CONFIGS");
    let mut json_out = std::env::var("DMC_BENCH_JSON").ok().map(|p| {
        std::fs::OpenOptions::new().create(true).append(true).open(&p).unwrap_or_else(|e| panic!("{p}: {e}"))
    });
    let n_peak = if reduced { 256 } else { 4096 };
    let peak = gemm_peak(&ctx, n_peak, tiles, false);
    let peak16 = if has_f16 { Some(gemm_peak(&ctx, n_peak, tiles, true)) } else { None };
    println!(
        "adapter: {} ({}, {}; driver {} {}); GEMM {n_peak}^3 f32 {peak:.1} GFLOP/s{}; tiles {}",
        ctx.adapter.name,
        ctx.adapter.device_type,
        ctx.adapter.backend,
        ctx.adapter.driver,
        ctx.adapter.driver_info,
        peak16.map(|p| format!(", f16 weights {p:.1} GFLOP/s")).unwrap_or_default(),
        if no_tune { "fixed (DMC_BENCH_NO_TUNE=1)" } else { "tuned" }
    );
    if let Some(f) = json_out.as_mut() {
        let v = serde_json::json!({"kind": "gemm_peak", "adapter": ctx.adapter.name, "driver": ctx.adapter.driver,
            "driver_info": ctx.adapter.driver_info, "n": n_peak, "f32_gflops": peak, "f16_gflops": peak16,
            "tuned": !no_tune, "tiles": tuned.reports});
        writeln!(f, "{v}").unwrap();
    }
    if reduced {
        println!("software adapter: reduced batch and steps (DMC_BENCH_FULL=1 for the full sizes)");
    }
    let mut c = Criterion::default()
        .sample_size(10)
        .warm_up_time(Duration::from_millis(1))
        .measurement_time(Duration::from_secs(1))
        .configure_from_args();
    let sched = Schedule::new(ScheduleKind::Linear, 1000).unwrap();
    let mut summary = Vec::new();
    for cfg in configs() {
        if keep.as_ref().is_some_and(|k| !k.iter().any(|w| cfg.name.contains(w.as_str()))) {
            continue;
        }
        let (rows0, steps) = if reduced { cfg.software } else { (cfg.batch, cfg.steps) };
        let steps = steps_env.unwrap_or(steps);
        for rows in batches.clone().unwrap_or(vec![rows0]) {
            let d = cfg.arch.dim();
            let w = init_weights(&cfg.arch, 1);
            let flops_row = Denoiser::<f32>::new(&cfg.arch, &w).unwrap().flops_per_row(cfg.ctx_tokens);
            let ts = sched.timesteps(steps, Spacing::Trailing).unwrap();
            let plan = reverse_plan(&sched, SamplerKind::Ddpm, &ts, 0.0).unwrap();
            let warm_ts = sched.timesteps(2, Spacing::Trailing).unwrap();
            let warm_plan = reverse_plan(&sched, SamplerKind::Ddpm, &warm_ts, 0.0).unwrap();
            let prior = PriorTable { k: 1, dim: d, means: vec![0.0; d], sigmas: vec![1.0] };
            let job = Job {
                plan: &plan,
                prior: &prior,
                start_shift: 1.0,
                seed: 7,
                clip_x0: None,
                cfg_scale: None,
                guidance: None,
                inpaint: None,
                to_x0: None,
            };
            let modes = vec![0u32; rows];
            let c_dim = cfg.arch.ctx_dim().unwrap_or(0);
            let feats = vec![0.1f32; cfg.ctx_tokens * c_dim];
            let mask = vec![true; cfg.ctx_tokens];
            let chunk = Chunk {
                first_index: 0,
                modes: &modes,
                labels: None,
                cond: None,
                context: cfg.arch.ctx_dim().map(|_| SceneRef {
                    tokens: cfg.ctx_tokens,
                    features: &feats,
                    mask: &mask,
                }),
            };
            let warm = Job { plan: &warm_plan, ..job };
            let mut out = vec![0f32; rows * d];
            let mut g = c.benchmark_group(cfg.name);
            g.sampling_mode(SamplingMode::Flat);
            g.throughput(Throughput::Elements((rows * steps) as u64));
            let mut lines = Vec::new();
            for (precision, pname) in [(Precision::F32, "f32"), (Precision::F16, "f16")] {
                if precision == Precision::F16 && !has_f16 {
                    continue;
                }
                let mut gpu = GpuBackend::new(ctx.clone(), &cfg.arch, &w, precision).unwrap();
                gpu.set_tiles(tiles);
                g.bench_function(format!("gpu_{pname}_batch{rows}_steps{steps}"), |b| {
                    b.iter(|| gpu.run(&job, &chunk, &mut out).unwrap())
                });
                gpu.run(&warm, &chunk, &mut out).unwrap();
                let t = Instant::now();
                gpu.run(&job, &chunk, &mut out).unwrap();
                let s = t.elapsed().as_secs_f64();
                let work = (rows * steps) as f64;
                let gflops = work * flops_row / s / 1e9;
                if let Some(f) = json_out.as_mut() {
                    let v = serde_json::json!({"kind": "model", "config": cfg.name, "precision": pname, "batch": rows,
                    "steps": steps, "seconds": s, "trajectory_steps_per_second": work / s, "gflops": gflops,
                    "of_f32_gemm_peak": gflops / peak, "of_f16_gemm_peak": peak16.map(|p| gflops / p),
                    "flops_per_row_step": flops_row, "tuned": !no_tune});
                    writeln!(f, "{v}").unwrap();
                }
                lines.push(format!(
                "{:<28} {pname} batch {rows:>6} x {steps:>3} steps: {:>12.0} trajectory-steps/s, {:>8.2} GFLOP/s ({:.0}% of GEMM peak)",
                cfg.name,
                work / s,
                work * flops_row / s / 1e9,
                100.0 * work * flops_row / s / 1e9 / peak
            ));
            }
            g.finish();
            summary.extend(lines);
        }
    }
    for line in summary {
        println!("{line}");
    }
}
