//! Whole reverse chains per sampling method, one body each, on every engine: coupled and unimodal
//! sampling and classifier-free guidance, for DDPM, DDIM and DPM-Solver++ and (through
//! `prediction::each_type`) noise and velocity networks. A GPU engine is held to the CPU engine;
//! every engine to the method's exact properties (`engine` says why the CPU has no reference).

use dmc::backend::{Chunk, PriorTable};
use dmc::process::SamplerKind;
use dmc::schedule::ShiftKind;
use dmc::testing::tol;

use crate::parity::engine::*;
use crate::parity::prediction::each_type;

/// The plain chain from each row's own component (docs/method.md, "The coupled forward process").
fn coupled(e: &Engine) {
    let mut r = Rand::new(fresh_seed("coupled"));
    // (arch, sampler, eta, context tokens, clip, run in f16 too: the f16 kernels are the f32 ones
    // with f16 operands, so f16 runs one case per architecture; the mode shift's schedule)
    let cases = [
        (mlp_arch(), SamplerKind::Ddpm, 0.0, 0, None, true, ShiftKind::Eta),
        (mlp_arch(), SamplerKind::Ddim, 0.0, 0, Some(2.0f32), false, ShiftKind::Eta),
        (tf_arch(true), SamplerKind::Ddpm, 0.0, 9, None, false, ShiftKind::Eta),
        (tf_arch(true), SamplerKind::Ddim, 0.5, 3, None, false, ShiftKind::Eta),
        (tf_arch(true), SamplerKind::Ddim, 0.5, 9, None, true, ShiftKind::Eta),
        (tf_arch(false), SamplerKind::Ddpm, 0.0, 0, None, true, ShiftKind::Eta),
        (tf_cond_arch(), SamplerKind::Ddim, 0.0, 0, None, false, ShiftKind::Eta),
        // DPM-Solver++ (docs/method.md, "Sampling"): the previous xhat_0 kept on the device
        (mlp_arch(), SamplerKind::DpmPp2m, 0.0, 0, None, false, ShiftKind::Eta),
        (tf_arch(true), SamplerKind::DpmPp2mSde, 0.0, 9, Some(2.5), false, ShiftKind::Eta),
        // the mean-reverting mode shift (`--shift-schedule revert`): other a_mu coefficients
        (mlp_arch(), SamplerKind::Ddpm, 0.0, 0, None, true, ShiftKind::Revert),
        (tf_arch(true), SamplerKind::DpmPp2m, 0.0, 9, None, false, ShiftKind::Revert),
    ];
    for (arch, kind, eta, m, clip, f16, shift) in cases {
        if e.is_f16() && !f16 {
            continue;
        }
        let w = random_weights(&arch, r.word() as u64);
        let mut eng = e.backend(&arch, &w);
        if e.is_f16() {
            assert!(eng.describe().contains("f16"), "{}", eng.describe());
        }
        let mut reference = e.chain_reference(&arch, &w, tol::GPU_F32);
        let (rows, d) = (45, arch.dim());
        let pr = prior(&mut r, 3, d);
        let pl = plan_with(kind, 12, eta, shift);
        let job = dmc::backend::Job { clip_x0: clip, ..plain_job(&pl, &pr, r.word() as u64 | 1 << 40) };
        let inp = inputs(&mut r, &arch, rows, m, 3);
        let ch = chunk(&arch, &inp, 1_000_003);
        let what = format!("coupled {arch:?} {kind:?} eta {eta} clip {clip:?} {shift:?}");
        let (_, c) = run_and_compare(eng.as_mut(), reference.as_mut(), &job, &ch, d, &what);
        assert_eq!((c.forward_rows, c.backward_rows), ((rows * pl.len()) as u64, 0), "{what}: counters");
    }
    if e.is_f16() {
        // f16 is held to x0 networks: a noise network's conversion multiplies x_t by 1 / a_t and
        // f16's network error with it (4e-2 seen near t = 0, twice GPU_F16_CHAIN)
        return;
    }
    each_type(
        e,
        "coupled",
        &[
            ("coupled ddpm", SamplerKind::Ddpm, None, None, false, false),
            ("ddim clip", SamplerKind::Ddim, Some(3.0), None, false, false),
            ("dpm++2m", SamplerKind::DpmPp2m, Some(4.0), None, false, false),
        ],
    );
}
engines!(coupled: cpu, gpu_f32, gpu_f16);

/// The unimodal chain (every mode's component is N(0, I)): the rows' modes cannot matter.
fn unimodal(e: &Engine) {
    let mut r = Rand::new(fresh_seed("unimodal"));
    let cases = [(mlp_arch(), SamplerKind::DpmPp2mSde, 0), (tf_arch(true), SamplerKind::Ddim, 5)];
    for (arch, kind, m) in cases {
        let w = random_weights(&arch, r.word() as u64);
        let mut eng = e.backend(&arch, &w);
        let mut reference = e.chain_reference(&arch, &w, tol::GPU_F32);
        let (rows, d, k) = (33, arch.dim(), 3);
        let pr = PriorTable { k, dim: d, means: vec![0.0; k * d], sigmas: vec![1.0; k] };
        let pl = plan(kind, 8, 0.0);
        let job = plain_job(&pl, &pr, r.word() as u64);
        let mut inp = inputs(&mut r, &arch, rows, m, k);
        let what = format!("unimodal {arch:?} {kind:?}");
        let (got, _) =
            run_and_compare(eng.as_mut(), reference.as_mut(), &job, &chunk(&arch, &inp, 40), d, &what);
        inp.modes = vec![0; rows];
        let (zero, _) = run_on(eng.as_mut(), &job, &chunk(&arch, &inp, 40), d);
        assert_eq!(got, zero, "{what}: the modes changed a unimodal chain");
    }
}
engines!(unimodal: cpu, gpu_f32);

/// An engine's own chunking, and a chunk split by the caller by global index, give the same bits.
fn chunking_does_not_change_results(e: &Engine) {
    let mut r = Rand::new(fresh_seed("chunking"));
    for arch in [mlp_arch(), tf_arch(true)] {
        let w = random_weights(&arch, 11);
        let (d, rows) = (arch.dim(), 50);
        let pr = prior(&mut r, 2, d);
        let pl = plan(SamplerKind::Ddpm, 6, 0.0);
        let job = plain_job(&pl, &pr, 77);
        let inp = inputs(&mut r, &arch, rows, 5, 2);
        let ch = chunk(&arch, &inp, 500);
        let (whole, _) = run_on(e.backend(&arch, &w).as_mut(), &job, &ch, d);
        let mut small = e.chunked(&arch, &w, 7).unwrap_or_else(|| e.backend(&arch, &w));
        let (parts, _) = run_on(small.as_mut(), &job, &ch, d);
        assert_eq!(whole, parts, "chunks of 7 differ from one chunk");
        let mut split = vec![0f32; rows * d];
        let cw = arch.cond_dim().unwrap_or(0);
        for (a, b) in [(0usize, 13usize), (13, 50)] {
            let sub = Chunk {
                first_index: ch.first_index + a as u64,
                modes: &ch.modes[a..b],
                labels: ch.labels.map(|l| &l[a..b]),
                cond: ch.cond.map(|c| &c[a * cw..b * cw]),
                context: ch.context,
            };
            small.run(&job, &sub, &mut split[a * d..b * d]).unwrap();
        }
        assert_eq!(whole, split, "caller-side split differs");
    }
}
engines!(chunking_does_not_change_results: cpu, gpu_f32);

/// Classifier-free guidance (docs/method.md, "Methods and guidance"): `(1 - lambda) xhat_u + lambda xhat_c`
/// from one batch of 2N rows per move.
fn cfg(e: &Engine) {
    let mut r = Rand::new(fresh_seed("cfg chain"));
    let cases = [
        (mlp_arch(), SamplerKind::Ddpm, 0.0, 0, 2.5f32),
        (mlp_arch(), SamplerKind::Ddim, 0.0, 0, -0.5),
        (tf_arch(true), SamplerKind::Ddpm, 0.0, 7, 3.0),
        (tf_arch(false), SamplerKind::Ddim, 0.5, 0, 1.5),
        (tf_cond_arch(), SamplerKind::Ddpm, 0.0, 0, 2.0),
        (mlp_arch(), SamplerKind::DpmPp2m, 0.0, 0, 2.0),
        (tf_arch(true), SamplerKind::DpmPp2mSde, 0.0, 4, 1.5),
    ];
    for (arch, kind, eta, m, lambda) in cases {
        let w = random_weights(&arch, r.word() as u64);
        let mut eng = e.backend(&arch, &w);
        let mut reference = e.chain_reference(&arch, &w, tol::GPU_F32);
        let (rows, d) = (45, arch.dim());
        let pr = prior(&mut r, 3, d);
        let pl = plan(kind, 10, eta);
        let job = dmc::backend::Job { cfg_scale: Some(lambda), ..plain_job(&pl, &pr, r.word() as u64) };
        let inp = real_label_inputs(&mut r, &arch, rows, m, 3);
        let ch = chunk(&arch, &inp, 77_000);
        let what = format!("cfg {arch:?} {kind:?} lambda {lambda}");
        let (got, c) = run_and_compare(eng.as_mut(), reference.as_mut(), &job, &ch, d, &what);
        assert_eq!(c.forward_rows, 2 * (rows * pl.len()) as u64, "CFG counts 2N rows per step");
        // chunked (odd chunk sizes) gives the same bits
        if let Some(mut small) = e.chunked(&arch, &w, 13) {
            assert_eq!(got, run_on(small.as_mut(), &job, &ch, d).0, "cfg in chunks differs");
        }
    }
    each_type(e, "cfg", &[("cfg", SamplerKind::Ddpm, Some(4.0), Some(2.0), false, false)]);
}
engines!(cfg: cpu, gpu_f32);

/// lambda = 1 is the conditional pass and lambda = 0 the null-label pass, bit for bit.
fn cfg_scale_one_and_zero_are_the_plain_passes(e: &Engine) {
    let mut r = Rand::new(fresh_seed("cfg 0/1"));
    for (arch, m) in [(mlp_arch(), 0), (tf_arch(true), 5)] {
        let w = random_weights(&arch, r.word() as u64);
        let mut eng = e.backend(&arch, &w);
        let (rows, d) = (21, arch.dim());
        let pr = prior(&mut r, 2, d);
        let pl = plan(SamplerKind::Ddpm, 6, 0.0);
        let mut inp = inputs(&mut r, &arch, rows, m, 2);
        let k = arch.labels().unwrap() as u32;
        // the `conditional` method: label = requested mode
        inp.labels = inp.modes.clone();
        let ch = chunk(&arch, &inp, 3);
        let job = |cfg| dmc::backend::Job { clip_x0: Some(3.0), cfg_scale: cfg, ..plain_job(&pl, &pr, 99) };
        let (plain, c1) = run_on(eng.as_mut(), &job(None), &ch, d);
        let (one, c2) = run_on(eng.as_mut(), &job(Some(1.0)), &ch, d);
        assert_eq!(plain, one, "lambda = 1 must be the conditional pass exactly");
        assert_eq!(c2.forward_rows, 2 * c1.forward_rows);
        let (zero, _) = run_on(eng.as_mut(), &job(Some(0.0)), &ch, d);
        let null = Inputs {
            modes: inp.modes.clone(),
            labels: vec![k; rows],
            cond: inp.cond.clone(),
            ctx: inp.ctx.clone(),
            mask: inp.mask.clone(),
        };
        let (unc, _) = run_on(eng.as_mut(), &job(None), &chunk(&arch, &null, 3), d);
        assert_eq!(zero, unc, "lambda = 0 must be the null-label pass exactly");
    }
}
engines!(cfg_scale_one_and_zero_are_the_plain_passes: cpu, gpu_f32);

fn cfg_needs_a_conditional_model(e: &Engine) {
    let arch = dmc::nn::ArchConfig::Mlp(dmc::nn::MlpConfig {
        dim: 3,
        hidden: 16,
        blocks: 1,
        ratio: 2,
        time_dim: 8,
        cond_dim: None,
        labels: None,
    });
    let w = random_weights(&arch, 1);
    let mut eng = e.backend(&arch, &w);
    let mut r = Rand::new(3);
    let pr = prior(&mut r, 2, 3);
    let pl = plan(SamplerKind::Ddpm, 2, 0.0);
    let inp = inputs(&mut r, &arch, 4, 0, 2);
    let mut out = vec![0f32; 12];
    let job = dmc::backend::Job { cfg_scale: Some(2.0), ..plain_job(&pl, &pr, 1) };
    let err = eng.run(&job, &chunk(&arch, &inp, 0), &mut out).unwrap_err().to_string();
    assert!(err.contains("conditional model"), "{err}");
}
engines!(cfg_needs_a_conditional_model: cpu, gpu_f32);
