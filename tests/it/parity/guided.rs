//! Classifier guidance (CG) and inpainting, one body each, on every engine: a GPU engine against
//! the CPU engine, every engine against the methods' own properties (eta 0 is the unguided chain,
//! a guided move moves the samples, a second iteration refines it, pins are exact, bad requests
//! are refused in the same words).

use dmc::backend::{Backend, Chunk, Inpaint, Job};
use dmc::guidance::{Classifier, Guidance, TaskSurrogate};
use dmc::model::Normalizer;
use dmc::nn::ArchConfig;
use dmc::process::SamplerKind;
use dmc::task::task_by_name;
use dmc::testing::tol;

use crate::parity::engine::*;
use crate::parity::prediction::each_type;

fn cg(e: &Engine) {
    let mut r = Rand::new(fresh_seed("cg chain"));
    let drive = task_by_name("drive").unwrap();
    let drive_s = TaskSurrogate::new(drive.as_ref());
    // (name, arch, classifier, k, rows, context tokens, steps, window)
    type Case<'a> = (&'a str, ArchConfig, &'a dyn Classifier, usize, usize, usize, usize, (usize, usize));
    // and (cfg, per_scene)
    let cases: [(Case, Option<f32>, Option<u64>); 3] = [
        // toy2d's surrogate is a confident softmax over modes on a random network: through ten
        // guided moves it amplifies the engines' f32 rounding differences past 1e-4 for some
        // seeds (seed 1797550024718545037: 3.8e-4, on the code before the chain rewrite too; at
        // eta 0.3 still 1.1e-4 for seed 11), so the engine comparison uses the smooth `Pull`;
        // the surrogate's own gradient is checked in tests/it/guidance_cg.rs
        (("toy mlp", toy_arch(), &Pull, 4, 45, 0, 10, (250, 650)), None, None),
        (("drive transformer", drive_arch(), &drive_s, drive.modes(), 6, 5, 6, (1, 700)), None, None),
        // cfg and cg together, and a chunk that straddles scenes (the whole chunk's first
        // index picks the scene, on every engine)
        (("mlp cfg", mlp_arch(), &Pull, 3, 45, 0, 8, (300, 1000)), Some(2.0), Some(20)),
    ];
    for ((name, arch, cls, k, rows, m, steps, window), cfg, per_scene) in cases {
        let w = random_weights(&arch, r.word() as u64);
        let mut eng = e.backend(&arch, &w);
        let d = arch.dim();
        let norm = Normalizer {
            shift: (0..d).map(|i| 0.3 - 0.1 * (i % 5) as f32).collect(),
            scale: (0..d).map(|i| 0.6 + 0.4 * (i % 3) as f32).collect(),
        };
        let pr = prior(&mut r, k, d);
        let pl = plan(SamplerKind::Ddpm, steps, 0.0);
        let guided = pl.iter().filter(|c| window.0 <= c.t && c.t <= window.1 && c.noise > 0.0).count();
        assert!(guided > 0 && guided < pl.len(), "{name}: the window must cover some moves only");
        let inp = real_label_inputs(&mut r, &arch, rows, m, k);
        let ch = chunk(&arch, &inp, 10);
        let unguided = Job { clip_x0: Some(2.5), cfg_scale: cfg, ..plain_job(&pl, &pr, r.word() as u64) };
        let (plain, _) = run_on(eng.as_mut(), &unguided, &ch, d);
        let mut first_iter: Option<Vec<f32>> = None;
        for iters in [1, 2] {
            for scale in [1.5, 0.0] {
                let g = Guidance {
                    classifier: cls,
                    per_scene: per_scene.unwrap_or(1 << 40),
                    has_scenes: per_scene.is_some(),
                    ..pull(&norm, scale, window, iters)
                };
                let job = Job { guidance: Some(&g), ..unguided };
                let what = format!("cg {name} iters {iters} eta {scale}");
                // drive's surrogate is a confident classifier: through two iterations per move
                // some random networks amplify f32 rounding past 1e-4 (3.4e-4 for seed 32), so
                // the engines are held to the chain's own conditioning
                let mut reference = conditioned_reference(e, &arch, &w, &job, &ch, d, &what);
                let (got, gc) = run_and_compare(eng.as_mut(), reference.as_mut(), &job, &ch, d, &what);
                let passes = if cfg.is_some() { 2 } else { 1 };
                let fwd = rows * (passes * (pl.len() - guided) + iters * guided);
                assert_eq!((gc.forward_rows, gc.backward_rows), (fwd as u64, (rows * iters * guided) as u64));
                if scale == 0.0 && cfg.is_some() {
                    // a guided move evaluates the conditional pass only (no CFG mix)
                } else if scale == 0.0 {
                    let err = rel_err(&got, &f64s(&plain));
                    assert!(err <= tol::GPU_F32, "{name}: eta = 0 vs unguided: rel err {err}");
                } else {
                    assert!(rel_err(&got, &f64s(&plain)) > 1e-3, "{name}: eta {scale} must move the samples");
                    match &first_iter {
                        None => first_iter = Some(got.clone()),
                        Some(one) => assert!(one != &got, "{name}: a second iteration must refine the shift"),
                    }
                    // sub-chunks (odd sizes) give the same bits
                    if let Some(mut small) = e.chunked(&arch, &w, if cfg.is_some() { 14 } else { 4 }) {
                        let (parts, pc) = run_on(small.as_mut(), &job, &ch, d);
                        assert_eq!(pc, gc, "{name}: chunked counters");
                        assert_eq!(got, parts, "{name} iters {iters}: cg in chunks differs");
                    }
                }
            }
        }
    }
    each_type(
        e,
        "cg",
        &[
            // classifier guidance by the clean-prediction correction (docs/method.md, "Methods and guidance")
            ("ddim cg", SamplerKind::Ddim, Some(4.0), None, true, false),
            ("dpm++2m cg", SamplerKind::DpmPp2m, None, None, true, false),
            ("cg", SamplerKind::Ddpm, Some(4.0), None, true, false),
        ],
    );
}
engines!(cg: cpu, gpu_f32);

fn inpaint(e: &Engine) {
    let mut r = Rand::new(fresh_seed("inpaint"));
    let arch = mlp_arch();
    let (d, c, rows) = (arch.dim(), arch.cond_dim().unwrap(), 37);
    let w = random_weights(&arch, r.word() as u64);
    let mut eng = e.backend(&arch, &w);
    let mut reference = e.chain_reference(&arch, &w, tol::GPU_F32);
    let mut small = e.chunked(&arch, &w, 10);
    // x[0] is pinned twice: the last pair wins
    let ip = Inpaint {
        pairs: vec![(0, 0), (4, 2), (5, 1), (0, 2)],
        shift: vec![0.5, -1.25, 0.0, 2.0],
        scale: vec![1.5, 0.75, 3.0, 0.3],
    };
    let pr = prior(&mut r, 3, d);
    let pl = plan(SamplerKind::Ddpm, 8, 0.0);
    let inp = real_label_inputs(&mut r, &arch, rows, 0, 3);
    let ch = chunk(&arch, &inp, 1234);
    let norm = Normalizer { shift: vec![0.1; d], scale: vec![0.8; d] };
    let g = pull(&norm, 1.0, (1, 600), 2);
    for (cfg, guidance) in [(None, None), (Some(1.5), None), (None, Some(&g))] {
        let job =
            Job { cfg_scale: cfg, guidance, inpaint: Some(&ip), ..plain_job(&pl, &pr, r.word() as u64) };
        let what = format!("inpaint cfg {cfg:?} cg {}", guidance.is_some());
        let (got, _) = run_and_compare(eng.as_mut(), reference.as_mut(), &job, &ch, d, &what);
        for row in 0..rows {
            for (j, p) in [(0, 3), (4, 1), (5, 2)] {
                let v = (inp.cond[row * c + ip.pairs[p].1] - ip.shift[p]) / ip.scale[p];
                assert_eq!(got[row * d + j].to_bits(), v.to_bits(), "{what}: row {row} x[{j}]");
            }
        }
        if let Some(small) = small.as_mut() {
            assert_eq!(got, run_on(small.as_mut(), &job, &ch, d).0, "inpainting in chunks differs");
        }
    }
    // the refusals name the pair; a GPU engine's are the CPU engine's, word for word
    let job = |ip| Job { inpaint: Some(ip), ..plain_job(&pl, &pr, 1) };
    let bad = Inpaint { pairs: vec![(6, 0)], shift: vec![0.0], scale: vec![1.0] };
    let bad_col = Inpaint { pairs: vec![(1, 3)], shift: vec![0.0], scale: vec![1.0] };
    for ip in [&bad, &bad_col] {
        let err = refusal(eng.as_mut(), reference.as_mut(), &job(ip), &ch);
        assert!(err.contains(&format!("x[{}]", ip.pairs[0].0)), "{err}");
    }
    let plain = toy_arch();
    let w = random_weights(&plain, 3);
    let mut eng = e.backend(&plain, &w);
    let mut reference = e.chain_reference(&plain, &w, tol::GPU_F32);
    let pr = prior(&mut r, 3, 2);
    let modes = vec![0u32; 4];
    let ch = Chunk { first_index: 0, modes: &modes, labels: None, cond: None, context: None };
    let ip = Inpaint { pairs: vec![(0, 0)], shift: vec![0.0], scale: vec![1.0] };
    let err = refusal(eng.as_mut(), reference.as_mut(), &Job { prior: &pr, ..job(&ip) }, &ch);
    assert!(err.contains("inpainting needs a global condition"), "{err}");
    each_type(
        e,
        "inpaint",
        &[
            ("dpm++2m-sde inpaint", SamplerKind::DpmPp2mSde, Some(4.0), None, false, true),
            ("inpaint", SamplerKind::Ddpm, Some(4.0), None, false, true),
        ],
    );
}
engines!(inpaint: cpu, gpu_f32);

/// The refusal of `job` on the engine; a GPU engine's is the CPU engine's, word for word.
fn refusal(
    eng: &mut dyn Backend,
    reference: Option<&mut (Box<dyn Backend>, f64)>,
    job: &Job,
    ch: &Chunk,
) -> String {
    let mut out = vec![0f32; ch.rows() * job.prior.dim];
    let err = eng.run(job, ch, &mut out).unwrap_err().to_string();
    if let Some((cpu, _)) = reference {
        assert_eq!(err, cpu.run(job, ch, &mut out).unwrap_err().to_string());
    }
    err
}
