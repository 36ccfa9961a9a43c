//! Test-only: whole-network gradient checks of the backward (docs/architecture.md, "Engines") against central
//! finite differences in f64, for both architectures with conditions, labels, masks and per-row steps
//! and scenes; f32 against f64; the frozen VJP of guidance; and the training loss of docs/method.md,
//! "Training".

use crate::nn::backward::fd::{central, pick, rel, wsum, FD_REL_TOL};
use crate::nn::call::Extra;
use crate::nn::config::ArchConfig;
use crate::nn::denoiser::Denoiser;
use crate::nn::grad::Grads;
use crate::nn::reference::{mlp_arch, randn, random_weights, rel_err, tf_arch, tf_cond_arch};
use crate::nn::tape::{RowScenes, Tape, TrainExtra};
use crate::process::noise_to;
use crate::schedule::{Schedule, ScheduleKind};
use crate::testing::{assert_close, assert_close_floor, worst};
use crate::train::loss::{denoising_loss, loss_grad, loss_grad_sharded, loss_grad_sharded_with, Shards};

/// f32 backward against f64 backward, per tensor (`max|a-b| / max|b|`, denominators floored at
/// 1e-3 of the largest gradient so an all-but-zero tensor measures absolute error).
const F32_GRAD_TOL: f64 = crate::testing::tol::F32_GRAD;

/// Elements checked per tensor beyond which a spread-out subset is used.
const FD_SUBSET: usize = 40;

fn f32s(v: &[f64]) -> Vec<f32> {
    v.iter().map(|&x| x as f32).collect()
}

/// A batch owning its inputs, so tests can build `TrainExtra` views of either float type.
struct Batch {
    rows: usize,
    x: Vec<f64>,
    ts: Vec<usize>,
    cond: Option<Vec<f64>>,
    labels: Option<Vec<u32>>,
    /// (ctx, mask, tokens)
    scenes: Option<(Vec<f64>, Vec<bool>, usize)>,
}

impl Batch {
    fn extra(&self) -> TrainExtra<'_, f64> {
        TrainExtra {
            cond: self.cond.as_deref(),
            labels: self.labels.as_deref(),
            scenes: self.scenes.as_ref().map(|(c, m, t)| RowScenes { ctx: c, mask: m, tokens: *t }),
        }
    }
}

fn mlp_batch() -> Batch {
    let rows = 6;
    Batch {
        rows,
        x: randn(11, 1, rows * 2),
        ts: vec![1, 7, 250, 999, 7, 1000],
        cond: Some(randn(11, 2, rows * 3)),
        labels: Some((0..rows as u32).map(|r| r % 5).collect()), // 4 = null label
        scenes: None,
    }
}

fn tf_batch() -> Batch {
    let (rows, m, c) = (4, 5, 5);
    let mut ctx = randn(12, 2, rows * m * c);
    #[rustfmt::skip]
    let mask = vec![
        true, false, true, true, false,     // partly masked
        false, false, false, false, false,  // no real token: cross-attention is o.bias
        true, true, true, true, true,
        false, false, true, false, false,
    ];
    for (i, &real) in mask.iter().enumerate() {
        if !real {
            ctx[i * c..(i + 1) * c].fill(f64::NAN); // masked features must not matter
        }
    }
    Batch {
        rows,
        x: randn(12, 1, rows * 12),
        ts: vec![3, 640, 1, 999],
        cond: None,
        labels: Some(vec![0, 3, 2, 1]), // 3 = null label
        scenes: Some((ctx, mask, m)),
    }
}

/// [`tf_batch`] for [`tf_cond_arch`]: a global condition instead of scenes and labels.
fn tf_cond_batch() -> Batch {
    let mut b = tf_batch();
    (b.labels, b.scenes, b.cond) = (None, None, Some(randn(13, 2, b.rows * 3)));
    b
}

fn train_out(net: &Denoiser<f64>, b: &Batch, x: &[f64]) -> Vec<f64> {
    let mut tape = Tape::new();
    let mut out = vec![0.0; b.rows * net.dim()];
    net.forward_train(x, b.rows, &b.ts, &b.extra(), &mut tape, &mut out);
    out
}

/// `L = sum(w * out)`: analytic `d_x` and every weight gradient against finite differences.
fn check_network(arch: &ArchConfig, b: &Batch, seed: u64) {
    let net = Denoiser::<f64>::new(arch, &random_weights(arch, seed)).unwrap();
    let d = net.dim();
    let w = randn(seed, 99, b.rows * d);
    let mut tape = Tape::new();
    let mut out = vec![0.0; b.rows * d];
    net.forward_train(&b.x, b.rows, &b.ts, &b.extra(), &mut tape, &mut out);
    assert!(out.iter().all(|v| v.is_finite()));
    let mut g = Grads::new(&net);
    let mut dx = vec![0.0; b.rows * d];
    net.backward(&mut tape, &w, &mut g, Some(&mut dx));

    let mut xv = b.x.clone();
    let all: Vec<usize> = (0..xv.len()).collect();
    let num = central(&mut xv, &all, |x| wsum(&w, &train_out(&net, b, x)));
    let e = rel(&dx, &num);
    assert!(e < FD_REL_TOL, "d_x: rel err {e}");

    let mut probe = net.clone();
    let mut worst = (0.0f64, String::new());
    for (k, (name, gv)) in g.params().into_iter().enumerate() {
        // embeddings in full: unused label rows must be exactly zero, used rows sums over rows
        let full = name == "label_emb.weight" || name == "pos_emb";
        let idx = pick(gv.len(), if full { usize::MAX } else { FD_SUBSET }, k as u64);
        let orig = net.params()[k].1.to_vec();
        let mut vals = orig.clone();
        let num = central(&mut vals, &idx, |v| {
            probe.params_mut().swap_remove(k).1.copy_from_slice(v);
            wsum(&w, &train_out(&probe, b, &b.x))
        });
        probe.params_mut().swap_remove(k).1.copy_from_slice(&orig);
        let got: Vec<f64> = idx.iter().map(|&i| gv[i]).collect();
        let e = rel(&got, &num);
        assert!(e < FD_REL_TOL, "{name}: rel err {e}\n got {got:?}\nwant {num:?}");
        assert!(gv.iter().all(|v| v.is_finite()), "{name} not finite");
        if e > worst.0 {
            worst = (e, name);
        }
    }
    eprintln!("worst weight-gradient rel err {:.2e} ({})", worst.0, worst.1);
}

#[test]
fn mlp_gradients_match_finite_differences() {
    check_network(&mlp_arch(), &mlp_batch(), 31);
}

#[test]
fn transformer_gradients_match_finite_differences() {
    check_network(&tf_arch(), &tf_batch(), 32);
}

#[test]
fn plain_transformer_gradients_match_finite_differences() {
    // no context, no labels, 4 heads
    let ArchConfig::Transformer(mut c) = tf_arch() else { unreachable!() };
    (c.ctx_dim, c.ctx_layers, c.labels, c.heads) = (None, 0, None, 4);
    let mut b = tf_batch();
    (b.labels, b.scenes) = (None, None);
    check_network(&ArchConfig::Transformer(c), &b, 33);
}

#[test]
fn conditioned_transformer_gradients_match_finite_differences() {
    // a global condition through cond_proj on the time token (maze's start and goal)
    check_network(&tf_cond_arch(), &tf_cond_batch(), 45);
}

#[test]
fn masked_scene_tokens_get_no_gradient_and_change_nothing() {
    let arch = tf_arch();
    let net = Denoiser::<f64>::new(&arch, &random_weights(&arch, 34)).unwrap();
    let b = tf_batch();
    let run = |b: &Batch| {
        let mut tape = Tape::new();
        let mut out = vec![0.0; b.rows * 12];
        net.forward_train(&b.x, b.rows, &b.ts, &b.extra(), &mut tape, &mut out);
        let mut g = Grads::new(&net);
        net.backward(&mut tape, &randn(1, 1, b.rows * 12), &mut g, None);
        (out, g.to_weights())
    };
    let (o1, g1) = run(&b);
    let mut b2 = tf_batch();
    let (ctx, mask, _) = b2.scenes.as_mut().unwrap();
    for (i, &real) in mask.iter().enumerate() {
        if !real {
            ctx[i * 5..(i + 1) * 5].fill(1e6);
        }
    }
    let (o2, g2) = run(&b2);
    assert_eq!(o1, o2);
    assert_eq!(g1, g2);
}

#[test]
fn training_forward_matches_inference_forward() {
    // one step for every row and the same scene in every row: forward_train = forward
    for (arch, mut b) in
        [(mlp_arch(), mlp_batch()), (tf_arch(), tf_batch()), (tf_cond_arch(), tf_cond_batch())]
    {
        let net = Denoiser::<f64>::new(&arch, &random_weights(&arch, 35)).unwrap();
        b.ts = vec![123; b.rows];
        let scene = b.scenes.as_mut().map(|(ctx, mask, m)| {
            let (c, mm) = (ctx.len() / (b.rows * *m), *m);
            for r in 1..b.rows {
                ctx.copy_within(0..mm * c, r * mm * c);
                mask.copy_within(0..mm, r * mm);
            }
            net.encode_context(&ctx[..mm * c], &mask[..mm], mm).unwrap()
        });
        let got = train_out(&net, &b, &b.x);
        let ex = Extra { cond: b.cond.as_deref(), labels: b.labels.as_deref(), ctx: scene.as_ref() };
        let want = net.forward_batch(&b.x, b.rows, 123, &ex);
        let e = rel_err(&got, &want);
        assert!(e < 1e-12, "{e}");
        // the recorded frozen forward gives exactly the inference bits
        let mut tape = Tape::new();
        let mut out = vec![0.0; want.len()];
        net.forward_tape(&b.x, b.rows, &net.step_table(123), &ex, &mut tape, &mut out);
        assert_eq!(out, want);
    }
}

#[test]
fn guidance_vjp_matches_finite_differences() {
    for (arch, b, seed) in [(mlp_arch(), mlp_batch(), 36u64), (tf_arch(), tf_batch(), 37)] {
        let net = Denoiser::<f64>::new(&arch, &random_weights(&arch, seed)).unwrap();
        let d = net.dim();
        let scene = b.scenes.as_ref().map(|(ctx, mask, m)| {
            let real: Vec<f64> = ctx[..*m * 5].iter().map(|v| if v.is_nan() { 0.0 } else { *v }).collect();
            net.encode_context(&real, &mask[..*m], *m).unwrap()
        });
        let ex = Extra { cond: b.cond.as_deref(), labels: b.labels.as_deref(), ctx: scene.as_ref() };
        let table = net.step_table(77);
        let w = randn(seed, 5, b.rows * d);
        let dx = net.vjp(&b.x, b.rows, &table, &ex, &w);
        let mut xv = b.x.clone();
        let all: Vec<usize> = (0..xv.len()).collect();
        let num = central(&mut xv, &all, |x| wsum(&w, &net.forward_batch(x, b.rows, 77, &ex)));
        let e = rel(&dx, &num);
        assert!(e < FD_REL_TOL, "{arch:?}: rel err {e}");
        // a training tape gives the same input gradient
        let mut bt = b;
        bt.ts = vec![77; bt.rows];
        if let (Some((ctx, mask, m)), Some(_)) = (bt.scenes.as_mut(), scene.as_ref()) {
            for r in 0..bt.rows {
                ctx.copy_within(0..*m * 5, r * *m * 5);
                mask.copy_within(0..*m, r * *m);
            }
        }
        let mut tape = Tape::new();
        let mut out = vec![0.0; bt.rows * d];
        net.forward_train(&bt.x, bt.rows, &bt.ts, &bt.extra(), &mut tape, &mut out);
        let mut dx2 = vec![0.0; bt.rows * d];
        net.vjp_tape(&mut tape, &w, &mut dx2);
        assert!(rel_err(&dx2, &dx) < 1e-12);
    }
}

#[test]
fn f32_backward_matches_f64() {
    for (arch, b, seed) in
        [(mlp_arch(), mlp_batch(), 38u64), (tf_arch(), tf_batch(), 39), (tf_cond_arch(), tf_cond_batch(), 46)]
    {
        let wts = random_weights(&arch, seed);
        let (lo, hi) =
            (Denoiser::<f32>::new(&arch, &wts).unwrap(), Denoiser::<f64>::new(&arch, &wts).unwrap());
        let d = arch.dim();
        let w = randn(seed, 3, b.rows * d);
        let mut g64 = Grads::new(&hi);
        let mut dx64 = vec![0.0; b.rows * d];
        let mut tape = Tape::new();
        let mut out = vec![0.0; b.rows * d];
        hi.forward_train(&b.x, b.rows, &b.ts, &b.extra(), &mut tape, &mut out);
        hi.backward(&mut tape, &w, &mut g64, Some(&mut dx64));

        let (x32, w32) = (f32s(&b.x), f32s(&w));
        let cond32 = b.cond.as_deref().map(f32s);
        let ctx32 = b.scenes.as_ref().map(|(c, m, t)| (f32s(c), m.clone(), *t));
        let ex32 = TrainExtra {
            cond: cond32.as_deref(),
            labels: b.labels.as_deref(),
            scenes: ctx32.as_ref().map(|(c, m, t)| RowScenes { ctx: c, mask: m, tokens: *t }),
        };
        let mut g32 = Grads::new(&lo);
        let mut dx32 = vec![0.0f32; b.rows * d];
        let mut tape32 = Tape::new();
        let mut out32 = vec![0.0f32; b.rows * d];
        lo.forward_train(&x32, b.rows, &b.ts, &ex32, &mut tape32, &mut out32);
        lo.backward(&mut tape32, &w32, &mut g32, Some(&mut dx32));

        let up = |v: &[f32]| v.iter().map(|&x| x as f64).collect::<Vec<_>>();
        assert_close(&up(&dx32), &dx64, F32_GRAD_TOL, "d_x");
        let (p32, p64) = (g32.params(), g64.params());
        assert_eq!(p32.len(), p64.len(), "gradient tensor counts");
        let top = worst(p64.iter().flat_map(|(_, v)| v.iter().map(|v| v.abs())));
        let mut worst_e = 0.0f64;
        for ((name, a), (_, b)) in p32.iter().zip(&p64) {
            let e = assert_close_floor(a, b, F32_GRAD_TOL, 1e-3 * top, &format!("{name}: f32 vs f64"));
            worst_e = worst_e.max(e);
        }
        eprintln!(
            "{}: worst f32/f64 gradient rel err {worst_e:.2e}",
            if d == 2 { "mlp" } else { "transformer" }
        );
    }
}

#[test]
fn training_loss_gradient_matches_finite_differences() {
    let sched = Schedule::new(ScheduleKind::Linear, 1000).unwrap();
    for (arch, mut b, seed) in [(mlp_arch(), mlp_batch(), 40u64), (tf_arch(), tf_batch(), 41)] {
        let net = Denoiser::<f64>::new(&arch, &random_weights(&arch, seed)).unwrap();
        let (rows, d) = (b.rows, net.dim());
        let k = arch.labels().unwrap();
        let mus = randn(seed, 7, (k + 1) * d);
        let sigma = 0.7;
        let x0 = randn(seed, 8, rows * d);
        let eps = randn(seed, 9, rows * d);
        let labels = b.labels.clone().unwrap();
        let mut x_t = vec![0.0; rows * d];
        for (r, &l) in labels.iter().enumerate() {
            let l = l as usize;
            let rr = r * d..(r + 1) * d;
            noise_to(
                &sched,
                b.ts[r],
                &x0[rr.clone()],
                &mus[l * d..(l + 1) * d],
                sigma,
                &eps[rr.clone()],
                &mut x_t[rr],
            );
        }
        b.x = x_t;
        let mut tape = Tape::new();
        let mut g = Grads::new(&net);
        let loss = loss_grad(&net, &b.x, &x0, rows, &b.ts, &b.extra(), &mut tape, &mut g);
        let mean_loss = |n: &Denoiser<f64>| {
            let out = train_out(n, &b, &b.x);
            let mut dd = vec![0.0; out.len()];
            denoising_loss(&out, &x0, rows, &mut dd)
        };
        let direct: f64 =
            train_out(&net, &b, &b.x).iter().zip(&x0).map(|(a, t)| (a - t) * (a - t)).sum::<f64>()
                / rows as f64;
        assert!((loss - direct).abs() < 1e-12 * direct, "{loss} vs {direct}");
        let mut probe = net.clone();
        for (kk, (name, gv)) in g.params().into_iter().enumerate() {
            let idx = pick(gv.len(), 12, kk as u64 + 100);
            let orig = net.params()[kk].1.to_vec();
            let mut vals = orig.clone();
            let num = central(&mut vals, &idx, |v| {
                probe.params_mut().swap_remove(kk).1.copy_from_slice(v);
                mean_loss(&probe)
            });
            probe.params_mut().swap_remove(kk).1.copy_from_slice(&orig);
            let got: Vec<f64> = idx.iter().map(|&i| gv[i]).collect();
            let e = rel(&got, &num);
            assert!(e < FD_REL_TOL, "{name}: rel err {e}");
        }
        // a second step accumulates: gradients double, zero() resets
        let before = g.to_weights();
        loss_grad(&net, &b.x, &x0, rows, &b.ts, &b.extra(), &mut tape, &mut g);
        for (name, t) in g.to_weights() {
            for (a, &bv) in t.data.iter().zip(&before[&name].data) {
                assert!((a - 2.0 * bv).abs() <= 1e-6 * bv.abs().max(1e-6), "{name}");
            }
        }
        g.zero();
        assert_eq!(g.norm(), 0.0);
    }
}

#[test]
fn bad_training_inputs_are_reported() {
    let arch = tf_arch();
    let net = Denoiser::<f32>::new(&arch, &random_weights(&arch, 42)).unwrap();
    let x = vec![0.0f32; 2 * 12];
    let ctx = vec![0.0f32; 2 * 3 * 5];
    let mask = vec![true; 6];
    let ok =
        TrainExtra { scenes: Some(RowScenes { ctx: &ctx, mask: &mask, tokens: 3 }), ..TrainExtra::default() };
    assert!(net.check_train(&x, 2, &[1, 2], &ok).is_ok());
    assert!(net.check_train(&x, 2, &[1], &ok).unwrap_err().to_string().contains("steps"));
    assert!(net.check_train(&x, 2, &[1, 2], &TrainExtra::default()).is_err());
    let mut bad = ctx.clone();
    bad[7] = f32::NAN; // row 0, token 1
    let e =
        TrainExtra { scenes: Some(RowScenes { ctx: &bad, mask: &mask, tokens: 3 }), ..TrainExtra::default() };
    assert!(net.check_train(&x, 2, &[1, 2], &e).unwrap_err().to_string().contains("token 1"));
    let short = TrainExtra {
        scenes: Some(RowScenes { ctx: &ctx[..20], mask: &mask, tokens: 3 }),
        ..TrainExtra::default()
    };
    assert!(net.check_train(&x, 2, &[1, 2], &short).is_err());
}

#[test]
fn sharded_training_step_matches_one_shard() {
    for (arch, b, seed) in [(mlp_arch(), mlp_batch(), 43u64), (tf_arch(), tf_batch(), 44)] {
        let net = Denoiser::<f64>::new(&arch, &random_weights(&arch, seed)).unwrap();
        let x0 = randn(seed, 1, b.rows * net.dim());
        let mut g1 = Grads::new(&net);
        let l1 = loss_grad(&net, &b.x, &x0, b.rows, &b.ts, &b.extra(), &mut Tape::new(), &mut g1);
        for n in [1, 3, 16] {
            let mut shards = Shards::new(&net, n);
            let mut g = Grads::new(&net);
            let l = loss_grad_sharded(&net, &b.x, &x0, b.rows, &b.ts, &b.extra(), &mut shards, &mut g);
            assert!((l - l1).abs() < 1e-12 * l1, "{n} shards: loss {l} vs {l1}");
            // tensors whose gradient is zero in exact arithmetic (k biases) hold rounding noise
            let top = worst(g1.params().iter().flat_map(|(_, v)| v.iter().map(|v| v.abs())));
            for ((name, a), (_, w)) in g.params().iter().zip(g1.params().iter()) {
                assert_close_floor(a, w, 1e-12, 1e-3 * top, &format!("{n} shards: {name}"));
            }
            // shard gradients are reset each step; the target accumulates
            loss_grad_sharded(&net, &b.x, &x0, b.rows, &b.ts, &b.extra(), &mut shards, &mut g);
            let (a, w) = (&g.params()[0].1.to_vec(), g1.params()[0].1);
            assert!(a.iter().zip(w).all(|(x, y)| (x - 2.0 * y).abs() <= 1e-12 * y.abs().max(1.0)));
        }
    }
}

#[test]
fn weighted_loss_is_the_weighted_sum_of_its_rows() {
    for (arch, b, seed) in [(mlp_arch(), mlp_batch(), 45u64), (tf_arch(), tf_batch(), 46)] {
        let net = Denoiser::<f64>::new(&arch, &random_weights(&arch, seed)).unwrap();
        let x0 = randn(seed, 1, b.rows * net.dim());
        let run = |w: Option<&[f64]>| {
            let mut shards = Shards::new(&net, 3);
            let mut g = Grads::new(&net);
            let l = loss_grad_sharded_with(
                &net,
                &b.x,
                &x0,
                b.rows,
                &b.ts,
                &b.extra(),
                w,
                None,
                &mut shards,
                &mut g,
            );
            (l, g.params().iter().map(|(n, v)| (n.to_string(), v.to_vec())).collect::<Vec<_>>())
        };
        // all weights 1: the unweighted step, gradients bit for bit
        let (l0, g0) = run(None);
        let (l1, g1) = run(Some(&vec![1.0; b.rows]));
        assert!((l1 - l0).abs() <= 1e-12 * l0, "unit weights: loss {l1} vs {l0}");
        assert!(g0 == g1, "unit weights change the gradients");
        // any weights: the weighted sum of one-hot runs (each row's own loss and gradient)
        let w: Vec<f64> = (0..b.rows).map(|r| [0.0, 0.3, 1.7, 1e-4, 2.5, 0.9][r % 6]).collect();
        let (lw, gw) = run(Some(&w));
        let (mut l_sum, mut g_sum) = (0.0, vec![Vec::new(); gw.len()]);
        for r in 0..b.rows {
            let mut e = vec![0.0; b.rows];
            e[r] = 1.0;
            let (l, g) = run(Some(&e));
            l_sum += w[r] * l;
            for (acc, (_, v)) in g_sum.iter_mut().zip(&g) {
                acc.resize(v.len(), 0.0);
                acc.iter_mut().zip(v).for_each(|(a, x)| *a += w[r] * x);
            }
        }
        assert!((lw - l_sum).abs() <= 1e-12 * l_sum, "weighted loss {lw} vs {l_sum}");
        let top = worst(gw.iter().flat_map(|(_, v)| v.iter().map(|v| v.abs())));
        for ((name, a), want) in gw.iter().zip(&g_sum) {
            // the k biases' gradients are zero in exact arithmetic: rounding noise, hence the floor
            assert_close_floor(a, want, 1e-10, 1e-7 * top, &format!("weighted: {name}"));
        }
        // a zero weight removes the row: its one-hot run has zero loss and gradient
        let (lz, gz) = run(Some(&vec![0.0; b.rows]));
        assert!(lz == 0.0 && gz.iter().all(|(_, v)| v.iter().all(|&x| x == 0.0)));
    }
}
