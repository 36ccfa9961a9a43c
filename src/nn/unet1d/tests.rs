//! The unet1d through the library: diffusers' own `UNet1DModel` file
//! (`tests/fixtures/unet1d_reference.*`) loaded as a dmc network, its output and input gradient
//! against diffusers' (sampling and guidance's VJP at one step per call, training's forward and
//! backward at one step per row), the file's exact tensor set, and every weight gradient of the
//! optional condition and labels against finite differences.

use crate::nn::backward::fd::{central, pick, rel, wsum, FD_REL_TOL};
use crate::nn::call::Extra;
use crate::nn::config::ArchConfig;
use crate::nn::denoiser::Denoiser;
use crate::nn::grad::Grads;
use crate::nn::kernels::unet_reference::{numbers, Fixture};
use crate::nn::reference::{randn, random_weights};
use crate::nn::tape::{Tape, TrainExtra};
use crate::nn::Scalar;
use crate::tensor::{Tensor, Weights};
use crate::testing::assert_close;

use super::config::Unet1dConfig;

/// The fixture's network as a dmc architecture, and its tensors.
fn fixture_model(fx: &Fixture) -> (ArchConfig, Weights) {
    let (channels, horizon) = (fx.usize("in_channels"), fx.usize("sample_size"));
    let c = fx.cfg["block_out_channels"].as_array().unwrap().iter().map(|v| v.as_u64().unwrap() as usize);
    let cfg = Unet1dConfig {
        dim: channels * horizon,
        horizon,
        channels,
        block_out_channels: c.collect(),
        layers_per_block: fx.usize("layers_per_block"),
        norm_num_groups: fx.usize("norm_num_groups"),
        cond_dim: None,
        labels: None,
    };
    let w = fx.weights.iter().map(|(n, (s, d))| (n.clone(), Tensor::new(s.clone(), d.clone()))).collect();
    (ArchConfig::Unet1d(cfg), w)
}

/// diffusers' `[rows, C, H]` as dmc's time-major `[rows, H C]`.
fn time_major(v: &[f64], c: usize, h: usize) -> Vec<f64> {
    let rows = v.len() / (c * h);
    let mut out = vec![0.0; v.len()];
    for r in 0..rows {
        for ci in 0..c {
            for hi in 0..h {
                out[r * c * h + hi * c + ci] = v[r * c * h + ci * h + hi];
            }
        }
    }
    out
}

fn check<F: Scalar>(tol: f64) {
    let fx = Fixture::load();
    let (arch, w) = fixture_model(&fx);
    let ArchConfig::Unet1d(cfg) = &arch else { unreachable!() };
    let (c, h, d) = (cfg.channels, cfg.horizon, cfg.dim);
    let net = Denoiser::<F>::new(&arch, &w).unwrap();
    let to = |v: &[f64]| v.iter().map(|&x| F::from_f64(x)).collect::<Vec<F>>();
    let back = |v: &[F]| v.iter().map(|&x| x.to_f64()).collect::<Vec<f64>>();
    let x = time_major(&numbers(&fx.json["sample"]), c, h);
    let want = time_major(&numbers(&fx.json["output"]), c, h);
    let cot = time_major(&numbers(&fx.json["cotangent"]), c, h);
    let want_dx = time_major(&numbers(&fx.json["grad_sample"]), c, h);
    // diffusers' 0-based timestep k is dmc's step t = k + 1
    let ts: Vec<usize> = numbers(&fx.json["timesteps"]).iter().map(|&k| k as usize + 1).collect();
    let rows = ts.len();
    let ty = std::any::type_name::<F>();

    // sampling and guidance: one call per row at its step's table
    let (mut out, mut dx) = (Vec::new(), Vec::new());
    for (r, &t) in ts.iter().enumerate() {
        let xr = to(&x[r * d..(r + 1) * d]);
        out.extend(back(&net.forward_batch(&xr, 1, t, &Extra::default())));
        let table = net.step_table(t);
        dx.extend(back(&net.vjp(&xr, 1, &table, &Extra::default(), &to(&cot[r * d..(r + 1) * d]))));
    }
    let e = assert_close(&out, &want, tol, &format!("unet1d output ({ty})"));
    let eg = assert_close(&dx, &want_dx, tol, &format!("unet1d input gradient ({ty})"));
    eprintln!("{ty}: output rel err {e:.2e}, VJP rel err {eg:.2e}");

    // training: every row at its own step in one pass
    let mut tape = Tape::new();
    let mut out = vec![F::zero(); rows * d];
    net.forward_train(&to(&x), rows, &ts, &TrainExtra::default(), &mut tape, &mut out);
    assert_close(&back(&out), &want, tol, &format!("unet1d training forward ({ty})"));
    let mut g = Grads::new(&net);
    let mut dx = vec![F::zero(); rows * d];
    net.backward(&mut tape, &to(&cot), &mut g, Some(&mut dx));
    assert_close(&back(&dx), &want_dx, tol, &format!("unet1d training input gradient ({ty})"));
}

#[test]
fn diffusers_unet1d_file_runs_as_a_dmc_network() {
    check::<f64>(1e-4);
    check::<f32>(1e-4);
}

#[test]
fn the_file_is_exactly_the_table() {
    let fx = Fixture::load();
    let (arch, w) = fixture_model(&fx);
    let mut names: Vec<&String> = w.keys().collect();
    let mut expected: Vec<String> = arch.expected_tensors().into_iter().map(|(n, _)| n).collect();
    names.sort();
    expected.sort();
    assert_eq!(names.into_iter().cloned().collect::<Vec<_>>(), expected);
    // the walk of the parameters names them in the table's order, and writes the file back
    let net = Denoiser::<f32>::new(&arch, &w).unwrap();
    assert_eq!(net.to_weights(), w);
    let mut extra = w.clone();
    extra.insert("down_blocks.2.downsample.conv.weight".into(), Tensor::new(vec![16, 16, 3], vec![0.0; 768]));
    let e = Denoiser::<f32>::new(&arch, &extra).unwrap_err().to_string();
    assert!(e.contains("down_blocks.2.downsample.conv.weight"), "{e}");
    let mut missing = w.clone();
    missing.remove("mid_block.resnets.1.time_emb.bias");
    let e = Denoiser::<f32>::new(&arch, &missing).unwrap_err().to_string();
    assert!(e.contains("mid_block.resnets.1.time_emb.bias") && !e.contains('\n'), "{e}");
}

/// A small unet1d with a condition and labels: two levels, two blocks per block.
fn cond_arch() -> ArchConfig {
    ArchConfig::Unet1d(Unet1dConfig {
        dim: 4 * 3,
        horizon: 4,
        channels: 3,
        block_out_channels: vec![8, 16],
        layers_per_block: 1,
        norm_num_groups: 4,
        cond_dim: Some(2),
        labels: Some(3),
    })
}

fn train_out(net: &Denoiser<f64>, x: &[f64], ts: &[usize], ex: &TrainExtra<f64>) -> Vec<f64> {
    let mut tape = Tape::new();
    let mut out = vec![0.0; ts.len() * net.dim()];
    net.forward_train(x, ts.len(), ts, ex, &mut tape, &mut out);
    out
}

#[test]
fn unet1d_gradients_match_finite_differences() {
    let arch = cond_arch();
    let net = Denoiser::<f64>::new(&arch, &random_weights(&arch, 41)).unwrap();
    let (rows, d) = (3, net.dim());
    let x = randn(41, 1, rows * d);
    let ts = [1, 400, 1000];
    let cond = randn(41, 2, rows * 2);
    let labels = [0u32, 3, 2]; // 3 = null label
    let ex = TrainExtra { cond: Some(&cond), labels: Some(&labels), scenes: None };
    let w = randn(41, 99, rows * d);
    let mut tape = Tape::new();
    let mut out = vec![0.0; rows * d];
    net.forward_train(&x, rows, &ts, &ex, &mut tape, &mut out);
    let mut g = Grads::new(&net);
    let mut dx = vec![0.0; rows * d];
    net.backward(&mut tape, &w, &mut g, Some(&mut dx));

    let mut xv = x.clone();
    let all: Vec<usize> = (0..xv.len()).collect();
    let num = central(&mut xv, &all, |x| wsum(&w, &train_out(&net, x, &ts, &ex)));
    let e = rel(&dx, &num);
    assert!(e < FD_REL_TOL, "d_x: rel err {e}");

    let mut probe = net.clone();
    for (k, (name, gv)) in g.params().into_iter().enumerate() {
        let full = name == "label_emb.weight";
        let idx = pick(gv.len(), if full { usize::MAX } else { 24 }, k as u64);
        let orig = net.params()[k].1.to_vec();
        let mut vals = orig.clone();
        let num = central(&mut vals, &idx, |v| {
            probe.params_mut().swap_remove(k).1.copy_from_slice(v);
            wsum(&w, &train_out(&probe, &x, &ts, &ex))
        });
        probe.params_mut().swap_remove(k).1.copy_from_slice(&orig);
        let got: Vec<f64> = idx.iter().map(|&i| gv[i]).collect();
        let e = rel(&got, &num);
        assert!(e < FD_REL_TOL, "{name}: rel err {e}\n got {got:?}\nwant {num:?}");
    }

    // the frozen VJP at one step equals the training pass's input gradient at that step
    let table = net.step_table(400);
    let e1 = Extra { cond: Some(&cond[2..4]), labels: Some(&labels[1..2]), ctx: None };
    let v = net.vjp(&x[d..2 * d], 1, &table, &e1, &w[d..2 * d]);
    assert_close(&v, &dx[d..2 * d], 1e-10, "VJP at one step");
}

#[test]
fn horizons_and_widths_are_checked() {
    let ArchConfig::Unet1d(mut c) = cond_arch() else { unreachable!() };
    c.block_out_channels = vec![8, 16, 16, 16];
    let e = ArchConfig::Unet1d(c.clone()).validate().unwrap_err().to_string();
    assert!(e.contains("multiple of 2^(levels - 1) = 8"), "{e}");
    c.block_out_channels = vec![8, 12];
    assert!(ArchConfig::Unet1d(c).validate().unwrap_err().to_string().contains("12"));
}
