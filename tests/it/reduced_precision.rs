//! `--precision bf16 | f16` on the CPU engine (docs/method.md, "Reduced precision").
//! One network evaluation of every recipe shape against f32 and against the f64 oracle with the
//! same rounded operands, every kernel this CPU runs against the others, whole chains of every
//! method, sampler and prediction type (bitwise independent of batch size, threads and shards,
//! close to f32), and the CLI's choices and errors.

use crate::common::cli;

use dmc::model::{random_model, ModelFile};
use dmc::nn::reduced::KernelStatus;
use dmc::nn::{
    init_weights, ArchConfig, CpuFeatures, CpuKernel, Denoiser, Extra, MlpConfig, Reduced, ReducedGemm,
};
use dmc::process::{Prediction, SamplerKind};
use dmc::sampler::{CpuBackend, Method, ModelSpec, Modes, Request, Sampler, Scenes};
use dmc::task::task_with;
use dmc::testing::{rel_err, tol};
use dmc::train::recipe::recipe;

/// Every kernel this CPU runs for `ty`, in this build.
fn ready(ty: Reduced) -> Vec<ReducedGemm> {
    let f = CpuFeatures::detect();
    CpuKernel::ALL
        .into_iter()
        .filter(|k| k.computes(ty) && k.status(&f) == KernelStatus::Ready)
        .map(|kernel| ReducedGemm { ty, kernel })
        .collect()
}

fn normals(seed: u64, n: usize, scale: f64) -> Vec<f32> {
    let mut r = dmc::rng::PhiloxStream::new(seed, 7);
    (0..n).map(|_| (scale * r.normal()) as f32).collect()
}

/// `xhat_0` of `rows` rows at step `t` of `net` (f32 or f64) for one scene / condition.
fn eval<F: dmc::nn::Scalar>(
    net: &Denoiser<F>,
    x: &[f32],
    rows: usize,
    t: usize,
    cond: &[f32],
    ctx: &[f32],
) -> Vec<f64> {
    let arch = net.arch().clone();
    let to = |v: &[f32]| v.iter().map(|&a| F::from_f64(a as f64)).collect::<Vec<F>>();
    let (x, cond, ctx) = (to(x), to(cond), to(ctx));
    let scene = arch.ctx_dim().map(|c| {
        let m = ctx.len() / c;
        let mask: Vec<bool> = (0..m).map(|i| i % 5 != 3).collect();
        net.encode_context(&ctx, &mask, m).unwrap()
    });
    let extra = Extra { cond: arch.cond_dim().map(|_| &cond[..]), labels: None, ctx: scene.as_ref() };
    net.forward_batch(&x, rows, t, &extra).iter().map(|&v| dmc::nn::Scalar::to_f64(v)).collect()
}

#[test]
fn reduced_xhat0_is_within_1e_2_of_f32_on_every_recipe_shape() {
    for (task, seed) in [("toy2d", 1u64), ("drive", 2), ("maze", 3)] {
        let arch = recipe(task).unwrap().arch;
        let w = init_weights(&arch, seed);
        let rows = 48;
        let x = normals(seed, rows * arch.dim(), 1.5);
        let cond = normals(seed + 10, rows * arch.cond_dim().unwrap_or(0), 1.0);
        let ctx = normals(seed + 20, 48 * arch.ctx_dim().unwrap_or(0), 1.0);
        let f32net = Denoiser::<f32>::new(&arch, &w).unwrap();
        for ty in [Reduced::Bf16, Reduced::F16] {
            let kernels = ready(ty);
            assert!(
                kernels.iter().any(|g| g.kernel == CpuKernel::Portable),
                "the portable kernel runs everywhere"
            );
            let nets: Vec<Denoiser<f32>> =
                kernels.iter().map(|&g| Denoiser::<f32>::new(&arch, &w).unwrap().with_reduced(g)).collect();
            for t in [1, 250, 1000] {
                let want = eval(&f32net, &x, rows, t, &cond, &ctx);
                let mut first: Option<Vec<f64>> = None;
                for (net, g) in nets.iter().zip(&kernels) {
                    let got = eval(net, &x, rows, t, &cond, &ctx);
                    let e = rel_err(&got, &want);
                    eprintln!("{task} {} t {t}: {e:.2e} from f32", g.describe());
                    assert!(e <= tol::CPU_REDUCED, "{task} {} t {t}: {e:.3e} from f32", g.describe());
                    // every kernel here rounds alike and sums with the same GEMM: the same bits
                    match &first {
                        None => first = Some(got),
                        Some(f) => assert!(
                            got == *f,
                            "{task} {} differs from {}",
                            g.describe(),
                            kernels[0].describe()
                        ),
                    }
                }
            }
        }
    }
}

#[test]
fn every_kernel_sums_the_exact_products_of_the_rounded_operands() {
    // one GEMM layer against the f64 sum of the same rounded operands' products: only the f32
    // additions differ (awkward sizes, a wide range of magnitudes, bias and residual)
    for (rows, inp, out, seed) in
        [(128usize, 1024usize, 512usize, 1u64), (8, 2, 128, 2), (37, 130, 3, 3), (128, 28, 64, 4)]
    {
        let x: Vec<f32> = normals(seed, rows * inp, 1.0)
            .iter()
            .enumerate()
            .map(|(i, v)| v * 4f32.powi((i % 7) as i32 - 3))
            .collect();
        let w = normals(seed + 1, out * inp, 1.0 / (inp as f64).sqrt());
        let b = normals(seed + 2, out, 1.0);
        let y0 = normals(seed + 3, rows * out, 1.0);
        for ty in [Reduced::Bf16, Reduced::F16] {
            for g in ready(ty) {
                let mut lin =
                    dmc::nn::layers::Linear { weight: w.clone(), bias: b.clone(), inp, out, reduced: None };
                lin.reduce(g);
                let mut y = y0.clone();
                lin.forward_residual(&x, rows, &mut y);
                let want: Vec<f64> = (0..rows * out)
                    .map(|idx| {
                        let (r, o) = (idx / out, idx % out);
                        let dot: f64 = (0..inp)
                            .map(|i| {
                                ty.round_f64(x[r * inp + i] as f64) * ty.round_f64(w[o * inp + i] as f64)
                            })
                            .sum();
                        y0[idx] as f64 + b[o] as f64 + dot
                    })
                    .collect();
                let e = rel_err(&y, &want);
                assert!(e <= tol::CPU_REDUCED_GEMM, "{} [{rows}x{inp}x{out}]: {e:.3e}", g.describe());
            }
        }
    }
}

#[test]
fn reduced_weights_are_rounded_once_and_the_time_path_is_not() {
    let arch = recipe("toy2d").unwrap().arch;
    let w = init_weights(&arch, 4);
    let x = normals(4, 16 * 2, 1.0);
    let net = Denoiser::<f32>::new(&arch, &w)
        .unwrap()
        .with_reduced(ReducedGemm { ty: Reduced::Bf16, kernel: CpuKernel::Portable });
    assert_eq!(net.reduced().unwrap().describe(), "bf16 portable");
    // the per-step table is f32's (time.l1, time.l2, blocks.i.t are not rounded)
    let f = Denoiser::<f32>::new(&arch, &w).unwrap();
    assert_eq!(net.step_table(321).temb, f.step_table(321).temb);
    assert_eq!(net.step_table(321).block_t, f.step_table(321).block_t);
    // a file whose weights are already bf16 gives the same network
    let mut wb = w.clone();
    for t in wb.values_mut().filter(|t| t.shape.len() == 2) {
        t.data.iter_mut().for_each(|v| *v = half::bf16::from_f32(*v).to_f32());
    }
    let net_b = Denoiser::<f32>::new(&arch, &wb).unwrap().with_reduced(net.reduced().unwrap());
    let e = Extra::default();
    // time.l1/l2 and blocks.i.t of wb were rounded too, so compare only where they agree: the
    // GEMM path, by giving both the f32 table of the unrounded file
    let table = net.step_table(77);
    let (mut o1, mut o2) = (vec![0f32; 32], vec![0f32; 32]);
    net.forward(&x, 16, &table, &e, &mut Default::default(), &mut o1);
    net_b.forward(&x, 16, &table, &e, &mut Default::default(), &mut o2);
    assert_eq!(o1, o2);
}

fn sample(
    m: &ModelFile,
    g: Option<ReducedGemm>,
    req: &Request,
    threads: usize,
    task: Option<&str>,
) -> Vec<f32> {
    let spec = ModelSpec::from_model(m).unwrap();
    let mut net = Denoiser::<f32>::new(&m.meta.arch, &m.weights).unwrap();
    if let Some(g) = g {
        net = net.with_reduced(g);
    }
    let mut b = CpuBackend::new(net, Some(threads)).unwrap();
    let task = task.map(|t| task_with(t, None).unwrap());
    let sur = task.as_deref().map(dmc::guidance::TaskSurrogate::new);
    let mut s = Sampler::new(&spec, &mut b);
    if let Some(c) = &sur {
        s = s.with_classifier(c);
    }
    let mut out = Vec::new();
    s.run(
        req,
        &mut |blk| {
            out.extend_from_slice(blk.samples);
            Ok(())
        },
        &mut |_| {},
    )
    .unwrap();
    out
}

fn mlp(dim: usize, cond: Option<usize>, labels: Option<usize>, k: usize, seed: u64) -> ModelFile {
    let arch = ArchConfig::Mlp(MlpConfig {
        dim,
        hidden: 32,
        blocks: 2,
        ratio: 2,
        time_dim: 16,
        cond_dim: cond,
        labels,
    });
    random_model(arch, k, seed)
}

/// One request per method, sampler and prediction type the chain has.
fn cases() -> Vec<(&'static str, ModelFile, Request, Option<&'static str>)> {
    let mut out = Vec::new();
    let base = |n: usize, k: usize| {
        let mut r = Request::new(Modes::Counts(vec![n; k]));
        r.steps = Some(8);
        r.seed = 18;
        r
    };
    for (name, sampler, pred) in [
        ("coupled ddpm x0", SamplerKind::Ddpm, Prediction::X0),
        ("coupled ddim eps", SamplerKind::Ddim, Prediction::Eps),
        ("coupled dpm++2m v", SamplerKind::DpmPp2m, Prediction::V),
        ("coupled dpm++2m-sde v", SamplerKind::DpmPp2mSde, Prediction::V),
    ] {
        let mut m = mlp(2, None, None, 4, 5);
        m.meta.prediction = pred;
        let mut r = base(40, 4);
        r.sampler = sampler;
        out.push((name, m, r, None));
    }
    let mut r = base(30, 4);
    r.method = Method::Cfg;
    r.guidance_scale = 2.0;
    out.push(("cfg", mlp(2, None, Some(4), 4, 6), r, None));
    for (name, sampler) in [("cg ddpm", SamplerKind::Ddpm), ("cg ddim", SamplerKind::Ddim)] {
        let mut r = base(30, 4);
        r.method = Method::Cg;
        r.sampler = sampler;
        r.guidance_scale = 1.5;
        r.guidance_iters = if sampler == SamplerKind::Ddpm { 2 } else { 1 };
        out.push((name, mlp(2, None, None, 4, 7), r, Some("toy2d")));
    }
    // maze-shaped inpainting (horizon 3: D = 18, start and goal pinned)
    let maze = task_with("maze", Some(3)).unwrap();
    let mut r = base(20, 3);
    r.inpaint = maze.inpaint_pairs();
    r.scenes = Some(Scenes {
        count: 2,
        tokens: 0,
        features: 0,
        ctx: Vec::new(),
        mask: Vec::new(),
        cond: Some(vec![1.5, 2.25, 7.0, 3.5, 4.0, 1.0, 2.0, 9.5]),
    });
    out.push(("inpaint", mlp(18, Some(4), None, 3, 8), r, None));
    out
}

#[test]
fn every_method_sampler_and_prediction_runs_reduced_deterministically_and_near_f32() {
    for (name, m, req, task) in cases() {
        let want = sample(&m, None, &req, 2, task);
        for ty in [Reduced::Bf16, Reduced::F16] {
            for g in ready(ty) {
                let base = sample(&m, Some(g), &req, 2, task);
                let e = rel_err(&base, &want);
                eprintln!("{name} {}: {e:.2e} from f32", g.describe());
                assert!(e <= tol::CPU_REDUCED_CHAIN, "{name} {}: {e:.3e} from f32", g.describe());
                assert!(base != want, "{name} {}: rounding should change some bits", g.describe());
                for (batch, threads) in [(1usize, 1usize), (7, 2), (129, 1)] {
                    let mut r = req.clone();
                    r.batch_size = batch;
                    assert!(
                        sample(&m, Some(g), &r, threads, task) == base,
                        "{name} {} batch {batch} threads {threads}",
                        g.describe()
                    );
                }
                let mut cat = Vec::new();
                for i in 0..3 {
                    let mut r = req.clone();
                    r.shard = Some((i, 3));
                    r.batch_size = 16;
                    cat.extend(sample(&m, Some(g), &r, 2, task));
                }
                assert!(cat == base, "{name} {}: shards differ from one run", g.describe());
            }
        }
    }
}

#[test]
fn transformer_with_context_reduced_is_independent_of_batch_size() {
    let arch = recipe("drive").unwrap().arch;
    let m = random_model(arch, 9, 3);
    let scenes = Scenes {
        count: 2,
        tokens: 6,
        features: 28,
        ctx: normals(9, 2 * 6 * 28, 1.0),
        mask: vec![true, true, false, true, true, false, true, true, true, true, true, false],
        cond: None,
    };
    let mut req = Request::new(Modes::Counts(vec![3, 0, 0, 5, 0, 0, 0, 0, 2]));
    req.steps = Some(3);
    req.scenes = Some(scenes);
    for ty in [Reduced::Bf16, Reduced::F16] {
        let g = ReducedGemm::select(ty, &CpuFeatures::detect(), None).unwrap();
        let base = sample(&m, Some(g), &req, 2, None);
        for (batch, threads) in [(1usize, 1usize), (4, 2)] {
            let mut r = req.clone();
            r.batch_size = batch;
            assert!(sample(&m, Some(g), &r, threads, None) == base, "{} batch {batch}", g.describe());
        }
    }
}

#[test]
fn cli_precision_and_kernel_choices_and_errors() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path();
    let out = |n: &str| p.join(n).display().to_string();
    let common = ["--backend", "cpu", "-n", "40", "--steps", "4", "--mode", "all", "--json"];
    // f32 keeps its engine name; bf16 and f16 name their kernel in the JSON and the metadata
    let (code, stdout, err) = cli::dmc(&[&["sample", "-o", &out("a.safetensors")], &common[..]].concat(), p);
    assert_eq!(code, 0, "{err}");
    assert!(stdout.contains("\"cpu_kernel\":null"), "{stdout}");
    for (pr, k) in [("bf16", "portable"), ("f16", "portable"), ("f16", "f16c")] {
        if k == "f16c" && CpuKernel::F16c.status(&CpuFeatures::detect()) != KernelStatus::Ready {
            continue;
        }
        let o = out(&format!("{pr}-{k}.safetensors"));
        let (code, stdout, err) =
            cli::dmc(&[&["sample", "-o", &o, "--precision", pr, "--cpu-kernel", k], &common[..]].concat(), p);
        assert_eq!(code, 0, "{err}");
        assert!(stdout.contains(&format!("\"cpu_kernel\":\"{pr} {k}\"")), "{stdout}");
        let meta = dmc::output::read::OutputFile::open(std::path::Path::new(&o)).unwrap().metadata;
        assert_eq!(meta["engine"], format!("cpu {pr} {k}"), "{meta:?}");
    }
    // the environment variable forces a kernel too, and an unknown one names the allowed
    let (code, _, err) = cli::dmc_env(
        &[&["sample", "-o", &out("e.safetensors"), "--precision", "bf16"], &common[..]].concat(),
        p,
        &[("DMC_CPU_KERNEL", "avx9")],
    );
    assert_eq!(code, 2, "{err}");
    assert!(
        err.contains("DMC_CPU_KERNEL") && err.contains("portable") && err.trim().lines().count() == 1,
        "{err}"
    );
    for (args, needle) in [
        (vec!["--precision", "bf16", "--cpu-kernel", "avx9"], "expected one of amx-bf16, avx512-bf16"),
        (vec!["--cpu-kernel", "portable"], "needs --precision bf16 or f16"),
        (vec!["--precision", "bf16", "--cpu-kernel", "f16c"], "does not compute bf16"),
        (vec!["--precision", "bf16", "--cpu-kernel", "amx-bf16"], "amx-bf16"),
        (vec!["--precision", "f16", "--cpu-kernel", "avx512-fp16"], "avx512-fp16"),
    ] {
        let (code, _, err) =
            cli::dmc(&[&["sample", "-o", &out("x.safetensors")], &common[..], &args[..]].concat(), p);
        assert_eq!(code, 2, "{args:?}: {err}");
        assert!(err.contains(needle) && !err.contains("panicked"), "{args:?}: {err}");
    }
    let (code, _, err) = cli::dmc(&["sample", "--precision", "bf16", "--backend", "gpu", "--steps", "2"], p);
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("CPU engine only"), "{err}");
    let (code, _, err) =
        cli::dmc(&["sample", "--precision", "f16", "--cpu-kernel", "portable", "--backend", "gpu"], p);
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("cannot go with a GPU"), "{err}");
    // dmc devices has a CPU section naming every kernel
    let (code, stdout, err) = cli::dmc(&["devices"], p);
    assert_eq!(code, 0, "{err}");
    for k in CpuKernel::ALL {
        assert!(stdout.contains(k.name()), "{stdout}");
    }
}
