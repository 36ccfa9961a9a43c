//! CPU engine throughput (docs/perf.md, "CPU engine"): trajectories x steps per second and achieved GFLOP/s
//! against this machine's own f32 GEMM peak, measured in the same run; each configuration in f32
//! and with reduced-precision GEMMs (docs/method.md, "Reduced precision": bf16, f16 on the kernel the CPU
//! selects), with the speed-up over f32 of the same run.
//!
//! `cargo bench --bench cpu` — results and machine in docs/perf.md. `DMC_BENCH_PRECISIONS=f32,bf16`
//! picks precisions (default `f32,bf16,f16`); `DMC_CPU_KERNEL` forces a kernel.

use std::time::{Duration, Instant};

use criterion::{criterion_group, criterion_main, Criterion};
use dmc::model::random_model;
use dmc::nn::{ArchConfig, Denoiser, MlpConfig, Reduced, ReducedGemm, Scalar, TransformerConfig};
use dmc::sampler::{CpuBackend, ModelSpec, Modes, Request, Sampler, Scenes};
use rayon::prelude::*;

/// f32 GEMM peak of the machine: one 512 x 1024 x 1024 sgemm per thread, all threads at once.
fn gemm_peak_gflops() -> f64 {
    let (m, k, n) = (512usize, 1024usize, 1024usize);
    let threads = rayon::current_num_threads();
    let a = vec![0.5f32; m * k];
    let b = vec![0.25f32; k * n];
    let mut best = 0.0f64;
    for _ in 0..5 {
        let t0 = Instant::now();
        (0..threads).into_par_iter().for_each(|_| {
            let mut c = vec![0f32; m * n];
            f32::gemm(m, k, n, 1.0, &a, k, 1, &b, n, 1, 0.0, &mut c, n, 1);
            std::hint::black_box(&c);
        });
        let s = t0.elapsed().as_secs_f64();
        best = best.max(2.0 * (m * k * n * threads) as f64 / s / 1e9);
    }
    best
}

struct Config {
    name: &'static str,
    arch: ArchConfig,
    batch: usize,
    steps: usize,
    ctx_tokens: usize,
}

fn configs() -> Vec<Config> {
    vec![
        Config {
            name: "a_toy2d_mlp_D2_H128_B3_batch16384_100steps",
            arch: ArchConfig::Mlp(MlpConfig {
                dim: 2,
                hidden: 128,
                blocks: 3,
                ratio: 2,
                time_dim: 64,
                cond_dim: None,
                labels: None,
            }),
            batch: 16384,
            steps: 100,
            ctx_tokens: 0,
        },
        Config {
            name: "b_drive_mlp_D160_H512_B4_batch4096_50steps",
            arch: ArchConfig::Mlp(MlpConfig {
                dim: 160,
                hidden: 512,
                blocks: 4,
                ratio: 2,
                time_dim: 64,
                cond_dim: None,
                labels: None,
            }),
            batch: 4096,
            steps: 50,
            ctx_tokens: 0,
        },
        Config {
            name: "c_drive_transformer_D160_P20_W128_L4_ctx32_batch1024_50steps",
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
        },
    ]
}

fn bench(c: &mut Criterion) {
    // DMC_BENCH_QUICK=1 runs a tenth of each configuration's steps: trajectory-steps per second
    // are per step, so only the one-off setup (time tables, context encoding) weighs more.
    let quick = std::env::var_os("DMC_BENCH_QUICK").is_some();
    let peak = gemm_peak_gflops();
    println!("f32 GEMM peak ({} threads): {peak:.1} GFLOP/s", rayon::current_num_threads());
    let mut report = Vec::new();
    let precisions = std::env::var("DMC_BENCH_PRECISIONS").unwrap_or_else(|_| "f32,bf16,f16".into());
    let precisions: Vec<Option<Reduced>> = precisions
        .split(',')
        .map(|p| match p.trim() {
            "f32" => None,
            "bf16" => Some(Reduced::Bf16),
            "f16" => Some(Reduced::F16),
            other => panic!("DMC_BENCH_PRECISIONS: `{other}` is not f32, bf16 or f16"),
        })
        .collect();
    let mut group = c.benchmark_group("cpu_engine");
    group.sample_size(10).warm_up_time(Duration::from_millis(1)).measurement_time(Duration::from_secs(1));
    for mut cfg in configs() {
        if quick {
            cfg.steps = (cfg.steps / 10).max(1);
        }
        let model = random_model(cfg.arch.clone(), 9, 1);
        let spec = ModelSpec::from_model(&model).unwrap();
        let mut req = Request::new(Modes::Mixture { n: cfg.batch, weights: None, stratified: true });
        req.steps = Some(cfg.steps);
        req.batch_size = cfg.batch;
        if cfg.ctx_tokens > 0 {
            let mut g = dmc::rng::PhiloxStream::new(2, 2);
            req.scenes = Some(Scenes {
                count: 1,
                tokens: cfg.ctx_tokens,
                features: 8,
                ctx: (0..cfg.ctx_tokens * 8).map(|_| g.normal() as f32).collect(),
                mask: (0..cfg.ctx_tokens).map(|i| i % 5 != 4).collect(),
                cond: None,
            });
        }
        let real_tokens = (0..cfg.ctx_tokens).filter(|i| i % 5 != 4).count();
        let flops_row =
            Denoiser::<f32>::new(&model.meta.arch, &model.weights).unwrap().flops_per_row(real_tokens);
        let mut f32_rate = None;
        for &prec in &precisions {
            let mut net = Denoiser::<f32>::new(&model.meta.arch, &model.weights).unwrap();
            let label = match prec {
                None => "f32".to_string(),
                Some(ty) => match ReducedGemm::choose(ty, None, &|k| std::env::var(k).ok()) {
                    Ok(g) => {
                        net = net.with_reduced(g);
                        g.describe().replace(' ', "-")
                    }
                    // e.g. DMC_CPU_KERNEL=f16c with bf16
                    Err(e) => {
                        println!("{ty}: skipped ({e})");
                        continue;
                    }
                },
            };
            let mut backend = CpuBackend::new(net, None).unwrap();
            let (mut total, mut runs) = (Duration::ZERO, 0u32);
            group.bench_function(format!("{}/{label}", cfg.name), |b| {
                b.iter_custom(|iters| {
                    let t0 = Instant::now();
                    for _ in 0..iters {
                        Sampler::new(&spec, &mut backend).run(&req, &mut |_| Ok(()), &mut |_| {}).unwrap();
                    }
                    let e = t0.elapsed();
                    total += e;
                    runs += iters as u32;
                    e
                })
            });
            if runs == 0 {
                continue; // filtered out on the command line
            }
            let s = total.as_secs_f64() / runs as f64;
            let ts = (cfg.batch * cfg.steps) as f64 / s;
            let gf = flops_row * ts / 1e9;
            if prec.is_none() {
                f32_rate = Some(ts);
            }
            let vs = f32_rate.map_or_else(String::new, |r| format!(" {:>5.2}x f32", ts / r));
            report.push(format!(
                "{:<64} {:<18} {:>8.3} s/run {:>12.4e} traj-steps/s {:>7.1} GFLOP/s {:>5.1}% of peak{vs}",
                cfg.name,
                label,
                s,
                ts,
                gf,
                100.0 * gf / peak
            ));
        }
    }
    group.finish();
    println!("\nf32 GEMM peak: {peak:.1} GFLOP/s");
    for r in report {
        println!("{r}");
    }
}

criterion_group!(benches, bench);
criterion_main!(benches);
