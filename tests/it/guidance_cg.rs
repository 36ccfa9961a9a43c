//! Classifier guidance (CG) on the CPU engine — eta = 0 is unimodal sampling bitwise,
//! the guidance gradient equals finite differences of `log p(L | f(x_t))` through the whole
//! denoiser (f64), the engine adds exactly `eta Var grad` to the reverse mean, and the run's own
//! counters report one forward and one backward pass per guided move and iteration.

use crate::common::cli;

use dmc::backend::{Backend, Chunk, Job};
use dmc::guidance::{surrogate_cotangent, Classifier, Guidance, TaskSurrogate};
use dmc::model::{random_model, ModelFile, Normalizer};
use dmc::nn::{ArchConfig, Denoiser, Extra, MlpConfig, TransformerConfig};
use dmc::process::StepCoeffs;
use dmc::sampler::{table_of, CpuBackend, Method, ModelSpec, Modes, Request, Sampler, Summary};
use dmc::task::{task_by_name, Task};

fn toy_model() -> ModelFile {
    let arch = ArchConfig::Mlp(MlpConfig {
        dim: 2,
        hidden: 16,
        blocks: 2,
        ratio: 2,
        time_dim: 8,
        cond_dim: None,
        labels: None,
    });
    let mut m = random_model(arch, 4, 5);
    // a non-trivial normaliser, so the chain rule through it is exercised
    m.normalizer = Normalizer { shift: vec![0.3, -0.2], scale: vec![1.7, 0.6] };
    m
}

fn run(m: &ModelFile, task: &dyn Task, method: Method, f: impl Fn(&mut Request)) -> (Vec<f32>, Summary) {
    let spec = ModelSpec::from_model(m).unwrap();
    let mut b = CpuBackend::new(Denoiser::<f32>::new(&m.meta.arch, &m.weights).unwrap(), None).unwrap();
    let mut req = Request::new(Modes::Counts(vec![40, 0, 150, 10]));
    req.method = method;
    req.steps = Some(10);
    req.seed = 8;
    req.batch_size = 90;
    f(&mut req);
    let surrogate = TaskSurrogate::new(task);
    let mut out = Vec::new();
    let s = Sampler::new(&spec, &mut b)
        .with_classifier(&surrogate)
        .run(
            &req,
            &mut |blk| {
                out.extend_from_slice(blk.samples);
                Ok(())
            },
            &mut |_| {},
        )
        .unwrap();
    (out, s)
}

#[test]
fn cg_with_eta_zero_is_unimodal_sampling_bitwise() {
    let m = toy_model();
    let task = task_by_name("toy2d").unwrap();
    let (uni, su) = run(&m, task.as_ref(), Method::Unimodal, |_| {});
    for iters in [1, 3] {
        let (cg, sc) = run(&m, task.as_ref(), Method::Cg, |r| {
            r.guidance_scale = 0.0;
            r.guidance_iters = iters;
        });
        assert!(cg == uni, "eta = 0 with {iters} iterations differs from unimodal sampling");
        // cost accounting: one forward and one backward pass per guided move and iteration; of
        // the 10 moves the last one (to t = 0) has no variance, so it runs plain
        assert_eq!(su.forward_rows, 200 * 10);
        assert_eq!(su.backward_rows, 0);
        assert_eq!(sc.forward_rows, 200 * (1 + iters as u64 * 9));
        assert_eq!(sc.backward_rows, 200 * iters as u64 * 9);
    }
    let (cg, _) = run(&m, task.as_ref(), Method::Cg, |r| r.guidance_scale = 2.0);
    assert!(cg != uni && cg.iter().all(|v| v.is_finite()), "eta = 2 must move the samples");
    let (cg2, _) = run(&m, task.as_ref(), Method::Cg, |r| {
        r.guidance_scale = 2.0;
        r.guidance_iters = 2;
    });
    assert!(cg2 != cg, "a second iteration must refine the shift");
}

#[test]
fn the_guidance_window_limits_the_guided_moves_and_their_cost() {
    let m = toy_model();
    let task = task_by_name("toy2d").unwrap();
    // 10 trailing steps of T = 1000: t = 1000, 900, ..., 100; the window 250:650 holds 4 of them
    let (_, s) = run(&m, task.as_ref(), Method::Cg, |r| {
        r.guidance_scale = 1.0;
        r.guidance_window = Some((250, 650));
    });
    assert_eq!(s.backward_rows, 200 * 4);
    assert_eq!(s.forward_rows, 200 * 10);
}

#[test]
fn cg_requests_are_checked_before_any_work() {
    let m = toy_model();
    let spec = ModelSpec::from_model(&m).unwrap();
    let mut b = CpuBackend::new(Denoiser::<f32>::new(&m.meta.arch, &m.weights).unwrap(), None).unwrap();
    let task = task_by_name("toy2d").unwrap();
    let surrogate = TaskSurrogate::new(task.as_ref());
    type Edit = Box<dyn Fn(&mut Request)>;
    let cases: Vec<(Edit, &str)> = vec![
        (Box::new(|r| r.guidance_iters = 0), "--guidance-iters"),
        (Box::new(|r| r.guidance_window = Some((0, 10))), "--guidance-window 0:10"),
        (Box::new(|r| r.guidance_window = Some((10, 2000))), "T = 1000"),
        (Box::new(|r| r.guidance_scale = f64::NAN), "finite"),
        // DDPM scales by the move's variance: a window holding only noise-free moves guides none
        (Box::new(|r| r.guidance_window = Some((1, 50))), "variance"),
        // the clean-prediction correction of other samplers takes one gradient per move
        (
            Box::new(|r| {
                r.sampler = dmc::process::SamplerKind::Ddim;
                r.guidance_iters = 2
            }),
            "--guidance-iters > 1",
        ),
        (
            Box::new(|r| {
                r.sampler = dmc::process::SamplerKind::DpmPp2m;
                r.guidance_window = Some((1, 50))
            }),
            "holds none",
        ),
    ];
    for (f, want) in cases {
        let mut req = Request::new(Modes::Counts(vec![1, 1, 1, 1]));
        req.method = Method::Cg;
        req.steps = Some(10);
        f(&mut req);
        let e = Sampler::new(&spec, &mut b)
            .with_classifier(&surrogate)
            .run(&req, &mut |_| Ok(()), &mut |_| {})
            .unwrap_err();
        assert!(e.to_string().contains(want), "{want}: {e}");
        assert_eq!(e.exit_code(), 2);
    }
    // no classifier
    let mut req = Request::new(Modes::Counts(vec![1, 1, 1, 1]));
    req.method = Method::Cg;
    let e = Sampler::new(&spec, &mut b).run(&req, &mut |_| Ok(()), &mut |_| {}).unwrap_err();
    assert!(e.to_string().contains("classifier"), "{e}");
    // window and iterations belong to cg
    let mut req = Request::new(Modes::Counts(vec![1, 1, 1, 1]));
    req.guidance_iters = 2;
    let e = Sampler::new(&spec, &mut b).run(&req, &mut |_| Ok(()), &mut |_| {}).unwrap_err();
    assert!(e.to_string().contains("--method cg only"), "{e}");
}

/// `log p(target | denorm(f(x)))` for one row.
fn log_p(
    net: &Denoiser<f64>,
    x: &[f64],
    t: usize,
    extra: &Extra<f64>,
    c: &dyn Classifier,
    norm: &Normalizer,
    target: u32,
) -> f64 {
    let mut xh = net.forward_batch(x, 1, t, extra);
    norm.denormalize_row_f64(&mut xh);
    c.log_prob_grad(&xh, target, None).0
}

fn check_fd(m: &ModelFile, task: &dyn Task, extra: &Extra<f64>, coords: &[usize], t: usize, seed: u64) {
    let net = Denoiser::<f64>::new(&m.meta.arch, &m.weights).unwrap();
    let d = net.dim();
    let surrogate = TaskSurrogate::new(task);
    let mut r = seed;
    let mut next = || {
        r = r.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        ((r >> 11) as f64 / (1u64 << 53) as f64) * 2.0 - 1.0
    };
    let mut largest = 0f64;
    for target in 0..task.modes() as u32 {
        let x: Vec<f64> = (0..d).map(|_| next()).collect();
        let table = net.step_table(t);
        let xh = net.forward_batch(&x, 1, t, extra);
        let mut g = vec![0f64; d];
        surrogate_cotangent(&surrogate, &m.normalizer, &xh, target, None, &mut g);
        let grad = net.vjp(&x, 1, &table, extra, &g);
        for &i in coords {
            let h = 1e-5;
            let (mut xp, mut xm) = (x.clone(), x.clone());
            xp[i] += h;
            xm[i] -= h;
            let fd = (log_p(&net, &xp, t, extra, &surrogate, &m.normalizer, target)
                - log_p(&net, &xm, t, extra, &surrogate, &m.normalizer, target))
                / (2.0 * h);
            largest = largest.max(fd.abs());
            // relative 1e-5, with an absolute floor at the finite differences' own rounding
            let err = (grad[i] - fd).abs() / (1e-4 + fd.abs().max(grad[i].abs()));
            assert!(
                err < 1e-5,
                "{}: target {target}, x[{i}]: VJP {} vs finite differences {fd}",
                task.name(),
                grad[i]
            );
        }
    }
    assert!(largest > 1e-3, "{}: the gradients checked are all ~0 ({largest})", task.name());
}

#[test]
fn cg_gradient_equals_finite_differences_through_the_whole_denoiser_f64() {
    // mlp on toy2d's surrogate (the log posterior of the data's mode model), through a normaliser
    let m = toy_model();
    let task = task_by_name("toy2d").unwrap();
    check_fd(&m, task.as_ref(), &Extra::default(), &[0, 1], 370, 1);
    // transformer with scene context on drive's surrogate (soft steering and speed thresholds)
    let arch = ArchConfig::Transformer(TransformerConfig {
        dim: 160,
        tokens: 20,
        width: 12,
        heads: 3,
        layers: 2,
        ratio: 2,
        time_dim: 8,
        ctx_dim: Some(28),
        ctx_layers: 1,
        cond_dim: None,
        labels: None,
    });
    let mut m = random_model(arch, 9, 3);
    m.normalizer = Normalizer {
        shift: (0..160).map(|i| 0.01 * (i % 7) as f32).collect(),
        scale: (0..160).map(|i| 0.05 + 0.01 * (i % 5) as f32).collect(),
    };
    let net = Denoiser::<f64>::new(&m.meta.arch, &m.weights).unwrap();
    let tokens = 5;
    let ctx: Vec<f64> = (0..tokens * 28).map(|i| ((i * 37 % 23) as f64 / 23.0) - 0.5).collect();
    let mask = [true, true, false, true, false];
    let scene = net.encode_context(&ctx, &mask, tokens).unwrap();
    let extra = Extra { cond: None, labels: None, ctx: Some(&scene) };
    let task = task_by_name("drive").unwrap();
    check_fd(&m, task.as_ref(), &extra, &[0, 1, 77, 158, 159], 640, 2);
}

#[test]
fn the_engine_adds_eta_times_the_move_variance_times_the_gradient() {
    let m = toy_model();
    let task = task_by_name("toy2d").unwrap();
    let surrogate = TaskSurrogate::new(task.as_ref());
    let net = Denoiser::<f32>::new(&m.meta.arch, &m.weights).unwrap();
    let mut b = CpuBackend::new(net.clone(), Some(2)).unwrap();
    let spec = ModelSpec::from_model(&m).unwrap();
    let prior = table_of(&dmc::prior::Prior::standard(4, 2));
    let modes: Vec<u32> = (0..37).map(|i| i % 4).collect();
    let chunk = Chunk { first_index: 3, modes: &modes, labels: None, cond: None, context: None };
    let step = StepCoeffs { t: 420, s: 419, a_x0: 0.3, a_xt: 0.9, a_mu: 0.0, noise: 0.25, a_prev: 0.0 };
    let eta = 1.5;
    let g = Guidance {
        scale: eta,
        window: (1, 1000),
        iters: 1,
        classifier: &surrogate,
        normalizer: &spec.normalizer,
        per_scene: 37,
        has_scenes: false,
        correct_x0: None,
    };
    let run = |b: &mut CpuBackend<Denoiser<f32>>, plan: &[StepCoeffs], guided: bool| {
        let job = Job {
            plan,
            prior: &prior,
            start_shift: 1.0,
            seed: 99,
            clip_x0: None,
            cfg_scale: None,
            guidance: guided.then_some(&g),
            inpaint: None,
            to_x0: None,
        };
        let mut out = vec![0f32; 37 * 2];
        let c = b.run(&job, &chunk, &mut out).unwrap();
        (out, c)
    };
    let (x_t, _) = run(&mut b, &[], false);
    let (plain, _) = run(&mut b, &[step], false);
    let (guided, c) = run(&mut b, &[step], true);
    assert_eq!((c.forward_rows, c.backward_rows), (37, 37));
    // the expected shift, computed outside the engine: the gradient of
    // log p(L | denorm(f(x_t))) by central finite differences of the f64 denoiser's forward (no
    // VJP, no cotangent code of the engine's)
    let net64 = Denoiser::<f64>::new(&m.meta.arch, &m.weights).unwrap();
    let var = 0.25f64 * 0.25;
    let h = 1e-5;
    let mut moved = 0f64;
    for r in 0..37 {
        let x: Vec<f64> = x_t[2 * r..2 * r + 2].iter().map(|&v| v as f64).collect();
        for j in 0..2 {
            let (mut xp, mut xm) = (x.clone(), x.clone());
            xp[j] += h;
            xm[j] -= h;
            let lp =
                |x: &[f64]| log_p(&net64, x, 420, &Extra::default(), &surrogate, &m.normalizer, modes[r]);
            let grad = (lp(&xp) - lp(&xm)) / (2.0 * h);
            let i = 2 * r + j;
            let want = plain[i] as f64 + eta * var * grad;
            moved = moved.max((want - plain[i] as f64).abs());
            // f32 engine against an f64 reference: f32 rounding of O(1) values plus the
            // finite differences' own error (~1e-9 here)
            assert!(
                (guided[i] as f64 - want).abs() < 1e-5 * (1.0 + want.abs()),
                "row {r}: {} vs {want}",
                guided[i]
            );
        }
    }
    assert!(moved > 1e-3, "the guidance shift is too small to test ({moved})");
    assert!(guided != plain);
}

#[test]
fn cli_cg_reports_forward_and_backward_passes_and_checks_its_flags() {
    let dir = tempfile::tempdir().unwrap();
    let dmc = |args: &[&str]| cli::dmc(args, dir.path());
    let (code, out, err) = dmc(&[
        "sample",
        "--method",
        "cg",
        "--guidance-scale",
        "2",
        "--guidance-iters",
        "2",
        "--guidance-window",
        "1:500",
        "--sampler",
        "ddpm",
        "--steps",
        "20",
        "--mode",
        "1",
        "-n",
        "50",
        "--json",
        "--backend",
        "cpu",
        "-o",
        "cg.safetensors",
    ]);
    assert_eq!(code, 0, "{err}");
    let v: serde_json::Value = serde_json::from_str(out.trim()).unwrap();
    // 20 trailing steps of 1000: t = 1000, 950, ..., 50; 10 of them in 1..=500, of which the
    // last (to t = 0) has no variance: 9 guided moves of 2 iterations each
    assert_eq!(v["network_evaluations"]["backward_rows"], 50 * 2 * 9);
    assert_eq!(v["network_evaluations"]["forward_rows"], 50 * (11 + 2 * 9));
    assert!(v["seconds_per_trajectory"].as_f64().unwrap() > 0.0);
    for (args, want) in [
        (vec!["--guidance-window", "9:3"], "--guidance-window `9:3`"),
        (vec!["--guidance-window", "x"], "expected A:B"),
        (vec!["--guidance-iters", "0"], "--guidance-iters"),
        (vec!["--sampler", "ddim", "--guidance-iters", "2"], "--guidance-iters > 1"),
        (vec!["--classifier", "drive"], "--classifier drive"),
        (vec!["--classifier", "nope"], "nope"),
    ] {
        let mut a = vec!["sample", "--method", "cg", "--steps", "5", "-n", "3", "-o", "bad.safetensors"];
        a.extend(args);
        let (code, _, err) = dmc(&a);
        assert_eq!(code, 2, "{a:?}: {err}");
        assert!(err.contains(want), "{a:?}: {err}");
        assert_eq!(err.trim().lines().count(), 1, "{err}");
        assert!(!dir.path().join("bad.safetensors").exists());
    }
}

/// A classifier with a fixed gradient, to probe the cotangent's handling of its magnitude.
struct Fixed(f64);

impl Classifier for Fixed {
    fn log_prob_grad(&self, x: &[f64], _target: u32, _scene: Option<usize>) -> (f64, Vec<f64>) {
        (0.0, vec![self.0; x.len()])
    }
}

#[test]
fn negligible_and_non_finite_cotangents_are_flushed_to_zero() {
    // a confident classifier's gradient underflows towards f32 subnormals, which would make the
    // whole backward pass crawl: such entries (and non-finite ones) become exact zeros
    let norm = Normalizer { shift: vec![0.0, 1.0], scale: vec![2.0, 0.5] };
    let mut g = [1f32; 2];
    for (grad, want) in [
        (1e-40, [0.0, 0.0]),
        (1.5e-30, [3e-30, 0.0]),
        (f64::NAN, [0.0, 0.0]),
        (f64::INFINITY, [0.0, 0.0]),
        (1e-3, [2e-3, 5e-4]),
    ] {
        surrogate_cotangent(&Fixed(grad), &norm, &[0.5f32, -0.5], 0, None, &mut g);
        assert_eq!(g, want.map(|v: f64| v as f32), "gradient {grad:e}");
        assert!(g.iter().all(|v| *v == 0.0 || v.is_normal()), "{g:?}");
    }
}
