//! Cost of control on the CPU engine (docs/perf.md, "Cost of control: coupling vs CFG vs CG on
//! the CPU engine"): milliseconds per trajectory of modal coupling
//! against classifier-free guidance (2N rows per step) and classifier guidance (a forward and a
//! backward pass per guided move and iteration), same model shape, engine, steps and seeds.
//!
//! `cargo bench --bench guidance` — results and machine in docs/perf.md. `DMC_BENCH_QUICK=1`
//! runs a quarter of the batch.

use std::time::{Duration, Instant};

use criterion::{criterion_group, criterion_main, Criterion};
use dmc::guidance::Classifier;
use dmc::model::random_model;
use dmc::nn::{ArchConfig, Denoiser};
use dmc::sampler::{CpuBackend, Method, ModelSpec, Modes, Request, Sampler, Scenes};

/// A Gaussian log-likelihood around a per-mode target: its own cost is negligible next to the
/// network's, so the bench measures the engine's guidance path, not a task's surrogate.
struct Pull;

impl Classifier for Pull {
    fn log_prob_grad(&self, x: &[f64], target: u32, _scene: Option<usize>) -> (f64, Vec<f64>) {
        let g: Vec<f64> = x.iter().map(|&v| target as f64 - v).collect();
        (-0.5 * g.iter().map(|v| v * v).sum::<f64>(), g)
    }
}

struct Shape {
    name: &'static str,
    /// The built-in task whose default recipe gives the network's shape.
    recipe: &'static str,
    batch: usize,
    ctx: Option<(usize, usize)>,
}

fn shapes() -> Vec<Shape> {
    vec![
        Shape { name: "toy2d_recipe_mlp_D2_H128_B3", recipe: "toy2d", batch: 2048, ctx: None },
        Shape {
            name: "drive_recipe_transformer_D160_P20_W64_L2_ctx32",
            recipe: "drive",
            batch: 256,
            ctx: Some((32, 28)),
        },
    ]
}

/// The recipe's architecture, with a label embedding for `labels` (CFG's conditional model).
fn arch_of(recipe: &str, labels: Option<usize>) -> ArchConfig {
    let mut arch = dmc::train::recipe::recipe(recipe).expect("a built-in recipe").arch;
    match &mut arch {
        ArchConfig::Mlp(c) => c.labels = labels,
        ArchConfig::Transformer(c) => c.labels = labels,
        ArchConfig::Unet1d(c) => c.labels = labels,
    }
    arch
}

fn bench(c: &mut Criterion) {
    let quick = std::env::var_os("DMC_BENCH_QUICK").is_some();
    let steps = 20;
    let methods: [(&str, Method, f64, usize); 4] = [
        ("coupled", Method::Coupled, 1.0, 1),
        ("cfg_lambda2", Method::Cfg, 2.0, 1),
        ("cg_iters1", Method::Cg, 1.0, 1),
        ("cg_iters2", Method::Cg, 1.0, 2),
    ];
    let mut report = Vec::new();
    let mut group = c.benchmark_group("guidance_cost");
    group.sample_size(10).warm_up_time(Duration::from_millis(1)).measurement_time(Duration::from_secs(1));
    for shape in shapes() {
        let batch = if quick { shape.batch / 4 } else { shape.batch };
        let mut base = None;
        for &(label, method, scale, iters) in &methods {
            // CFG needs a label embedding; the others run the same shape without one
            let labels = (method == Method::Cfg).then_some(4);
            let model = random_model(arch_of(shape.recipe, labels), 4, 1);
            let spec = ModelSpec::from_model(&model).unwrap();
            let net = Denoiser::<f32>::new(&model.meta.arch, &model.weights).unwrap();
            let mut backend = CpuBackend::new(net, None).unwrap();
            let mut req = Request::new(Modes::Mixture { n: batch, weights: None, stratified: true });
            req.method = method;
            req.steps = Some(steps);
            req.batch_size = batch;
            req.guidance_scale = scale;
            req.guidance_iters = iters;
            if let Some((tokens, features)) = shape.ctx {
                let mut g = dmc::rng::PhiloxStream::new(2, 2);
                req.scenes = Some(Scenes {
                    count: 1,
                    tokens,
                    features,
                    ctx: (0..tokens * features).map(|_| g.normal() as f32).collect(),
                    mask: (0..tokens).map(|i| i % 5 != 4).collect(),
                    cond: None,
                });
            }
            let (mut total, mut runs, mut rows) = (Duration::ZERO, 0u32, (0u64, 0u64));
            group.bench_function(format!("{}/{label}", shape.name), |b| {
                b.iter_custom(|iters| {
                    let t0 = Instant::now();
                    for _ in 0..iters {
                        let s = Sampler::new(&spec, &mut backend)
                            .with_classifier(&Pull)
                            .run(&req, &mut |_| Ok(()), &mut |_| {})
                            .unwrap();
                        rows = (s.forward_rows, s.backward_rows);
                    }
                    let e = t0.elapsed();
                    total += e;
                    runs += iters as u32;
                    e
                })
            });
            let ms = 1e3 * total.as_secs_f64() / runs as f64 / batch as f64;
            let base_ms = *base.get_or_insert(ms);
            report.push(format!(
                "{:<48} {:<12} {:>9.4} ms/traj {:>5.2}x coupled   rows/traj: {:>3} forward {:>3} backward",
                shape.name,
                label,
                ms,
                ms / base_ms,
                rows.0 / batch as u64,
                rows.1 / batch as u64
            ));
        }
    }
    group.finish();
    println!("\n{steps} steps, CPU engine, {} threads", rayon::current_num_threads());
    for r in report {
        println!("{r}");
    }
}

criterion_group!(benches, bench);
criterion_main!(benches);
