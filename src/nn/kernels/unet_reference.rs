//! Test-only: the `unet1d` of docs/formats.md composed directly from this module's kernels (a
//! reference composition, not the network), forward and input gradient, against diffusers'
//! `UNet1DModel` itself (`tests/fixtures/unet1d_reference.{json,safetensors}`, written by
//! `scripts/diffusers_unet1d_reference.py`): the fixture's output and the gradient of
//! `sum(out * cotangent)` with respect to the sample, in f64 and in f32.

use std::collections::HashMap;

use safetensors::SafeTensors;
use serde_json::Value;

use super::*;
use crate::nn::Scalar;
use crate::testing::assert_close;

/// GroupNorm groups of every residual block (fixed in diffusers' `ResidualTemporalBlock1D`).
const RESNET_GROUPS: usize = 8;

fn fixture_path(ext: &str) -> String {
    format!("{}/tests/fixtures/unet1d_reference.{ext}", env!("CARGO_MANIFEST_DIR"))
}

/// Every number of a nested JSON list, in order.
fn flat(v: &Value, out: &mut Vec<f64>) {
    match v {
        Value::Array(a) => a.iter().for_each(|x| flat(x, out)),
        x => out.push(x.as_f64().expect("a number")),
    }
}

pub(crate) fn numbers(v: &Value) -> Vec<f64> {
    let mut out = Vec::new();
    flat(v, &mut out);
    out
}

/// The fixture's config and tensors.
pub(crate) struct Fixture {
    pub(crate) cfg: Value,
    pub(crate) weights: HashMap<String, (Vec<usize>, Vec<f32>)>,
    pub(crate) json: Value,
}

impl Fixture {
    pub(crate) fn load() -> Self {
        let json: Value =
            serde_json::from_str(&std::fs::read_to_string(fixture_path("json")).expect("fixture json"))
                .unwrap();
        let bytes = std::fs::read(fixture_path("safetensors")).expect("fixture weights");
        let st = SafeTensors::deserialize(&bytes).unwrap();
        let weights = st
            .tensors()
            .into_iter()
            .map(|(name, t)| {
                assert_eq!(t.dtype(), safetensors::Dtype::F32, "{name}");
                let data =
                    t.data().chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect();
                (name, (t.shape().to_vec(), data))
            })
            .collect();
        Self { cfg: json["config"].clone(), weights, json }
    }

    pub(crate) fn usize(&self, key: &str) -> usize {
        self.cfg[key].as_u64().unwrap_or_else(|| panic!("config {key}")) as usize
    }
}

/// The network's parameters in `F`, by diffusers' names, each used exactly once.
struct Net<F> {
    w: HashMap<String, (Vec<usize>, Vec<F>)>,
    used: std::cell::RefCell<Vec<String>>,
    channels: Vec<usize>,
    out_groups: usize,
}

/// A residual block's saved activations (each conv output and GroupNorm output).
struct ResTape<F> {
    c1: Vec<F>,
    g1: Vec<F>,
    c2: Vec<F>,
    g2: Vec<F>,
    cin: usize,
    cout: usize,
    len: usize,
    prefix: String,
}

/// Everything the input gradient needs.
struct Tape<F> {
    rows: usize,
    down: Vec<[ResTape<F>; 2]>,
    /// Length of each down level.
    lens: Vec<usize>,
    mid: Vec<ResTape<F>>,
    /// Per up block: the two residual blocks and the concatenation's first part's channels.
    up: Vec<([ResTape<F>; 2], usize)>,
    out_c1: Vec<F>,
    out_gn: Vec<F>,
}

impl<F: Scalar> Net<F> {
    fn new(fx: &Fixture) -> Self {
        let w = fx
            .weights
            .iter()
            .map(|(k, (s, d))| (k.clone(), (s.clone(), d.iter().map(|&v| F::from_f64(v as f64)).collect())))
            .collect();
        let channels = fx.cfg["block_out_channels"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_u64().unwrap() as usize)
            .collect();
        Self { w, used: Default::default(), channels, out_groups: fx.usize("norm_num_groups") }
    }

    fn p(&self, name: &str, shape: &[usize]) -> &[F] {
        let (s, d) = self.w.get(name).unwrap_or_else(|| panic!("no tensor {name}"));
        assert_eq!(s, shape, "{name}");
        self.used.borrow_mut().push(name.to_string());
        d
    }

    fn has(&self, name: &str) -> bool {
        self.w.contains_key(name)
    }

    /// `y [rows, out] = x W^T + b`.
    fn linear(&self, name: &str, x: &[F], rows: usize, inp: usize, out: usize) -> Vec<F> {
        let w = self.p(&format!("{name}.weight"), &[out, inp]);
        let b = self.p(&format!("{name}.bias"), &[out]);
        let mut y = vec![F::zero(); rows * out];
        for r in 0..rows {
            for o in 0..out {
                let mut acc = b[o];
                for i in 0..inp {
                    acc = acc + w[o * inp + i] * x[r * inp + i];
                }
                y[r * out + o] = acc;
            }
        }
        y
    }

    fn conv(&self, name: &str, x: &[F], s: &ConvShape) -> Vec<F> {
        let w = self.p(&format!("{name}.weight"), &[s.cout, s.cin, s.kernel]);
        let b = self.p(&format!("{name}.bias"), &[s.cout]);
        let mut y = vec![F::nan(); s.rows * s.ldy];
        conv1d(s, x, w, Some(b), &mut y, false);
        y
    }

    fn gn(&self, name: &str, x: &[F], s: &NormShape) -> Vec<F> {
        let g = self.p(&format!("{name}.weight"), &[s.channels]);
        let b = self.p(&format!("{name}.bias"), &[s.channels]);
        let mut y = vec![F::nan(); x.len()];
        group_norm(s, x, g, b, &mut y);
        y
    }

    fn mish(x: &[F]) -> Vec<F> {
        let mut y = vec![F::zero(); x.len()];
        mish_slice(x, &mut y);
        y
    }

    /// `ResidualTemporalBlock1D`: `out = Conv1dBlock(Conv1dBlock(x) + time_emb(mish(temb))) +
    /// residual(x)`, each `Conv1dBlock` a k 5 conv, GroupNorm(8) and Mish.
    fn resnet(
        &self,
        prefix: &str,
        x: Vec<F>,
        temb: &[F],
        cin: usize,
        cout: usize,
        len: usize,
    ) -> (Vec<F>, ResTape<F>) {
        let c0 = self.channels[0];
        let rows = temb.len() / c0;
        let t = self.linear(&format!("{prefix}.time_emb"), &Self::mish(temb), rows, c0, cout);
        let s1 = ConvShape::conv(rows, cin, cout, len, 5, 1, 2);
        let ns = NormShape::new(rows, cout, len, RESNET_GROUPS);
        let c1 = self.conv(&format!("{prefix}.conv_in.conv1d"), &x, &s1);
        let g1 = self.gn(&format!("{prefix}.conv_in.group_norm"), &c1, &ns);
        let mut a = Self::mish(&g1);
        add_channels(rows, cout, len, &t, cout, &mut a, cout * len);
        let s2 = ConvShape::conv(rows, cout, cout, len, 5, 1, 2);
        let c2 = self.conv(&format!("{prefix}.conv_out.conv1d"), &a, &s2);
        let g2 = self.gn(&format!("{prefix}.conv_out.group_norm"), &c2, &ns);
        let mut out = Self::mish(&g2);
        if cin != cout {
            let name = format!("{prefix}.residual_conv");
            let w = self.p(&format!("{name}.weight"), &[cout, cin, 1]);
            let b = self.p(&format!("{name}.bias"), &[cout]);
            conv1d(&ConvShape::conv(rows, cin, cout, len, 1, 1, 0), &x, w, Some(b), &mut out, true);
        } else {
            assert!(
                !self.has(&format!("{prefix}.residual_conv.weight")),
                "{prefix}: a residual conv at equal widths"
            );
            out.iter_mut().zip(&x).for_each(|(o, &v)| *o = *o + v);
        }
        (out, ResTape { c1, g1, c2, g2, cin, cout, len, prefix: prefix.to_string() })
    }

    /// The residual block's input gradient.
    fn resnet_bwd(&self, t: &ResTape<F>, dout: &[F], rows: usize) -> Vec<F> {
        let (cin, cout, len, pre) = (t.cin, t.cout, t.len, &t.prefix);
        let ns = NormShape::new(rows, cout, len, RESNET_GROUPS);
        let w = |n: &str, shape: &[usize]| self.p(&format!("{pre}.{n}"), shape);
        let mut d = vec![F::zero(); rows * cout * len];
        mish_backward(&t.g2, dout, &mut d, false);
        let mut dc2 = vec![F::zero(); d.len()];
        group_norm_backward_input(&ns, &t.c2, w("conv_out.group_norm.weight", &[cout]), &d, &mut dc2, false);
        let mut da = vec![F::zero(); d.len()];
        let s2 = ConvShape::conv(rows, cout, cout, len, 5, 1, 2);
        conv1d_backward_input(&s2, w("conv_out.conv1d.weight", &[cout, cout, 5]), &dc2, &mut da, false);
        mish_backward(&t.g1, &da, &mut d, false);
        group_norm_backward_input(&ns, &t.c1, w("conv_in.group_norm.weight", &[cout]), &d, &mut dc2, false);
        let mut dx = vec![F::zero(); rows * cin * len];
        let s1 = ConvShape::conv(rows, cin, cout, len, 5, 1, 2);
        conv1d_backward_input(&s1, w("conv_in.conv1d.weight", &[cout, cin, 5]), &dc2, &mut dx, false);
        if cin != cout {
            let s = ConvShape::conv(rows, cin, cout, len, 1, 1, 0);
            conv1d_backward_input(&s, w("residual_conv.weight", &[cout, cin, 1]), dout, &mut dx, true);
        } else {
            dx.iter_mut().zip(dout).for_each(|(a, &g)| *a = *a + g);
        }
        dx
    }

    /// `[rows, ca, L] ++ [rows, cb, L]` along channels.
    fn cat(a: &[F], b: &[F], rows: usize, ca: usize, cb: usize, len: usize) -> Vec<F> {
        let mut y = Vec::with_capacity(a.len() + b.len());
        for r in 0..rows {
            y.extend_from_slice(&a[r * ca * len..(r + 1) * ca * len]);
            y.extend_from_slice(&b[r * cb * len..(r + 1) * cb * len]);
        }
        y
    }

    /// The whole forward from the time path's input `emb [rows, c0]` (diffusers' `time_proj`).
    fn forward(&self, sample: &[F], emb: &[F], rows: usize, cin: usize, horizon: usize) -> (Vec<F>, Tape<F>) {
        let ch = self.channels.clone();
        let (n, c0) = (ch.len(), ch[0]);
        let mut h1 = self.linear("time_mlp.linear_1", emb, rows, c0, 4 * c0);
        h1 = Self::mish(&h1);
        let temb = self.linear("time_mlp.linear_2", &h1, rows, 4 * c0, c0);

        let (mut h, mut len, mut c) = (sample.to_vec(), horizon, cin);
        let mut tape = Tape {
            rows,
            down: vec![],
            lens: vec![],
            mid: vec![],
            up: vec![],
            out_c1: vec![],
            out_gn: vec![],
        };
        let mut skips = Vec::new();
        for (i, &ci) in ch.iter().enumerate() {
            let (a, t0) = self.resnet(&format!("down_blocks.{i}.resnets.0"), h, &temb, c, ci, len);
            let (b, t1) = self.resnet(&format!("down_blocks.{i}.resnets.1"), a, &temb, ci, ci, len);
            tape.down.push([t0, t1]);
            tape.lens.push(len);
            skips.push(b.clone());
            (h, c) = (b, ci);
            if i + 1 < n {
                let s = ConvShape::conv(rows, ci, ci, len, 3, 2, 1);
                h = self.conv(&format!("down_blocks.{i}.downsample.conv"), &h, &s);
                len = s.lout();
            } else {
                assert!(!self.has(&format!("down_blocks.{i}.downsample.conv.weight")));
            }
        }
        for j in 0..2 {
            let (a, t) = self.resnet(&format!("mid_block.resnets.{j}"), h, &temb, c, c, len);
            h = a;
            tape.mid.push(t);
        }
        for j in 0..n - 1 {
            let skip = &skips[n - 1 - j];
            let out = ch[n - 2 - j];
            let cat = Self::cat(&h, skip, rows, c, c, len);
            let (a, t0) = self.resnet(&format!("up_blocks.{j}.resnets.0"), cat, &temb, 2 * c, out, len);
            let (b, t1) = self.resnet(&format!("up_blocks.{j}.resnets.1"), a, &temb, out, out, len);
            tape.up.push(([t0, t1], c));
            let s = ConvShape::transposed(rows, out, out, len, 4, 2, 1);
            let w = self.p(&format!("up_blocks.{j}.upsample.conv.weight"), &[out, out, 4]);
            let bias = self.p(&format!("up_blocks.{j}.upsample.conv.bias"), &[out]);
            h = vec![F::nan(); rows * s.ldy];
            conv_transpose1d(&s, &b, w, Some(bias), &mut h, false);
            (len, c) = (s.lout(), out);
        }
        assert_eq!((len, c), (horizon, c0));
        let s = ConvShape::conv(rows, c0, c0, len, 5, 1, 2);
        tape.out_c1 = self.conv("out_block.final_conv1d_1", &h, &s);
        tape.out_gn = self.gn(
            "out_block.final_conv1d_gn",
            &tape.out_c1,
            &NormShape::new(rows, c0, len, self.out_groups),
        );
        let m = Self::mish(&tape.out_gn);
        let cout = self.w["out_block.final_conv1d_2.bias"].0[0];
        let y = self.conv("out_block.final_conv1d_2", &m, &ConvShape::conv(rows, c0, cout, len, 1, 1, 0));
        (y, tape)
    }

    /// The gradient of `sum(out * dy)` with respect to the sample.
    fn input_grad(&self, tape: &Tape<F>, dy: &[F], horizon: usize) -> Vec<F> {
        let (rows, ch) = (tape.rows, &self.channels);
        let (n, c0, len) = (ch.len(), ch[0], horizon);
        let cout = dy.len() / (rows * len);
        let mut dm = vec![F::zero(); rows * c0 * len];
        let s = ConvShape::conv(rows, c0, cout, len, 1, 1, 0);
        conv1d_backward_input(
            &s,
            self.p("out_block.final_conv1d_2.weight", &[cout, c0, 1]),
            dy,
            &mut dm,
            false,
        );
        let mut dg = vec![F::zero(); dm.len()];
        mish_backward(&tape.out_gn, &dm, &mut dg, false);
        let ns = NormShape::new(rows, c0, len, self.out_groups);
        group_norm_backward_input(
            &ns,
            &tape.out_c1,
            self.p("out_block.final_conv1d_gn.weight", &[c0]),
            &dg,
            &mut dm,
            false,
        );
        let mut dh = vec![F::zero(); dm.len()];
        let s = ConvShape::conv(rows, c0, c0, len, 5, 1, 2);
        conv1d_backward_input(
            &s,
            self.p("out_block.final_conv1d_1.weight", &[c0, c0, 5]),
            &dm,
            &mut dh,
            false,
        );

        let mut dskips: Vec<Option<Vec<F>>> = (0..n).map(|_| None).collect();
        for j in (0..n - 1).rev() {
            let (res, c) = &tape.up[j];
            let (out, l) = (res[1].cout, res[1].len);
            let s = ConvShape::transposed(rows, out, out, l, 4, 2, 1);
            let mut db = vec![F::zero(); rows * out * l];
            conv_transpose1d_backward_input(
                &s,
                self.p(&format!("up_blocks.{j}.upsample.conv.weight"), &[out, out, 4]),
                &dh,
                &mut db,
                false,
            );
            let d = self.resnet_bwd(&res[1], &db, rows);
            let dcat = self.resnet_bwd(&res[0], &d, rows);
            let (mut da, mut ds) = (Vec::new(), Vec::new());
            for r in 0..rows {
                let row = &dcat[r * 2 * c * l..(r + 1) * 2 * c * l];
                da.extend_from_slice(&row[..c * l]);
                ds.extend_from_slice(&row[c * l..]);
            }
            dskips[n - 1 - j] = Some(ds);
            dh = da;
        }
        for t in tape.mid.iter().rev() {
            dh = self.resnet_bwd(t, &dh, rows);
        }
        for i in (0..n).rev() {
            let (ci, l) = (ch[i], tape.lens[i]);
            if i + 1 < n {
                let s = ConvShape::conv(rows, ci, ci, l, 3, 2, 1);
                let mut d = vec![F::zero(); rows * ci * l];
                conv1d_backward_input(
                    &s,
                    self.p(&format!("down_blocks.{i}.downsample.conv.weight"), &[ci, ci, 3]),
                    &dh,
                    &mut d,
                    false,
                );
                dh = d;
            }
            if let Some(ds) = &dskips[i] {
                dh.iter_mut().zip(ds).for_each(|(a, &b)| *a = *a + b);
            }
            dh = self.resnet_bwd(&tape.down[i][1], &dh, rows);
            dh = self.resnet_bwd(&tape.down[i][0], &dh, rows);
        }
        dh
    }
}

fn check<F: Scalar>(fx: &Fixture, tol: f64) {
    let net = Net::<F>::new(fx);
    let (cin, horizon) = (fx.usize("in_channels"), fx.usize("sample_size"));
    let to = |v: &[f64]| v.iter().map(|&x| F::from_f64(x)).collect::<Vec<F>>();
    let sample = numbers(&fx.json["sample"]);
    let rows = sample.len() / (cin * horizon);
    let emb = numbers(&fx.json["time_proj"]);
    let (y, tape) = net.forward(&to(&sample), &to(&emb), rows, cin, horizon);
    let want = numbers(&fx.json["output"]);
    let ty = std::any::type_name::<F>();
    let f64s = |v: &[F]| v.iter().map(|&x| Scalar::to_f64(x)).collect::<Vec<f64>>();
    let e = assert_close(&f64s(&y), &want, tol, &format!("unet1d output ({ty})"));
    let dx = net.input_grad(&tape, &to(&numbers(&fx.json["cotangent"])), horizon);
    let eg = assert_close(
        &f64s(&dx),
        &numbers(&fx.json["grad_sample"]),
        tol,
        &format!("unet1d input gradient ({ty})"),
    );
    eprintln!("{ty}: output rel err {e:.2e}, input gradient rel err {eg:.2e}");
    // every tensor of the file is read, none twice in the forward
    let used = net.used.borrow();
    let mut names: Vec<&String> = fx.weights.keys().collect();
    names.sort();
    for name in names {
        assert!(used.iter().any(|u| u == name), "{name} is never used");
    }
}

#[test]
fn composed_kernels_match_diffusers_unet1d() {
    let fx = Fixture::load();
    assert_eq!(fx.cfg["down_block_types"][0], "DownResnetBlock1D");
    check::<f64>(&fx, 1e-10);
    check::<f32>(&fx, 1e-4);
}

#[test]
fn time_embedding_matches_diffusers() {
    let fx = Fixture::load();
    let e = fx.cfg["block_out_channels"][0].as_u64().unwrap() as usize;
    let want = numbers(&fx.json["time_proj"]);
    let mut got = Vec::new();
    for k in numbers(&fx.json["timesteps"]) {
        let mut row = vec![0.0f64; e];
        unet_time_embedding(k as usize, &mut row);
        got.extend(row);
    }
    assert_eq!(got.len(), want.len());
    // diffusers computes the embedding in f32: its argument k f_j is off by up to k ulp(f32)
    let worst = got.iter().zip(&want).map(|(a, b)| (a - b).abs()).fold(0.0, f64::max);
    assert!(worst < 1e-5, "time embedding off by {worst}");
    // and the network fed dmc's own embedding stays within f32 distance of diffusers' output
    let net = Net::<f64>::new(&fx);
    let (cin, horizon) = (fx.usize("in_channels"), fx.usize("sample_size"));
    let sample = numbers(&fx.json["sample"]);
    let (y, _) = net.forward(&sample, &got, sample.len() / (cin * horizon), cin, horizon);
    assert_close(&y, &numbers(&fx.json["output"]), 1e-5, "unet1d output from dmc's time embedding");
}
