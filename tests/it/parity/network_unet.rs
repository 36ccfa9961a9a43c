//! The unet1d (docs/formats.md, "unet1d") on every engine against the engine one step more
//! exact (the GPU engine against `nn::Denoiser<f32>`, the CPU engine's network against itself in
//! f64): diffusers' own `UNet1DModel` file (`tests/fixtures/unet1d_reference.*`) against
//! diffusers' numbers; one network evaluation and its vector-Jacobian product, plain and with the optional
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
    dmc::nn::kernels::transpose(rows, a, b, v, &mut out);
    out
}

/// diffusers' own `UNet1DModel` file run as a dmc network on the engine (every row at its own
/// step, one call each, as sampling and guidance call it): its output and input gradient
/// against diffusers'.
fn diffusers_fixture(e: &Engine) {
    let fx = UnetFixture::load();
    let (c, h) = (fx.cfg("in_channels"), fx.cfg("sample_size"));
    let levels: Vec<usize> = fx.json["config"]["block_out_channels"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_u64().unwrap() as usize)
        .collect();
    let arch = ArchConfig::Unet1d(Unet1dConfig {
        dim: c * h,
        horizon: h,
        channels: c,
        block_out_channels: levels,
        layers_per_block: fx.cfg("layers_per_block"),
        norm_num_groups: fx.cfg("norm_num_groups"),
        cond_dim: None,
        labels: None,
    });
    let w: dmc::tensor::Weights = fx
        .weights
        .iter()
        .map(|(n, (s, d))| (n.clone(), dmc::tensor::Tensor::new(s.clone(), d.clone())))
        .collect();
    let sample = fx.numbers("sample");
    let rows = sample.len() / (c * h);
    let f32s = |v: Vec<f64>| v.into_iter().map(|x| x as f32).collect::<Vec<f32>>();
    let x = f32s(transposed(&sample, rows, c, h));
    let cot = f32s(transposed(&fx.numbers("cotangent"), rows, c, h));
    let ts: Vec<usize> = fx.numbers("timesteps").iter().map(|&k| k as usize + 1).collect();
    let cpu = Denoiser::<f32>::new(&arch, &w).unwrap();
    let mut gpu =
        e.is_gpu().then(|| GpuBackend::new(e.ctx().clone(), &arch, &w, dmc::gpu::Precision::F32).unwrap());
    let (d, modes) = (c * h, [0u32]);
    let (mut y, mut dx) = (Vec::new(), Vec::new());
    for (r, &t) in ts.iter().enumerate() {
        let (xr, gr) = (&x[r * d..(r + 1) * d], &cot[r * d..(r + 1) * d]);
        let ch = Chunk { first_index: 0, modes: &modes, labels: None, cond: None, context: None };
        match gpu.as_mut() {
            Some(b) => {
                let (yr, dr) = b.vjp(xr, t, &ch, gr).unwrap();
                y.extend(yr);
                dx.extend(dr);
            }
            None => {
                y.extend(cpu_eval(&cpu, xr, t, &ch, None).iter().map(|&v| v as f32));
                dx.extend(cpu_eval(&cpu, xr, t, &ch, Some(gr)).iter().map(|&v| v as f32));
            }
        }
    }
    let want_y = transposed(&fx.numbers("output"), rows, c, h);
    let want_dx = transposed(&fx.numbers("grad_sample"), rows, c, h);
    let (ey, edx) = (rel_err(&y, &want_y), rel_err(&dx, &want_dx));
    eprintln!("unet1d against diffusers: output rel err {ey:.2e}, input gradient rel err {edx:.2e}");
    assert!(ey <= tol::GPU_F32, "unet1d output: rel err {ey}");
    assert!(edx <= tol::GPU_F32, "unet1d input gradient: rel err {edx}");
}
engines!(diffusers_fixture: cpu, gpu_f32);

fn unet_forward_and_vjp(e: &Engine) {
    let mut r = Rand::new(fresh_seed("unet1d network"));
    // GroupNorms of at least 16 numbers: a group of a few numbers makes the network amplify f32
    // rounding past the tolerance whatever the engine (a 4-number group: 7e-4 between CPU and GPU)
    for arch in [
        unet(&[8, 16, 16], 32, None, None),
        unet(&[16, 16], 16, Some(4), Some(3)),
        unet(&[8], 16, None, Some(2)),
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
