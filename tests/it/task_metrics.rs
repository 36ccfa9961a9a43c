//! Task metrics on hand-made cases (docs/tasks.md, "Metrics every task reports" and "Fidelity: precision
//! and recall"): accuracy, confusion, spurious rate, energy
//! distance (exactness, invariance and the analytic value for 1-D Gaussians), improved
//! precision and recall (cases with known answers), covariance eigenvalue ratios (known
//! covariances), and NaN samples reported as NaN.

use dmc::rng::PhiloxStream;
use dmc::task::fidelity::{covariance_eigenvalues_2d, covariance_ratios_2d, precision_recall, PR_K};
use dmc::task::metrics::{
    confusion_matrix, energy_distance, energy_distance_bounded, Metrics, FIDELITY_MIN_ROWS,
};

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

fn normals(n: usize, seed: u64, scale: f64, shift: f64) -> Vec<f32> {
    let mut g = PhiloxStream::new(seed, 2);
    (0..n).map(|_| (shift + scale * g.normal()) as f32).collect()
}

#[test]
fn precision_and_recall_of_identical_sets_are_one() {
    for d in [1, 2, 160] {
        let x = normals(300 * d, 11, 1.0, 0.0);
        let pr = precision_recall(&x, &x, d, PR_K).unwrap();
        assert_eq!((pr.precision, pr.recall, pr.n), (1.0, 1.0, 300), "D = {d}");
    }
}

#[test]
fn precision_and_recall_of_far_apart_sets_are_zero() {
    for d in [2, 160] {
        let a = normals(200 * d, 12, 1.0, 0.0);
        let b = normals(200 * d, 13, 1.0, 100.0);
        let pr = precision_recall(&a, &b, d, PR_K).unwrap();
        assert_eq!((pr.precision, pr.recall), (0.0, 0.0), "D = {d}");
    }
}

#[test]
fn a_collapsed_copy_has_full_precision_and_low_recall() {
    // 500 data points; the samples are 10 of them, each repeated 50 times: every sample is a
    // data point (precision 1), but the samples' balls have radius 0 (their 5 nearest
    // neighbours are copies), so they cover exactly the 10 points they sit on.
    let d = 2;
    let data = normals(500 * d, 14, 1.0, 0.0);
    let samples: Vec<f32> = (0..500).flat_map(|i| data[(i % 10) * d..(i % 10 + 1) * d].to_vec()).collect();
    let pr = precision_recall(&samples, &data, d, PR_K).unwrap();
    assert_eq!(pr.precision, 1.0);
    assert_eq!(pr.recall, 10.0 / 500.0);
    // A narrow copy (the data shrunk 10x around its mean) is mostly precise, and recalls little.
    let narrow: Vec<f32> = data.iter().map(|v| 0.1 * v).collect();
    let pr = precision_recall(&narrow, &data, d, PR_K).unwrap();
    assert!(pr.precision > 0.95 && pr.recall < 0.2, "{pr:?}");
}

#[test]
fn precision_and_recall_match_a_hand_count() {
    // 1-D, k = 1: every data ball has radius 1. Samples 0.5, 2.2, 3, 4.1 lie in one, 10 and 100
    // do not: precision 4/6. Sample radii (nearest other sample): 1.7, 0.8, 0.8, 1.1, 5.9, 90;
    // every data point 0..5 is within one of them: recall 1.
    let data = [0.0f32, 1.0, 2.0, 3.0, 4.0, 5.0];
    let samples = [0.5f32, 10.0, 2.2, 3.0, 100.0, 4.1];
    let pr = precision_recall(&samples, &data, 1, 1).unwrap();
    assert_eq!((pr.precision, pr.recall, pr.n), (4.0 / 6.0, 1.0, 6));
    // k = 2 on the same points: data radii 1 (0 and 5: 2), so 10 and 100 still miss.
    let pr = precision_recall(&samples, &data, 1, 2).unwrap();
    assert_eq!(pr.precision, 4.0 / 6.0);
}

#[test]
fn precision_and_recall_use_the_first_min_rows_and_need_more_than_k() {
    let d = 3;
    let a = normals(40 * d, 15, 1.0, 0.0);
    let b = normals(1000 * d, 16, 1.0, 0.5);
    let pr = precision_recall(&a, &b, d, PR_K).unwrap();
    assert_eq!(pr.n, 40);
    assert_eq!(Some(pr), precision_recall(&a, &b[..40 * d], d, PR_K));
    assert_eq!(
        Some(pr),
        precision_recall(&a, &b[..41 * d], d, PR_K).map(|mut p| {
            p.n = 40;
            p
        })
    );
    assert!(precision_recall(&a[..PR_K * d], &b, d, PR_K).is_none(), "n = k has no k-th neighbour");
    assert!(precision_recall(&a[..(PR_K + 1) * d], &b, d, PR_K).is_some());
}

#[test]
fn precision_and_recall_do_not_depend_on_the_thread_count() {
    let d = 160;
    let a = normals(400 * d, 17, 1.0, 0.0);
    let b = normals(300 * d, 18, 1.0, 0.0); // same distribution: neither 0 nor 1 in D = 160
    let on = |threads: usize| {
        let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
        pool.install(|| precision_recall(&a, &b, d, PR_K).unwrap())
    };
    let one = on(1);
    assert!(one.precision > 0.0 && one.precision < 1.0 && one.recall > 0.0 && one.recall < 1.0, "{one:?}");
    for threads in [2, 3, 8] {
        assert_eq!(on(threads), one, "{threads} threads");
    }
}

#[test]
fn covariance_eigenvalues_of_known_sets() {
    // Points +-a u1, +-b u2 (u1, u2 orthonormal, rotated 30 deg): mean 0, covariance
    // (2 a^2 u1 u1' + 2 b^2 u2 u2') / 3, eigenvalues 2 a^2 / 3 and 2 b^2 / 3.
    let (c, s) = (30f64.to_radians().cos(), 30f64.to_radians().sin());
    let set = |a: f64, b: f64| -> Vec<f32> {
        [[a * c, a * s], [-a * c, -a * s], [-b * s, b * c], [b * s, -b * c]]
            .iter()
            .flat_map(|p| [p[0] as f32, p[1] as f32])
            .collect()
    };
    let e = covariance_eigenvalues_2d(&set(3.0, 1.0));
    assert!((e[0] - 6.0).abs() < 1e-5 && (e[1] - 2.0 / 3.0).abs() < 1e-5, "{e:?}");
    // samples twice as wide along the major axis, half along the minor: ratios 4 and 1/4
    let r = covariance_ratios_2d(&set(6.0, 0.5), &set(3.0, 1.0));
    assert!((r[0] - 4.0).abs() < 1e-5 && (r[1] - 0.25).abs() < 1e-5, "{r:?}");
    // a shifted copy has ratios 1
    let shifted: Vec<f32> = set(3.0, 1.0).iter().map(|v| v + 7.0).collect();
    let r = covariance_ratios_2d(&shifted, &set(3.0, 1.0));
    assert!((r[0] - 1.0).abs() < 1e-5 && (r[1] - 1.0).abs() < 1e-5, "{r:?}");
    // a Gaussian of covariance [[4, 1], [1, 2]]: eigenvalues 3 +- sqrt 2
    let z = normals(2 * 20000, 19, 1.0, 0.0);
    let x: Vec<f32> = z
        .chunks_exact(2)
        .flat_map(|p| {
            // Cholesky factor of [[4, 1], [1, 2]]: [[2, 0], [0.5, sqrt(1.75)]]
            let (u, v) = (p[0] as f64, p[1] as f64);
            [(2.0 * u) as f32, (0.5 * u + 1.75f64.sqrt() * v) as f32]
        })
        .collect();
    let e = covariance_eigenvalues_2d(&x);
    let want = [3.0 + 2f64.sqrt(), 3.0 - 2f64.sqrt()];
    assert!((e[0] - want[0]).abs() < 0.1 && (e[1] - want[1]).abs() < 0.05, "{e:?} vs {want:?}");
    assert!(covariance_eigenvalues_2d(&[1.0, 2.0])[0].is_nan(), "one point has no covariance");
}

#[test]
fn nan_samples_give_nan_metrics_not_zero() {
    let mut a = gaussian(200, 0.0, 30);
    let b = gaussian(200, 0.0, 31);
    a[7] = f32::NAN;
    assert!(energy_distance(&a, &b, 1).is_nan());
    assert!(energy_distance(&a, &a, 1).is_nan(), "identical NaN sets are not at distance 0");
    let pr = precision_recall(&a, &b, 1, PR_K).unwrap();
    assert!(pr.precision.is_nan() && pr.recall.is_nan(), "{pr:?}");
    let mut c = normals(2 * 100, 32, 1.0, 0.0);
    c[3] = f32::NAN;
    assert!(covariance_ratios_2d(&c, &normals(2 * 100, 33, 1.0, 0.0)).iter().all(|r| r.is_nan()));

    // through Metrics: the per-mode numbers and their means are NaN, the table says so, and
    // JSON (which writes NaN as null) reads back
    let labels = vec![0u32; 200];
    let m = Metrics::classify("t", &names(1), &labels, &labels, None).unwrap();
    let mut m = m.with_energy(&a, &labels, &b, &labels, 1).with_fidelity(&a, &labels, &b, &labels, 1);
    assert!(m.per_mode[0].energy_distance.unwrap().is_nan() && m.energy_distance.unwrap().is_nan());
    assert!(m.per_mode[0].precision.unwrap().is_nan() && m.recall.unwrap().is_nan());
    m.extra.insert("min_ade".into(), f64::NAN);
    let table = m.to_string();
    assert!(table.contains("NaN") && !table.contains("0.0000"), "{table}");
    let back: Metrics = serde_json::from_str(&m.to_json()).unwrap();
    assert!(back.extra["min_ade"].is_nan());
    assert_eq!(back.energy_distance, None, "JSON null, never 0");
}

#[test]
fn fidelity_is_per_mode_and_capped_rows_are_the_first_ones() {
    // mode 0: samples equal to the held-out rows; mode 1: samples far away
    let d = 2;
    let h = normals(2 * 60, 40, 1.0, 0.0);
    let far: Vec<f32> = h.iter().map(|v| v + 50.0).collect();
    let mut x = h.clone();
    x.extend(&far);
    let labels: Vec<u32> = (0..120).map(|i| (i >= 60) as u32).collect();
    let mut held = h.clone();
    held.extend(&h);
    let m = Metrics::classify("t", &names(2), &labels, &labels, None).unwrap();
    let m = m.with_fidelity(&x, &labels, &held, &labels, d);
    assert_eq!((m.per_mode[0].precision, m.per_mode[0].recall), (Some(1.0), Some(1.0)));
    assert_eq!((m.per_mode[1].precision, m.per_mode[1].recall), (Some(0.0), Some(0.0)));
    assert_eq!((m.precision, m.recall, m.per_mode[0].fidelity_rows), (Some(0.5), Some(0.5), 60));
    let json: Metrics = serde_json::from_str(&m.to_json()).unwrap();
    assert_eq!(json, m);
    // fewer than FIDELITY_MIN_ROWS rows a side: no numbers (the 5-NN balls would span the set)
    let n = FIDELITY_MIN_ROWS;
    let (x2, l2): (Vec<f32>, Vec<u32>) =
        ([&x[..2 * (n - 1)], &x[2 * 60..2 * (60 + n)]].concat(), [vec![0; n - 1], vec![1; n]].concat());
    let few =
        Metrics::classify("t", &names(2), &l2, &l2, None).unwrap().with_fidelity(&x2, &l2, &held, &labels, d);
    assert_eq!((few.per_mode[0].precision, few.per_mode[1].precision), (None, Some(0.0)));
    assert_eq!((few.per_mode[0].fidelity_rows, few.per_mode[1].fidelity_rows), (0, n));
    let table = m.to_string();
    assert!(table.contains("prec") && table.contains("recall"), "{table}");
    // pooled, modes ignored: held-out is mode 0's rows twice, the samples half on them, half far
    assert_eq!((m.precision_all, m.recall_all), (Some(0.5), Some(1.0)));
    assert!(table.contains("prec/recall (all) 0.500/1.000"), "{table}");
}

#[test]
fn pooled_fidelity_sees_every_mode_of_samples_ordered_by_mode() {
    // an uncontrolled model's samples requested as modes 0, 1 in order, each half of the data
    // mixture: the pooled comparison must not just take the first rows (mode 0's requests)
    let d = 2;
    let a = normals(2 * 100, 7, 1.0, 0.0);
    let b = normals(2 * 100, 8, 1.0, 30.0);
    // held-out rows of both clusters, the samples a then b (ordered by requested mode)
    let held = [a.clone(), b.clone()].concat();
    let x = [a.clone(), b.clone()].concat();
    let labels: Vec<u32> = (0..200).map(|i| (i >= 100) as u32).collect();
    let held_labels = labels.clone();
    let m = Metrics::classify("t", &names(2), &labels, &labels, None).unwrap();
    let m = m.with_fidelity(&x[..2 * 150], &labels[..150], &held, &held_labels, d);
    // 150 samples (100 of a, 50 of b) against 150 held-out rows spread over both: both sides
    // cover both clusters
    let (p, r) = (m.precision_all.unwrap(), m.recall_all.unwrap());
    assert!(p > 0.9 && r > 0.6, "precision {p}, recall {r}");
    // a collapsed copy (one cluster only) keeps precision and loses recall
    let m = Metrics::classify("t", &names(2), &labels[..100], &labels[..100], None).unwrap();
    let m = m.with_fidelity(&x[..2 * 100], &labels[..100], &held, &held_labels, d);
    let (p, r) = (m.precision_all.unwrap(), m.recall_all.unwrap());
    assert!(p > 0.9 && r < 0.6, "collapsed: precision {p}, recall {r}");
}

#[test]
fn metrics_stored_before_the_fidelity_columns_still_read() {
    // a per-mode entry and a line as older dmc versions wrote them (no precision, recall,
    // covariance ratios or reference)
    let old = r#"{"task":"toy2d","samples":4,"label_names":["a"],"per_mode":[{"mode":0,"name":"a","count":4,
        "accuracy":1.0,"spurious_rate":0.0,"energy_distance":0.5,"held_out":10,"extra":{}}],
        "confusion":[[4]],"accuracy":1.0,"pooled_accuracy":1.0,"spurious_rate":0.0,
        "energy_distance":0.5,"energy_distance_all":0.5,"extra":{}}"#;
    let m: Metrics = serde_json::from_str(old).unwrap();
    assert_eq!((m.precision, m.recall, m.reference.is_none()), (None, None, true));
    assert_eq!((m.per_mode[0].precision, m.per_mode[0].fidelity_rows), (None, 0));
    assert!(!m.to_string().contains("prec"));
}

/// A size that must stay practical: 2000 x 2000 rows of D = 160 (drive's paths).
/// `cargo test --release --test it task_metrics:: -- --ignored --nocapture` prints the time.
#[test]
#[ignore = "timing; run in release"]
fn precision_recall_of_2000_by_2000_rows_of_160_values() {
    let d = 160;
    let a = normals(2000 * d, 50, 1.0, 0.0);
    let b = normals(2000 * d, 51, 1.0, 0.0);
    let t = std::time::Instant::now();
    let pr = precision_recall(&a, &b, d, PR_K).unwrap();
    let s = t.elapsed().as_secs_f64();
    println!("2000 x 2000, D = 160, {} threads: {s:.2} s, {pr:?}", rayon::current_num_threads());
    assert_eq!(pr.n, 2000);
}
