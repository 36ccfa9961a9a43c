//! Prediction types (docs/method.md, "Prediction types"): the conversions to `xhat_0` and their training
//! targets in f64 against closed forms, model files that carry the type (and `x0` files that do not), a
//! hand-built network whose noise or velocity output gives a known `xhat_0` through the whole
//! sampler, and classifier guidance through the conversion against finite differences.

use dmc::backend::{Backend, Chunk, Job, PriorTable};
use dmc::guidance::{Classifier, Guidance};
use dmc::model::{random_model, ModelFile, Normalizer, WeightDtype};
use dmc::nn::{ArchConfig, Denoiser, Extra, MlpConfig};
use dmc::process::{noise_to, Prediction, StepCoeffs};
use dmc::rng::{fill_normals, seed_key, STREAM_PRIOR};
use dmc::sampler::{CpuBackend, ModelSpec, Modes, Request};
use dmc::schedule::{Schedule, ScheduleKind};

/// The y-space spread of the `edm` cases (the other types ignore it).
const SD: f64 = 1.7;

/// Every prediction type.
const TYPES: [Prediction; 4] = [Prediction::X0, Prediction::Eps, Prediction::V, Prediction::Edm];

/// `edm`'s `c_skip` and `c_out` at step `t` for spread `sd`, written out.
fn edm_closed_form(sched: &Schedule, t: usize, sd: f64) -> (f64, f64) {
    let (a, s) = (sched.abar(t).sqrt(), (1.0 - sched.abar(t)).sqrt());
    (sd * sd * a / (s * s + a * a * sd * sd), s * sd / (s * s + a * a * sd * sd).sqrt())
}

fn schedules() -> Vec<Schedule> {
    vec![
        Schedule::new(ScheduleKind::Linear, 1000).unwrap(),
        Schedule::new(ScheduleKind::Cosine, 200).unwrap(),
    ]
}

/// A small deterministic generator of test numbers (no dependence on the crate's RNG).
struct Lcg(u64);
impl Lcg {
    fn next(&mut self) -> f64 {
        self.0 = self.0.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        ((self.0 >> 11) as f64 / (1u64 << 53) as f64) * 2.0 - 1.0
    }
    fn vec(&mut self, n: usize, s: f64) -> Vec<f64> {
        (0..n).map(|_| s * self.next()).collect()
    }
}

#[test]
fn each_conversion_inverts_its_training_target_in_f64() {
    let mut g = Lcg(7);
    for sched in schedules() {
        let tmax = sched.train_steps();
        for t in [1, 2, tmax / 3, tmax / 2, tmax - 1, tmax] {
            let (a, s, m) = (sched.abar(t).sqrt(), (1.0 - sched.abar(t)).sqrt(), sched.shift_fraction(t));
            let d = 5;
            let (x0, eps, mu) = (g.vec(d, 2.0), g.vec(d, 1.5), g.vec(d, 3.0));
            let sigma = 0.3 + g.next().abs();
            let mut xt = vec![0.0; d];
            noise_to(&sched, t, &x0, &mu, sigma, &eps, &mut xt);
            // y-space is plain DDPM: y_t = a y_0 + s eps
            for j in 0..d {
                let (yt, y0) = ((xt[j] - m * mu[j]) / sigma, x0[j] / sigma);
                assert!((yt - (a * y0 + s * eps[j])).abs() < 1e-12);
            }
            assert!(Prediction::X0.to_x0(&sched, t, SD).is_none(), "x0 needs no conversion");
            for pred in TYPES {
                let mut f = vec![0.0; d];
                pred.target(&sched, t, &x0, &eps, sigma, SD, &mut f);
                let want: Vec<f64> = match pred {
                    Prediction::X0 => x0.clone(),
                    Prediction::Eps => eps.clone(),
                    Prediction::V => (0..d).map(|j| a * eps[j] - s * x0[j] / sigma).collect(),
                    // (y_0 - c_skip y_t) / c_out
                    Prediction::Edm => {
                        let (skip, out) = edm_closed_form(&sched, t, SD);
                        (0..d).map(|j| (x0[j] / sigma - skip * (xt[j] - m * mu[j]) / sigma) / out).collect()
                    }
                };
                for j in 0..d {
                    // edm's closed form goes through x_t: its round-off, divided by c_out
                    let tol = if pred == Prediction::Edm { 1e-12 * (1.0 + xt[j].abs() / s) } else { 1e-14 };
                    assert!(
                        (f[j] - want[j]).abs() < tol,
                        "{pred:?} target at t {t}: {} vs {}",
                        f[j],
                        want[j]
                    );
                }
                // the network that outputs its target exactly gives back x_0
                if let Some(c) = pred.to_x0(&sched, t, SD) {
                    c.apply(&xt, &mu, sigma, &mut f);
                }
                for j in 0..d {
                    // eps at t = T divides by a_T (~6e-3): the round-off of x_t is amplified
                    let tol = 1e-12 * (1.0 + xt[j].abs() / a);
                    assert!((f[j] - x0[j]).abs() < tol, "{pred:?} t {t}: {} vs {}", f[j], x0[j]);
                }
            }
            // the closed forms of docs/method.md, "Prediction types", written out
            let c = Prediction::Eps.to_x0(&sched, t, SD).unwrap();
            assert_eq!((c.c_x, c.c_mu, c.c_f), (1.0 / a, -m / a, -s / a));
            let c = Prediction::V.to_x0(&sched, t, SD).unwrap();
            assert_eq!((c.c_x, c.c_mu, c.c_f), (a, -a * m, -s));
            let c = Prediction::Edm.to_x0(&sched, t, SD).unwrap();
            let (skip, out) = edm_closed_form(&sched, t, SD);
            let close = |u: f64, v: f64| (u - v).abs() <= 1e-15 * (1.0 + v.abs());
            assert!(close(c.c_x, skip) && close(c.c_mu, -skip * m) && close(c.c_f, out), "edm t {t}: {c:?}");
            // at unit spread edm is v with the output's sign flipped
            let (e1, v) =
                (Prediction::Edm.to_x0(&sched, t, 1.0).unwrap(), Prediction::V.to_x0(&sched, t, SD).unwrap());
            assert!(
                close(e1.c_x, v.c_x) && close(e1.c_mu, v.c_mu) && close(e1.c_f, -v.c_f),
                "edm at sd 1 vs v"
            );
            // c_skip is the linear least-squares estimate of y_0 from y_t when E y_0^2 = SD^2, and
            // the residual target (s y_0 - SD^2 a eps) / (SD sqrt(s^2 + a^2 SD^2)) then has unit
            // variance: (s^2 SD^2 + SD^4 a^2) / (SD^2 (s^2 + a^2 SD^2)) = 1
            assert!(close(skip, a * SD * SD / (a * a * SD * SD + s * s)));
            let q = SD * (s * s + a * a * SD * SD).sqrt();
            let (cy, ce) = (s / q, SD * SD * a / q);
            assert!(close(cy * cy * SD * SD + ce * ce, 1.0), "edm t {t}: the target's variance");
        }
    }
}

/// One prediction type's output 0.1 off its training target: the output's own squared error,
/// the `xhat_0` it converts to (x-space), the row's `x_0` and its `sigma`.
struct OffTarget {
    pred: Prediction,
    own: f64,
    xhat0: Vec<f64>,
    x0: Vec<f64>,
    sigma: f64,
}

/// Every prediction type's [`OffTarget`] output for a random row noised to step `t`.
fn off_target_outputs(g: &mut Lcg, sched: &Schedule, t: usize) -> Vec<OffTarget> {
    let d = 4;
    let (x0, eps, mu) = (g.vec(d, 2.0), g.vec(d, 1.5), g.vec(d, 3.0));
    let sigma = 0.3 + g.next().abs();
    let mut xt = vec![0.0; d];
    noise_to(sched, t, &x0, &mu, sigma, &eps, &mut xt);
    TYPES
        .into_iter()
        .map(|pred| {
            let mut target = vec![0.0; d];
            pred.target(sched, t, &x0, &eps, sigma, SD, &mut target);
            let mut f: Vec<f64> = target.iter().map(|v| v + 0.1 * g.next()).collect();
            let own: f64 = f.iter().zip(&target).map(|(a, b)| (a - b) * (a - b)).sum();
            if let Some(c) = pred.to_x0(sched, t, SD) {
                c.apply(&xt, &mu, sigma, &mut f);
            }
            OffTarget { pred, own, xhat0: f, x0: x0.clone(), sigma }
        })
        .collect()
}

#[test]
fn min_snr_weights_give_every_type_the_same_weighting_of_the_clean_error() {
    // Hang et al.'s Min-SNR-gamma: whatever the network outputs, its weighted loss is
    // min(snr_t, gamma) |yhat_0 - y_0|^2 times a constant per type (x0: sigma^2 / gamma)
    let mut g = Lcg(11);
    for sched in schedules() {
        let tmax = sched.train_steps();
        for gamma in [1.0, 5.0] {
            for t in [1, 2, tmax / 10, tmax / 3, tmax / 2, tmax] {
                let abar = sched.abar(t);
                let snr = abar / (1.0 - abar);
                for OffTarget { pred, own, xhat0, x0, sigma } in off_target_outputs(&mut g, &sched, t) {
                    let dy0: f64 = xhat0.iter().zip(&x0).map(|(a, b)| ((a - b) / sigma).powi(2)).sum();
                    let w = pred.min_snr_weight(&sched, t, gamma, SD);
                    let per_type = if pred.is_x0() { sigma * sigma / gamma } else { 1.0 };
                    let want = snr.min(gamma) * per_type * dy0;
                    assert!(
                        (w * own - want).abs() <= 1e-9 * want,
                        "{pred:?} t {t} gamma {gamma}: {} vs {want}",
                        w * own
                    );
                    assert!(w > 0.0 && w <= 1.0, "{pred:?} t {t}: weight {w} outside (0, 1]");
                }
            }
        }
    }
    // the closed forms, at a step with snr below and one above gamma
    let sched = Schedule::new(ScheduleKind::Linear, 1000).unwrap();
    let (lo, hi) = (1000, 1);
    let snr = |t: usize| sched.abar(t) / (1.0 - sched.abar(t));
    assert!(snr(lo) < 5.0 && snr(hi) > 5.0);
    assert_eq!(Prediction::X0.min_snr_weight(&sched, lo, 5.0, SD), snr(lo) / 5.0);
    assert_eq!(Prediction::X0.min_snr_weight(&sched, hi, 5.0, SD), 1.0);
    assert_eq!(Prediction::Eps.min_snr_weight(&sched, lo, 5.0, SD), 1.0);
    assert_eq!(Prediction::Eps.min_snr_weight(&sched, hi, 5.0, SD), 5.0 / snr(hi));
    assert_eq!(Prediction::V.min_snr_weight(&sched, hi, 5.0, SD), 5.0 / (snr(hi) + 1.0));
    assert_eq!(Prediction::Edm.min_snr_weight(&sched, hi, 5.0, 2.0), 5.0 / (snr(hi) + 0.25));
}

#[test]
fn x0_weights_make_every_type_s_loss_the_clean_error() {
    // `--x0-weighting`: whatever the network outputs, its weighted loss is x0's own loss,
    // |xhat_0 - x_0|^2 in x-space
    let mut g = Lcg(12);
    for sched in schedules() {
        let tmax = sched.train_steps();
        for t in [1, 2, tmax / 10, tmax / 3, tmax / 2, tmax] {
            for OffTarget { pred, own, xhat0, x0, sigma } in off_target_outputs(&mut g, &sched, t) {
                let want: f64 = xhat0.iter().zip(&x0).map(|(a, b)| (a - b) * (a - b)).sum();
                let w = pred.x0_weight(&sched, t, sigma, SD);
                assert!((w * own - want).abs() <= 1e-9 * want, "{pred:?} t {t}: {} vs {want}", w * own);
            }
        }
    }
    let sched = Schedule::new(ScheduleKind::Linear, 1000).unwrap();
    assert_eq!(Prediction::X0.x0_weight(&sched, 500, 0.5, SD), 1.0);
    assert_eq!(Prediction::V.x0_weight(&sched, 500, 0.5, SD), 0.25 * (1.0 - sched.abar(500)));
}

fn tiny_arch() -> ArchConfig {
    ArchConfig::Mlp(MlpConfig {
        dim: 3,
        hidden: 16,
        blocks: 2,
        ratio: 2,
        time_dim: 8,
        cond_dim: None,
        labels: None,
    })
}

/// A model whose network outputs the constant `b` whatever its input (out_proj's weight zero).
fn constant_model(b: &[f32], pred: Prediction) -> ModelFile {
    let mut m = random_model(tiny_arch(), 3, 11);
    m.weights.get_mut("out_proj.weight").unwrap().data.iter_mut().for_each(|v| *v = 0.0);
    m.weights.get_mut("out_proj.bias").unwrap().data.copy_from_slice(b);
    m.normalizer = Normalizer { shift: vec![0.5, -1.0, 2.0], scale: vec![2.0, 0.5, 1.5] };
    m.meta.prediction = pred;
    m.meta.sigma_data = pred.uses_sigma_data().then_some(SD);
    m
}

fn sample(m: &ModelFile, steps: usize, counts: Vec<usize>, seed: u64) -> Vec<f32> {
    let spec = ModelSpec::from_model(m).unwrap();
    let mut b = CpuBackend::new(Denoiser::<f32>::new(&m.meta.arch, &m.weights).unwrap(), Some(2)).unwrap();
    let mut req = Request::new(Modes::Counts(counts));
    req.steps = Some(steps);
    req.seed = seed;
    dmc::testing::collect_samples(&spec, &mut b, &req).unwrap()
}

#[test]
fn eps_v_and_edm_files_reproduce_the_known_xhat0_of_a_hand_built_network() {
    let b = [0.7f32, -1.2, 0.25];
    let counts = vec![2, 3, 1];
    let seed = 41;
    for pred in [Prediction::Eps, Prediction::V, Prediction::Edm] {
        // through the file: the key is written, read and used
        let bytes = constant_model(&b, pred).to_bytes(WeightDtype::F32).unwrap();
        let m = ModelFile::from_bytes(&bytes).unwrap().model;
        assert_eq!(m.meta.prediction, pred);
        assert_eq!(
            m.meta.sigma_data,
            pred.uses_sigma_data().then_some(SD),
            "{pred:?}: sigma_data round trip"
        );
        let out = sample(&m, 1, counts.clone(), seed);
        // one move from t = T straight to 0: the sample is xhat_0 itself, here
        // c_x x_T + c_mu mu + c_f sigma b with x_T = mu + sigma z (Philox stream 0), denormalised
        let sched = Schedule::new(ScheduleKind::Linear, 1000).unwrap();
        let c = pred.to_x0(&sched, 1000, SD).unwrap();
        let (d, mut n) = (3, 0u64);
        let mut z = vec![0f64; d];
        for (l, &cnt) in counts.iter().enumerate() {
            let mu: Vec<f64> = m.prior.mean(l).iter().map(|&v| v as f64).collect();
            let sigma = m.prior.sigmas[l] as f64;
            for _ in 0..cnt {
                fill_normals(seed_key(seed), STREAM_PRIOR, n, &mut z);
                let mut want: Vec<f64> = (0..d)
                    .map(|j| c.c_x * (mu[j] + sigma * z[j]) + c.c_mu * mu[j] + c.c_f * sigma * b[j] as f64)
                    .collect();
                m.normalizer.denormalize_row_f64(&mut want);
                for j in 0..d {
                    let got = out[n as usize * d + j] as f64;
                    // f32 engine; eps at t = T scales x_T by 1 / a_T ~ 156
                    let tol = 1e-5 * (1.0 + (c.c_x * (mu[j] + sigma * z[j])).abs());
                    assert!((got - want[j]).abs() < tol, "{pred:?} n {n} j {j}: {got} vs {}", want[j]);
                }
                n += 1;
            }
        }
        // and the same network read as an x0 model outputs b itself (denormalised)
        let mut x0m = m.clone();
        x0m.meta.prediction = Prediction::X0;
        x0m.meta.sigma_data = None;
        let out = sample(&x0m, 1, vec![1, 0, 0], seed);
        let mut want: Vec<f64> = b.iter().map(|&v| v as f64).collect();
        m.normalizer.denormalize_row_f64(&mut want);
        for j in 0..d {
            assert!((out[j] as f64 - want[j]).abs() < 1e-5, "x0 reading: {} vs {}", out[j], want[j]);
        }
    }
}

#[test]
fn x0_files_carry_no_prediction_key_and_bad_values_are_named() {
    let m = random_model(tiny_arch(), 3, 2);
    assert_eq!(m.meta.prediction, Prediction::X0);
    let json = serde_json::to_string(&m.meta).unwrap();
    assert!(!json.contains("prediction"), "an x0 model's metadata is as before: {json}");
    // a file that says x0 explicitly is the same model
    let mut v: serde_json::Value = serde_json::from_str(&json).unwrap();
    v["prediction"] = "x0".into();
    let meta: dmc::model::ModelMeta = serde_json::from_value(v.clone()).unwrap();
    assert_eq!(meta, m.meta);
    v["prediction"] = "eps".into();
    let meta: dmc::model::ModelMeta = serde_json::from_value(v.clone()).unwrap();
    assert_eq!(meta.prediction, Prediction::Eps);
    let eps = ModelFile { meta, ..m.clone() };
    let back = ModelFile::from_bytes(&eps.to_bytes(WeightDtype::F32).unwrap()).unwrap().model;
    assert_eq!(back.meta.prediction, Prediction::Eps);
    // an unknown value is refused with a message that names the key
    let mut bad = m.clone();
    bad.meta.training = None;
    let bytes = bad.to_bytes(WeightDtype::F32).unwrap();
    // rewrite the safetensors header: its `__metadata__.dmc` string gets `"prediction": "score"`
    let hlen = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let mut header: serde_json::Value = serde_json::from_slice(&bytes[8..8 + hlen]).unwrap();
    let mut meta: serde_json::Value =
        serde_json::from_str(header["__metadata__"]["dmc"].as_str().unwrap()).unwrap();
    meta["prediction"] = "score".into();
    header["__metadata__"]["dmc"] = meta.to_string().into();
    let mut h = serde_json::to_vec(&header).unwrap();
    while (8 + h.len()) % 8 != 0 {
        h.push(b' ');
    }
    let mut out = (h.len() as u64).to_le_bytes().to_vec();
    out.extend_from_slice(&h);
    out.extend_from_slice(&bytes[8 + hlen..]);
    let e = ModelFile::from_bytes(&out).unwrap_err().to_string();
    assert!(e.contains("score") && e.contains("x0"), "the error names the value and the choices: {e}");
}

/// `log p(target | denorm(xhat_0(x)))` for one row, `xhat_0` converted from the network.
#[allow(clippy::too_many_arguments)]
fn log_p(
    net: &Denoiser<f64>,
    conv: Option<&dmc::process::ToX0>,
    x: &[f64],
    mu: &[f64],
    sigma: f64,
    t: usize,
    c: &dyn Classifier,
    norm: &Normalizer,
    target: u32,
) -> f64 {
    let mut xh = net.forward_batch(x, 1, t, &Extra::default());
    if let Some(c) = conv {
        c.apply(x, mu, sigma, &mut xh);
    }
    norm.denormalize_row_f64(&mut xh);
    c.log_prob_grad(&xh, target, None).0
}

/// A smooth classifier: log p = -|x - c_L|^2 / 2.
struct Pull;
impl Classifier for Pull {
    fn log_prob_grad(&self, x: &[f64], target: u32, _scene: Option<usize>) -> (f64, Vec<f64>) {
        let g: Vec<f64> = x.iter().enumerate().map(|(j, &v)| target as f64 - 0.5 * j as f64 - v).collect();
        (-0.5 * g.iter().map(|v| v * v).sum::<f64>(), g)
    }
}

#[test]
fn classifier_guidance_goes_through_the_conversion_as_finite_differences_say() {
    for pred in [Prediction::Eps, Prediction::V, Prediction::Edm, Prediction::X0] {
        for correct in [false, true] {
            guidance_against_finite_differences(pred, correct);
        }
    }
}

/// One guided move on the CPU engine against finite differences of the f64 network: DDPM's mean
/// shift `eta Var grad` (`correct = false`) or, on a DDIM move, the clean-prediction correction
/// of docs/method.md, "Methods and guidance", `xhat_0 += eta sigma^2 (s_t^2 / a_t) grad`, which moves the
/// sample by `a_x0` times that.
fn guidance_against_finite_differences(pred: Prediction, correct: bool) {
    let m = {
        let mut m = random_model(tiny_arch(), 3, 5);
        m.normalizer = Normalizer { shift: vec![0.3, -0.2, 0.1], scale: vec![1.7, 0.6, 1.1] };
        m
    };
    let net = Denoiser::<f32>::new(&m.meta.arch, &m.weights).unwrap();
    let net64 = Denoiser::<f64>::new(&m.meta.arch, &m.weights).unwrap();
    let mut b = CpuBackend::new(net, Some(2)).unwrap();
    let d = 3;
    let prior = PriorTable {
        k: 3,
        dim: d,
        means: vec![1.0, -0.5, 0.0, 0.0, 2.0, 0.5, -1.5, 0.0, 1.0],
        sigmas: vec![0.7, 1.0, 0.4],
    };
    let rows = 21;
    let modes: Vec<u32> = (0..rows).map(|i| (i % 3) as u32).collect();
    let chunk = Chunk { first_index: 5, modes: &modes, labels: None, cond: None, context: None };
    let sched = Schedule::new(ScheduleKind::Linear, 1000).unwrap();
    let t = 420;
    let step = if correct { StepCoeffs::ddim(&sched, t, 400, 0.0) } else { StepCoeffs::ddpm(&sched, t, 400) };
    let eta = 0.8;
    let spec = ModelSpec::from_model(&m).unwrap();
    let ab = sched.abar(t);
    let weights = [(1.0 - ab) / ab.sqrt()];
    let g = Guidance {
        scale: eta,
        window: (1, 1000),
        iters: 1,
        classifier: &Pull,
        normalizer: &spec.normalizer,
        per_scene: 1 << 40,
        has_scenes: false,
        correct_x0: correct.then_some(&weights[..]),
    };
    let conv = pred.to_x0(&sched, t, SD);
    let mut run = |plan: &[StepCoeffs], guided: bool| {
        let convs: Option<Vec<_>> = conv.map(|c| vec![c; plan.len()]);
        let job = Job {
            plan,
            prior: &prior,
            start_shift: 1.0,
            seed: 99,
            clip_x0: None,
            cfg_scale: None,
            guidance: guided.then_some(&g),
            inpaint: None,
            to_x0: convs.as_deref(),
        };
        let mut out = vec![0f32; rows * d];
        let c = b.run(&job, &chunk, &mut out).unwrap();
        (out, c)
    };
    let (x_t, _) = run(&[], false);
    let (plain, _) = run(&[step], false);
    let (guided, c) = run(&[step], true);
    assert_eq!((c.forward_rows, c.backward_rows), (rows as u64, rows as u64));
    let h = 1e-5;
    let mut moved = 0f64;
    for r in 0..rows {
        let l = modes[r] as usize;
        let mu: Vec<f64> = prior.means[l * d..(l + 1) * d].iter().map(|&v| v as f64).collect();
        let sigma = prior.sigmas[l] as f64;
        // DDPM: the move's own variance; the correction: a_x0 sigma^2 s^2 / a
        let w = if correct { step.a_x0 * sigma * sigma * weights[0] } else { (step.noise * sigma).powi(2) };
        let x: Vec<f64> = x_t[r * d..(r + 1) * d].iter().map(|&v| v as f64).collect();
        for j in 0..d {
            let (mut xp, mut xm) = (x.clone(), x.clone());
            xp[j] += h;
            xm[j] -= h;
            let lp =
                |x: &[f64]| log_p(&net64, conv.as_ref(), x, &mu, sigma, t, &Pull, &m.normalizer, modes[r]);
            let grad = (lp(&xp) - lp(&xm)) / (2.0 * h);
            let i = r * d + j;
            let want = plain[i] as f64 + eta * w * grad;
            moved = moved.max((want - plain[i] as f64).abs());
            assert!(
                (guided[i] as f64 - want).abs() < 2e-5 * (1.0 + want.abs()),
                "{pred:?} correct {correct} row {r} j {j}: {} vs {want}",
                guided[i]
            );
        }
    }
    assert!(moved > 1e-3, "{pred:?} correct {correct}: the guidance shift is too small to test ({moved})");
}

/// The command line: `dmc init --prediction` and `dmc train --prediction` write the key, the
/// sampler reads it, and a bad value is a usage error naming the choices.
#[test]
fn cli_init_and_train_write_the_prediction_type() {
    use crate::common::cli::{dmc, ok};
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path();
    let read = |f: &str| ModelFile::load(p.join(f)).unwrap().model.meta.prediction;
    // a small random mlp of 2 modes, with the extra flags `more`
    let init_args = |more: &[&'static str], out: &'static str| {
        let mut args = vec!["init", "--arch", "mlp", "--dim", "2", "--hidden", "8", "--blocks", "1"];
        args.extend(["--modes", "2", "-o", out]);
        args.extend(more);
        args
    };
    let init = |more: &[&'static str], out: &'static str| ok(&init_args(more, out), p);
    init(&["--prediction", "eps"], "i.safetensors");
    assert_eq!(read("i.safetensors"), Prediction::Eps);
    init(&[], "x.safetensors");
    assert_eq!(read("x.safetensors"), Prediction::X0);
    // a tiny run of the toy2d recipe, with the extra flags `more`
    let train = |more: &[&str], out: &str| {
        let mut args = vec!["train", "--task", "toy2d", "-n", "500", "--hidden", "16", "--blocks", "1"];
        args.extend(["--steps", "5", "--batch-size", "32", "-o", out]);
        args.extend(more);
        ok(&args, p)
    };
    train(&["--prediction", "v"], "v.safetensors");
    assert_eq!(read("v.safetensors"), Prediction::V);
    // the recipe's own type when the flag is left out (toy2d: v), and sampling reads it
    train(&[], "r.safetensors");
    assert_eq!(read("r.safetensors"), dmc::train::recipe::recipe("toy2d").unwrap().prediction);
    ok(
        &[
            "sample",
            "--model",
            "v.safetensors",
            "--mode",
            "all",
            "-n",
            "4",
            "--steps",
            "5",
            "-o",
            "s.safetensors",
        ],
        p,
    );
    let (code, _, err) = dmc(&init_args(&["--prediction", "score"], "b.safetensors"), p);
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("score") && err.contains("eps"), "{err}");
    assert!(!p.join("b.safetensors").exists());
    // edm: `init` stores the spread of unit-variance data (1 / sigma) unless told, `train`
    // measures it on the normalised data (toy2d: the recipe's sigma 0.5, so near 2), and
    // --sigma-data without edm is a usage error that writes nothing
    let meta = |f: &str| ModelFile::load(p.join(f)).unwrap().model.meta;
    init(&["--prediction", "edm", "--sigma", "0.5"], "e.safetensors");
    assert_eq!(
        (meta("e.safetensors").prediction, meta("e.safetensors").sigma_data),
        (Prediction::Edm, Some(2.0))
    );
    init(&["--prediction", "edm", "--sigma-data", "1.5"], "e2.safetensors");
    assert_eq!(meta("e2.safetensors").sigma_data, Some(1.5));
    train(&["--prediction", "edm"], "te.safetensors");
    let sd = meta("te.safetensors").sigma_data.unwrap();
    assert!((1.6..2.4).contains(&sd), "toy2d's y-space spread at sigma 0.5: {sd}");
    ok(
        &["sample", "--model", "te.safetensors", "--mode", "all", "-n", "4", "--steps", "5", "-o", "te.npy"],
        p,
    );
    train(&["--prediction", "edm", "--sigma-data", "3"], "te3.safetensors");
    assert_eq!(meta("te3.safetensors").sigma_data, Some(3.0));
    for (cmd, out) in [("init", "bi.safetensors"), ("train", "bt.safetensors")] {
        let bad = ["--prediction", "v", "--sigma-data", "2"];
        let args = if cmd == "init" {
            init_args(&bad, out)
        } else {
            [&["train", "--task", "toy2d", "-n", "100", "--steps", "1", "-o", out][..], &bad].concat()
        };
        let (code, _, err) = dmc(&args, p);
        assert_eq!(code, 2, "{cmd}: {err}");
        assert!(err.contains("--sigma-data") && err.contains("edm"), "{cmd}: {err}");
        assert!(!p.join(out).exists(), "{cmd} wrote {out}");
    }
    let (code, _, err) = dmc(&init_args(&["--prediction", "edm", "--sigma-data", "0"], "z.safetensors"), p);
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("--sigma-data") && err.contains("0"), "{err}");
}

#[test]
fn edm_files_need_their_spread_and_other_types_refuse_one() {
    let mut m = random_model(tiny_arch(), 3, 2);
    m.meta.prediction = Prediction::Edm;
    m.meta.sigma_data = Some(2.5);
    let json = serde_json::to_string(&m.meta).unwrap();
    assert!(json.contains("\"prediction\":\"edm\"") && json.contains("\"sigma_data\":2.5"), "{json}");
    let back = ModelFile::from_bytes(&m.to_bytes(WeightDtype::F32).unwrap()).unwrap().model;
    assert_eq!((back.meta.prediction, back.meta.sigma_data), (Prediction::Edm, Some(2.5)));
    for (pred, sd, words) in [
        (Prediction::Edm, None, &["edm", "sigma_data"][..]),
        (Prediction::Edm, Some(-1.0), &["sigma_data", "-1"][..]),
        (Prediction::Edm, Some(f64::INFINITY), &["sigma_data", "inf"][..]),
        (Prediction::V, Some(2.0), &["sigma_data", "\"v\""][..]),
    ] {
        let mut bad = m.clone();
        bad.meta.prediction = pred;
        bad.meta.sigma_data = sd;
        let e = bad.meta.validate().unwrap_err().to_string();
        assert!(words.iter().all(|w| e.contains(w)), "{pred:?} {sd:?}: {e}");
    }
}
