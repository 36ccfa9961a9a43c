//! Task metrics on hand-made cases (SPEC §4): accuracy, confusion, spurious rate, energy
//! distance (exactness, invariance and the analytic value for 1-D Gaussians).

use dmc::rng::PhiloxStream;
use dmc::task::metrics::{confusion_matrix, energy_distance, energy_distance_bounded, Metrics};

fn names(k: usize) -> Vec<String> {
    (0..k).map(|i| format!("m{i}")).collect()
}

fn gaussian(n: usize, mean: f64, seed: u64) -> Vec<f32> {
    let mut r = PhiloxStream::new(seed, 1);
    (0..n).map(|_| (mean + r.normal()) as f32).collect()
}

/// `E|Z|` for `Z ~ N(mu, s^2)`.
fn mean_abs_normal(mu: f64, s: f64) -> f64 {
    let phi = |z: f64| 0.5 * libm::erfc(-z / std::f64::consts::SQRT_2);
    s * (2.0 / std::f64::consts::PI).sqrt() * (-mu * mu / (2.0 * s * s)).exp()
        + mu * (1.0 - 2.0 * phi(-mu / s))
}

#[test]
fn samples_equal_to_held_out_give_zero_distance_and_full_accuracy() {
    let x: Vec<f32> = (0..40).map(|i| (i as f32 * 0.37).sin()).collect(); // 20 rows of D = 2
    let labels: Vec<u32> = (0..20).map(|i| i % 2).collect();
    let m = Metrics::classify("t", &names(2), &labels, &labels, Some(&[false; 20])).unwrap();
    let m = m.with_energy(&x, &labels, &x, &labels, 2);
    assert_eq!((m.accuracy, m.pooled_accuracy), (1.0, 1.0));
    assert_eq!(m.spurious_rate, Some(0.0));
    assert_eq!(m.energy_distance, Some(0.0));
    assert_eq!(m.energy_distance_all, Some(0.0));
    assert_eq!(m.confusion, vec![vec![10, 0], vec![0, 10]]);
    assert_eq!(m.per_mode[1].held_out, 10);
}

#[test]
fn mode_0_samples_labelled_as_mode_1_give_zero_accuracy() {
    let req = vec![0u32; 8];
    let lab = vec![1u32; 8];
    let m = Metrics::classify("t", &names(3), &req, &lab, None).unwrap();
    assert_eq!(m.per_mode[0].accuracy, Some(0.0));
    assert_eq!(m.accuracy, 0.0);
    assert_eq!(m.confusion, vec![vec![0, 8, 0], vec![0; 3], vec![0; 3]]);
    assert_eq!(m.per_mode[1].accuracy, None, "mode 1 was never requested");
    assert_eq!(m.per_mode[1].count, 0);
    assert_eq!(m.spurious_rate, None);
}

#[test]
fn accuracy_is_averaged_per_mode_and_pooled() {
    // Mode 0: 3 of 4 right; mode 1: 1 of 1 right. Per-mode mean 0.875, pooled 0.8.
    let req = [0, 0, 0, 0, 1];
    let lab = [0, 0, 0, 1, 1];
    let spur = [true, false, false, false, true];
    let m = Metrics::classify("t", &names(2), &req, &lab, Some(&spur)).unwrap();
    assert_eq!(m.per_mode[0].accuracy, Some(0.75));
    assert!((m.accuracy - 0.875).abs() < 1e-12);
    assert!((m.pooled_accuracy - 0.8).abs() < 1e-12);
    assert_eq!(m.per_mode[0].spurious_rate, Some(0.25));
    assert_eq!(m.per_mode[1].spurious_rate, Some(1.0));
    assert_eq!(m.spurious_rate, Some(0.625));
    let json: Metrics = serde_json::from_str(&m.to_json()).unwrap();
    assert_eq!(json, m);
    let table = m.to_string();
    assert!(table.contains("m0") && table.contains("0.750") && table.contains("0.625"), "{table}");
}

#[test]
fn bad_inputs_are_errors() {
    assert!(confusion_matrix(&[0, 1], &[0], 2).is_err());
    assert!(confusion_matrix(&[0, 2], &[0, 0], 2).is_err());
    assert!(Metrics::classify("t", &names(2), &[0], &[0], Some(&[true, false])).is_err());
}

#[test]
fn energy_distance_of_one_distribution_is_near_zero() {
    let a = gaussian(2000, 0.0, 1);
    let b = gaussian(2000, 0.0, 2);
    let e = energy_distance(&a, &b, 1);
    // The V-statistic's bias is about E|X-X'| / n per side: 2 * 1.128 / 2000 ~ 0.0011; its sd
    // over 300 simulated replicates is 0.0009, so 0.0012 + 4 sd ~ 0.005 bounds it.
    assert!(e > 0.0 && e < 0.005, "{e}");
}

#[test]
fn energy_distance_of_shifted_gaussians_matches_the_analytic_value() {
    // X ~ N(0,1), Y ~ N(m,1): 2 E|N(m,2)| - 2 E|N(0,2)|.
    // The estimator's sd at n = 2000 per side, over 300 simulated replicates: 0.0184 (m = 0.5),
    // 0.0340 (m = 1), 0.0573 (m = 2), bias under 0.002; it falls as 1/sqrt(n). With n = 10000
    // that is 0.0082 / 0.0152 / 0.0256, and the band is 4 sd: 24%, 11% and 5.3% of the value
    // (it was 0.05 + 10%, i.e. 46% at m = 0.5; n = 20000 would halve it again at 4x the time).
    for (m, sd_2000) in [(0.5, 0.0184), (1.0, 0.0340), (2.0, 0.0573)] {
        let want = 2.0 * mean_abs_normal(m, 2f64.sqrt()) - 2.0 * mean_abs_normal(0.0, 2f64.sqrt());
        let n = 10_000;
        let a = gaussian(n, 0.0, 10);
        let b = gaussian(n, m, 20);
        let got = energy_distance(&a, &b, 1);
        let tol = 4.0 * sd_2000 * (2000.0 / n as f64).sqrt();
        assert!((got - want).abs() < tol, "shift {m}: {got} vs analytic {want} (tolerance {tol})");
    }
}

#[test]
fn energy_distance_is_symmetric_and_translation_invariant() {
    let a: Vec<f32> = gaussian(600, 0.0, 3);
    let b: Vec<f32> = gaussian(400, 0.7, 4);
    let e = energy_distance(&a, &b, 2);
    assert!((e - energy_distance(&b, &a, 2)).abs() < 1e-9);
    let shift = |v: &[f32]| v.iter().map(|x| x + 5.0).collect::<Vec<f32>>();
    assert!((e - energy_distance(&shift(&a), &shift(&b), 2)).abs() < 1e-4);
}

#[test]
fn bounded_energy_distance_subsamples_deterministically() {
    let a = gaussian(5000, 0.0, 5);
    let b = gaussian(5000, 1.0, 6);
    let e1 = energy_distance_bounded(&a, &b, 1, 1000, 7);
    assert_eq!(e1, energy_distance_bounded(&a, &b, 1, 1000, 7));
    assert_eq!(energy_distance_bounded(&a, &a, 1, 1000, 7), 0.0);
    // Subsampling error: the mean shift of 1000-row subsets alone is off by about 0.045.
    let full = energy_distance(&a, &b, 1);
    assert!((e1 - full).abs() < 0.15, "{e1} vs {full}");
}

#[test]
fn energy_distance_does_not_depend_on_the_thread_count() {
    let mut g = PhiloxStream::new(5, 1);
    let a: Vec<f32> = (0..3 * 1500).map(|_| g.normal() as f32).collect();
    let b: Vec<f32> = (0..3 * 700).map(|_| 0.3 + g.normal() as f32).collect();
    let on = |threads: usize| {
        let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
        pool.install(|| energy_distance(&a, &b, 3))
    };
    let one = on(1);
    for threads in [2, 3, 8] {
        assert_eq!(on(threads).to_bits(), one.to_bits(), "{threads} threads");
    }
}
