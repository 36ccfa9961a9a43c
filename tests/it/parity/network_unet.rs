//! The unet1d (docs/formats.md, "unet1d") on every engine against the engine one step more
//! exact (the GPU engine against `nn::Denoiser<f32>`, the CPU engine's network against itself in
//! f64): one network evaluation and its vector-Jacobian product, plain and with the optional
//! condition and labels, at several batch sizes and steps; and a short coupled chain (held to
//! its conditioning, as guided chains are).

use dmc::backend::Chunk;
use dmc::gpu::GpuBackend;
use dmc::nn::{ArchConfig, Denoiser, Extra, Scalar, Unet1dConfig};
use dmc::process::SamplerKind;
use dmc::testing::{rel_err_floor, tol};

use crate::parity::engine::*;

fn unet(levels: &[usize], horizon: usize, cond_dim: Option<usize>, labels: Option<usize>) -> ArchConfig {
    ArchConfig::Unet1d(Unet1dConfig {
        dim: 3 * horizon,
        horizon,
        channels: 3,
        block_out_channels: levels.to_vec(),
        layers_per_block: 1,
        norm_num_groups: 4,
        cond_dim,
        labels,
    })
}

/// The CPU network in `F` at step `t` (with a cotangent: the VJP), as f64.
fn cpu_eval<F: Scalar>(den: &Denoiser<F>, x: &[f32], t: usize, ch: &Chunk, g: Option<&[f32]>) -> Vec<f64> {
    let cv = |v: &[f32]| v.iter().map(|&a| F::from_f64(a as f64)).collect::<Vec<F>>();
    let cond = ch.cond.map(cv);
    let extra = Extra { cond: cond.as_deref(), labels: ch.labels, ctx: None };
    let out = match g {
        None => den.forward_batch(&cv(x), ch.rows(), t, &extra),
        Some(g) => den.vjp(&cv(x), ch.rows(), &den.step_table(t), &extra, &cv(g)),
    };
    out.iter().map(|&v| Scalar::to_f64(v)).collect()
}

fn unet_forward_and_vjp(e: &Engine) {
    let mut r = Rand::new(fresh_seed("unet1d network"));
    for arch in [
        unet(&[8, 16, 16], 8, None, None),
        unet(&[16, 16], 8, Some(4), Some(3)),
        unet(&[8], 5, None, Some(2)),
    ] {
        let w = random_weights(&arch, r.word() as u64);
        let reference = Denoiser::<f64>::new(&arch, &w).unwrap();
        let cpu = Denoiser::<f32>::new(&arch, &w).unwrap();
        let mut gpu = e
            .is_gpu()
            .then(|| GpuBackend::new(e.ctx().clone(), &arch, &w, dmc::gpu::Precision::F32).unwrap());
        let (ftol, gtol) =
            if e.is_gpu() { (tol::GPU_F32, tol::GPU_F32) } else { (tol::F32_ENGINE, tol::F32_GRAD) };
        for (rows, t) in [(1, 1), (7, 431), (40, 1000)] {
            let inp = inputs(&mut r, &arch, rows, 0, 2);
            let ch = chunk(&arch, &inp, 0);
            let x = r.normals(rows * arch.dim(), 1.0);
            let g = r.normals(rows * arch.dim(), 1.0);
            let (got, got_dx) = match gpu.as_mut() {
                Some(b) => {
                    let y = b.denoise(&x, t, &ch).unwrap();
                    let (y2, dx) = b.vjp(&x, t, &ch, &g).unwrap();
                    assert_eq!(y, y2, "the recorded forward differs from denoise");
                    (y, dx)
                }
                None => {
                    let f = |v: Vec<f64>| v.iter().map(|&a| a as f32).collect::<Vec<f32>>();
                    (f(cpu_eval(&cpu, &x, t, &ch, None)), f(cpu_eval(&cpu, &x, t, &ch, Some(&g))))
                }
            };
            let want = if e.is_gpu() {
                cpu_eval(&cpu, &x, t, &ch, None)
            } else {
                cpu_eval(&reference, &x, t, &ch, None)
            };
            let err = rel_err(&got, &want);
            assert!(err <= ftol, "{arch:?} rows {rows} t {t}: forward rel err {err}");
            let want_dx = if e.is_gpu() {
                cpu_eval(&cpu, &x, t, &ch, Some(&g))
            } else {
                cpu_eval(&reference, &x, t, &ch, Some(&g))
            };
            let floor = 1e-2 * g.iter().fold(0.0f64, |a, &v| a.max((v as f64).abs()));
            let err = rel_err_floor(&got_dx, &want_dx, floor);
            eprintln!("unet1d rows {rows} t {t}: vjp rel err {err:.2e}");
            assert!(err <= gtol, "{arch:?} rows {rows} t {t}: VJP rel err {err}");
        }
    }
}
engines!(unet_forward_and_vjp: cpu, gpu_f32);

fn unet_coupled_chain(e: &Engine) {
    let mut r = Rand::new(fresh_seed("unet1d chain"));
    let arch = unet(&[8, 16], 4, Some(2), None);
    let w = random_weights(&arch, r.word() as u64);
    let mut eng = e.backend(&arch, &w);
    let (rows, d) = (21, arch.dim());
    let pr = prior(&mut r, 3, d);
    let pl = plan(SamplerKind::Ddim, 8, 0.0);
    let job = plain_job(&pl, &pr, r.word() as u64 | 1 << 40);
    let inp = inputs(&mut r, &arch, rows, 0, 3);
    let ch = chunk(&arch, &inp, 17);
    // GroupNorms over few numbers make the chain amplify rounding: held to its conditioning
    let mut reference = conditioned_reference(e, &arch, &w, &job, &ch, d, "unet1d coupled ddim");
    let (got, c) = run_and_compare(eng.as_mut(), reference.as_mut(), &job, &ch, d, "unet1d coupled ddim");
    assert!(got.iter().all(|v| v.is_finite()));
    assert_eq!(c.forward_rows, (rows * pl.len()) as u64, "counters");
}
engines!(unet_coupled_chain: cpu, gpu_f32);
