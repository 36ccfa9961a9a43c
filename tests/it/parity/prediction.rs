//! A method's chains for noise and velocity networks (docs/method.md, "Prediction types"): the network's
//! output converted to `xhat_0` in the reverse move (and on the host for classifier guidance), each method
//! body passing its own cases.

use dmc::backend::{Inpaint, Job};
use dmc::guidance::Guidance;
use dmc::model::Normalizer;
use dmc::nn::ArchConfig;
use dmc::process::{Prediction, SamplerKind};
use dmc::testing::tol;

use crate::parity::engine::*;

/// One case: (name, sampler, clip, cfg scale, classifier guidance, inpainting).
pub type Case = (&'static str, SamplerKind, Option<f32>, Option<f32>, bool, bool);

/// Every case for a noise and a velocity network, an mlp and a transformer with context (which
/// has no global condition to pin to, so it skips inpainting), on the engine against its
/// reference; and, on the CPU engine, the conversion is really applied (the same network read as
/// `x0` differs) and guidance moves the samples.
pub fn each_type(e: &Engine, method: &str, cases: &[Case]) {
    let mut r = Rand::new(fresh_seed(&format!("{method} prediction types")));
    let sched = sched();
    let ip = Inpaint { pairs: vec![(1, 0), (3, 2)], shift: vec![0.5, -1.0], scale: vec![1.5, 0.75] };
    for pred in [Prediction::Eps, Prediction::V, Prediction::Edm] {
        for (name, arch, m) in [
            ("mlp", mlp_arch(), 0),
            ("transformer+context", tf_arch(true), 5),
            ("transformer+cond", tf_cond_arch(), 0),
        ] {
            // edm's conversion is v's affine map with other coefficients: one network kind
            // checks that its coefficients reach the kernels
            if pred == Prediction::Edm && name != "mlp" {
                continue;
            }
            let w = random_weights(&arch, r.word() as u64);
            let mut eng = e.backend(&arch, &w);
            let (rows, d) = (29, arch.dim());
            let pr = prior(&mut r, 3, d);
            let norm = Normalizer { shift: vec![0.1; d], scale: vec![0.8; d] };
            let inp = real_label_inputs(&mut r, &arch, rows, m, 3);
            let ch = chunk(&arch, &inp, 77);
            // eta 0.5 and one iteration per move: at eta 1.5 with two iterations, the second
            // gradient, taken through a noise or velocity network's conversion at the shifted
            // point, amplifies the engines' f32 rounding past the tolerance on some seeds (a
            // transformer with context: v 4.1e-3 for seed 1797595301091470742, eps 4.2e-3 at
            // eta 0.5 for seed 1797598315308719107); two iterations stay checked on x0 networks
            // in `guided::cg`
            let g = pull(&norm, 0.5, (200, 700), 1);
            let mlp = matches!(arch, ArchConfig::Mlp(_));
            for &(case, kind, clip, cfg, cg, inpaint) in cases {
                if inpaint && !mlp {
                    continue;
                }
                let pl = plan(kind, 10, 0.0);
                let conv = pred.plan_to_x0(&sched, &pl, 1.7).unwrap();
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
                    start_shift: 1.0,
                    seed: r.word() as u64,
                    clip_x0: clip,
                    cfg_scale: cfg,
                    guidance: cg.then_some(g),
                    inpaint: inpaint.then_some(&ip),
                    to_x0: Some(&conv),
                };
                let what = format!("{pred:?} {name} {case}");
                // guided chains amplify rounding as far as their own conditioning says
                let mut reference = if cg {
                    conditioned_reference(e, &arch, &w, &job, &ch, d, &what)
                } else {
                    e.chain_reference(&arch, &w, tol::GPU_F32)
                };
                let (got, _) = run_and_compare(eng.as_mut(), reference.as_mut(), &job, &ch, d, &what);
                // the effects, on the CPU engine (a GPU engine's reference: its guided runs cost
                // a host round trip per move, and parity above ties it to the CPU's)
                let cpu = reference.as_mut().map_or(eng.as_mut(), |(b, _)| b.as_mut());
                let (want, _) =
                    if e.is_gpu() { run_on(cpu, &job, &ch, d) } else { (got, Default::default()) };
                if cg {
                    let (plain, _) = run_on(cpu, &Job { guidance: None, ..job }, &ch, d);
                    let moved = rel_err(&plain, &f64s(&want));
                    assert!(moved > 1e-4, "{what}: guidance moved the samples by {moved}");
                }
                let (as_x0, _) = run_on(cpu, &Job { to_x0: None, ..job }, &ch, d);
                assert!(rel_err(&as_x0, &f64s(&want)) > 1e-2, "{what}: no conversion");
            }
        }
    }
}
