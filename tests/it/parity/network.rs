//! One network evaluation and its vector-Jacobian product on each engine against the engine one
//! step more exact (GPU against `nn::Denoiser<f32>`, the CPU network against itself in f64), and
//! the network-level behaviour every engine shares (masked scenes, bad inputs); the GPU engine's
//! own record (`forward_tape` / `vjp_tape`), row splitting, profiling and adapter choice.

use dmc::backend::{Chunk, SceneRef};
use dmc::gpu::{AdapterChoice, GpuBackend, GpuContext, Precision};
use dmc::nn::{ArchConfig, Denoiser, Extra, Scalar};
use dmc::process::SamplerKind;
use dmc::tensor::Weights;
use dmc::testing::{rel_err_floor, tol};

use crate::parity::engine::*;

/// A network on an engine.
enum Net {
    Cpu(Box<Denoiser<f32>>),
    Gpu(Box<GpuBackend>),
}

/// The CPU network in `F`: `xhat_0` for `x` at step `t` with the chunk's inputs (and, with a
/// cotangent `g`, the VJP instead), as f64.
fn cpu_eval<F: Scalar>(den: &Denoiser<F>, x: &[f32], t: usize, ch: &Chunk, g: Option<&[f32]>) -> Vec<f64> {
    let cv = |v: &[f32]| v.iter().map(|&a| F::from_f64(a as f64)).collect::<Vec<F>>();
    let scene = ch
        .context
        .filter(|_| den.arch().ctx_dim().is_some())
        .map(|s| den.encode_context(&cv(s.features), s.mask, s.tokens).unwrap());
    let cond = ch.cond.map(cv);
    let extra = Extra { cond: cond.as_deref(), labels: ch.labels, ctx: scene.as_ref() };
    let out = match g {
        None => den.forward_batch(&cv(x), ch.rows(), t, &extra),
        Some(g) => den.vjp(&cv(x), ch.rows(), &den.step_table(t), &extra, &cv(g)),
    };
    out.iter().map(|&v| Scalar::to_f64(v)).collect()
}

/// The engine's network, its reference (`nn::Denoiser` in f32, or in f64 for the CPU engine)
/// and the (forward, VJP) tolerances it is held to.
/// A reference evaluation: `(x, t, chunk, cotangent)` to the forward (or VJP) in f64.
type Reference = Box<dyn Fn(&[f32], usize, &Chunk, Option<&[f32]>) -> Vec<f64>>;

fn nets(e: &Engine, arch: &ArchConfig, w: &Weights) -> (Net, Reference, f64, f64) {
    match e {
        Engine::Cpu => {
            let r = Denoiser::<f64>::new(arch, w).unwrap();
            let net = Net::Cpu(Box::new(Denoiser::<f32>::new(arch, w).unwrap()));
            (net, Box::new(move |x, t, ch, g| cpu_eval(&r, x, t, ch, g)), tol::F32_ENGINE, tol::F32_GRAD)
        }
        Engine::Gpu(c, p) => {
            let r = Denoiser::<f32>::new(arch, w).unwrap();
            let net = Net::Gpu(Box::new(GpuBackend::new(c.clone(), arch, w, *p).unwrap()));
            let t = if *p == Precision::F16 { tol::GPU_F16 } else { tol::GPU_F32 };
            (net, Box::new(move |x, s, ch, g| cpu_eval(&r, x, s, ch, g)), t, t)
        }
    }
}

impl Net {
    fn denoise(&mut self, x: &[f32], t: usize, ch: &Chunk) -> Vec<f32> {
        match self {
            Net::Cpu(d) => cpu_eval(d, x, t, ch, None).iter().map(|&v| v as f32).collect(),
            Net::Gpu(g) => g.denoise(x, t, ch).unwrap(),
        }
    }

    /// The VJP; on the GPU through its record, checking the record's life on the way: the
    /// recorded forward equals `denoise`, which discards the record.
    fn vjp(&mut self, x: &[f32], t: usize, ch: &Chunk, g: &[f32]) -> Vec<f32> {
        match self {
            Net::Cpu(d) => cpu_eval(d, x, t, ch, Some(g)).iter().map(|&v| v as f32).collect(),
            Net::Gpu(gpu) => {
                let xhat = gpu.forward_tape(x, t, ch).unwrap();
                assert_eq!(xhat, gpu.denoise(x, t, ch).unwrap(), "the recorded forward differs from denoise");
                assert!(gpu.vjp_tape(g).is_err(), "a record survived another evaluation");
                gpu.forward_tape(x, t, ch).unwrap();
                gpu.vjp_tape(g).unwrap()
            }
        }
    }

    /// A second cotangent: on the GPU on the same record.
    fn vjp_again(&mut self, x: &[f32], t: usize, ch: &Chunk, g: &[f32]) -> Vec<f32> {
        match self {
            Net::Cpu(_) => self.vjp(x, t, ch, g),
            Net::Gpu(gpu) => gpu.vjp_tape(g).unwrap(),
        }
    }
}

fn forward(e: &Engine) {
    let mut r = Rand::new(fresh_seed("forward"));
    // (arch, context tokens, run in f16 too: one batch per architecture, the f16 kernels being
    // the f32 ones with f16 operands)
    for (arch, m, f16) in [
        (mlp_arch(), 0, true),
        (tf_arch(false), 0, true),
        (tf_cond_arch(), 0, true),
        (tf_arch(true), 7, true),
        (tf_arch(true), 1, false),
        (tf_arch(true), 0, false),
        (tf_arch(true), 100, false),
    ] {
        if e.is_f16() && !f16 {
            continue;
        }
        let w = random_weights(&arch, r.word() as u64);
        let (mut net, reference, tol, _) = nets(e, &arch, &w);
        // the f16 path really is f16: not bit-equal to f32
        let mut f32_net =
            e.is_f16().then(|| GpuBackend::new(e.ctx().clone(), &arch, &w, Precision::F32).unwrap());
        let batches: &[usize] = if e.is_f16() { &[37] } else { &[1, 37, 130] };
        for &rows in batches {
            let inp = inputs(&mut r, &arch, rows, m, 2);
            let ch = chunk(&arch, &inp, 0);
            let x = r.normals(rows * arch.dim(), 1.0);
            for t in [1, 431, 1000] {
                let got = net.denoise(&x, t, &ch);
                let e = rel_err(&got, &reference(&x, t, &ch, None));
                assert!(e <= tol, "{arch:?} rows {rows} m {m} t {t}: rel err {e}");
                if let Some(g32) = f32_net.as_mut() {
                    assert_ne!(got, g32.denoise(&x, t, &ch).unwrap(), "f16 forward equals f32");
                }
            }
        }
    }
}
engines!(forward: cpu, gpu_f32, gpu_f16);

/// One VJP case: the engine's VJP (and a second cotangent) against the reference's.
fn vjp_case(
    r: &mut Rand,
    e: &Engine,
    arch: &ArchConfig,
    w: &Weights,
    cases: &[(usize, usize)],
    mask: &[bool],
) {
    let (mut net, reference, _, tol) = nets(e, arch, w);
    let cases = if e.is_f16() { &[(37, 400)] } else { cases };
    let (d, c, m) = (arch.dim(), arch.ctx_dim().unwrap_or(0), mask.len());
    for &(rows, t) in cases {
        let mut feats = r.normals(m * c, 1.0);
        for j in (0..m).filter(|&j| !mask[j]) {
            feats[j * c..(j + 1) * c].iter_mut().for_each(|v| *v = f32::NAN); // must not matter
        }
        let labels: Vec<u32> = (0..rows).map(|_| r.below(arch.labels().unwrap_or(0) as u32 + 1)).collect();
        let cond = r.normals(rows * arch.cond_dim().unwrap_or(0), 1.0);
        let modes = vec![0u32; rows];
        let x = r.normals(rows * d, 1.0);
        let g = r.normals(rows * d, 1.0);
        let ch = Chunk {
            first_index: 0,
            modes: &modes,
            labels: arch.labels().map(|_| &labels[..]),
            cond: arch.cond_dim().map(|_| &cond[..]),
            context: arch.ctx_dim().map(|_| SceneRef { tokens: m, features: &feats, mask }),
        };
        let want = reference(&x, t, &ch, Some(&g));
        let got = net.vjp(&x, t, &ch, &g);
        // Relative to the larger of the result and 1% of the cotangent: a VJP that cancels to
        // near zero (one row of D = 1, say) would otherwise turn f32 rounding of its terms into
        // a large relative error (seed 1797605520675120653: 3.8e-4 on a result far below |g|).
        let floor = 1e-2 * g.iter().fold(0.0f64, |a, &v| a.max((v as f64).abs()));
        let err = rel_err_floor(&got, &want, floor);
        eprintln!("vjp rows {rows} t {t} m {m}: rel err {err:.2e}");
        assert!(err <= tol, "vjp {arch:?} rows {rows} t {t} mask {mask:?}: rel err {err}");
        let g2: Vec<f32> = g.iter().map(|v| -2.0 * v).collect();
        let got2 = net.vjp_again(&x, t, &ch, &g2);
        let e2 = rel_err_floor(&got2, &want.iter().map(|&v| -2.0 * v).collect::<Vec<_>>(), 2.0 * floor);
        assert!(e2 <= tol, "second cotangent: rel err {e2}");
    }
}

fn vjp_mlp(e: &Engine) {
    let mut r = Rand::new(fresh_seed("vjp mlp"));
    for arch in [mlp(3, None, None), mlp(13, Some(5), Some(4)), mlp(13, None, Some(3)), mlp(1, Some(2), None)]
    {
        // f16: one case of each architecture (the f16 kernels are the f32 ones with f16 operands)
        if e.is_f16() && arch != mlp(13, Some(5), Some(4)) {
            continue;
        }
        let w = random_weights(&arch, r.word() as u64);
        vjp_case(&mut r, e, &arch, &w, &[(1, 1), (7, 500), (130, 1000)], &[]);
    }
}
engines!(vjp_mlp: cpu, gpu_f32, gpu_f16);

fn vjp_transformer(e: &Engine) {
    let mut r = Rand::new(fresh_seed("vjp transformer"));
    let some_masked = [true, false, true, true, false, true, true];
    let cases: Vec<(ArchConfig, Vec<bool>)> = vec![
        (tf(3, 2, 1, None, None), vec![]),
        (tf(5, 3, 3, None, Some(4)), vec![]),
        (tf(3, 2, 3, Some(4), Some(2)), some_masked.to_vec()),
        (tf(3, 2, 1, Some(4), None), vec![false; 4]), // a fully masked scene
        (tf(6, 1, 3, Some(3), None), vec![true]),
        (tf_cond_arch(), vec![]),
    ];
    for (arch, mask) in cases {
        if e.is_f16() && arch != tf(3, 2, 3, Some(4), Some(2)) {
            continue;
        }
        let w = random_weights(&arch, r.word() as u64);
        vjp_case(&mut r, e, &arch, &w, &[(1, 1000), (7, 1), (130, 321)], &mask);
    }
}
engines!(vjp_transformer: cpu, gpu_f32, gpu_f16);

/// A scene whose tokens are all masked acts as an empty scene, exactly.
fn all_context_masked_equals_no_context_tokens(e: &Engine) {
    let mut r = Rand::new(fresh_seed("all masked"));
    let arch = tf_arch(true);
    let w = random_weights(&arch, 5);
    let (mut net, ..) = nets(e, &arch, &w);
    let rows = 9;
    let mut inp = inputs(&mut r, &arch, rows, 6, 2);
    inp.mask = vec![false; 6];
    let x = r.normals(rows * arch.dim(), 1.0);
    let a = net.denoise(&x, 250, &chunk(&arch, &inp, 0));
    let mut empty = inputs(&mut r, &arch, rows, 0, 2);
    empty.labels = inp.labels.clone();
    let b = net.denoise(&x, 250, &chunk(&arch, &empty, 0));
    assert_eq!(a, b, "a scene whose tokens are all masked must act as an empty scene");
}
engines!(all_context_masked_equals_no_context_tokens: cpu, gpu_f32);

/// A bad label, a mode out of range and a missing weight are errors, not panics.
fn bad_inputs_are_errors_not_panics(e: &Engine) {
    let arch = mlp_arch();
    let w = random_weights(&arch, 3);
    let mut eng = e.backend(&arch, &w);
    let mut r = Rand::new(2);
    let pr = prior(&mut r, 2, 6);
    let pl = plan(SamplerKind::Ddpm, 2, 0.0);
    let mut inp = inputs(&mut r, &arch, 4, 0, 2);
    inp.labels[1] = 9;
    let mut out = vec![0f32; 24];
    let job = plain_job(&pl, &pr, 1);
    assert!(eng.run(&job, &chunk(&arch, &inp, 0), &mut out).unwrap_err().to_string().contains("label 9"));
    inp.labels[1] = 0;
    inp.modes[0] = 5;
    assert!(eng.run(&job, &chunk(&arch, &inp, 0), &mut out).is_err());
    let mut missing = w.clone();
    missing.remove("blocks.1.l2.bias");
    let err = match e {
        Engine::Cpu => Denoiser::<f32>::new(&arch, &missing).unwrap_err().to_string(),
        Engine::Gpu(c, p) => GpuBackend::new(c.clone(), &arch, &missing, *p).unwrap_err().to_string(),
    };
    assert!(err.contains("blocks.1.l2.bias"), "{err}");
}
engines!(bad_inputs_are_errors_not_panics: cpu, gpu_f32);

/// The GPU VJP split into row pieces gives the same bits, and wrong sizes are errors.
fn vjp_splits_rows_and_checks_inputs(e: &Engine) {
    let mut r = Rand::new(fresh_seed("vjp split"));
    let arch = tf(3, 2, 3, Some(4), Some(2));
    let w = random_weights(&arch, 9);
    let cpu = Denoiser::<f32>::new(&arch, &w).unwrap();
    let mut gpu = GpuBackend::new(e.ctx().clone(), &arch, &w, Precision::F32).unwrap();
    let (rows, d, m) = (20, arch.dim(), 5);
    let mask = [true, true, false, true, true];
    let feats = r.normals(m * 4, 1.0);
    let labels: Vec<u32> = (0..rows as u32).map(|i| i % 3).collect();
    let modes = vec![0u32; rows];
    let x = r.normals(rows * d, 1.0);
    let g = r.normals(rows * d, 1.0);
    let ch = Chunk {
        first_index: 0,
        modes: &modes,
        labels: Some(&labels),
        cond: None,
        context: Some(SceneRef { tokens: m, features: &feats, mask: &mask }),
    };
    let (xhat, whole) = gpu.vjp(&x, 200, &ch, &g).unwrap();
    gpu.set_max_rows(6);
    assert_eq!(gpu.max_vjp_rows(), 6);
    let (xhat6, parts) = gpu.vjp(&x, 200, &ch, &g).unwrap();
    assert_eq!(whole, parts, "rows split in sixes differ");
    assert_eq!(xhat, xhat6);
    let err = rel_err(&whole, &cpu_eval(&cpu, &x, 200, &ch, Some(&g)));
    assert!(err <= tol::GPU_F32, "split vjp: rel err {err}");
    // wrong sizes are errors, not panics
    assert!(gpu.vjp(&x[1..], 200, &ch, &g).is_err());
    assert!(gpu.forward_tape(&x, 200, &ch).is_err(), "20 rows > max_vjp_rows 6");
    let small = Chunk { modes: &modes[..6], labels: Some(&labels[..6]), ..ch };
    gpu.forward_tape(&x[..6 * d], 200, &small).unwrap();
    assert!(gpu.vjp_tape(&g).is_err(), "cotangent of 20 rows for a record of 6");
}
engines!(vjp_splits_rows_and_checks_inputs: gpu_f32);

fn profile_reports_kernels(e: &Engine) {
    let ctx = e.ctx();
    let arch = mlp_arch();
    let w = random_weights(&arch, 3);
    let mut gpu = GpuBackend::new(ctx.clone(), &arch, &w, Precision::F32).unwrap();
    dmc::backend::Backend::set_profiling(&mut gpu, true);
    let mut r = Rand::new(1);
    let pr = prior(&mut r, 2, 6);
    let pl = plan(SamplerKind::Ddpm, 4, 0.0);
    let inp = inputs(&mut r, &arch, 8, 0, 2);
    let mut out = vec![0f32; 8 * 6];
    dmc::backend::Backend::run(&mut gpu, &plain_job(&pl, &pr, 1), &chunk(&arch, &inp, 0), &mut out).unwrap();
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
engines!(profile_reports_kernels: gpu_f32);

fn adapter_selection_rules(e: &Engine) {
    let ctx = e.ctx();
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
    let err = GpuContext::new(&AdapterChoice::Named("no-such-adapter-xyz".into())).unwrap_err().to_string();
    assert!(err.contains("no adapter matches"), "{err}");
    let json = serde_json::to_string(&list).unwrap();
    assert!(json.contains("max_storage_binding"));
}
engines!(adapter_selection_rules: gpu_f32);
