//! The GPU engine's gathers and per-element kernels against the CPU engine: the time-token and
//! label-embedding gathers, the activations, the guidance mix, the inpainting pins, and the prior
//! draw and reverse move (the CPU engine's own prior draw, `process::reverse_step`).

use dmc::backend::{Chunk, Inpaint, Job, PriorTable};
use dmc::gpu::ops::{ReverseParams, RowsParams};
use dmc::gpu::recorder::Recorder;
use dmc::gpu::Act;
use dmc::process::{reverse_step, StepCoeffs};
use dmc::rng;
use dmc::testing::ops;
use dmc::testing::tol;

use crate::parity::engine::*;
use crate::parity::ops::run;

fn rows_gathers_and_time_token(e: &Engine) {
    let ctx = e.ctx();
    let mut r = Rand::new(fresh_seed("rows"));
    let (rows, w, k, l) = (9, 13, 4, 3);
    let emb = r.normals((k + 1) * w, 1.0);
    let table = r.normals(2 * w, 1.0);
    let idx: Vec<u32> = (0..rows).map(|_| r.below(k as u32 + 1)).collect();
    let mut wb = vec![1.0f32; 2];
    wb.extend_from_slice(&emb);
    let eb = ctx.upload_f32(&wb).unwrap();
    let tb = ctx.upload_f32(&table).unwrap();
    let ib = ctx.upload_u32(&idx).unwrap();
    let out = ctx.buffer(rows * l * w).unwrap();
    ctx.poison(&out);
    let p = RowsParams {
        rows: rows as u32,
        width: w as u32,
        use_table: 1,
        t_off: w as u32,
        use_emb: 1,
        e_off: 2,
        out_stride: l as u32,
        ldo: w as u32,
        ..Default::default()
    };
    let mut rec = Recorder::new();
    rec.rows(&tb, &eb, &ib, &out, p);
    // then accumulate the gather alone into row 1 of each sequence (after setting it)
    rec.rows(&tb, &eb, &ib, &out, RowsParams { out_row_off: 1, use_emb: 0, ..p });
    rec.rows(&tb, &eb, &ib, &out, RowsParams { out_row_off: 1, use_table: 0, accumulate: 1, ..p });
    run(ctx, &mut rec);
    let got = ctx.read_f32(&out, rows * l * w).unwrap();
    for rr in 0..rows {
        let e = &emb[idx[rr] as usize * w..(idx[rr] as usize + 1) * w];
        for c in 0..w {
            let want = table[w + c] + e[c];
            assert_eq!(got[(rr * l) * w + c], want);
            assert_eq!(got[(rr * l + 1) * w + c], table[w + c] + e[c]);
            assert!(got[(rr * l + 2) * w + c].is_nan(), "row 2 must stay unwritten");
        }
    }
}
engines!(rows_gathers_and_time_token: gpu_f32);

fn prior_draw_and_reverse_step_match_the_cpu_engine(e: &Engine) {
    let ctx = e.ctx();
    let mut r = Rand::new(fresh_seed("reverse step"));
    let sched = dmc::schedule::Schedule::new(dmc::schedule::ScheduleKind::Linear, 1000).unwrap();
    let steps = [
        StepCoeffs::ddpm(&sched, 1000, 999),
        StepCoeffs::ddpm(&sched, 10, 1),
        StepCoeffs::ddpm(&sched, 1, 0),
        StepCoeffs::ddim(&sched, 500, 400, 0.0),
        StepCoeffs::ddim(&sched, 500, 400, 0.7),
    ];
    // each case also runs with the network output read as eps and as v (docs/method.md, "Prediction types"):
    // the kernel converts it to xhat_0 before the clamp, as `chain::convert_rows` does on the CPU
    let preds = [
        None,
        Some(dmc::process::Prediction::Eps),
        Some(dmc::process::Prediction::V),
        Some(dmc::process::Prediction::Edm),
    ];
    for ((dim, rows, n0, clip), pred) in [
        (1usize, 5usize, 0u64, None),
        (5, 33, (1u64 << 32) - 7, Some(1.5f32)),
        (160, 70, 123_456_789_012, None),
        (2, 1, 42, Some(0.3)),
    ]
    .into_iter()
    .flat_map(|c| preds.map(|p| (c, p)))
    {
        let conv: Option<Vec<dmc::process::ToX0>> = pred.and_then(|p| p.plan_to_x0(&sched, &steps, 1.7));
        let k = 3;
        let seed = r.word() as u64 | (r.word() as u64) << 32;
        let means = r.normals(k * dim, 2.0);
        let sigmas = vec![1.0f32, 0.5, 2.5];
        let modes: Vec<u32> = (0..rows).map(|_| r.below(k as u32)).collect();
        let xhat = r.normals(rows * dim, 1.5);
        let mut prior = means.clone();
        prior.extend_from_slice(&sigmas);
        let coeffs = dmc::gpu::ops::reverse::coeff_table(&steps, conv.as_deref());
        let key = rng::seed_key(seed);
        // the CPU engine's own prior draw, x_T = mu + sigma z (stream 0): its chain with no moves
        let table = PriorTable { k, dim, means: means.clone(), sigmas: sigmas.clone() };
        let net = mlp(dim, None, None);
        let ch = Chunk { first_index: n0, modes: &modes, labels: None, cond: None, context: None };
        let mut cpu = cpu_backend(&net, &random_weights(&net, 1));
        let (x_cpu, _) = run_on(&mut cpu, &plain_job(&[], &table, seed), &ch, dim);
        let mut z = vec![0f32; dim];
        let xb = ctx.buffer(rows * dim).unwrap();
        ctx.poison(&xb);
        let xhb = ctx.upload_f32(&xhat).unwrap();
        let mb = ctx.upload_u32(&modes).unwrap();
        let pb = ctx.upload_f32(&prior).unwrap();
        let cb = ctx.upload_f32(&coeffs).unwrap();
        let mut rp = ReverseParams::new(rows, dim, seed, n0, k);
        if let Some(v) = clip {
            (rp.use_clip, rp.clip) = (1, v);
        }
        rp.convert = conv.is_some() as u32;
        let mut rec = Recorder::new();
        rec.prior_draw(&xb, &mb, &pb, rp);
        run(ctx, &mut rec);
        let x0 = ctx.read_f32(&xb, rows * dim).unwrap();
        let e = rel_err(&x0, &f64s(&x_cpu));
        assert!(e <= tol::GPU_MOVE, "prior draw D {dim}: {e}");
        // a chain whose first step is below T starts at that step's marginal,
        // start_shift mu + sigma z (docs/method.md): both engines, and the formula by hand
        let start = 0.05 + 0.9 * r.below(1000) as f32 / 1000.0;
        let job = Job { start_shift: start, ..plain_job(&[], &table, seed) };
        let (x_cpu_s, _) = run_on(&mut cpu, &job, &ch, dim);
        let mut by_hand = vec![0f64; rows * dim];
        for (rr, &mode) in modes.iter().enumerate() {
            let l = mode as usize;
            rng::fill_normals(key, rng::STREAM_PRIOR, n0 + rr as u64, &mut z);
            for c in 0..dim {
                by_hand[rr * dim + c] = (start * means[l * dim + c] + sigmas[l] * z[c]) as f64;
            }
        }
        assert!(rel_err(&x_cpu_s, &by_hand) <= 1e-6, "CPU first state at start_shift {start}");
        let mut rec = Recorder::new();
        rec.prior_draw(&xb, &mb, &pb, ReverseParams { start_shift: start, ..rp });
        run(ctx, &mut rec);
        let e = rel_err(&ctx.read_f32(&xb, rows * dim).unwrap(), &by_hand);
        assert!(e <= tol::GPU_MOVE, "GPU first state at start_shift {start}, D {dim}: {e}");
        let mut x_gpu = x0;
        for (i, c) in steps.iter().enumerate() {
            // both sides start from the same x so each move is compared on its own
            ctx.write_f32(&xb, 0, &x_gpu);
            let mut next_cpu = vec![0f32; rows * dim];
            for (rr, &mode) in modes.iter().enumerate() {
                let l = mode as usize;
                if c.noise > 0.0 {
                    rng::fill_normals(key, i as u32 + 1, n0 + rr as u64, &mut z);
                }
                let row = rr * dim..(rr + 1) * dim;
                let mut xh: Vec<f32> = xhat[row.clone()].to_vec();
                if let Some(cv) = &conv {
                    cv[i].apply(&x_gpu[row.clone()], &means[l * dim..(l + 1) * dim], sigmas[l], &mut xh);
                }
                if let Some(v) = clip {
                    xh.iter_mut().for_each(|e| *e = e.clamp(-v, v));
                }
                reverse_step(
                    c,
                    &x_gpu[row.clone()],
                    &xh,
                    &[],
                    &means[l * dim..(l + 1) * dim],
                    sigmas[l],
                    &z,
                    &mut next_cpu[row],
                );
            }
            let mut rp_i = rp;
            rp_i.stream = i as u32 + 1;
            rp_i.step = i as u32;
            let mut rec = Recorder::new();
            rec.reverse_step(&xb, &xhb, &mb, &pb, &cb, &xb, rp_i);
            run(ctx, &mut rec);
            x_gpu = ctx.read_f32(&xb, rows * dim).unwrap();
            let e = rel_err(&x_gpu, &f64s(&next_cpu));
            assert!(
                e <= tol::GPU_MOVE,
                "reverse step {i} (t {} -> {}) D {dim} {pred:?}: rel err {e}",
                c.t,
                c.s
            );
        }
    }
}
engines!(prior_draw_and_reverse_step_match_the_cpu_engine: gpu_f32);

/// silu and gelu against the CPU engine's activations in f64, and fill.
fn activations_and_fill(e: &Engine) {
    let ctx = e.ctx();
    let mut r = Rand::new(fresh_seed("elementwise"));
    let n = 1000;
    let x = r.normals(n + 5, 3.0);
    let xb = ctx.upload_f32(&x).unwrap();
    let y = ctx.buffer(3 * n).unwrap();
    ctx.poison(&y);
    let mut rec = Recorder::new();
    rec.act_fwd(&xb, 5, &y, 0, n, Act::Silu);
    rec.act_fwd(&xb, 5, &y, n, n, Act::Gelu);
    rec.fill(&xb, &y, 2 * n, n, 0.25);
    run(ctx, &mut rec);
    let got = ctx.read_f32(&y, 3 * n).unwrap();
    assert!(rel_err(&got[..n], &ops::activation(&x[5..], Act::Silu)) <= tol::GPU_F32);
    assert!(rel_err(&got[n..2 * n], &ops::activation(&x[5..], Act::Gelu)) <= tol::GPU_F32);
    assert!(got[2 * n..].iter().all(|&v| v == 0.25));
}
engines!(activations_and_fill: gpu_f32);

/// The guidance mix in place (the CPU engine's `(1 - lambda) xhat_u + lambda xhat_c`), then
/// `copy_within` and `add_scaled`.
fn mix_copy_and_add_scaled(e: &Engine) {
    let ctx = e.ctx();
    let mut r = Rand::new(fresh_seed("mix"));
    let n = 1000;
    let x = r.normals(n + 5, 3.0);
    let xb = ctx.upload_f32(&x).unwrap();
    for lambda in [0.0f32, 1.0, 2.5, -0.5] {
        let c = r.normals(n, 1.0);
        let u = r.normals(n, 1.0);
        let buf = ctx.upload_f32(&[c.clone(), u.clone()].concat()).unwrap();
        let mut rec = Recorder::new();
        rec.mix(&xb, &buf, 0, n, n, lambda);
        run(ctx, &mut rec);
        let got = ctx.read_f32(&buf, n).unwrap();
        if lambda == 0.0 {
            assert_eq!(got, u, "lambda 0 is the null-label pass exactly");
        } else if lambda == 1.0 {
            assert_eq!(got, c, "lambda 1 is the conditional pass exactly");
        } else {
            let want: Vec<f64> = c
                .iter()
                .zip(&u)
                .map(|(&c, &u)| (1.0 - lambda as f64) * u as f64 + lambda as f64 * c as f64)
                .collect();
            assert!(rel_err(&got, &want) <= tol::GPU_F32, "mix lambda {lambda}");
        }
        let mut rec = Recorder::new();
        rec.copy_within(&xb, &buf, 0, n, n);
        rec.add_scaled(&xb, 5, &buf, 0, n, -2.0);
        run(ctx, &mut rec);
        let all = ctx.read_f32(&buf, 2 * n).unwrap();
        assert_eq!(&all[n..], &got[..], "copy_within");
        let want: Vec<f64> = got.iter().zip(&x[5..]).map(|(&g, &v)| g as f64 - 2.0 * v as f64).collect();
        assert!(rel_err(&all[..n], &want) <= tol::GPU_F32, "add_scaled");
    }
}
engines!(mix_copy_and_add_scaled: gpu_f32);

/// Inpainting pins against `Inpaint::apply` (the CPU engine's pin): coordinates [3, 0, 10] of
/// rows of 11 (the last coordinate of a row, and rows past 64 invocations), the rest untouched.
fn pins(e: &Engine) {
    let ctx = e.ctx();
    let mut r = Rand::new(fresh_seed("pins"));
    let (rows, d, cols) = (70, 11, [3usize, 0, 10]);
    let vals = r.normals(rows * cols.len(), 1.0);
    let table: Vec<f32> = cols.iter().map(|&j| j as f32).chain(vals.iter().copied()).collect();
    let tb = ctx.upload_f32(&table).unwrap();
    let before = r.normals(rows * d, 1.0);
    let xs = ctx.upload_f32(&before).unwrap();
    let mut rec = Recorder::new();
    rec.pin(&tb, &xs, rows, cols.len(), d);
    run(ctx, &mut rec);
    let got = ctx.read_f32(&xs, rows * d).unwrap();
    let ip = Inpaint {
        pairs: cols.iter().enumerate().map(|(q, &j)| (j, q)).collect(),
        shift: vec![0.0; cols.len()],
        scale: vec![1.0; cols.len()],
    };
    let mut want = before.clone();
    ip.apply(&mut want, d, &vals, cols.len(), rows);
    for (i, (g, w)) in got.iter().zip(&want).enumerate() {
        assert_eq!(g.to_bits(), w.to_bits(), "pin row {} x[{}]", i / d, i % d);
    }
}
engines!(pins: gpu_f32);
