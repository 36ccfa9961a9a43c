//! DPM-Solver++ (docs/method.md, "Sampling"): the per-move coefficients against a hand transcription of
//! its formulas in f64 (first move, multistep moves with unequal h, the final move to t = 0, with a
//! mode's mean and scale), and whole runs against diffusers' `DPMSolverMultistepScheduler`
//! (`tests/fixtures/dpm_solver_reference.json`, written by `scripts/diffusers_dpm_reference.py`):
//! timesteps for every spacing and S, the schedule's alpha/sigma/lambda at them, and the samples
//! after every step of both algorithms.

use dmc::process::{reverse_plan, reverse_step, SamplerKind, StepCoeffs};
use dmc::schedule::{Schedule, ScheduleKind, Spacing};
use serde_json::Value;

fn fixture() -> Value {
    let text = std::fs::read_to_string(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/fixtures/dpm_solver_reference.json"
    ))
    .expect("the diffusers fixture");
    serde_json::from_str(&text).unwrap()
}

fn sched() -> Schedule {
    Schedule::new(ScheduleKind::Linear, 1000).unwrap()
}

fn spacing(name: &str) -> Spacing {
    match name {
        "linspace" => Spacing::Linspace,
        "leading" => Spacing::Leading,
        "trailing" => Spacing::Trailing,
        _ => panic!("spacing {name}"),
    }
}

fn floats(v: &Value) -> Vec<f64> {
    v.as_array().unwrap().iter().map(|x| x.as_f64().unwrap_or(f64::INFINITY)).collect()
}

#[test]
fn solver_timesteps_and_their_tables_equal_diffusers() {
    let f = fixture();
    let s = sched();
    for (name, per_s) in f["timesteps"].as_object().unwrap() {
        for (steps, t) in per_s.as_object().unwrap() {
            let n: usize = steps.parse().unwrap();
            let want: Vec<usize> =
                t["timesteps"].as_array().unwrap().iter().map(|v| v.as_u64().unwrap() as usize + 1).collect();
            let got = s.solver_timesteps(n, spacing(name)).unwrap();
            assert_eq!(got, want, "{name} S {n}: 1-based timesteps");
            // alpha_t, sigma_t and lambda_t at them (diffusers' tables are f32), then the final 0
            let (alpha, sigma, lambda) =
                (floats(&t["alpha_t"]), floats(&t["sigma_t"]), floats(&t["lambda_t"]));
            for (k, &tt) in got.iter().enumerate() {
                let (a, sg) = (s.abar(tt).sqrt(), (1.0 - s.abar(tt)).sqrt());
                assert!((a - alpha[k]).abs() <= 2e-6 * (1.0 + a) + 1e-7, "{name} S {n} alpha at {tt}");
                assert!((sg - sigma[k]).abs() <= 2e-6, "{name} S {n} sigma at {tt}");
                assert!(((a / sg).ln() - lambda[k]).abs() <= 1e-4 * (1.0 + lambda[k].abs()), "{name} S {n}");
            }
            assert_eq!((alpha[n], sigma[n]), (1.0, 0.0), "the final sigma is zero");
        }
    }
    // DDIM's placement differs for linspace and leading (S = 5: diffusers' 0-based values + 1)
    assert_eq!(s.solver_timesteps(5, Spacing::Linspace).unwrap(), [1000, 800, 600, 401, 201]);
    assert_eq!(s.timesteps(5, Spacing::Linspace).unwrap(), [1000, 750, 501, 251, 1]);
    assert_eq!(s.solver_timesteps(5, Spacing::Leading).unwrap(), [831, 665, 499, 333, 167]);
    assert!(s.solver_timesteps(0, Spacing::Trailing).is_err());
    assert!(s.solver_timesteps(1001, Spacing::Trailing).is_err());
}

/// The fixture's closed-form x0 model: `tanh(0.7 x) (1 + t / 1000) + 0.05 (j + 1)`, t 0-based.
fn model(x: &[f64], t0: usize, d: usize) -> Vec<f64> {
    x.iter()
        .enumerate()
        .map(|(i, &v)| (0.7 * v).tanh() * (1.0 + t0 as f64 / 1000.0) + 0.05 * ((i % d) + 1) as f64)
        .collect()
}

#[test]
fn whole_runs_equal_diffusers_dpm_solver_multistep() {
    let f = fixture();
    let s = sched();
    let (rows, d) = (3, 4);
    let mut checked = 0;
    for run in f["runs"].as_array().unwrap() {
        let sde = run["algorithm_type"] == "sde-dpmsolver++";
        let kind = if sde { SamplerKind::DpmPp2mSde } else { SamplerKind::DpmPp2m };
        let n = run["num_inference_steps"].as_u64().unwrap() as usize;
        let sp = spacing(run["timestep_spacing"].as_str().unwrap());
        let ts = s.solver_timesteps(n, sp).unwrap();
        let plan = reverse_plan(&s, kind, &ts, 0.0).unwrap();
        let mut x: Vec<f64> = run["x_T"].as_array().unwrap().iter().flat_map(floats).collect();
        let mut prev = vec![0f64; rows * d];
        for (i, (c, step)) in plan.iter().zip(run["steps"].as_array().unwrap()).enumerate() {
            assert_eq!(step["timestep"].as_u64().unwrap() as usize + 1, c.t);
            let order = step["order"].as_u64().unwrap();
            assert_eq!(order, if c.a_prev != 0.0 { 2 } else { 1 }, "move {i} of {n}: order");
            let dx = model(&x, c.t - 1, d);
            let z: Vec<f64> = if sde && c.noise > 0.0 {
                step["noise"].as_array().unwrap().iter().flat_map(floats).collect()
            } else {
                vec![0.0; rows * d]
            };
            let mut next = vec![0f64; rows * d];
            for r in 0..rows {
                let row = r * d..(r + 1) * d;
                reverse_step(
                    c,
                    &x[row.clone()],
                    &dx[row.clone()],
                    &prev[row.clone()],
                    &[0.0; 4],
                    1.0,
                    &z[row.clone()],
                    &mut next[row],
                );
            }
            let want: Vec<f64> = step["sample_after"].as_array().unwrap().iter().flat_map(floats).collect();
            for j in 0..rows * d {
                // diffusers rounds the sample and its coefficients to f32 in every step
                assert!(
                    (next[j] - want[j]).abs() <= 2e-5 * (1.0 + want[j].abs()),
                    "{kind:?} {sp:?} S {n} move {i}: {} vs {}",
                    next[j],
                    want[j]
                );
            }
            // continue from diffusers' state, so each move is compared on its own
            x = want;
            prev = dx;
            checked += 1;
        }
    }
    assert!(checked > 100, "{checked} moves compared");
}

/// The DPM-Solver++ moves of docs/method.md, "Sampling", written out by hand in y-space for one row of mode
/// (mu, sigma), mapped to x-space.
#[allow(clippy::too_many_arguments)]
fn by_hand(
    s: &Schedule,
    ts: &[usize],
    i: usize,
    sde: bool,
    x: &[f64],
    d_now: &[f64],
    d_prev: &[f64],
    mu: &[f64],
    sigma: f64,
    z: &[f64],
) -> Vec<f64> {
    let a = |t: usize| if t == 0 { 1.0 } else { s.abar(t).sqrt() };
    let sg = |t: usize| if t == 0 { 0.0 } else { (1.0 - s.abar(t)).sqrt() };
    let lam = |t: usize| (a(t) / sg(t)).ln();
    let m = |t: usize| s.shift_fraction(t);
    let (from, to) = (ts[i], ts.get(i + 1).copied().unwrap_or(0));
    let y: Vec<f64> = x.iter().zip(mu).map(|(&v, &u)| (v - m(from) * u) / sigma).collect();
    let dy: Vec<f64> = d_now.iter().map(|v| v / sigma).collect();
    let dpy: Vec<f64> = d_prev.iter().map(|v| v / sigma).collect();
    let out: Vec<f64> = if to == 0 {
        dy.clone()
    } else {
        let h = lam(to) - lam(from);
        let d1: Option<Vec<f64>> = (i > 0).then(|| {
            let r = (lam(from) - lam(ts[i - 1])) / h;
            dy.iter().zip(&dpy).map(|(p, q)| (p - q) / r).collect()
        });
        (0..y.len())
            .map(|j| {
                let d1j = d1.as_ref().map_or(0.0, |v| v[j]);
                if sde {
                    let e = 1.0 - (-2.0 * h).exp();
                    sg(to) / sg(from) * (-h).exp() * y[j]
                        + a(to) * e * dy[j]
                        + 0.5 * a(to) * e * d1j
                        + sg(to) * e.sqrt() * z[j]
                } else {
                    let e = (-h).exp() - 1.0;
                    sg(to) / sg(from) * y[j] - a(to) * e * dy[j] - 0.5 * a(to) * e * d1j
                }
            })
            .collect()
    };
    out.iter().zip(mu).map(|(&v, &u)| sigma * v + m(to) * u).collect()
}

#[test]
fn moves_equal_a_hand_transcription_of_the_spec_in_f64() {
    let s = Schedule::new(ScheduleKind::Cosine, 1000).unwrap();
    let mut g = 0x1234_5678u64;
    let mut rnd = || {
        g = g.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        ((g >> 11) as f64 / (1u64 << 53) as f64) * 2.0 - 1.0
    };
    // unequal h: an irregular subsequence
    let ts = [997usize, 870, 640, 633, 402, 120, 37, 5];
    let d = 6;
    for sde in [false, true] {
        let kind = if sde { SamplerKind::DpmPp2mSde } else { SamplerKind::DpmPp2m };
        let plan = reverse_plan(&s, kind, &ts, 0.0).unwrap();
        assert_eq!(plan.len(), ts.len());
        assert!(plan[0].a_prev == 0.0 && plan.last().unwrap().a_prev == 0.0, "first order at both ends");
        assert!(plan[1..ts.len() - 1].iter().all(|c| c.a_prev != 0.0), "second order in between");
        let last = plan.last().unwrap();
        assert_eq!((last.a_x0, last.a_xt, last.noise), (1.0, 0.0, 0.0), "the move to 0 returns xhat_0");
        for (i, c) in plan.iter().enumerate() {
            let mu: Vec<f64> = (0..d).map(|_| 3.0 * rnd()).collect();
            let sigma = 0.4 + rnd().abs();
            let (x, dn, dp, z): (Vec<f64>, Vec<f64>, Vec<f64>, Vec<f64>) = (
                (0..d).map(|_| 4.0 * rnd()).collect(),
                (0..d).map(|_| 2.0 * rnd()).collect(),
                (0..d).map(|_| 2.0 * rnd()).collect(),
                (0..d).map(|_| rnd()).collect(),
            );
            let want = by_hand(&s, &ts, i, sde, &x, &dn, &dp, &mu, sigma, &z);
            let mut got = vec![0f64; d];
            reverse_step(c, &x, &dn, &dp, &mu, sigma, &z, &mut got);
            for j in 0..d {
                assert!(
                    (got[j] - want[j]).abs() <= 1e-12 * (1.0 + want[j].abs()),
                    "{kind:?} move {i}: {} vs {}",
                    got[j],
                    want[j]
                );
            }
        }
    }
    // the DDPM and DDIM moves have no second order term
    let p = reverse_plan(&s, SamplerKind::Ddim, &ts, 0.3).unwrap();
    assert!(p.iter().chain(&reverse_plan(&s, SamplerKind::Ddpm, &ts, 0.0).unwrap()).all(|c| c.a_prev == 0.0));
    let _ = StepCoeffs::default();
}

/// The y-space identity (docs/method.md, "The coupled forward process") on the engine: a coupled model whose
/// prior is N(0, I) for every mode samples the same bits as the unimodal path, for both solvers and
/// prediction types.
#[test]
fn coupled_with_a_standard_prior_is_the_unimodal_path_bitwise() {
    use dmc::model::random_model;
    use dmc::nn::{ArchConfig, Denoiser, MlpConfig};
    use dmc::process::Prediction;
    use dmc::sampler::{CpuBackend, Method, ModelSpec, Modes, Request};
    let arch = ArchConfig::Mlp(MlpConfig {
        dim: 3,
        hidden: 16,
        blocks: 2,
        ratio: 2,
        time_dim: 8,
        cond_dim: None,
        labels: None,
    });
    for pred in [Prediction::X0, Prediction::V] {
        let mut m = random_model(arch.clone(), 2, 9);
        m.prior.means.iter_mut().for_each(|v| *v = 0.0);
        m.prior.sigmas.iter_mut().for_each(|v| *v = 1.0);
        m.meta.prediction = pred;
        let spec = ModelSpec::from_model(&m).unwrap();
        for sampler in [SamplerKind::DpmPp2m, SamplerKind::DpmPp2mSde] {
            let run = |method: Method| {
                let mut b = CpuBackend::new(Denoiser::<f32>::new(&m.meta.arch, &m.weights).unwrap(), Some(2))
                    .unwrap();
                let mut req = Request::new(Modes::Counts(vec![20, 0]));
                req.method = method;
                req.sampler = sampler;
                req.steps = Some(8);
                req.seed = 5;
                dmc::testing::collect_samples(&spec, &mut b, &req).unwrap()
            };
            let (c, u) = (run(Method::Coupled), run(Method::Unimodal));
            assert!(c.iter().all(|v| v.is_finite()));
            assert!(c == u, "{pred:?} {sampler:?}: coupled with N(0, I) differs from unimodal");
        }
    }
}

/// Whole coupled runs (mode means of norm ~2, sigma 0.7) through dmc's batched sampler against
/// diffusers' DDPM, DDIM and DPM-Solver++ schedulers run in y-space on the same exact denoiser
/// and the same Philox normals (`tests/fixtures/coupled_runs_reference.json`, written by
/// `scripts/diffusers_coupled_reference.py`): every spacing, S in {5, 10, 20}, so `leading`
/// runs start below T and test the chain's first state (docs/method.md).
#[test]
fn coupled_runs_equal_diffusers_at_every_spacing() {
    use dmc::analytic::{AnalyticNet, GaussianModes};
    use dmc::prior::Prior;
    use dmc::sampler::{CpuBackend, ModelSpec, Modes, Request};
    let text = std::fs::read_to_string(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/fixtures/coupled_runs_reference.json"
    ))
    .expect("the diffusers coupled fixture");
    let f: Value = serde_json::from_str(&text).unwrap();
    let rows = |v: &Value| -> Vec<Vec<f64>> { v.as_array().unwrap().iter().map(floats).collect() };
    let schedule = sched();
    let data = GaussianModes {
        means: rows(&f["data_means"]),
        stds: floats(&f["data_stds"]),
        weights: floats(&f["weights"]),
    };
    let prior = Prior {
        means: rows(&f["prior_means"]),
        sigmas: floats(&f["prior_sigmas"]),
        weights: vec![1.0 / 3.0; 3],
    };
    let spec = ModelSpec::new(schedule.clone(), &prior);
    let want_modes: Vec<i64> = f["modes"].as_array().unwrap().iter().map(|v| v.as_i64().unwrap()).collect();
    let mut checked = 0;
    let mut below_t = 0;
    for run in f["runs"].as_array().unwrap() {
        let sampler = match run["sampler"].as_str().unwrap() {
            "ddpm" => SamplerKind::Ddpm,
            "ddim" => SamplerKind::Ddim,
            "dpm++2m" => SamplerKind::DpmPp2m,
            "dpm++2m-sde" => SamplerKind::DpmPp2mSde,
            s => panic!("sampler {s}"),
        };
        let (sp, n) = (spacing(run["spacing"].as_str().unwrap()), run["steps"].as_u64().unwrap() as usize);
        let what = format!("{sampler:?} eta {} {sp:?} S {n}", run["eta_ddim"]);
        let ts: Vec<usize> = run["timesteps_1based"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_u64().unwrap() as usize)
            .collect();
        let ours = match sampler {
            SamplerKind::DpmPp2m | SamplerKind::DpmPp2mSde => schedule.solver_timesteps(n, sp),
            _ => schedule.timesteps(n, sp),
        };
        assert_eq!(ours.unwrap(), ts, "{what}: timesteps");
        below_t += (ts[0] < 1000) as usize;
        let net = AnalyticNet { data: data.clone(), schedule: schedule.clone(), prior: prior.clone() };
        let mut backend = CpuBackend::new(net, Some(2)).unwrap();
        let mut req = Request::new(Modes::Counts(vec![0, 3, 3]));
        req.sampler = sampler;
        req.steps = Some(n);
        req.spacing = sp;
        req.eta_ddim = run["eta_ddim"].as_f64().unwrap();
        req.seed = f["seed"].as_u64().unwrap();
        let (mut got, mut modes) = (Vec::new(), Vec::new());
        dmc::sampler::Sampler::new(&spec, &mut backend)
            .run(
                &req,
                &mut |b| {
                    got.extend_from_slice(b.samples);
                    modes.extend_from_slice(b.modes);
                    Ok(())
                },
                &mut |_| {},
            )
            .unwrap();
        assert_eq!(modes, want_modes, "{what}: the trajectories' modes");
        let want: Vec<f64> = rows(&run["x_0"]).concat();
        let e = dmc::testing::rel_err(&got, &want);
        // f32 chains on both sides (1.1e-6 seen); a first state off by (1 - m_tau) mu_L is 6e-3
        assert!(e <= 1e-5, "{what}: relative error {e} against diffusers");
        checked += 1;
    }
    assert!(checked >= 39 && below_t >= 12, "{checked} runs, {below_t} starting below T");
}
