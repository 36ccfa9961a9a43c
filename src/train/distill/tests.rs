use super::*;
use crate::analytic::GaussianModes;
use crate::prior::Prior;
use crate::schedule::{ScheduleKind, ShiftKind};

fn cfg(from: usize, to: usize) -> DistillConfig {
    DistillConfig {
        method: DistillMethod::Progressive,
        from,
        to,
        spacing: Spacing::Trailing,
        prediction: Prediction::V,
        steps: 1,
        batch: 1,
        optim: OptimConfig::default(),
        label_dropout: 0.0,
        seed: 0,
    }
}

#[test]
fn rounds_halve_down_to_the_target_and_refuse_other_counts() {
    assert_eq!(cfg(8, 2).rounds().unwrap(), [8, 4]);
    assert_eq!(cfg(1000, 125).rounds().unwrap(), [1000, 500, 250]);
    for (f, t, what) in
        [(8, 3, "power of two"), (12, 8, "power of two"), (4, 4, "below"), (4, 0, "at least 1")]
    {
        let e = cfg(f, t).rounds().unwrap_err().to_string();
        assert!(e.contains(what), "{f} -> {t}: {e}");
    }
}

#[test]
fn trailing_grids_nest_and_a_grid_that_does_not_is_refused() {
    let sched = Schedule::new(ScheduleKind::Linear, 1000).unwrap();
    let g = Grid::new(&sched, 8, Spacing::Trailing).unwrap();
    assert_eq!(g.teacher, [1000, 875, 750, 625, 500, 375, 250, 125, 0]);
    assert_eq!(g.student, [1000, 750, 500, 250, 0]);
    assert_eq!(g.moves(), [(1000, 875, 750), (750, 625, 500), (500, 375, 250), (250, 125, 0)]);
    // every trailing round of T = 1000 from 1000 steps down nests (rounding included)
    let mut n = 1000;
    while n % 2 == 0 {
        Grid::new(&sched, n, Spacing::Trailing).unwrap();
        n /= 2;
    }
    let odd = Schedule::new(ScheduleKind::Cosine, 999).unwrap();
    for n in [2, 6, 10, 38, 222] {
        Grid::new(&odd, n, Spacing::Trailing).unwrap();
    }
    let e = Grid::new(&sched, 8, Spacing::Leading).unwrap_err().to_string();
    assert!(e.contains("--spacing leading") && e.contains("every other point"), "{e}");
    assert!(Grid::new(&sched, 8, Spacing::Linspace).is_err());
    assert!(Grid::new(&sched, 7, Spacing::Trailing).is_err());
}

/// The exact denoiser of Gaussian data as the teacher: the target's single DDIM move from
/// t (the sampler's own coefficients) lands where the teacher's two moves land, and at
/// t'' = 0 the target is the teacher's last clean prediction.
#[test]
fn the_target_of_an_exact_teacher_reproduces_its_two_moves_in_one() {
    for shift in [ShiftKind::Eta, ShiftKind::Revert] {
        let sched = Schedule::new(ScheduleKind::Linear, 1000).unwrap().with_shift(shift);
        let prior = Prior {
            means: vec![vec![3.0, 0.0, 1.0], vec![-1.5, 2.5, -0.5]],
            sigmas: vec![0.5, 0.8],
            weights: vec![0.4, 0.6],
        };
        let data = GaussianModes {
            means: vec![vec![1.0, -0.5, 0.2], vec![-0.8, 0.3, 0.9]],
            stds: vec![0.3, 0.6],
            weights: vec![0.4, 0.6],
        };
        let teacher = |t: usize, x: &[f64]| {
            let mut o = vec![0.0; x.len()];
            data.posterior_mean(&sched, &prior, t, x, &mut o);
            o
        };
        let grid = Grid::new(&sched, 8, Spacing::Trailing).unwrap();
        let mut g = PhiloxStream::new(7, 0);
        for (l, (mu, &sigma)) in prior.means.iter().zip(&prior.sigmas).enumerate() {
            for &(t, t1, t2) in &grid.moves() {
                let x0: Vec<f64> = data.means[l].iter().map(|m| m + data.stds[l] * g.normal()).collect();
                let eps: Vec<f64> = (0..3).map(|_| g.normal()).collect();
                let mut x_t = vec![0.0; 3];
                noise_to(&sched, t, &x0, mu, sigma, &eps, &mut x_t);
                let (mut x1, mut x2) = (vec![0.0; 3], vec![0.0; 3]);
                ddim_move(&sched, t, t1, &x_t, &teacher(t, &x_t), mu, &mut x1);
                let last = teacher(t1, &x1);
                ddim_move(&sched, t1, t2, &x1, &last, mu, &mut x2);
                let y = |x: &[f64], s: usize| -> Vec<f64> {
                    x.iter().zip(mu).map(|(v, m)| (v - sched.shift_fraction(s) * m) / sigma).collect()
                };
                let mut yt = vec![0.0; 3];
                clean_target(&sched, t, t2, &y(&x_t, t), &y(&x2, t2), &mut yt);
                // the student's one move, with the sampler's coefficients, from its xhat_0
                let c = StepCoeffs::ddim(&sched, t, t2, 0.0);
                for j in 0..3 {
                    let one = c.a_x0 * sigma * yt[j] + c.a_xt * x_t[j] + c.a_mu * mu[j];
                    let tol = 1e-5 * (1.0 + x2[j].abs());
                    assert!(
                        (one - x2[j]).abs() < tol,
                        "{shift:?} mode {l} {t}->{t2} [{j}]: {one} vs {}",
                        x2[j]
                    );
                    if t2 == 0 {
                        assert!((sigma * yt[j] - last[j]).abs() < 1e-12, "at t'' = 0 the target is yhat_0");
                    }
                }
                // and it is not the teacher's own one-move answer (the test can tell them apart)
                if t2 > 0 {
                    let direct = teacher(t, &x_t);
                    assert!((0..3).any(|j| (sigma * yt[j] - direct[j]).abs() > 1e-6));
                }
            }
        }
    }
}

#[test]
fn the_students_target_converts_back_to_the_clean_target() {
    let sched = Schedule::new(ScheduleKind::Linear, 1000).unwrap().with_shift(ShiftKind::Revert);
    let (mu, sigma) = ([2.0, -1.0], 0.6);
    let (y_t, yt) = ([0.4, -1.3], [1.1, 0.25]);
    for pred in [Prediction::V, Prediction::X0] {
        for t in [3, 250, 1000] {
            let mut f = [0f32; 2];
            student_target(pred, &sched, t, sigma, &y_t, &yt, &mut f);
            let x_t: Vec<f64> = (0..2).map(|j| sigma * y_t[j] + sched.shift_fraction(t) * mu[j]).collect();
            let mut x0: Vec<f64> = f.iter().map(|&v| v as f64).collect();
            if let Some(c) = pred.to_x0(&sched, t, 1.0) {
                c.apply(&x_t, &mu, sigma, &mut x0);
            }
            for j in 0..2 {
                assert!(
                    (x0[j] - sigma * yt[j]).abs() < 1e-5,
                    "{pred:?} t {t}: {} vs {}",
                    x0[j],
                    sigma * yt[j]
                );
            }
        }
    }
}

#[test]
fn the_weight_is_truncated_snr_on_the_clean_error() {
    let sched = Schedule::new(ScheduleKind::Linear, 1000).unwrap();
    for t in [1, 100, 400, 1000] {
        let abar = sched.abar(t);
        let snr = abar / (1.0 - abar);
        // weight times the type's squared error in dy_0 = max(snr, 1) |dy_0|^2
        let (sigma, dy) = (0.5, 0.3);
        let x0_err = (sigma * dy) * (sigma * dy);
        let v_err = (dy / (1.0 - abar).sqrt()).powi(2);
        let want = snr.max(1.0) * dy * dy;
        assert!(
            (distill_weight(Prediction::X0, &sched, t, sigma) * x0_err - want).abs() < 1e-9 * want.max(1.0)
        );
        assert!(
            (distill_weight(Prediction::V, &sched, t, sigma) * v_err - want).abs() < 1e-9 * want.max(1.0)
        );
    }
}

/// A consistency move re-noises the clean prediction by the forward process itself: from any
/// state at t, `x_s` is `noise_to(s, xhat_0, eps)` for the move's noise, and the move to 0 is
/// `xhat_0`.
#[test]
fn a_consistency_move_is_the_forward_process_from_the_clean_prediction() {
    for shift in [ShiftKind::Eta, ShiftKind::Revert] {
        let sched = Schedule::new(ScheduleKind::Linear, 1000).unwrap().with_shift(shift);
        let (mu, sigma, x0, z) = ([2.0, -1.0], 0.6, [0.3, 1.2], [0.7, -0.4]);
        for (t, s) in [(1000, 500), (500, 1), (64, 63), (250, 0)] {
            let c = StepCoeffs::consistency(&sched, t, s);
            let mut want = [0.0; 2];
            noise_to(&sched, s, &x0, &mu, sigma, &z, &mut want);
            if s == 0 {
                assert_eq!(want, x0);
            }
            for j in 0..2 {
                // the state at t is not kept, whatever it is
                let got = c.a_x0 * x0[j] + c.a_xt * 123.0 + c.a_mu * mu[j] + c.noise * sigma * z[j];
                assert!((got - want[j]).abs() < 1e-12, "{shift:?} {t}->{s} [{j}]: {got} vs {}", want[j]);
            }
        }
    }
}

/// A consistency round trains on every adjacent pair of the teacher's grid, and refuses a
/// student grid that is not on it.
#[test]
fn consistency_pairs_cover_the_teachers_grid_and_hold_the_students() {
    let sched = Schedule::new(ScheduleKind::Linear, 1000).unwrap();
    let p = consistency::pairs(&sched, 8, 2, Spacing::Trailing).unwrap();
    assert_eq!(
        p,
        [(1000, 875), (875, 750), (750, 625), (625, 500), (500, 375), (375, 250), (250, 125), (125, 0)]
    );
    assert_eq!(consistency::pairs(&sched, 8, 1, Spacing::Trailing).unwrap(), p);
    let e = consistency::pairs(&sched, 8, 3, Spacing::Trailing).unwrap_err().to_string();
    assert!(e.contains("--to 3") && e.contains("not on the teacher's 8-step grid"), "{e}");
    let mut c = cfg(8, 3);
    c.method = DistillMethod::Consistency;
    assert!(c.rounds().unwrap_err().to_string().contains("not a multiple of --to 3"));
    c.to = 2;
    assert_eq!(c.rounds().unwrap(), [8]);
    // the weight makes every step's loss the squared error of yhat_0
    for t in [1, 400, 1000] {
        let (abar, sigma, dy) = (sched.abar(t), 0.5, 0.3);
        let v_err = (dy / (1.0 - abar).sqrt()).powi(2);
        assert!((consistency::weight(Prediction::V, &sched, t, sigma) * v_err - dy * dy).abs() < 1e-12);
        let x0_err = (sigma * dy) * (sigma * dy);
        assert!((consistency::weight(Prediction::X0, &sched, t, sigma) * x0_err - dy * dy).abs() < 1e-12);
    }
}
