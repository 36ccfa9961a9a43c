//! The GPU engine end to end against the CPU engine: one network evaluation against
//! `nn::Denoiser<f32>`, whole reverse chains against `sampler::CpuBackend` (mlp and transformer
//! with context, DDPM and DDIM), chunked against unchunked, adapter selection and profiling,
//! classifier-free guidance, classifier guidance (CG) and inpainting against the CPU engine.

mod gpu_common;

use dmc::backend::{Backend, Chunk, Inpaint, Job, PriorTable, SceneRef};
use dmc::gpu::{AdapterChoice, GpuBackend, GpuContext, Precision};
use dmc::guidance::{Classifier, Guidance, TaskSurrogate};
use dmc::model::Normalizer;
use dmc::nn::{ArchConfig, Denoiser, Extra, MlpConfig, TransformerConfig};
use dmc::process::{reverse_plan, SamplerKind};
use dmc::sampler::cpu::CpuBackend;
use dmc::schedule::{Schedule, ScheduleKind, Spacing};
use dmc::task::task_by_name;
use gpu_common::{fresh_seed, gpu_or_skip, rel_err, Rand, GPU_F16, GPU_F16_CHAIN, GPU_F32};

fn mlp_arch() -> ArchConfig {
    ArchConfig::Mlp(MlpConfig {
        dim: 6,
        hidden: 48,
        blocks: 2,
        ratio: 2,
        time_dim: 16,
        cond_dim: Some(3),
        labels: Some(4),
    })
}

fn tf_arch(ctx: bool) -> ArchConfig {
    ArchConfig::Transformer(TransformerConfig {
        dim: 12,
        tokens: 4,
        width: 32,
        heads: 4,
        layers: 2,
        ratio: 2,
        time_dim: 16,
        ctx_dim: ctx.then_some(5),
        ctx_layers: if ctx { 2 } else { 0 },
        labels: Some(3),
    })
}

fn f64s(v: &[f32]) -> Vec<f64> {
    v.iter().map(|&x| x as f64).collect()
}

struct Inputs {
    modes: Vec<u32>,
    labels: Vec<u32>,
    cond: Vec<f32>,
    ctx: Vec<f32>,
    mask: Vec<bool>,
}

fn inputs(r: &mut Rand, arch: &ArchConfig, rows: usize, m: usize, k: usize) -> Inputs {
    let c = arch.ctx_dim().unwrap_or(0);
    let mask: Vec<bool> = (0..m).map(|j| j % 3 != 2).collect();
    let mut ctx = r.normals(m * c, 1.0);
    // masked tokens carry garbage that must not matter
    for j in (0..m).filter(|&j| !mask[j]) {
        ctx[j * c..(j + 1) * c].iter_mut().for_each(|v| *v = f32::NAN);
    }
    Inputs {
        modes: (0..rows).map(|_| r.below(k as u32)).collect(),
        labels: (0..rows).map(|_| r.below(arch.labels().unwrap_or(0) as u32 + 1)).collect(),
        cond: r.normals(rows * arch.cond_dim().unwrap_or(0), 1.0),
        ctx,
        mask,
    }
}

fn chunk<'a>(arch: &ArchConfig, inp: &'a Inputs, first: u64) -> Chunk<'a> {
    let c = arch.ctx_dim().unwrap_or(0);
    Chunk {
        first_index: first,
        modes: &inp.modes,
        labels: arch.labels().map(|_| &inp.labels[..]),
        cond: arch.cond_dim().map(|_| &inp.cond[..]),
        context: arch.ctx_dim().map(|_| SceneRef {
            tokens: inp.mask.len(),
            features: &inp.ctx[..inp.mask.len() * c],
            mask: &inp.mask,
        }),
    }
}

#[test]
fn network_forward_matches_cpu_denoiser() {
    let Some(ctx) = gpu_or_skip() else { return };
    let mut r = Rand::new(fresh_seed("forward"));
    for (arch, m) in [
        (mlp_arch(), 0),
        (tf_arch(false), 0),
        (tf_arch(true), 7),
        (tf_arch(true), 1),
        (tf_arch(true), 0),
        (tf_arch(true), 100),
    ] {
        let w = gpu_common::random_weights(&arch, r.word() as u64);
        let cpu = Denoiser::<f32>::new(&arch, &w).unwrap();
        let mut gpu = GpuBackend::new(ctx.clone(), &arch, &w, Precision::F32).unwrap();
        for rows in [1, 37, 130] {
            let inp = inputs(&mut r, &arch, rows, m, 2);
            let ch = chunk(&arch, &inp, 0);
            let x = r.normals(rows * arch.dim(), 1.0);
            let scene = arch.ctx_dim().map(|_| cpu.encode_context(&inp.ctx, &inp.mask, m).unwrap());
            for t in [1, 431, 1000] {
                let extra = Extra { cond: ch.cond, labels: ch.labels, ctx: scene.as_ref() };
                let want = cpu.forward_batch(&x, rows, t, &extra);
                let got = gpu.denoise(&x, t, &ch).unwrap();
                let e = rel_err(&got, &f64s(&want));
                assert!(e <= GPU_F32, "{arch:?} rows {rows} m {m} t {t}: rel err {e}");
            }
        }
    }
}

#[test]
fn all_context_masked_equals_no_context_tokens() {
    let Some(ctx) = gpu_or_skip() else { return };
    let mut r = Rand::new(fresh_seed("all masked"));
    let arch = tf_arch(true);
    let w = gpu_common::random_weights(&arch, 5);
    let mut gpu = GpuBackend::new(ctx, &arch, &w, Precision::F32).unwrap();
    let rows = 9;
    let mut inp = inputs(&mut r, &arch, rows, 6, 2);
    inp.mask = vec![false; 6];
    let x = r.normals(rows * arch.dim(), 1.0);
    let a = gpu.denoise(&x, 250, &chunk(&arch, &inp, 0)).unwrap();
    let mut empty = inputs(&mut r, &arch, rows, 0, 2);
    empty.labels = inp.labels.clone();
    let b = gpu.denoise(&x, 250, &chunk(&arch, &empty, 0)).unwrap();
    assert_eq!(a, b, "a scene whose tokens are all masked must act as an empty scene");
}

fn plan(kind: SamplerKind, steps: usize, eta: f64) -> Vec<dmc::process::StepCoeffs> {
    let s = Schedule::new(ScheduleKind::Linear, 1000).unwrap();
    let ts = s.timesteps(steps, Spacing::Trailing).unwrap();
    reverse_plan(&s, kind, &ts, eta).unwrap()
}

fn prior(r: &mut Rand, k: usize, d: usize) -> PriorTable {
    PriorTable {
        k,
        dim: d,
        means: r.normals(k * d, 2.0),
        sigmas: (0..k).map(|i| 0.5 + i as f32 * 0.5).collect(),
    }
}

#[test]
fn whole_chain_matches_cpu_backend() {
    let Some(ctx) = gpu_or_skip() else { return };
    let mut r = Rand::new(fresh_seed("chain"));
    let cases = [
        (mlp_arch(), SamplerKind::Ddpm, 0.0, 0, None),
        (mlp_arch(), SamplerKind::Ddim, 0.0, 0, Some(2.0f32)),
        (tf_arch(true), SamplerKind::Ddpm, 0.0, 9, None),
        (tf_arch(true), SamplerKind::Ddim, 0.5, 3, None),
        (tf_arch(false), SamplerKind::Ddpm, 0.0, 0, None),
        // DPM-Solver++ (SPEC §1.3a): the previous xhat_0 kept on the device
        (mlp_arch(), SamplerKind::DpmPp2m, 0.0, 0, None),
        (tf_arch(true), SamplerKind::DpmPp2mSde, 0.0, 9, Some(2.5)),
    ];
    for (arch, kind, eta, m, clip) in cases {
        let w = gpu_common::random_weights(&arch, r.word() as u64);
        let mut cpu = CpuBackend::new(Denoiser::<f32>::new(&arch, &w).unwrap(), Some(2)).unwrap();
        let mut gpu = GpuBackend::new(ctx.clone(), &arch, &w, Precision::F32).unwrap();
        let rows = 45;
        let d = arch.dim();
        let pr = prior(&mut r, 3, d);
        let pl = plan(kind, 12, eta);
        let job = Job {
            plan: &pl,
            prior: &pr,
            seed: r.word() as u64 | 1 << 40,
            clip_x0: clip,
            cfg_scale: None,
            guidance: None,
            inpaint: None,
            to_x0: None,
        };
        let inp = inputs(&mut r, &arch, rows, m, 3);
        let ch = chunk(&arch, &inp, 1_000_003);
        let mut want = vec![0f32; rows * d];
        let mut got = vec![f32::NAN; rows * d];
        let cc = cpu.run(&job, &ch, &mut want).unwrap();
        let gc = gpu.run(&job, &ch, &mut got).unwrap();
        assert_eq!(cc, gc, "counters");
        let e = rel_err(&got, &f64s(&want));
        assert!(e <= GPU_F32, "{arch:?} {kind:?}: rel err {e}");
    }
}

#[test]
fn f16_forward_and_chain_match_cpu_within_f16_tolerance() {
    let Some(ctx) = gpu_or_skip() else { return };
    if !gpu_common::has_f16(&ctx) {
        return;
    }
    let mut r = Rand::new(fresh_seed("f16"));
    let cases = [
        (mlp_arch(), SamplerKind::Ddpm, 0.0, 0),
        (tf_arch(true), SamplerKind::Ddim, 0.5, 9),
        (tf_arch(false), SamplerKind::Ddpm, 0.0, 0),
    ];
    for (arch, kind, eta, m) in cases {
        let name = match &arch {
            ArchConfig::Mlp(_) => "mlp",
            ArchConfig::Transformer(c) if c.ctx_dim.is_some() => "transformer+context",
            ArchConfig::Transformer(_) => "transformer",
        };
        let w = gpu_common::random_weights(&arch, r.word() as u64);
        let den = Denoiser::<f32>::new(&arch, &w).unwrap();
        let mut g16 = GpuBackend::new(ctx.clone(), &arch, &w, Precision::F16).unwrap();
        let mut g32 = GpuBackend::new(ctx.clone(), &arch, &w, Precision::F32).unwrap();
        assert!(g16.describe().contains("f16"), "{}", g16.describe());
        let (rows, d) = (37, arch.dim());
        let inp = inputs(&mut r, &arch, rows, m, 3);
        let ch = chunk(&arch, &inp, 1_000_003);
        // one network evaluation
        let x = r.normals(rows * d, 1.0);
        let scene = arch.ctx_dim().map(|_| den.encode_context(&inp.ctx, &inp.mask, m).unwrap());
        for t in [1, 500, 1000] {
            let extra = Extra { cond: ch.cond, labels: ch.labels, ctx: scene.as_ref() };
            let want = f64s(&den.forward_batch(&x, rows, t, &extra));
            let got = g16.denoise(&x, t, &ch).unwrap();
            let e = rel_err(&got, &want);
            eprintln!("f16 forward {} t {t}: rel err {e:.2e}", name);
            assert!(e <= GPU_F16, "f16 forward {arch:?} t {t}: rel err {e}");
            // and it really is the f16 path: not bit-equal to f32
            assert_ne!(got, g32.denoise(&x, t, &ch).unwrap(), "f16 forward equals f32");
        }
        // a short chain against the CPU engine
        let mut cpu = CpuBackend::new(den, Some(2)).unwrap();
        let pr = prior(&mut r, 3, d);
        let pl = plan(kind, 12, eta);
        let job = Job {
            plan: &pl,
            prior: &pr,
            seed: r.word() as u64,
            clip_x0: None,
            cfg_scale: None,
            guidance: None,
            inpaint: None,
            to_x0: None,
        };
        let mut want = vec![0f32; rows * d];
        let mut got = vec![f32::NAN; rows * d];
        cpu.run(&job, &ch, &mut want).unwrap();
        g16.run(&job, &ch, &mut got).unwrap();
        let e = rel_err(&got, &f64s(&want));
        eprintln!("f16 chain {} {kind:?}: rel err {e:.2e}", name);
        assert!(e <= GPU_F16_CHAIN, "f16 chain {arch:?} {kind:?}: rel err {e}");
    }
}

#[test]
fn chunking_does_not_change_results() {
    let Some(ctx) = gpu_or_skip() else { return };
    let mut r = Rand::new(fresh_seed("chunking"));
    for arch in [mlp_arch(), tf_arch(true)] {
        let w = gpu_common::random_weights(&arch, 11);
        let d = arch.dim();
        let rows = 50;
        let pr = prior(&mut r, 2, d);
        let pl = plan(SamplerKind::Ddpm, 6, 0.0);
        let job = Job {
            plan: &pl,
            prior: &pr,
            seed: 77,
            clip_x0: None,
            cfg_scale: None,
            guidance: None,
            inpaint: None,
            to_x0: None,
        };
        let inp = inputs(&mut r, &arch, rows, 5, 2);
        let ch = chunk(&arch, &inp, 500);
        let mut whole = vec![0f32; rows * d];
        GpuBackend::new(ctx.clone(), &arch, &w, Precision::F32).unwrap().run(&job, &ch, &mut whole).unwrap();
        let mut small = GpuBackend::new(ctx.clone(), &arch, &w, Precision::F32).unwrap();
        small.set_max_rows(7);
        assert_eq!(small.max_rows(), 7);
        let mut parts = vec![0f32; rows * d];
        small.run(&job, &ch, &mut parts).unwrap();
        assert_eq!(whole, parts, "chunks of 7 differ from one chunk");
        // and a chunk split by the caller by global index
        let mut split = vec![0f32; rows * d];
        for (a, b) in [(0usize, 13usize), (13, 50)] {
            let sub = Chunk {
                first_index: ch.first_index + a as u64,
                modes: &ch.modes[a..b],
                labels: ch.labels.map(|l| &l[a..b]),
                cond: ch.cond.map(|c| &c[a * 3..b * 3]),
                context: ch.context,
            };
            small.run(&job, &sub, &mut split[a * d..b * d]).unwrap();
        }
        assert_eq!(whole, split, "caller-side split differs");
    }
}

#[test]
fn profile_reports_kernels() {
    let Some(ctx) = gpu_or_skip() else { return };
    let arch = mlp_arch();
    let w = gpu_common::random_weights(&arch, 3);
    let mut gpu = GpuBackend::new(ctx.clone(), &arch, &w, Precision::F32).unwrap();
    gpu.set_profiling(true);
    let mut r = Rand::new(1);
    let pr = prior(&mut r, 2, 6);
    let pl = plan(SamplerKind::Ddpm, 4, 0.0);
    let inp = inputs(&mut r, &arch, 8, 0, 2);
    let mut out = vec![0f32; 8 * 6];
    gpu.run(
        &Job {
            plan: &pl,
            prior: &pr,
            seed: 1,
            clip_x0: None,
            cfg_scale: None,
            guidance: None,
            inpaint: None,
            to_x0: None,
        },
        &chunk(&arch, &inp, 0),
        &mut out,
    )
    .unwrap();
    let prof = gpu.take_profile().unwrap();
    if ctx.has_timestamps() {
        let get = |n: &str| prof.kernels.iter().find(|k| k.0 == n).map(|k| k.1);
        assert_eq!(get("reverse_step"), Some(4));
        assert_eq!(get("prior_draw"), Some(1));
        assert_eq!(get("layer_norm"), Some(4 * 3));
        assert!(prof.kernels.iter().all(|k| k.2 >= 0.0 && k.2.is_finite()));
    } else {
        assert!(prof.kernels.is_empty());
    }
}

#[test]
fn adapter_selection_rules() {
    let Some(ctx) = gpu_or_skip() else { return };
    let list = dmc::gpu::list_adapters();
    assert!(!list.is_empty());
    let any_real = list.iter().any(|a| a.is_real_gpu);
    match GpuContext::new(&AdapterChoice::Auto).unwrap() {
        Some(c) => assert!(c.adapter.is_real_gpu, "auto took {:?}", c.adapter),
        None => assert!(!any_real, "auto found no GPU among {list:?}"),
    }
    let part = ctx.adapter.name.chars().take(4).collect::<String>().to_uppercase();
    let named = GpuContext::new(&AdapterChoice::Named(part)).unwrap().unwrap();
    assert!(named.adapter.name.to_lowercase().starts_with(&ctx.adapter.name[..4].to_lowercase()));
    let e = GpuContext::new(&AdapterChoice::Named("no-such-adapter-xyz".into())).unwrap_err().to_string();
    assert!(e.contains("no adapter matches"), "{e}");
    let json = serde_json::to_string(&list).unwrap();
    assert!(json.contains("max_storage_binding"));
}

#[test]
fn bad_inputs_are_errors_not_panics() {
    let Some(ctx) = gpu_or_skip() else { return };
    let arch = mlp_arch();
    let w = gpu_common::random_weights(&arch, 3);
    let mut gpu = GpuBackend::new(ctx.clone(), &arch, &w, Precision::F32).unwrap();
    let mut r = Rand::new(2);
    let pr = prior(&mut r, 2, 6);
    let pl = plan(SamplerKind::Ddpm, 2, 0.0);
    let mut inp = inputs(&mut r, &arch, 4, 0, 2);
    inp.labels[1] = 9;
    let mut out = vec![0f32; 24];
    let job = Job {
        plan: &pl,
        prior: &pr,
        seed: 1,
        clip_x0: None,
        cfg_scale: None,
        guidance: None,
        inpaint: None,
        to_x0: None,
    };
    assert!(gpu.run(&job, &chunk(&arch, &inp, 0), &mut out).unwrap_err().to_string().contains("label 9"));
    inp.labels[1] = 0;
    inp.modes[0] = 5;
    assert!(gpu.run(&job, &chunk(&arch, &inp, 0), &mut out).is_err());
    let mut missing = w.clone();
    missing.remove("blocks.1.l2.bias");
    let e = GpuBackend::new(ctx, &arch, &missing, Precision::F32).unwrap_err().to_string();
    assert!(e.contains("blocks.1.l2.bias"), "{e}");
}

#[test]
fn cfg_chain_matches_cpu_cfg() {
    let Some(ctx) = gpu_or_skip() else { return };
    let mut r = Rand::new(fresh_seed("cfg chain"));
    let cases = [
        (mlp_arch(), SamplerKind::Ddpm, 0.0, 0, 2.5f32),
        (mlp_arch(), SamplerKind::Ddim, 0.0, 0, -0.5),
        (tf_arch(true), SamplerKind::Ddpm, 0.0, 7, 3.0),
        (tf_arch(false), SamplerKind::Ddim, 0.5, 0, 1.5),
        (mlp_arch(), SamplerKind::DpmPp2m, 0.0, 0, 2.0),
        (tf_arch(true), SamplerKind::DpmPp2mSde, 0.0, 4, 1.5),
    ];
    for (arch, kind, eta, m, lambda) in cases {
        let w = gpu_common::random_weights(&arch, r.word() as u64);
        let mut cpu = CpuBackend::new(Denoiser::<f32>::new(&arch, &w).unwrap(), Some(2)).unwrap();
        let mut gpu = GpuBackend::new(ctx.clone(), &arch, &w, Precision::F32).unwrap();
        let (rows, d) = (45, arch.dim());
        let pr = prior(&mut r, 3, d);
        let pl = plan(kind, 10, eta);
        let job = Job {
            plan: &pl,
            prior: &pr,
            seed: r.word() as u64,
            clip_x0: None,
            cfg_scale: Some(lambda),
            guidance: None,
            inpaint: None,
            to_x0: None,
        };
        let mut inp = inputs(&mut r, &arch, rows, m, 3);
        // the conditions are real labels (the null label is the other pass)
        let k = arch.labels().unwrap() as u32;
        inp.labels.iter_mut().for_each(|l| *l %= k);
        let ch = chunk(&arch, &inp, 77_000);
        let mut want = vec![0f32; rows * d];
        let mut got = vec![f32::NAN; rows * d];
        let cc = cpu.run(&job, &ch, &mut want).unwrap();
        let gc = gpu.run(&job, &ch, &mut got).unwrap();
        assert_eq!(cc, gc, "counters");
        assert_eq!(gc.forward_rows, 2 * (rows * pl.len()) as u64, "CFG counts 2N rows per step");
        let e = rel_err(&got, &f64s(&want));
        eprintln!("cfg {arch:?} lambda {lambda}: rel err {e:.2e}");
        assert!(e <= GPU_F32, "cfg {arch:?} {kind:?} lambda {lambda}: rel err {e}");
        // chunked (odd chunk sizes) gives the same bits
        let mut small = GpuBackend::new(ctx.clone(), &arch, &w, Precision::F32).unwrap();
        small.set_max_rows(13);
        let mut parts = vec![f32::NAN; rows * d];
        small.run(&job, &ch, &mut parts).unwrap();
        assert_eq!(got, parts, "cfg in chunks differs");
    }
}

#[test]
fn cfg_scale_one_and_zero_are_the_plain_passes() {
    let Some(ctx) = gpu_or_skip() else { return };
    let mut r = Rand::new(fresh_seed("cfg 0/1"));
    for (arch, m) in [(mlp_arch(), 0), (tf_arch(true), 5)] {
        let w = gpu_common::random_weights(&arch, r.word() as u64);
        let mut gpu = GpuBackend::new(ctx.clone(), &arch, &w, Precision::F32).unwrap();
        let (rows, d) = (21, arch.dim());
        let pr = prior(&mut r, 2, d);
        let pl = plan(SamplerKind::Ddpm, 6, 0.0);
        let mut inp = inputs(&mut r, &arch, rows, m, 2);
        let k = arch.labels().unwrap() as u32;
        // the `conditional` method: label = requested mode
        inp.labels = inp.modes.clone();
        let ch = chunk(&arch, &inp, 3);
        let job = |cfg| Job {
            plan: &pl,
            prior: &pr,
            seed: 99,
            clip_x0: Some(3.0),
            cfg_scale: cfg,
            guidance: None,
            inpaint: None,
            to_x0: None,
        };
        let mut plain = vec![0f32; rows * d];
        let c1 = gpu.run(&job(None), &ch, &mut plain).unwrap();
        let mut one = vec![f32::NAN; rows * d];
        let c2 = gpu.run(&job(Some(1.0)), &ch, &mut one).unwrap();
        assert_eq!(plain, one, "lambda = 1 must be the conditional pass exactly");
        assert_eq!(c2.forward_rows, 2 * c1.forward_rows);
        let mut zero = vec![f32::NAN; rows * d];
        gpu.run(&job(Some(0.0)), &ch, &mut zero).unwrap();
        let mut null = inputs(&mut r, &arch, rows, m, 2);
        null.modes = inp.modes.clone();
        null.cond = inp.cond.clone();
        null.ctx = inp.ctx.clone();
        null.mask = inp.mask.clone();
        null.labels = vec![k; rows];
        let mut unc = vec![0f32; rows * d];
        gpu.run(&job(None), &chunk(&arch, &null, 3), &mut unc).unwrap();
        assert_eq!(zero, unc, "lambda = 0 must be the null-label pass exactly");
    }
}

#[test]
fn cfg_needs_a_conditional_model() {
    let Some(ctx) = gpu_or_skip() else { return };
    let arch = ArchConfig::Mlp(MlpConfig {
        dim: 3,
        hidden: 16,
        blocks: 1,
        ratio: 2,
        time_dim: 8,
        cond_dim: None,
        labels: None,
    });
    let w = gpu_common::random_weights(&arch, 1);
    let mut gpu = GpuBackend::new(ctx, &arch, &w, Precision::F32).unwrap();
    let mut r = Rand::new(3);
    let pr = prior(&mut r, 2, 3);
    let pl = plan(SamplerKind::Ddpm, 2, 0.0);
    let inp = inputs(&mut r, &arch, 4, 0, 2);
    let mut out = vec![0f32; 12];
    let job = Job {
        plan: &pl,
        prior: &pr,
        seed: 1,
        clip_x0: None,
        cfg_scale: Some(2.0),
        guidance: None,
        inpaint: None,
        to_x0: None,
    };
    let e = gpu.run(&job, &chunk(&arch, &inp, 0), &mut out).unwrap_err().to_string();
    assert!(e.contains("conditional model"), "{e}");
}

/// A scene-dependent test classifier: `log p(L | x) = -|x - c|^2 / 2` with
/// `c_j = L + 0.1 j + 0.5 scene`.
struct Pull;

impl Classifier for Pull {
    fn log_prob_grad(&self, x: &[f64], target: u32, scene: Option<usize>) -> (f64, Vec<f64>) {
        let s = scene.map_or(0.0, |s| 0.5 * s as f64);
        let g: Vec<f64> =
            x.iter().enumerate().map(|(j, &v)| target as f64 + 0.1 * j as f64 + s - v).collect();
        (-0.5 * g.iter().map(|v| v * v).sum::<f64>(), g)
    }
}

fn toy_arch() -> ArchConfig {
    ArchConfig::Mlp(MlpConfig {
        dim: 2,
        hidden: 16,
        blocks: 2,
        ratio: 2,
        time_dim: 8,
        cond_dim: None,
        labels: None,
    })
}

fn drive_arch() -> ArchConfig {
    ArchConfig::Transformer(TransformerConfig {
        dim: 160,
        tokens: 20,
        width: 12,
        heads: 3,
        layers: 2,
        ratio: 2,
        time_dim: 8,
        ctx_dim: Some(28),
        ctx_layers: 1,
        labels: None,
    })
}

/// `(out, counters)` of one run.
fn run_on(b: &mut dyn Backend, job: &Job, ch: &Chunk, d: usize) -> (Vec<f32>, dmc::backend::Counters) {
    let mut out = vec![f32::NAN; ch.rows() * d];
    let c = b.run(job, ch, &mut out).unwrap();
    (out, c)
}

#[test]
fn cg_chain_matches_cpu_cg() {
    let Some(ctx) = gpu_or_skip() else { return };
    let mut r = Rand::new(fresh_seed("cg chain"));
    let drive = task_by_name("drive").unwrap();
    let drive_s = TaskSurrogate::new(drive.as_ref());
    // (name, arch, classifier, k, rows, context tokens, steps, window, cfg, per_scene)
    type Case<'a> = (&'a str, ArchConfig, &'a dyn Classifier, usize, usize, usize, usize, (usize, usize));
    let cases: [(Case, Option<f32>, Option<u64>); 3] = [
        // toy2d's surrogate is a confident softmax over modes on a random network: through ten
        // guided moves it amplifies the engines' f32 rounding differences past 1e-4 for some
        // seeds (seed 1797550024718545037: 3.8e-4, on the code before the chain rewrite too; at
        // eta 0.3 still 1.1e-4 for seed 11), so the engine comparison uses the smooth `Pull`;
        // the surrogate's own gradient is checked in tests/guidance_cg.rs
        (("toy mlp", toy_arch(), &Pull, 4, 45, 0, 10, (250, 650)), None, None),
        (("drive transformer", drive_arch(), &drive_s, drive.modes(), 6, 5, 6, (1, 700)), None, None),
        // cfg and cg together, and a chunk that straddles scenes (the whole chunk's first
        // index picks the scene, as on the CPU engine)
        (("mlp cfg", mlp_arch(), &Pull, 3, 45, 0, 8, (300, 1000)), Some(2.0), Some(20)),
    ];
    for ((name, arch, cls, k, rows, m, steps, window), cfg, per_scene) in cases {
        let w = gpu_common::random_weights(&arch, r.word() as u64);
        let mut cpu = CpuBackend::new(Denoiser::<f32>::new(&arch, &w).unwrap(), Some(2)).unwrap();
        let mut gpu = GpuBackend::new(ctx.clone(), &arch, &w, Precision::F32).unwrap();
        let d = arch.dim();
        let norm = Normalizer {
            shift: (0..d).map(|i| 0.3 - 0.1 * (i % 5) as f32).collect(),
            scale: (0..d).map(|i| 0.6 + 0.4 * (i % 3) as f32).collect(),
        };
        let pr = prior(&mut r, k, d);
        let pl = plan(SamplerKind::Ddpm, steps, 0.0);
        let guided = pl.iter().filter(|c| window.0 <= c.t && c.t <= window.1 && c.noise > 0.0).count();
        assert!(guided > 0 && guided < pl.len(), "{name}: the window must cover some moves only");
        let mut inp = inputs(&mut r, &arch, rows, m, k);
        if let Some(kl) = arch.labels() {
            inp.labels.iter_mut().for_each(|l| *l %= kl as u32);
        }
        let ch = chunk(&arch, &inp, 10);
        let seed = r.word() as u64;
        let unguided = Job {
            plan: &pl,
            prior: &pr,
            seed,
            clip_x0: Some(2.5),
            cfg_scale: cfg,
            guidance: None,
            inpaint: None,
            to_x0: None,
        };
        let (plain, _) = run_on(&mut gpu, &unguided, &ch, d);
        let mut first_iter: Option<Vec<f32>> = None;
        for iters in [1, 2] {
            for scale in [1.5, 0.0] {
                let g = Guidance {
                    scale,
                    window,
                    iters,
                    classifier: cls,
                    normalizer: &norm,
                    per_scene: per_scene.unwrap_or(1 << 40),
                    has_scenes: per_scene.is_some(),
                    correct_x0: None,
                };
                let job = Job { guidance: Some(&g), ..unguided };
                let (want, cc) = run_on(&mut cpu, &job, &ch, d);
                let (got, gc) = run_on(&mut gpu, &job, &ch, d);
                assert_eq!(cc, gc, "{name} iters {iters}: counters");
                let passes = if cfg.is_some() { 2 } else { 1 };
                let fwd = rows * (passes * (pl.len() - guided) + iters * guided);
                assert_eq!((gc.forward_rows, gc.backward_rows), (fwd as u64, (rows * iters * guided) as u64));
                let e = rel_err(&got, &f64s(&want));
                eprintln!("cg {name} iters {iters} eta {scale}: rel err {e:.2e}");
                assert!(e <= GPU_F32, "cg {name} iters {iters} eta {scale}: rel err {e}");
                if scale == 0.0 && cfg.is_some() {
                    // a guided move evaluates the conditional pass only (no CFG mix), as on the CPU
                } else if scale == 0.0 {
                    let e = rel_err(&got, &f64s(&plain));
                    assert!(e <= GPU_F32, "{name}: eta = 0 vs unguided GPU: rel err {e}");
                } else {
                    assert!(rel_err(&got, &f64s(&plain)) > 1e-3, "{name}: eta {scale} must move the samples");
                    match &first_iter {
                        None => first_iter = Some(got.clone()),
                        Some(one) => assert!(one != &got, "{name}: a second iteration must refine the shift"),
                    }
                    // sub-chunks (odd sizes) give the same bits
                    let mut small = GpuBackend::new(ctx.clone(), &arch, &w, Precision::F32).unwrap();
                    small.set_max_rows(if cfg.is_some() { 14 } else { 4 });
                    let (parts, pc) = run_on(&mut small, &job, &ch, d);
                    assert_eq!(pc, gc, "{name}: chunked counters");
                    assert_eq!(got, parts, "{name} iters {iters}: cg in chunks differs");
                }
            }
        }
    }
}

#[test]
fn inpainting_matches_cpu_and_pins_exactly() {
    let Some(ctx) = gpu_or_skip() else { return };
    let mut r = Rand::new(fresh_seed("inpaint"));
    let arch = mlp_arch();
    let (d, c, rows) = (arch.dim(), arch.cond_dim().unwrap(), 37);
    let w = gpu_common::random_weights(&arch, r.word() as u64);
    let mut cpu = CpuBackend::new(Denoiser::<f32>::new(&arch, &w).unwrap(), Some(2)).unwrap();
    let mut gpu = GpuBackend::new(ctx.clone(), &arch, &w, Precision::F32).unwrap();
    let mut small = GpuBackend::new(ctx.clone(), &arch, &w, Precision::F32).unwrap();
    small.set_max_rows(10);
    // x[0] is pinned twice: the last pair wins, as on the CPU
    let ip = Inpaint {
        pairs: vec![(0, 0), (4, 2), (5, 1), (0, 2)],
        shift: vec![0.5, -1.25, 0.0, 2.0],
        scale: vec![1.5, 0.75, 3.0, 0.3],
    };
    let pr = prior(&mut r, 3, d);
    let pl = plan(SamplerKind::Ddpm, 8, 0.0);
    let mut inp = inputs(&mut r, &arch, rows, 0, 3);
    inp.labels.iter_mut().for_each(|l| *l %= 4);
    let ch = chunk(&arch, &inp, 1234);
    let norm = Normalizer { shift: vec![0.1; d], scale: vec![0.8; d] };
    let g = Guidance {
        scale: 1.0,
        window: (1, 600),
        iters: 2,
        classifier: &Pull,
        normalizer: &norm,
        per_scene: 1 << 40,
        has_scenes: false,
        correct_x0: None,
    };
    for (cfg, guidance) in [(None, None), (Some(1.5), None), (None, Some(&g))] {
        let job = Job {
            plan: &pl,
            prior: &pr,
            seed: r.word() as u64,
            clip_x0: None,
            cfg_scale: cfg,
            guidance,
            inpaint: Some(&ip),
            to_x0: None,
        };
        let (want, cc) = run_on(&mut cpu, &job, &ch, d);
        let (got, gc) = run_on(&mut gpu, &job, &ch, d);
        assert_eq!(cc, gc, "counters");
        let e = rel_err(&got, &f64s(&want));
        eprintln!("inpaint cfg {cfg:?} cg {}: rel err {e:.2e}", guidance.is_some());
        assert!(e <= GPU_F32, "inpaint cfg {cfg:?}: rel err {e}");
        for row in 0..rows {
            for (j, p) in [(0, 3), (4, 1), (5, 2)] {
                let v = (inp.cond[row * c + ip.pairs[p].1] - ip.shift[p]) / ip.scale[p];
                assert_eq!(got[row * d + j].to_bits(), v.to_bits(), "row {row} x[{j}]");
                assert_eq!(want[row * d + j].to_bits(), v.to_bits(), "cpu row {row} x[{j}]");
            }
        }
        let (parts, _) = run_on(&mut small, &job, &ch, d);
        assert_eq!(got, parts, "inpainting in chunks differs");
    }
    // the same refusals, word for word, as the CPU engine
    let job = |ip| Job {
        plan: &pl,
        prior: &pr,
        seed: 1,
        clip_x0: None,
        cfg_scale: None,
        guidance: None,
        inpaint: Some(ip),
        to_x0: None,
    };
    let bad = Inpaint { pairs: vec![(6, 0)], shift: vec![0.0], scale: vec![1.0] };
    let bad_col = Inpaint { pairs: vec![(1, 3)], shift: vec![0.0], scale: vec![1.0] };
    for ip in [&bad, &bad_col] {
        let mut out = vec![0f32; rows * d];
        let e = gpu.run(&job(ip), &ch, &mut out).unwrap_err().to_string();
        assert_eq!(e, cpu.run(&job(ip), &ch, &mut out).unwrap_err().to_string());
        assert!(e.contains(&format!("x[{}]", ip.pairs[0].0)), "{e}");
    }
    let plain = toy_arch();
    let w = gpu_common::random_weights(&plain, 3);
    let mut gpu = GpuBackend::new(ctx, &plain, &w, Precision::F32).unwrap();
    let mut cpu = CpuBackend::new(Denoiser::<f32>::new(&plain, &w).unwrap(), Some(2)).unwrap();
    let pr = prior(&mut r, 3, 2);
    let modes = vec![0u32; 4];
    let ch = Chunk { first_index: 0, modes: &modes, labels: None, cond: None, context: None };
    let ip = Inpaint { pairs: vec![(0, 0)], shift: vec![0.0], scale: vec![1.0] };
    let job = Job { prior: &pr, ..job(&ip) };
    let mut out = vec![0f32; 8];
    let e = gpu.run(&job, &ch, &mut out).unwrap_err().to_string();
    assert_eq!(e, cpu.run(&job, &ch, &mut out).unwrap_err().to_string());
    assert!(e.contains("inpainting needs a global condition"), "{e}");
}

/// SPEC §1.4a on both engines: a noise or velocity network's output converted to `xhat_0` in the
/// reverse kernel (and on the host for classifier guidance) matches the CPU engine, for every
/// method: coupled DDPM, DDIM with clipping, classifier-free guidance, classifier guidance
/// through the conversion, inpainting, and a transformer with context.
#[test]
fn every_prediction_type_matches_cpu_for_every_method() {
    use dmc::process::Prediction;
    let Some(ctx) = gpu_or_skip() else { return };
    let mut r = Rand::new(fresh_seed("prediction types"));
    let sched = Schedule::new(ScheduleKind::Linear, 1000).unwrap();
    let ip = Inpaint { pairs: vec![(1, 0), (3, 2)], shift: vec![0.5, -1.0], scale: vec![1.5, 0.75] };
    for pred in [Prediction::Eps, Prediction::V] {
        for (name, arch, m) in [("mlp", mlp_arch(), 0), ("transformer+context", tf_arch(true), 5)] {
            let w = gpu_common::random_weights(&arch, r.word() as u64);
            let mut cpu = CpuBackend::new(Denoiser::<f32>::new(&arch, &w).unwrap(), Some(2)).unwrap();
            let mut gpu = GpuBackend::new(ctx.clone(), &arch, &w, Precision::F32).unwrap();
            let (rows, d) = (29, arch.dim());
            let pr = prior(&mut r, 3, d);
            let norm = Normalizer { shift: vec![0.1; d], scale: vec![0.8; d] };
            let mut inp = inputs(&mut r, &arch, rows, m, 3);
            if let Some(kl) = arch.labels() {
                inp.labels.iter_mut().for_each(|l| *l %= kl as u32);
            }
            let ch = chunk(&arch, &inp, 77);
            let g = Guidance {
                scale: 1.5,
                window: (200, 700),
                iters: 2,
                classifier: &Pull,
                normalizer: &norm,
                per_scene: 1 << 40,
                has_scenes: false,
                correct_x0: None,
            };
            let mlp = matches!(arch, ArchConfig::Mlp(_));
            // (method, sampler, clip, cfg, cg, inpaint)
            let cases = [
                ("coupled ddpm", SamplerKind::Ddpm, None, None, false, false),
                ("ddim clip", SamplerKind::Ddim, Some(3.0f32), None, false, false),
                ("dpm++2m", SamplerKind::DpmPp2m, Some(4.0), None, false, false),
                ("dpm++2m-sde inpaint", SamplerKind::DpmPp2mSde, Some(4.0), None, false, mlp),
                // classifier guidance by the clean-prediction correction (SPEC §1.3a)
                ("ddim cg", SamplerKind::Ddim, Some(4.0), None, true, false),
                ("dpm++2m cg", SamplerKind::DpmPp2m, None, None, true, false),
                ("cfg", SamplerKind::Ddpm, Some(4.0), Some(2.0f32), false, false),
                ("cg", SamplerKind::Ddpm, Some(4.0), None, true, false),
                ("inpaint", SamplerKind::Ddpm, Some(4.0), None, false, mlp),
            ];
            for (method, kind, clip, cfg, cg, inpaint) in cases {
                if method.contains("inpaint") && !inpaint {
                    continue; // the transformer has no global condition to pin to
                }
                let pl = plan(kind, 10, 0.0);
                let conv = pred.plan_to_x0(&sched, &pl).unwrap();
                let weights: Vec<f64> =
                    pl.iter().map(|c| (1.0 - sched.abar(c.t)) / sched.abar(c.t).sqrt()).collect();
                // the correction multiplies the gradient by eta sigma^2 s_t^2 / a_t (up to 40 here
                // at eta 1.5): past 1 a pull towards a point overshoots and every guided move
                // multiplies the engines' rounding differences (3e-4 seen on one seed), so the
                // engines are compared at a stable scale
                let g_correct = Guidance { iters: 1, correct_x0: Some(&weights), scale: 0.02, ..g };
                let g = if kind == SamplerKind::Ddpm { &g } else { &g_correct };
                let job = Job {
                    plan: &pl,
                    prior: &pr,
                    seed: r.word() as u64,
                    clip_x0: clip,
                    cfg_scale: cfg,
                    guidance: cg.then_some(g),
                    inpaint: inpaint.then_some(&ip),
                    to_x0: Some(&conv),
                };
                let (want, cc) = run_on(&mut cpu, &job, &ch, d);
                let (got, gc) = run_on(&mut gpu, &job, &ch, d);
                assert_eq!(cc, gc, "{pred:?} {name} {method}: counters");
                let e = rel_err(&got, &f64s(&want));
                eprintln!("{pred:?} {name} {method}: rel err {e:.2e}");
                // DDPM's guided moves feed the VJP's rounding back into x twice per move (two
                // iterations), and eps's conversion multiplies x_t's by 1 / a_t (up to 12 in this
                // window): measured up to 1.3e-4 on some seeds, every other case below 1e-5
                let tol = if pred == Prediction::Eps && cg && kind == SamplerKind::Ddpm {
                    10.0 * GPU_F32
                } else {
                    GPU_F32
                };
                assert!(e <= tol, "{pred:?} {name} {method}: rel err {e}");
                if cg {
                    let (plain, _) = run_on(&mut cpu, &Job { guidance: None, ..job }, &ch, d);
                    let moved = rel_err(&plain, &f64s(&want));
                    assert!(moved > 1e-4, "{pred:?} {name} {method}: guidance moved the samples by {moved}");
                }
                // the conversion is really applied: the same network read as x0 differs
                let (as_x0, _) = run_on(&mut cpu, &Job { to_x0: None, ..job }, &ch, d);
                assert!(rel_err(&as_x0, &f64s(&want)) > 1e-2, "{pred:?} {name} {method}: no conversion");
            }
        }
    }
}
