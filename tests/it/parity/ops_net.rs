//! The GPU engine's row and attention ops of the op interface (`dmc::nn::ops::Ops` on
//! `dmc::gpu::ops_rig::OpsRig`) against what the CPU engine's ops compute, on fresh random inputs:
//! `step_rows`, `emb_rows` (labels and position cycles, written and added), `scatter_rows` and
//! `gather_rows`, and `attention` / `attention_dx` over sequences (keys and values in one buffer
//! or two, masked or not, gradients into one buffer or three; the three as column views of one
//! fused q|k|v and of its gradient) and over a scene. Every tensor sits
//! at an offset of a buffer that is NaN elsewhere, so a write outside it shows; the copies must
//! be exact, attention within `tol::GPU_F32` of the CPU engine's attention in f64.

use dmc::gpu::ops_rig::OpsRig;
use dmc::nn::ops::{Attend, EmbRows, Keys, KvGrads, Ops, RowMap, StepVec};
use dmc::testing::ops::{self as refs, AttnLayout};
use dmc::testing::tol;

use crate::parity::engine::*;

/// The elements of a rig tensor's buffer at `off`, and that the rest is still NaN.
fn part(all: &[f32], off: usize, n: usize, what: &str) -> Vec<f32> {
    for (i, x) in all.iter().enumerate() {
        assert!((off..off + n).contains(&i) || x.is_nan(), "{what}: element {i} outside was written ({x})");
    }
    all[off..off + n].to_vec()
}

fn row_ops_match_cpu(e: &Engine) {
    let ctx = e.ctx();
    let mut r = Rand::new(fresh_seed("row ops"));
    let (w, k, n) = (12, 5, 4);
    // parameters: junk, a label table [K + 1, W] at 3, a position table [n, W] after it
    let params = r.normals(3 + (k + 1) * w + n * w, 1.0);
    let (lab_off, pos_off) = (3usize, 3 + (k + 1) * w);
    let mut rig = OpsRig::new(ctx, &params).unwrap();
    let table = r.normals(40 + 3 * w, 1.0);
    rig.step_table(&table, 40, w).unwrap();
    let rows = 3 * n;
    let labels: Vec<u32> = (0..rows).map(|_| r.below(k as u32 + 1)).collect();
    rig.labels(&labels).unwrap();

    // step_rows: every row the step's vector (Temb at the row, Shift(1) two vectors on)
    for (v, at) in [(StepVec::Temb, 40), (StepVec::Shift(1), 40 + 2 * w)] {
        let out = rig.tensor(&vec![0.0; rows * w], 7, rows, w).unwrap();
        rig.record(|o| o.step_rows(v, &out));
        let got = part(&rig.read(&out).unwrap(), 7, rows * w, "step_rows");
        for (i, x) in got.iter().enumerate() {
            assert_eq!(*x, table[at + i % w], "step_rows {v:?} element {i}");
        }
    }

    // emb_rows: labels and a position cycle, written and added
    let base = r.normals(rows * w, 1.0);
    for (which, acc) in [
        (EmbRows::Labels, false),
        (EmbRows::Labels, true),
        (EmbRows::Cycle(n), false),
        (EmbRows::Cycle(n), true),
    ] {
        let out = rig.tensor(&base, 5, rows, w).unwrap();
        let emb = match which {
            EmbRows::Labels => lab_off as u32,
            EmbRows::Cycle(_) => pos_off as u32,
        };
        rig.record(|o| o.emb_rows(&emb, which, &out, acc));
        let got = part(&rig.read(&out).unwrap(), 5, rows * w, "emb_rows");
        for (i, x) in got.iter().enumerate() {
            let row = match which {
                EmbRows::Labels => labels[i / w] as usize,
                EmbRows::Cycle(n) => (i / w) % n,
            };
            let v = params[emb as usize + row * w + i % w];
            let want = if acc { base[i] + v } else { v };
            assert_eq!(*x, want, "emb_rows {which:?} accumulate {acc} element {i}");
        }
    }

    // scatter_rows / gather_rows: the transformer's data tokens (n rows of each group at 1 of
    // n + 1) and time tokens (one row of each group at 0)
    let groups = 3;
    for map in [RowMap { n, stride: n + 1, off: 1 }, RowMap { n: 1, stride: n + 1, off: 0 }] {
        let dense = r.normals(groups * map.n * w, 1.0);
        let strided = r.normals(groups * map.stride * w, 1.0);
        let src = rig.tensor(&dense, 2, groups * map.n, w).unwrap();
        let dst = rig.tensor(&strided, 9, groups * map.stride, w).unwrap();
        rig.record(|o| o.scatter_rows(&src, map, &dst));
        let got = part(&rig.read(&dst).unwrap(), 9, strided.len(), "scatter_rows");
        let mut want = strided.clone();
        for i in 0..groups * map.n {
            let d = (i / map.n) * map.stride + map.off + i % map.n;
            want[d * w..(d + 1) * w].copy_from_slice(&dense[i * w..(i + 1) * w]);
        }
        assert_eq!(got, want, "scatter_rows {map:?}");

        let src = rig.tensor(&strided, 4, groups * map.stride, w).unwrap();
        let dst = rig.tensor(&vec![0.0; dense.len()], 6, groups * map.n, w).unwrap();
        rig.record(|o| o.gather_rows(&src, map, &dst));
        let got = part(&rig.read(&dst).unwrap(), 6, dense.len(), "gather_rows");
        let want: Vec<f32> = (0..groups * map.n)
            .flat_map(|i| {
                let d = (i / map.n) * map.stride + map.off + i % map.n;
                strided[d * w..(d + 1) * w].to_vec()
            })
            .collect();
        assert_eq!(got, want, "gather_rows {map:?}");
    }
}
engines!(row_ops_match_cpu: gpu_f32);

/// `[n, W]` k and v rows side by side as `[n, 2W]` `k|v` rows (the reference's layout).
fn side_by_side(k: &[f32], v: &[f32], w: usize) -> Vec<f32> {
    k.chunks(w).zip(v.chunks(w)).flat_map(|(a, b)| a.iter().chain(b).copied()).collect()
}

fn attention_ops_match_cpu(e: &Engine) {
    let ctx = e.ctx();
    let mut r = Rand::new(fresh_seed("attention ops"));
    // (seqs, lq, lk, heads, dh, masked, k and v in one buffer)
    for (seqs, lq, lk, heads, dh, masked, shared) in [
        (1, 1, 1, 1, 2, false, false),
        (3, 9, 9, 2, 4, false, true),
        (1, 17, 17, 4, 8, true, false),
        (2, 5, 7, 3, 2, true, true),
    ] {
        let w = heads * dh;
        let (nq, nk) = (seqs * lq, seqs * lk);
        let (q, k, v) = (r.normals(nq * w, 1.0), r.normals(nk * w, 1.0), r.normals(nk * w, 1.0));
        let d_out = r.normals(nq * w, 1.0);
        let mut mask: Vec<bool> = (0..nk).map(|_| r.below(3) != 0).collect();
        mask[0] = true;
        let mut rig = OpsRig::new(ctx, &[0.0; 4]).unwrap();
        rig.mask(&mask).unwrap();
        let qt = rig.tensor(&q, 3, nq, w).unwrap();
        let (kt, vt) = if shared {
            let kv = rig.tensor(&[k.clone(), v.clone()].concat(), 2, 2 * nk, w).unwrap();
            let (mut kt, mut vt) = (kv.clone(), kv.clone());
            (kt.rows, vt.rows, vt.off) = (nk, nk, 2 + nk * w);
            (kt, vt)
        } else {
            (rig.tensor(&k, 1, nk, w).unwrap(), rig.tensor(&v, 4, nk, w).unwrap())
        };
        let keys = Keys::Seq { k: kt.clone(), v: vt.clone(), lk, masked };
        let a = Attend { q: &qt, keys: &keys, heads };
        let out = rig.tensor(&vec![f32::NAN; nq * w], 5, nq, w).unwrap();
        rig.record(|o| o.attention(&a, &out, Some(0)));
        let got = part(&rig.read(&out).unwrap(), 5, nq * w, "attention");
        let kv = side_by_side(&k, &v, w);
        let lay = AttnLayout::cross(w, heads);
        let dims = (seqs, lq, lk);
        let want = refs::attention(lay, &q, Some(&kv), dims, masked.then_some(&mask[..]));
        let err = rel_err(&got, &want);
        let what =
            format!("seqs {seqs} lq {lq} lk {lk} heads {heads} dh {dh} masked {masked} shared {shared}");
        assert!(err <= tol::GPU_F32, "attention {what}: {err}");

        // the backward: dq, dk and dv into three buffers, then into one
        let (want_dq, want_dkv) =
            refs::attention_backward(lay, &q, Some(&kv), dims, masked.then_some(&mask[..]), &d_out);
        let dot = rig.tensor(&d_out, 2, nq, w).unwrap();
        for one in [false, true] {
            let (dq, dk, dv) = if one {
                let g = rig.tensor(&vec![f32::NAN; (nq + 2 * nk) * w], 3, nq + 2 * nk, w).unwrap();
                let (mut dq, mut dk, mut dv) = (g.clone(), g.clone(), g.clone());
                (dq.rows, dk.rows, dv.rows) = (nq, nk, nk);
                (dk.off, dv.off) = (3 + nq * w, 3 + (nq + nk) * w);
                (dq, dk, dv)
            } else {
                let t = |n: usize, off| rig.tensor(&vec![f32::NAN; n * w], off, n, w).unwrap();
                (t(nq, 1), t(nk, 6), t(nk, 2))
            };
            rig.record(|o| o.attention_dx(&a, &dot, &dq, Some(KvGrads { dk: &dk, dv: &dv }), 0));
            let all = rig.read(&dq).unwrap();
            let read = |t: &dmc::nn::ops::Tensor<dmc::gpu::GBuf>, rig: &mut OpsRig| {
                if one {
                    all[t.off..t.off + t.len()].to_vec()
                } else {
                    part(&rig.read(t).unwrap(), t.off, t.len(), "attention_dx")
                }
            };
            let (gq, gk, gv) = (read(&dq, &mut rig), read(&dk, &mut rig), read(&dv, &mut rig));
            let err = rel_err(&gq, &want_dq);
            assert!(err <= tol::GPU_F32, "attention_dx dq {what} one buffer {one}: {err}");
            let err = rel_err(&side_by_side(&gk, &gv, w), &want_dkv);
            assert!(err <= tol::GPU_F32, "attention_dx dk|dv {what} one buffer {one}: {err}");
        }
    }

    // a fused q|k|v [n, 3W] of a self-attention: the queries, keys and values are column views
    // of it (`Tensor::columns`), and the backward writes dq|dk|dv into column views of one
    // fused gradient, as a walk over stacked projections does
    for (seqs, l, heads, dh, masked) in [(2, 5, 2, 4, false), (1, 9, 3, 2, true), (3, 4, 1, 8, false)] {
        let (w, n) = (heads * dh, seqs * l);
        let (q, k, v) = (r.normals(n * w, 1.0), r.normals(n * w, 1.0), r.normals(n * w, 1.0));
        let d_out = r.normals(n * w, 1.0);
        let rows = |x: &[f32], i: usize| x[i * w..(i + 1) * w].to_vec();
        let fused: Vec<f32> = (0..n).flat_map(|i| [rows(&q, i), rows(&k, i), rows(&v, i)].concat()).collect();
        let mut mask: Vec<bool> = (0..n).map(|_| r.below(3) != 0).collect();
        mask[0] = true;
        let mut rig = OpsRig::new(ctx, &[0.0; 4]).unwrap();
        rig.mask(&mask).unwrap();
        let qkv = rig.tensor(&fused, 2, n, 3 * w).unwrap();
        let (qt, kt, vt) = (qkv.columns(0, w), qkv.columns(w, w), qkv.columns(2 * w, w));
        assert!(!qt.is_dense() && qt.extent() == (n - 1) * 3 * w + w, "a column view");
        let keys = Keys::Seq { k: kt, v: vt, lk: l, masked };
        let a = Attend { q: &qt, keys: &keys, heads };
        let out = rig.tensor(&vec![f32::NAN; n * w], 5, n, w).unwrap();
        rig.record(|o| o.attention(&a, &out, Some(0)));
        let got = part(&rig.read(&out).unwrap(), 5, n * w, "fused attention");
        let kv = side_by_side(&k, &v, w);
        let (lay, dims) = (AttnLayout::cross(w, heads), (seqs, l, l));
        let mask_ref = masked.then_some(&mask[..]);
        let what = format!("fused q|k|v seqs {seqs} l {l} heads {heads} dh {dh} masked {masked}");
        let err = rel_err(&got, &refs::attention(lay, &q, Some(&kv), dims, mask_ref));
        assert!(err <= tol::GPU_F32, "attention {what}: {err}");
        let (want_dq, want_dkv) = refs::attention_backward(lay, &q, Some(&kv), dims, mask_ref, &d_out);
        let dot = rig.tensor(&d_out, 1, n, w).unwrap();
        let g = rig.tensor(&vec![f32::NAN; n * 3 * w], 4, n, 3 * w).unwrap();
        let (dq, dk, dv) = (g.columns(0, w), g.columns(w, w), g.columns(2 * w, w));
        rig.record(|o| o.attention_dx(&a, &dot, &dq, Some(KvGrads { dk: &dk, dv: &dv }), 0));
        let all = part(&rig.read(&g).unwrap(), 4, n * 3 * w, "fused attention_dx");
        let col = |c: usize| -> Vec<f32> { (0..n).flat_map(|i| rows(&all, 3 * i + c)).collect() };
        let err = rel_err(&col(0), &want_dq);
        assert!(err <= tol::GPU_F32, "attention_dx dq {what}: {err}");
        let err = rel_err(&side_by_side(&col(1), &col(2), w), &want_dkv);
        assert!(err <= tol::GPU_F32, "attention_dx dk|dv {what}: {err}");
    }

    // a scene's keys: layer 1 of a two-layer table of m k|v rows, the scene's mask
    for (nq, m, heads, dh) in [(7, 1, 1, 4), (30, 9, 2, 8)] {
        let w = heads * dh;
        let (q, table, d_out) =
            (r.normals(nq * w, 1.0), r.normals(2 * m * 2 * w, 1.0), r.normals(nq * w, 1.0));
        let mask: Vec<bool> = (0..m).map(|j| j % 3 != 1 || m == 1).collect();
        let mut rig = OpsRig::new(ctx, &[0.0; 4]).unwrap();
        rig.mask(&mask).unwrap();
        rig.scene(&table, m).unwrap();
        let qt = rig.tensor(&q, 3, nq, w).unwrap();
        let keys = Keys::Scene(1);
        let a = Attend { q: &qt, keys: &keys, heads };
        let out = rig.tensor(&vec![f32::NAN; nq * w], 5, nq, w).unwrap();
        rig.record(|o| o.attention(&a, &out, Some(0)));
        let got = part(&rig.read(&out).unwrap(), 5, nq * w, "scene attention");
        let kv = &table[m * 2 * w..];
        let lay = AttnLayout::cross(w, heads);
        let want = refs::attention(lay, &q, Some(kv), (1, nq, m), Some(&mask));
        let err = rel_err(&got, &want);
        assert!(err <= tol::GPU_F32, "scene attention nq {nq} m {m}: {err}");
        let dot = rig.tensor(&d_out, 2, nq, w).unwrap();
        let dq = rig.tensor(&vec![f32::NAN; nq * w], 4, nq, w).unwrap();
        rig.record(|o| o.attention_dx(&a, &dot, &dq, None, 0));
        let got = part(&rig.read(&dq).unwrap(), 4, nq * w, "scene attention_dx");
        let (want, _) = refs::attention_backward(lay, &q, Some(kv), (1, nq, m), Some(&mask), &d_out);
        let err = rel_err(&got, &want);
        assert!(err <= tol::GPU_F32, "scene attention_dx nq {nq} m {m}: {err}");
    }
}
engines!(attention_ops_match_cpu: gpu_f32);
