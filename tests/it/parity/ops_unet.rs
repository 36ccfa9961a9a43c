//! The unet1d's GPU kernels (docs/formats.md, "Model files") against the CPU engine's
//! `dmc::nn::kernels` in f64 on fresh random inputs: Conv1d and ConvTranspose1d (with and without
//! bias, written and accumulated) and their input gradients, GroupNorm (with and without the
//! fused Mish) and its input gradient, Mish and its gradient, the per-channel add and the
//! transpose. Every tensor sits at an offset in its buffer with rows further apart than they
//! are long, and outputs are poisoned (NaN) first, so unwritten elements and writes between rows
//! both fail. Then the small unet1d of `tests/fixtures/unet1d_reference.*` recorded from these
//! ops alone, forward and input gradient, against diffusers' own numbers.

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

/// The fixture of `scripts/diffusers_unet1d_reference.py`: its JSON and its weights by name.
struct UnetFixture {
    json: serde_json::Value,
    weights: std::collections::HashMap<String, (Vec<usize>, Vec<f32>)>,
}

impl UnetFixture {
    fn load() -> Self {
        let dir = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/unet1d_reference");
        let json = serde_json::from_str(&std::fs::read_to_string(format!("{dir}.json")).unwrap()).unwrap();
        let bytes = std::fs::read(format!("{dir}.safetensors")).unwrap();
        let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
        let weights = st
            .tensors()
            .into_iter()
            .map(|(name, t)| {
                let data =
                    t.data().chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect();
                (name, (t.shape().to_vec(), data))
            })
            .collect();
        Self { json, weights }
    }

    fn numbers(&self, key: &str) -> Vec<f64> {
        fn flat(v: &serde_json::Value, out: &mut Vec<f64>) {
            match v {
                serde_json::Value::Array(a) => a.iter().for_each(|x| flat(x, out)),
                x => out.push(x.as_f64().unwrap()),
            }
        }
        let mut out = Vec::new();
        flat(&self.json[key], &mut out);
        out
    }

    fn cfg(&self, key: &str) -> usize {
        self.json["config"][key].as_u64().unwrap() as usize
    }
}

/// `[rows, a, b]` to `[rows, b, a]` on the CPU.
fn transposed(v: &[f64], rows: usize, a: usize, b: usize) -> Vec<f64> {
    let mut out = vec![0.0; v.len()];
    k::transpose(rows, a, b, v, &mut out);
    out
}

/// One recording of the unet1d's forward and input gradient on the device, from the GPU ops
/// alone (the time path, a table per residual block, comes from the CPU as the engine's per-step
/// tables do): the weights packed in one buffer.
struct GpuUnet<'a> {
    ctx: &'a std::sync::Arc<dmc::gpu::GpuContext>,
    fx: &'a UnetFixture,
    rec: Recorder,
    w: dmc::gpu::GBuf,
    off: std::collections::HashMap<String, usize>,
    /// The residual blocks' time projections `[rows, o]`, in order of use, and their offsets.
    tables: dmc::gpu::GBuf,
    table_off: std::collections::HashMap<String, usize>,
    rows: usize,
}

/// A residual block's recorded activations.
struct GpuRes {
    prefix: String,
    c1: dmc::gpu::GBuf,
    g1: dmc::gpu::GBuf,
    c2: dmc::gpu::GBuf,
    g2: dmc::gpu::GBuf,
    cin: usize,
    cout: usize,
    len: usize,
}

impl<'a> GpuUnet<'a> {
    fn new(ctx: &'a std::sync::Arc<dmc::gpu::GpuContext>, fx: &'a UnetFixture, rows: usize) -> Self {
        let mut names: Vec<&String> = fx.weights.keys().collect();
        names.sort();
        let (mut packed, mut off) = (vec![0.0f32; 1], std::collections::HashMap::new());
        for n in names {
            off.insert(n.clone(), packed.len());
            packed.extend_from_slice(&fx.weights[n].1);
        }
        // the time path in f64: temb = linear_2(mish(linear_1(time_proj))), then per block
        // time_emb(mish(temb))
        let lin = |name: &str, x: &[f64]| -> Vec<f64> {
            let (s, w) = &fx.weights[&format!("{name}.weight")];
            let b = &fx.weights[&format!("{name}.bias")].1;
            let (o, i) = (s[0], s[1]);
            (0..rows)
                .flat_map(|r| {
                    (0..o).map(move |j| {
                        b[j] as f64 + (0..i).map(|q| w[j * i + q] as f64 * x[r * i + q]).sum::<f64>()
                    })
                })
                .collect()
        };
        let mish = |v: Vec<f64>| v.into_iter().map(k::mish).collect::<Vec<f64>>();
        let temb = lin("time_mlp.linear_2", &mish(lin("time_mlp.linear_1", &fx.numbers("time_proj"))));
        let mut blocks: Vec<String> = fx
            .weights
            .keys()
            .filter_map(|n| n.strip_suffix(".time_emb.weight").map(str::to_string))
            .collect();
        blocks.sort();
        let (mut table, mut table_off) = (vec![0.0f32; 1], std::collections::HashMap::new());
        for b in blocks {
            table_off.insert(b.clone(), table.len());
            table.extend(lin(&format!("{b}.time_emb"), &mish(temb.clone())).iter().map(|&v| v as f32));
        }
        Self {
            ctx,
            fx,
            rec: Recorder::new(),
            w: ctx.upload_f32(&packed).unwrap(),
            off,
            tables: ctx.upload_f32(&table).unwrap(),
            table_off,
            rows,
        }
    }

    fn o(&self, name: &str) -> u32 {
        *self.off.get(name).unwrap_or_else(|| panic!("no tensor {name}")) as u32
    }

    fn buf(&self, n: usize) -> dmc::gpu::GBuf {
        let b = self.ctx.buffer(n).unwrap();
        self.ctx.poison(&b);
        b
    }

    fn conv(&mut self, name: &str, x: &dmc::gpu::GBuf, s: &ConvShape) -> dmc::gpu::GBuf {
        let y = self.buf(s.rows * s.ldy);
        let p = ConvParams::new(s, self.o(&format!("{name}.weight")), self.o(&format!("{name}.bias")))
            .with_bias();
        let w = self.w.clone();
        if s.transposed {
            self.rec.conv_transpose1d(x, &w, &w, &y, p);
        } else {
            self.rec.conv1d(x, &w, &w, &y, p);
        }
        y
    }

    fn gn(&mut self, name: &str, x: &dmc::gpu::GBuf, s: &NormShape) -> dmc::gpu::GBuf {
        let y = self.buf(s.rows * s.ldy);
        let p = GroupNormParams::new(
            s,
            self.o(&format!("{name}.weight")),
            self.o(&format!("{name}.bias")),
            false,
        );
        let w = self.w.clone();
        self.rec.group_norm(x, &w, &w, &y, p);
        y
    }

    fn mish(&mut self, x: &dmc::gpu::GBuf, n: usize) -> dmc::gpu::GBuf {
        let y = self.buf(n);
        self.rec.mish(x, 0, &y, 0, n);
        y
    }

    /// `y[r ldy + y_off + i] += x[r ldx + x_off + i]`, `i < n`: a row copy into or out of a
    /// concatenation (the per-channel add with one number per "channel").
    #[allow(clippy::too_many_arguments)]
    fn add_rows(
        &mut self,
        x: &dmc::gpu::GBuf,
        x_off: usize,
        ldx: usize,
        y: &dmc::gpu::GBuf,
        y_off: usize,
        ldy: usize,
        n: usize,
    ) {
        self.rec.add_channels(x, x_off, ldx, y, y_off, ldy, self.rows, n, 1);
    }

    fn zeros(&mut self, n: usize) -> dmc::gpu::GBuf {
        let y = self.buf(n);
        let other = self.tables.clone();
        self.rec.fill(&other, &y, 0, n, 0.0);
        y
    }

    fn res(
        &mut self,
        prefix: &str,
        x: dmc::gpu::GBuf,
        cin: usize,
        cout: usize,
        len: usize,
    ) -> (dmc::gpu::GBuf, GpuRes) {
        let rows = self.rows;
        let n = rows * cout * len;
        let ns = NormShape::new(rows, cout, len, 8);
        let c1 = self.conv(
            &format!("{prefix}.conv_in.conv1d"),
            &x,
            &ConvShape::conv(rows, cin, cout, len, 5, 1, 2),
        );
        let g1 = self.gn(&format!("{prefix}.conv_in.group_norm"), &c1, &ns);
        let a = self.mish(&g1, n);
        let t = self.tables.clone();
        self.rec.add_channels(&t, self.table_off[prefix], cout, &a, 0, cout * len, rows, cout, len);
        let c2 = self.conv(
            &format!("{prefix}.conv_out.conv1d"),
            &a,
            &ConvShape::conv(rows, cout, cout, len, 5, 1, 2),
        );
        let g2 = self.gn(&format!("{prefix}.conv_out.group_norm"), &c2, &ns);
        let out = self.mish(&g2, n);
        if cin != cout {
            let s = ConvShape::conv(rows, cin, cout, len, 1, 1, 0);
            let name = format!("{prefix}.residual_conv");
            let p = ConvParams::new(&s, self.o(&format!("{name}.weight")), self.o(&format!("{name}.bias")));
            let w = self.w.clone();
            self.rec.conv1d(&x, &w, &w, &out, p.with_bias().accumulating());
        } else {
            self.rec.add_scaled(&x, 0, &out, 0, n, 1.0);
        }
        (out, GpuRes { prefix: prefix.to_string(), c1, g1, c2, g2, cin, cout, len })
    }

    fn res_bwd(&mut self, t: &GpuRes, dout: &dmc::gpu::GBuf) -> dmc::gpu::GBuf {
        let (rows, cin, cout, len) = (self.rows, t.cin, t.cout, t.len);
        let n = rows * cout * len;
        let ns = NormShape::new(rows, cout, len, 8);
        let w = self.w.clone();
        let pre = &t.prefix;
        let d = self.buf(n);
        self.rec.mish_bwd(&t.g2, 0, dout, 0, &d, 0, n, false);
        let dc2 = self.buf(n);
        let p = GnBwdParams::new(&ns, self.o(&format!("{pre}.conv_out.group_norm.weight")), false);
        self.rec.group_norm_bwd(&t.c2, &w, &d, &dc2, p);
        let da = self.buf(n);
        let s2 = ConvShape::conv(rows, cout, cout, len, 5, 1, 2);
        self.rec.conv1d_bwd(
            &w,
            &dc2,
            &da,
            ConvParams::new(&s2, self.o(&format!("{pre}.conv_out.conv1d.weight")), 0),
        );
        let d1 = self.buf(n);
        self.rec.mish_bwd(&t.g1, 0, &da, 0, &d1, 0, n, false);
        let dc1 = self.buf(n);
        let p = GnBwdParams::new(&ns, self.o(&format!("{pre}.conv_in.group_norm.weight")), false);
        self.rec.group_norm_bwd(&t.c1, &w, &d1, &dc1, p);
        let dx = self.buf(rows * cin * len);
        let s1 = ConvShape::conv(rows, cin, cout, len, 5, 1, 2);
        self.rec.conv1d_bwd(
            &w,
            &dc1,
            &dx,
            ConvParams::new(&s1, self.o(&format!("{pre}.conv_in.conv1d.weight")), 0),
        );
        if cin != cout {
            let s = ConvShape::conv(rows, cin, cout, len, 1, 1, 0);
            let p = ConvParams::new(&s, self.o(&format!("{pre}.residual_conv.weight")), 0).accumulating();
            self.rec.conv1d_bwd(&w, dout, &dx, p);
        } else {
            self.rec.add_scaled(dout, 0, &dx, 0, n, 1.0);
        }
        dx
    }

    /// The output `[rows, H, C]` and the gradient of `sum(out * cot)` by the time-major sample,
    /// both time-major as dmc's rows are.
    fn run(mut self, sample_tm: &[f32], cot_tm: &[f32]) -> (Vec<f32>, Vec<f32>) {
        let ch: Vec<usize> = self.fx.json["config"]["block_out_channels"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_u64().unwrap() as usize)
            .collect();
        let (c_in, horizon, rows, n) =
            (self.fx.cfg("in_channels"), self.fx.cfg("sample_size"), self.rows, ch.len());
        let groups_out = self.fx.cfg("norm_num_groups");
        let xt = self.ctx.upload_f32(sample_tm).unwrap();
        let mut h = self.buf(rows * c_in * horizon);
        self.rec.transpose(&xt, 0, &h, 0, rows, horizon, c_in);
        let (mut c, mut len) = (c_in, horizon);
        let (mut down, mut skips, mut lens) = (Vec::new(), Vec::new(), Vec::new());
        for (i, &ci) in ch.iter().enumerate() {
            let (a, t0) = self.res(&format!("down_blocks.{i}.resnets.0"), h, c, ci, len);
            let (b, t1) = self.res(&format!("down_blocks.{i}.resnets.1"), a, ci, ci, len);
            down.push((t0, t1));
            skips.push(b.clone());
            lens.push(len);
            (h, c) = (b, ci);
            if i + 1 < n {
                let s = ConvShape::conv(rows, ci, ci, len, 3, 2, 1);
                h = self.conv(&format!("down_blocks.{i}.downsample.conv"), &h, &s);
                len = s.lout();
            }
        }
        let mut mid = Vec::new();
        for j in 0..2 {
            let (a, t) = self.res(&format!("mid_block.resnets.{j}"), h, c, c, len);
            h = a;
            mid.push(t);
        }
        let mut up = Vec::new();
        for j in 0..n - 1 {
            let out = ch[n - 2 - j];
            let cat = self.zeros(rows * 2 * c * len);
            self.add_rows(&h, 0, c * len, &cat, 0, 2 * c * len, c * len);
            self.add_rows(&skips[n - 1 - j], 0, c * len, &cat, c * len, 2 * c * len, c * len);
            let (a, t0) = self.res(&format!("up_blocks.{j}.resnets.0"), cat, 2 * c, out, len);
            let (b, t1) = self.res(&format!("up_blocks.{j}.resnets.1"), a, out, out, len);
            up.push((t0, t1, c));
            let s = ConvShape::transposed(rows, out, out, len, 4, 2, 1);
            h = self.conv(&format!("up_blocks.{j}.upsample.conv"), &b, &s);
            (len, c) = (s.lout(), out);
        }
        let c0 = ch[0];
        let o1 = self.conv("out_block.final_conv1d_1", &h, &ConvShape::conv(rows, c0, c0, len, 5, 1, 2));
        let gn = self.gn("out_block.final_conv1d_gn", &o1, &NormShape::new(rows, c0, len, groups_out));
        let m = self.mish(&gn, rows * c0 * len);
        let s_out = ConvShape::conv(rows, c0, c_in, len, 1, 1, 0);
        let y = self.conv("out_block.final_conv1d_2", &m, &s_out);
        let yt = self.buf(rows * c_in * len);
        self.rec.transpose(&y, 0, &yt, 0, rows, c_in, len);

        // the input gradient, from the time-major cotangent
        let w = self.w.clone();
        let dyt = self.ctx.upload_f32(cot_tm).unwrap();
        let dy = self.buf(rows * c_in * len);
        self.rec.transpose(&dyt, 0, &dy, 0, rows, len, c_in);
        let dm = self.buf(rows * c0 * len);
        self.rec.conv1d_bwd(
            &w,
            &dy,
            &dm,
            ConvParams::new(&s_out, self.o("out_block.final_conv1d_2.weight"), 0),
        );
        let dg = self.buf(rows * c0 * len);
        self.rec.mish_bwd(&gn, 0, &dm, 0, &dg, 0, rows * c0 * len, false);
        let do1 = self.buf(rows * c0 * len);
        let ns = NormShape::new(rows, c0, len, groups_out);
        self.rec.group_norm_bwd(
            &o1,
            &w,
            &dg,
            &do1,
            GnBwdParams::new(&ns, self.o("out_block.final_conv1d_gn.weight"), false),
        );
        let mut dh = self.buf(rows * c0 * len);
        let s = ConvShape::conv(rows, c0, c0, len, 5, 1, 2);
        self.rec.conv1d_bwd(&w, &do1, &dh, ConvParams::new(&s, self.o("out_block.final_conv1d_1.weight"), 0));
        let mut dskips: Vec<Option<dmc::gpu::GBuf>> = (0..n).map(|_| None).collect();
        for j in (0..n - 1).rev() {
            let (t0, t1, c) = &up[j];
            let (out, l) = (t1.cout, t1.len);
            let s = ConvShape::transposed(rows, out, out, l, 4, 2, 1);
            let db = self.buf(rows * out * l);
            let p = ConvParams::new(&s, self.o(&format!("up_blocks.{j}.upsample.conv.weight")), 0);
            self.rec.conv_transpose1d_bwd(&w, &dh, &db, p);
            let d = self.res_bwd(t1, &db);
            let dcat = self.res_bwd(t0, &d);
            let da = self.zeros(rows * c * l);
            self.add_rows(&dcat, 0, 2 * c * l, &da, 0, c * l, c * l);
            let ds = self.zeros(rows * c * l);
            self.add_rows(&dcat, c * l, 2 * c * l, &ds, 0, c * l, c * l);
            dskips[n - 1 - j] = Some(ds);
            dh = da;
        }
        for t in mid.iter().rev() {
            dh = self.res_bwd(t, &dh);
        }
        for i in (0..n).rev() {
            let (ci, l) = (ch[i], lens[i]);
            if i + 1 < n {
                let s = ConvShape::conv(rows, ci, ci, l, 3, 2, 1);
                let d = self.buf(rows * ci * l);
                let p = ConvParams::new(&s, self.o(&format!("down_blocks.{i}.downsample.conv.weight")), 0);
                self.rec.conv1d_bwd(&w, &dh, &d, p);
                dh = d;
            }
            if let Some(ds) = &dskips[i] {
                self.rec.add_scaled(ds, 0, &dh, 0, rows * ci * l, 1.0);
            }
            let (t0, t1) = &down[i];
            dh = self.res_bwd(t1, &dh);
            dh = self.res_bwd(t0, &dh);
        }
        let dxt = self.buf(rows * c_in * horizon);
        self.rec.transpose(&dh, 0, &dxt, 0, rows, c_in, horizon);
        run(self.ctx, &mut self.rec);
        (
            self.ctx.read_f32(&yt, rows * c_in * horizon).unwrap(),
            self.ctx.read_f32(&dxt, rows * c_in * horizon).unwrap(),
        )
    }
}

/// The unet1d recorded from the GPU ops alone (time-major rows in and out through the
/// transpose, skips joined by row copies into the concatenation) against diffusers' own output
/// and input gradient.
fn unet1d_composed_on_the_device_matches_diffusers(e: &Engine) {
    let fx = UnetFixture::load();
    let (c, h) = (fx.cfg("in_channels"), fx.cfg("sample_size"));
    let sample = fx.numbers("sample");
    let rows = sample.len() / (c * h);
    let f32s = |v: Vec<f64>| v.into_iter().map(|x| x as f32).collect::<Vec<f32>>();
    let sample_tm = f32s(transposed(&sample, rows, c, h));
    let cot_tm = f32s(transposed(&fx.numbers("cotangent"), rows, c, h));
    let (y, dx) = GpuUnet::new(e.ctx(), &fx, rows).run(&sample_tm, &cot_tm);
    let want_y = transposed(&fx.numbers("output"), rows, c, h);
    let want_dx = transposed(&fx.numbers("grad_sample"), rows, c, h);
    let (ey, edx) = (rel_err(&y, &want_y), rel_err(&dx, &want_dx));
    eprintln!("unet1d on the device: output rel err {ey:.2e}, input gradient rel err {edx:.2e}");
    assert!(ey <= tol::GPU_F32, "unet1d output: rel err {ey}");
    assert!(edx <= tol::GPU_F32, "unet1d input gradient: rel err {edx}");
}
engines!(unet1d_composed_on_the_device_matches_diffusers: gpu_f32);
