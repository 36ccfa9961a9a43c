//! The math of docs/method.md, shown: Lemma 1 and 2, reduction to DDPM, DDIM,
//! sampler correctness with an exact denoiser, schedules and spacings.

use dmc::analytic::GaussianModes;
use dmc::prior::{Prior, PriorSpec, SigmaChoice};
use dmc::process::{self, reverse_plan, SamplerKind, StepCoeffs};
use dmc::rng::{fill_normals, seed_key};
use dmc::schedule::{Schedule, ScheduleKind, ShiftKind, Spacing};

fn close(a: f64, b: f64, tol: f64) -> bool {
    (a - b).abs() <= tol * (1.0 + b.abs())
}

#[test]
fn lemma1_forward_iteration_matches_marginal() {
    for shift in [ShiftKind::Eta, ShiftKind::Revert] {
        lemma1_forward_iteration_matches_marginal_with(shift);
    }
}

fn lemma1_forward_iteration_matches_marginal_with(shift: ShiftKind) {
    let sched = Schedule::new(ScheduleKind::Linear, 200).unwrap().with_shift(shift);
    let (d, n) = (3usize, 40_000u64);
    let x0 = [0.8f64, -1.2, 0.3];
    let mu = [1.5f64, -2.0, 0.5];
    let sigma = 0.7;
    let key = seed_key(11);
    let checks = [1usize, 10, 60, 200];
    let mut sums = vec![[0.0f64; 2]; checks.len() * d];
    let mut eps = vec![0.0f64; d];
    for i in 0..n {
        let mut x = x0;
        for t in 1..=200 {
            fill_normals(key, t as u32, i, &mut eps);
            process::forward_step(&sched, t, &mut x, &mu, sigma, &eps);
            if let Some(c) = checks.iter().position(|&c| c == t) {
                for j in 0..d {
                    sums[c * d + j][0] += x[j];
                    sums[c * d + j][1] += x[j] * x[j];
                }
            }
        }
    }
    for (c, &t) in checks.iter().enumerate() {
        let var = (1.0 - sched.abar(t)) * sigma * sigma;
        for j in 0..d {
            let mean = sched.abar(t).sqrt() * x0[j] + sched.shift_fraction(t) * mu[j];
            let m = sums[c * d + j][0] / n as f64;
            let v = sums[c * d + j][1] / n as f64 - m * m;
            let se = (var / n as f64).sqrt();
            assert!((m - mean).abs() < 5.0 * se, "{shift:?} t={t} dim {j}: mean {m} vs {mean}");
            assert!((v - var).abs() < 5.0 * var * (2.0 / n as f64).sqrt(), "t={t} dim {j}: var {v} vs {var}");
        }
    }
    // at t = T the marginal mean is mu up to sqrt(abar_T) x_0
    assert!((sched.shift_fraction(200) - 1.0).abs() < 1e-15);
    assert_eq!(sched.shift_fraction(0), 0.0);
    match shift {
        // the paper's shift: every step adds mu / eta_T
        ShiftKind::Eta => (1..=200).for_each(|t| assert_eq!(sched.step_shift(t), 1.0 / sched.eta(200))),
        // mean-reverting: a pull of 1 - sqrt(alpha_t) towards mu / (1 - a_T), and f_t monotone
        ShiftKind::Revert => {
            let a_max = sched.abar(200).sqrt();
            for t in 1..=200 {
                assert!(close(sched.step_shift(t), (1.0 - sched.alpha(t).sqrt()) / (1.0 - a_max), 1e-12));
                assert!(sched.shift_fraction(t) > sched.shift_fraction(t - 1));
                assert!(close(sched.shift_fraction(t), (1.0 - sched.abar(t).sqrt()) / (1.0 - a_max), 1e-15));
            }
        }
    }
}

#[test]
fn the_papers_shift_overshoots_the_mode_mean_and_revert_does_not() {
    // eta_t / eta_T on the linear schedule peaks near 2 mid-chain (docs/method.md, "The shift's schedule
    // (`--shift-schedule eta|revert`)")
    let eta = Schedule::new(ScheduleKind::Linear, 1000).unwrap();
    let peak = (0..=1000).map(|t| eta.shift_fraction(t)).fold(0.0, f64::max);
    assert!(peak > 1.9 && peak < 2.1, "peak {peak}");
    let revert = eta.clone().with_shift(ShiftKind::Revert);
    assert!((0..=1000).all(|t| revert.shift_fraction(t) <= 1.0 + 1e-15));
    // at the low-noise steps where a sample's shape is decided the shift is a few percent
    assert!(revert.shift_fraction(70) < 0.04 && eta.shift_fraction(70) > 0.55);
}

/// The exact posterior q(x_s | x_t, x_0) by Gaussian conjugacy for the shifted process, 1-D.
fn bayes_posterior(
    sched: &Schedule,
    t: usize,
    s: usize,
    x0: f64,
    xt: f64,
    mu: f64,
    sigma: f64,
) -> (f64, f64) {
    let (ab_t, ab_s) = (sched.abar(t), sched.abar(s));
    let f = |t: usize| match sched.shift() {
        ShiftKind::Eta => sched.eta(t) / sched.eta(sched.train_steps()),
        ShiftKind::Revert => (1.0 - sched.abar(t).sqrt()) / (1.0 - sched.abar(sched.train_steps()).sqrt()),
    };
    // prior x_s | x_0
    let (pm, pv) = (ab_s.sqrt() * x0 + f(s) * mu, (1.0 - ab_s) * sigma * sigma);
    // likelihood x_t | x_s: composition of the one-step forward process from s+1 to t
    let a = (ab_t / ab_s).sqrt();
    let shift = (f(t) - a * f(s)) * mu;
    let lv = (1.0 - ab_t / ab_s) * sigma * sigma;
    let prec = 1.0 / pv + a * a / lv;
    ((pm / pv + a * (xt - shift) / lv) / prec, 1.0 / prec)
}

#[test]
fn lemma2_reverse_equals_bayes_posterior() {
    for (kind, shift) in [
        (ScheduleKind::Linear, ShiftKind::Eta),
        (ScheduleKind::Cosine, ShiftKind::Eta),
        (ScheduleKind::Linear, ShiftKind::Revert),
        (ScheduleKind::Cosine, ShiftKind::Revert),
    ] {
        let sched = Schedule::new(kind, 1000).unwrap().with_shift(shift);
        let (x0, xt, mu, sigma) = (0.37, -1.9, 2.3, 0.6);
        for (t, s) in [(2usize, 1usize), (10, 9), (500, 499), (1000, 999), (1000, 980), (731, 3)] {
            let c = StepCoeffs::ddpm(&sched, t, s);
            let mean = c.a_x0 * x0 + c.a_xt * xt + c.a_mu * mu;
            let (bm, bv) = bayes_posterior(&sched, t, s, x0, xt, mu, sigma);
            assert!(close(mean, bm, 1e-10), "{kind:?} {shift:?} t={t} s={s}: mean {mean} vs {bm}");
            assert!(close(c.variance(sigma), bv, 1e-10), "{kind:?} t={t}: var {} vs {bv}", c.variance(sigma));
            if s == t - 1 && shift == ShiftKind::Eta {
                assert!(close(c.a_x0, sched.c0(t), 1e-12) && close(c.a_xt, sched.c1(t), 1e-12));
                assert!(close(c.a_mu, sched.cmu(t), 1e-12));
                // the paper's closed form of cmu (docs/method.md, "The reverse move")
                let (a, ab_prev, ab) = (sched.alpha(t), sched.abar(t - 1), sched.abar(t));
                let closed = (sched.eta(t - 1) * (1.0 - a) - a.sqrt() * (1.0 - ab_prev))
                    / ((1.0 - ab) * sched.eta(1000));
                assert!(close(sched.cmu(t), closed, 1e-12));
                assert!(close(c.variance(sigma), sched.posterior_variance(t) * sigma * sigma, 1e-12));
            }
        }
        // at t = 1 the step returns xhat_0 with no noise
        let c = StepCoeffs::ddpm(&sched, 1, 0);
        assert!(close(c.a_x0, 1.0, 1e-15) && c.a_xt.abs() < 1e-15 && c.a_mu.abs() < 1e-15 && c.noise == 0.0);
    }
}

#[test]
fn unimodal_reduces_to_standard_ddpm_and_ddim_eta1_equals_ddpm() {
    let sched = Schedule::new(ScheduleKind::Linear, 1000).unwrap();
    for t in [1usize, 2, 50, 999, 1000] {
        let c = StepCoeffs::ddpm(&sched, t, t - 1);
        // standard DDPM (Ho et al. eq. 11): mean = (x_t - beta/sqrt(1-abar) eps)/sqrt(alpha), with
        // eps = (x_t - sqrt(abar) x0)/sqrt(1-abar); variance btilde.
        let (x0, xt) = (0.4, -0.7);
        let (b, a, ab) = (sched.beta(t), sched.alpha(t), sched.abar(t));
        let eps = (xt - ab.sqrt() * x0) / (1.0 - ab).sqrt();
        let ho = (xt - b / (1.0 - ab).sqrt() * eps) / a.sqrt();
        let ours = c.a_x0 * x0 + c.a_xt * xt; // mu = 0, sigma = 1
        assert!(close(ours, ho, 1e-9), "t={t}: {ours} vs {ho}");
        let btilde = if t == 1 { 0.0 } else { (1.0 - sched.abar(t - 1)) / (1.0 - ab) * b };
        assert!(close(c.variance(1.0), btilde, 1e-12));
        let d = StepCoeffs::ddim(&sched, t, t - 1, 1.0);
        for (p, q) in [(c.a_x0, d.a_x0), (c.a_xt, d.a_xt), (c.a_mu, d.a_mu), (c.noise, d.noise)] {
            assert!(close(p, q, 1e-9), "t={t}: ddpm {p} vs ddim(1) {q}");
        }
    }
    // the whole plan, over all steps and strided
    for steps in [1000usize, 50] {
        let ts = sched.timesteps(steps, Spacing::Trailing).unwrap();
        let p = reverse_plan(&sched, SamplerKind::Ddpm, &ts, 0.0).unwrap();
        let q = reverse_plan(&sched, SamplerKind::Ddim, &ts, 1.0).unwrap();
        for (c, d) in p.iter().zip(&q) {
            assert!(
                close(c.a_x0, d.a_x0, 1e-9) && close(c.a_xt, d.a_xt, 1e-9) && close(c.noise, d.noise, 1e-9)
            );
        }
    }
    // DDIM with eta 0 is deterministic
    assert_eq!(StepCoeffs::ddim(&sched, 500, 480, 0.0).noise, 0.0);
}

#[test]
fn schedules_and_spacings() {
    let s = Schedule::new(ScheduleKind::Linear, 1000).unwrap();
    assert!((s.beta(1) - 1e-4).abs() < 1e-15 && (s.beta(1000) - 0.02).abs() < 1e-15);
    let s10 = Schedule::new(ScheduleKind::Linear, 10).unwrap();
    let s100 = Schedule::new(ScheduleKind::Linear, 100).unwrap();
    assert!((s100.beta(1) - 1e-3).abs() < 1e-15 && (s100.beta(100) - 0.2).abs() < 1e-12);
    // small T: the scaled upper end is capped at 0.999
    assert!((s10.beta(1) - 1e-2).abs() < 1e-15 && s10.beta(10) == 0.999 && s10.abar(10) > 0.0);
    assert!(Schedule::new(ScheduleKind::Linear, 0).is_err());
    let one = Schedule::new(ScheduleKind::Cosine, 1).unwrap();
    assert_eq!(one.timesteps(1, Spacing::Trailing).unwrap(), vec![1]);
    let c = Schedule::new(ScheduleKind::Cosine, 1000).unwrap();
    assert!(c.beta(1000) <= 0.999 && c.beta(1) > 0.0 && c.abar(1000) < 1e-4);
    assert_eq!(c.eta(1), 1.0);
    // the common libraries' 0-based timesteps plus one
    let tr = s.timesteps(10, Spacing::Trailing).unwrap();
    assert_eq!(tr, vec![1000, 900, 800, 700, 600, 500, 400, 300, 200, 100]);
    let ld = s.timesteps(10, Spacing::Leading).unwrap();
    assert_eq!(ld, vec![901, 801, 701, 601, 501, 401, 301, 201, 101, 1]);
    let ls = s.timesteps(10, Spacing::Linspace).unwrap();
    assert_eq!(ls, vec![1000, 889, 778, 667, 556, 445, 334, 223, 112, 1]);
    for sp in [Spacing::Leading, Spacing::Trailing, Spacing::Linspace] {
        assert_eq!(s.timesteps(1000, sp).unwrap(), (1..=1000).rev().collect::<Vec<_>>());
    }
    assert!(s.timesteps(0, Spacing::Trailing).is_err() && s.timesteps(1001, Spacing::Trailing).is_err());
}

/// Run the reverse chain from prior component `mode` with the exact denoiser; return per-dim mean and
/// variance.
fn run_chain(
    sched: &Schedule,
    prior: &Prior,
    data: &GaussianModes,
    plan: &[StepCoeffs],
    mode: usize,
    n: u64,
) -> (Vec<f64>, Vec<f64>) {
    let d = prior.dim();
    let key = seed_key(1234 + mode as u64);
    let (mut sum, mut sq) = (vec![0.0; d], vec![0.0; d]);
    let (mut x, mut z, mut xh, mut nx) = (vec![0.0; d], vec![0.0; d], vec![0.0; d], vec![0.0; d]);
    for i in 0..n {
        fill_normals(key, 0, i, &mut z);
        for j in 0..d {
            x[j] = prior.means[mode][j] + prior.sigmas[mode] * z[j];
        }
        for (step, c) in plan.iter().enumerate() {
            data.posterior_mean(sched, prior, c.t, &x, &mut xh);
            fill_normals(key, step as u32 + 1, i, &mut z);
            process::reverse_step(c, &x, &xh, &[], &prior.means[mode], prior.sigmas[mode], &z, &mut nx);
            std::mem::swap(&mut x, &mut nx);
        }
        for j in 0..d {
            sum[j] += x[j];
            sq[j] += x[j] * x[j];
        }
    }
    let m: Vec<f64> = sum.iter().map(|s| s / n as f64).collect();
    let v = sq.iter().zip(&m).map(|(s, m)| s / n as f64 - m * m).collect();
    (m, v)
}

/// The variance the chain must end with when the denoiser is the single-mode (affine) predictor,
/// from the papers' closed forms (`dmc::testing::exact_chain_variance`, which never reads the
/// `StepCoeffs` the chain runs on). It differs from the data variance only by the sampler's time
/// discretisation (ancestral steps drop `Var(x_0 | x_t)`; DDIM's chords shrink it).
fn chain_variance(sched: &Schedule, sampler: SamplerKind, ts: &[usize], s: f64, sigma: f64) -> f64 {
    dmc::testing::exact_chain_variance(|t| sched.abar(t), ts, sampler == SamplerKind::Ddpm, s, sigma)
}

#[test]
fn exact_denoiser_chain_reproduces_each_mode() {
    let sched = Schedule::new(ScheduleKind::Linear, 1000).unwrap();
    // Data scales comparable to sigma (as after normalisation), modes separated in data space: the
    // denoiser does not know L, so where data modes overlap at low noise E[x_0 | x_t] mixes them
    // and the chain from component L leaks (inherent to coupling with an L-blind network).
    let data = GaussianModes {
        means: vec![vec![1.5, 1.0], vec![-1.5, 0.8], vec![0.0, -1.8]],
        stds: vec![0.35, 0.45, 0.4],
        weights: vec![0.5, 0.3, 0.2],
    };
    for (shift, delta) in [(ShiftKind::Eta, 4.0), (ShiftKind::Eta, 8.0), (ShiftKind::Revert, 8.0)] {
        let sched = sched.clone().with_shift(shift);
        let mut spec = PriorSpec::new(3, 2, delta);
        spec.sigma = SigmaChoice::Given(0.5);
        let prior = Prior::build(&spec).unwrap();
        for (sampler, steps, n) in [
            (SamplerKind::Ddpm, 1000usize, 4000u64),
            (SamplerKind::Ddpm, 50, 8000),
            (SamplerKind::Ddim, 20, 8000),
        ] {
            let ts = sched.timesteps(steps, Spacing::Trailing).unwrap();
            let plan = reverse_plan(&sched, sampler, &ts, 0.0).unwrap();
            for mode in 0..3 {
                let (m, v) = run_chain(&sched, &prior, &data, &plan, mode, n);
                let s2 = data.stds[mode].powi(2);
                let vc = chain_variance(&sched, sampler, &ts, data.stds[mode], 0.5);
                let what = format!("{shift:?} delta {delta} {sampler:?}/{steps} mode {mode}");
                // Over all 1000 steps the sampler's own discretisation bias is small. Strided DDPM
                // and few-step DDIM are biased for any correct implementation (ancestral steps drop
                // Var(x_0 | x_t); DDIM's chords shrink the variance): there the exact per-sampler
                // expectation `vc` is the reference (about -15% at 50 DDPM / 20 DDIM steps).
                if steps == 1000 {
                    assert!((vc - s2).abs() < 0.03 * s2, "{what}: chain variance {vc} vs data {s2}");
                }
                // 4 standard errors: the sample variance's SE is var sqrt(2 / n), so the band is
                // 8.9% of the variance at n = 4000 and 6.3% at n = 8000 (it was 5 SE at n = 1500,
                // 18%); the mean's SE is sqrt(var / n)
                for j in 0..2 {
                    let se = (s2 / n as f64).sqrt();
                    assert!(
                        (m[j] - data.means[mode][j]).abs() < 4.0 * se,
                        "{what} dim {j}: mean {} vs {}",
                        m[j],
                        data.means[mode][j]
                    );
                    let tol = 4.0 * vc * (2.0 / n as f64).sqrt();
                    assert!(
                        (v[j] - vc).abs() < tol,
                        "{what} dim {j}: var {} vs exact chain {vc} (data {s2})",
                        v[j]
                    );
                }
            }
        }
    }
}
