//! The unet1d's GPU kernels (docs/formats.md, "Model files") against the CPU engine's
//! `dmc::nn::kernels` in f64 on fresh random inputs: Conv1d and ConvTranspose1d (with and without
//! bias, written and accumulated) and their input gradients, GroupNorm (with and without the
//! fused Mish) and its input gradient, Mish and its gradient, the per-channel add and the
//! transpose. Every tensor sits at an offset in its buffer with rows further apart than they
//! are long, and outputs are poisoned (NaN) first, so unwritten elements and writes between rows
//! both fail. The network these ops make is tested in `network_unet`.

use dmc::gpu::ops::{ConvParams, GnBwdParams, GroupNormParams};
use dmc::gpu::recorder::Recorder;
use dmc::nn::kernels::{self as k, ConvShape, NormShape};
use dmc::testing::tol;

use crate::parity::engine::*;
use crate::parity::ops::run;

/// Offsets of x, y and the weights in their buffers.
const X_OFF: usize = 5;
const Y_OFF: usize = 7;
const W_OFF: usize = 3;

/// The values from `off` on, as f64 for the CPU kernels.
fn at(v: &[f32], off: usize) -> Vec<f64> {
    v[off..].iter().map(|&a| a as f64).collect()
}

/// The rows' `[C, L]` parts of a strided buffer (from `off`, rows `ld` apart, `n` long).
fn rows_of<T: Copy>(v: &[T], off: usize, rows: usize, ld: usize, n: usize) -> Vec<T> {
    (0..rows).flat_map(|r| v[off + r * ld..off + r * ld + n].to_vec()).collect()
}

/// Everything between and around the rows is still NaN (poison).
fn untouched(v: &[f32], off: usize, rows: usize, ld: usize, n: usize, what: &str) {
    for (i, x) in v.iter().enumerate() {
        let inside = i >= off && (i - off) / ld < rows && (i - off) % ld < n;
        assert!(inside || x.is_nan(), "{what}: element {i} outside the rows was written ({x})");
    }
}

fn conv_case(e: &Engine, r: &mut Rand, s: ConvShape) {
    let ctx = e.ctx();
    let (lout, nw) = (s.lout(), s.weights());
    let (nx, ny) = (s.cin * s.lin, s.cout * lout);
    let (xlen, ylen) = (X_OFF + s.rows * s.ldx, Y_OFF + s.rows * s.ldy);
    let x = r.normals(xlen, 1.0);
    let wb = r.normals(W_OFF + nw + s.cout, 0.5);
    let y0 = r.normals(ylen, 1.0);
    let (w64, b64) = (at(&wb, W_OFF)[..nw].to_vec(), at(&wb, W_OFF + nw));
    let p = ConvParams {
        x_off: X_OFF as u32,
        y_off: Y_OFF as u32,
        ..ConvParams::new(&s, W_OFF as u32, (W_OFF + nw) as u32)
    };
    let xb = ctx.upload_f32(&x).unwrap();
    let wbb = ctx.upload_f32(&wb).unwrap();
    let what = format!("{}{s:?}", if s.transposed { "conv_transpose1d " } else { "conv1d " });

    // forward: written with the bias, then accumulated without and with it
    for (bias, acc) in [(true, false), (false, true), (true, true)] {
        let yb = if acc { ctx.upload_f32(&y0).unwrap() } else { ctx.buffer(ylen).unwrap() };
        if !acc {
            ctx.poison(&yb);
        }
        let mut q = if bias { p.with_bias() } else { p };
        if acc {
            q = q.accumulating();
        }
        let mut rec = Recorder::new();
        if s.transposed {
            rec.conv_transpose1d(&xb, &wbb, &wbb, &yb, q);
        } else {
            rec.conv1d(&xb, &wbb, &wbb, &yb, q);
        }
        run(ctx, &mut rec);
        let got = ctx.read_f32(&yb, ylen).unwrap();
        let mut want = if acc { at(&y0, Y_OFF) } else { vec![0.0; ylen - Y_OFF] };
        let b = bias.then_some(&b64[..s.cout]);
        if s.transposed {
            k::conv_transpose1d(&s, &at(&x, X_OFF), &w64, b, &mut want, acc);
        } else {
            k::conv1d(&s, &at(&x, X_OFF), &w64, b, &mut want, acc);
        }
        let err = rel_err(&rows_of(&got, Y_OFF, s.rows, s.ldy, ny), &rows_of(&want, 0, s.rows, s.ldy, ny));
        assert!(err <= tol::GPU_F32, "{what} bias {bias} accumulate {acc}: rel err {err}");
        if !acc {
            untouched(&got, Y_OFF, s.rows, s.ldy, ny, &what);
        }
    }

    // input gradient: dy at y's place, dx at x's, written then accumulated
    let dy = r.normals(ylen, 1.0);
    let dyb = ctx.upload_f32(&dy).unwrap();
    let dx0 = r.normals(xlen, 1.0);
    for acc in [false, true] {
        let dxb = if acc { ctx.upload_f32(&dx0).unwrap() } else { ctx.buffer(xlen).unwrap() };
        if !acc {
            ctx.poison(&dxb);
        }
        // the bias flag must not matter to a gradient
        let q = if acc { p.with_bias().accumulating() } else { p.with_bias() };
        let mut rec = Recorder::new();
        if s.transposed {
            rec.conv_transpose1d_bwd(&wbb, &dyb, &dxb, q);
        } else {
            rec.conv1d_bwd(&wbb, &dyb, &dxb, q);
        }
        run(ctx, &mut rec);
        let got = ctx.read_f32(&dxb, xlen).unwrap();
        let mut want = if acc { at(&dx0, X_OFF) } else { vec![0.0; xlen - X_OFF] };
        if s.transposed {
            k::conv_transpose1d_backward_input(&s, &w64, &at(&dy, Y_OFF), &mut want, acc);
        } else {
            k::conv1d_backward_input(&s, &w64, &at(&dy, Y_OFF), &mut want, acc);
        }
        let err = rel_err(&rows_of(&got, X_OFF, s.rows, s.ldx, nx), &rows_of(&want, 0, s.rows, s.ldx, nx));
        assert!(err <= tol::GPU_F32, "{what} input gradient, accumulate {acc}: rel err {err}");
        if !acc {
            untouched(&got, X_OFF, s.rows, s.ldx, nx, &format!("{what} dx"));
        }
    }
}

fn conv_matches_cpu_kernels(e: &Engine) {
    let mut r = Rand::new(fresh_seed("unet conv"));
    let c = ConvShape::conv;
    let t = ConvShape::transposed;
    for s in [
        // diffusers' convolutions: k 5 p 2, the 1x1 residual and output, the downsampling on even
        // and odd lengths, the upsampling
        c(3, 6, 8, 16, 5, 1, 2),
        c(2, 16, 8, 8, 1, 1, 0),
        c(2, 8, 8, 16, 3, 2, 1),
        c(2, 8, 8, 7, 3, 2, 1),
        t(3, 8, 8, 8, 4, 2, 1),
        t(2, 16, 16, 4, 4, 2, 1),
        // awkward: stride 3, padding past the kernel's reach, length 1, a wide one
        c(1, 2, 3, 5, 3, 3, 4),
        c(2, 3, 2, 1, 5, 1, 2),
        t(2, 3, 2, 5, 3, 3, 0),
        t(1, 3, 2, 4, 5, 1, 2),
        c(37, 64, 32, 64, 5, 1, 2),
        t(5, 64, 64, 32, 4, 2, 1),
    ] {
        let n = s.cin * s.lin;
        let m = s.cout * s.lout();
        conv_case(e, &mut r, s.with_ld(n + 3, m + 2));
    }
}
engines!(conv_matches_cpu_kernels: gpu_f32);

fn group_norm_matches_cpu_kernels(e: &Engine) {
    let ctx = e.ctx();
    let mut r = Rand::new(fresh_seed("unet group norm"));
    for (rows, ch, len, groups) in
        [(3, 8, 16, 8), (2, 16, 8, 8), (4, 8, 16, 4), (1, 6, 1, 2), (2, 32, 200, 8), (70, 64, 4, 1)]
    {
        let s = NormShape::new(rows, ch, len, groups);
        let n = ch * len;
        let s = s.with_ld(n + 4, n + 1);
        let (xlen, ylen) = (X_OFF + rows * s.ldx, Y_OFF + rows * s.ldy);
        let x: Vec<f32> = r.normals(xlen, 2.0).iter().map(|v| v + 1.5).collect();
        let gb = r.normals(W_OFF + 2 * ch, 1.0);
        let (gamma, beta) = (at(&gb, W_OFF)[..ch].to_vec(), at(&gb, W_OFF + ch));
        let xb = ctx.upload_f32(&x).unwrap();
        let gbb = ctx.upload_f32(&gb).unwrap();
        let what = format!("{s:?}");
        for mish in [false, true] {
            let yb = ctx.buffer(ylen).unwrap();
            ctx.poison(&yb);
            let p = GroupNormParams {
                x_off: X_OFF as u32,
                y_off: Y_OFF as u32,
                ..GroupNormParams::new(&s, W_OFF as u32, (W_OFF + ch) as u32, mish)
            };
            let mut rec = Recorder::new();
            rec.group_norm(&xb, &gbb, &gbb, &yb, p);
            run(ctx, &mut rec);
            let got = ctx.read_f32(&yb, ylen).unwrap();
            let mut want = vec![0.0; ylen - Y_OFF];
            k::group_norm(&s, &at(&x, X_OFF), &gamma, &beta[..ch], &mut want);
            let mut want = rows_of(&want, 0, rows, s.ldy, n);
            if mish {
                want = want.iter().map(|&v| k::mish(v)).collect();
            }
            let err = rel_err(&rows_of(&got, Y_OFF, rows, s.ldy, n), &want);
            assert!(err <= tol::GPU_F32, "group norm {what} mish {mish}: rel err {err}");
            untouched(&got, Y_OFF, rows, s.ldy, n, &what);
        }
        // input gradient: dy at y's place, dx at x's
        let dy = r.normals(ylen, 1.0);
        let dyb = ctx.upload_f32(&dy).unwrap();
        let dx0 = r.normals(xlen, 1.0);
        for acc in [false, true] {
            let dxb = if acc { ctx.upload_f32(&dx0).unwrap() } else { ctx.buffer(xlen).unwrap() };
            if !acc {
                ctx.poison(&dxb);
            }
            let p = GnBwdParams {
                x_off: X_OFF as u32,
                dy_off: Y_OFF as u32,
                dx_off: X_OFF as u32,
                ..GnBwdParams::new(&s, W_OFF as u32, acc)
            };
            let mut rec = Recorder::new();
            rec.group_norm_bwd(&xb, &gbb, &dyb, &dxb, p);
            run(ctx, &mut rec);
            let got = ctx.read_f32(&dxb, xlen).unwrap();
            let mut want = if acc { at(&dx0, X_OFF) } else { vec![0.0; xlen - X_OFF] };
            k::group_norm_backward_input(&s, &at(&x, X_OFF), &gamma, &at(&dy, Y_OFF), &mut want, acc);
            let err = rel_err(&rows_of(&got, X_OFF, rows, s.ldx, n), &rows_of(&want, 0, rows, s.ldx, n));
            assert!(err <= tol::GPU_F32, "group norm {what} input gradient, accumulate {acc}: rel err {err}");
            if !acc {
                untouched(&got, X_OFF, rows, s.ldx, n, &format!("{what} dx"));
            }
        }
    }
}
engines!(group_norm_matches_cpu_kernels: gpu_f32);

fn channel_ops_match_cpu_kernels(e: &Engine) {
    let ctx = e.ctx();
    let mut r = Rand::new(fresh_seed("unet channel ops"));
    // Mish and its gradient over a flat range, large and very negative inputs included
    let n = 70_001;
    let mut x = r.normals(X_OFF + n, 5.0);
    x[X_OFF..X_OFF + 6].copy_from_slice(&[0.0, -90.0, 19.5, 20.5, 300.0, -1e4]);
    let xb = ctx.upload_f32(&x).unwrap();
    let yb = ctx.buffer(Y_OFF + n).unwrap();
    ctx.poison(&yb);
    let mut rec = Recorder::new();
    rec.mish(&xb, X_OFF, &yb, Y_OFF, n);
    run(ctx, &mut rec);
    let got = ctx.read_f32(&yb, Y_OFF + n).unwrap();
    let want: Vec<f64> = at(&x, X_OFF).iter().map(|&v| k::mish(v)).collect();
    let err = rel_err(&got[Y_OFF..], &want);
    assert!(err <= tol::GPU_F32, "mish: rel err {err}");
    untouched(&got, Y_OFF, 1, n, n, "mish");
    let dy = r.normals(n, 1.0);
    let dyb = ctx.upload_f32(&dy).unwrap();
    let dx0 = r.normals(Y_OFF + n, 1.0);
    for acc in [false, true] {
        let dxb = ctx.upload_f32(&dx0).unwrap();
        let mut rec = Recorder::new();
        rec.mish_bwd(&xb, X_OFF, &dyb, 0, &dxb, Y_OFF, n, acc);
        run(ctx, &mut rec);
        let got = ctx.read_f32(&dxb, Y_OFF + n).unwrap();
        let mut want = if acc { at(&dx0, Y_OFF) } else { vec![0.0; n] };
        k::mish_backward(&at(&x, X_OFF), &at(&dy, 0), &mut want, acc);
        let err = rel_err(&got[Y_OFF..], &want);
        assert!(err <= tol::GPU_F32, "mish gradient, accumulate {acc}: rel err {err}");
        assert_eq!(&got[..Y_OFF], &dx0[..Y_OFF], "mish gradient wrote before its range");
    }

    // the per-channel add, one vector per row and one for all
    let (rows, ch, len) = (5, 16, 9);
    let ldy = ch * len + 3;
    for ldv in [0, ch + 2] {
        let v = r.normals(X_OFF + rows * (ch + 2), 1.0);
        let y0 = r.normals(Y_OFF + rows * ldy, 1.0);
        let (vb, yb) = (ctx.upload_f32(&v).unwrap(), ctx.upload_f32(&y0).unwrap());
        let mut rec = Recorder::new();
        rec.add_channels(&vb, X_OFF, ldv, &yb, Y_OFF, ldy, rows, ch, len);
        run(ctx, &mut rec);
        let got = ctx.read_f32(&yb, y0.len()).unwrap();
        let mut want = at(&y0, Y_OFF);
        k::add_channels(rows, ch, len, &at(&v, X_OFF), ldv, &mut want, ldy);
        // between the rows y is as it was
        let err = rel_err(&got[Y_OFF..], &want);
        assert!(err <= tol::GPU_F32, "add_channels ldv {ldv}: rel err {err}");
        assert_eq!(&got[..Y_OFF], &y0[..Y_OFF]);
    }

    // the transpose both ways
    let (rows, l, c) = (7, 16, 6);
    let x = r.normals(X_OFF + rows * l * c, 1.0);
    let xb = ctx.upload_f32(&x).unwrap();
    let tb = ctx.buffer(Y_OFF + rows * l * c).unwrap();
    ctx.poison(&tb);
    let back = ctx.buffer(X_OFF + rows * l * c).unwrap();
    ctx.poison(&back);
    let mut rec = Recorder::new();
    rec.transpose(&xb, X_OFF, &tb, Y_OFF, rows, l, c);
    rec.transpose(&tb, Y_OFF, &back, X_OFF, rows, c, l);
    run(ctx, &mut rec);
    let got = ctx.read_f32(&tb, Y_OFF + rows * l * c).unwrap();
    let mut want = vec![0.0; rows * l * c];
    k::transpose(rows, l, c, &at(&x, X_OFF), &mut want);
    assert_eq!(got[Y_OFF..].iter().map(|&v| v as f64).collect::<Vec<_>>(), want, "transpose");
    let b = ctx.read_f32(&back, X_OFF + rows * l * c).unwrap();
    assert_eq!(&b[X_OFF..], &x[X_OFF..], "transpose back");
}
engines!(channel_ops_match_cpu_kernels: gpu_f32);
