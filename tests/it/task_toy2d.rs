//! toy2d (docs/tasks.md, "toy2d"): deterministic generation, weights, labeller, spurious region,
//! the guidance surrogate, evaluation and the plot.

use dmc::data::RowContext;
use dmc::task::toy2d::{Toy2d, CENTRES, REGION, SIGMA_R, SIGMA_T, WEIGHTS};
use dmc::task::{task_by_name, Samples, Task};

#[test]
fn generation_is_deterministic_and_a_prefix() {
    let t = Toy2d::new();
    let a = t.generate(3000, 11).unwrap();
    assert_eq!(a, t.generate(3000, 11).unwrap());
    assert_ne!(a.x, t.generate(3000, 12).unwrap().x);
    let short = t.generate(1000, 11).unwrap();
    assert_eq!(short.x[..], a.x[..2000]);
    assert_eq!(short.labels[..], a.labels[..1000]);
    a.validate_for(2, 4).unwrap();
    assert_eq!(a.label_names, vec!["NE", "NW", "SW", "SE"]);
}

#[test]
fn weights_match_within_sampling_error_and_one_mode_is_rare() {
    let n = 40_000usize;
    let d = Toy2d::new().generate(n, 3).unwrap();
    let counts = d.mode_counts();
    for (l, (&c, &w)) in counts.iter().zip(&WEIGHTS).enumerate() {
        let p = c as f64 / n as f64;
        let se = (w * (1.0 - w) / n as f64).sqrt();
        assert!((p - w).abs() < 4.0 * se, "mode {l}: frequency {p} vs weight {w}");
    }
    assert!(WEIGHTS.iter().any(|&w| w <= 0.10));
    assert!((counts[3] as f64 / n as f64) <= 0.10);
    assert!((WEIGHTS.iter().sum::<f64>() - 1.0).abs() < 1e-12);
}

#[test]
fn data_lie_in_their_own_mode_region_with_the_stated_shape() {
    let d = Toy2d::new().generate(20_000, 5).unwrap();
    for (i, row) in d.x.chunks_exact(2).enumerate() {
        assert!(!Toy2d::is_spurious(row), "row {i} {row:?} is outside every region");
    }
    // Per mode: mean near the centre; radial and tangential spreads ordered as defined
    // (truncation at 3 sigma shrinks each by about 3%).
    for l in 0..4u32 {
        let rows = d.rows_of(l);
        let n = rows.len() as f64 / 2.0;
        let c = CENTRES[l as usize];
        let r = [c[0] / c[0].hypot(c[1]), c[1] / c[0].hypot(c[1])];
        let (mut m, mut sr, mut st) = ([0.0f64; 2], 0.0, 0.0);
        for p in rows.chunks_exact(2) {
            let dx = [p[0] as f64 - c[0], p[1] as f64 - c[1]];
            m[0] += dx[0] / n;
            m[1] += dx[1] / n;
            sr += (dx[0] * r[0] + dx[1] * r[1]).powi(2) / n;
            st += (-dx[0] * r[1] + dx[1] * r[0]).powi(2) / n;
        }
        assert!(m[0].abs() < 0.05 && m[1].abs() < 0.05, "mode {l} mean offset {m:?}");
        assert!((sr.sqrt() / SIGMA_R - 0.97).abs() < 0.05, "mode {l} radial sd {}", sr.sqrt());
        assert!((st.sqrt() / SIGMA_T - 0.97).abs() < 0.05, "mode {l} tangential sd {}", st.sqrt());
    }
}

#[test]
fn labeller_on_constructed_points() {
    let t = Toy2d::new();
    for (l, c) in CENTRES.iter().enumerate() {
        let p = [c[0] as f32, c[1] as f32];
        assert_eq!(t.label(&p, RowContext::none()), l as u32);
        assert!(!Toy2d::is_spurious(&p));
        // 2.9 sigma out along the long (tangential) axis is still inside.
        let tang = [-c[1] / c[0].hypot(c[1]), c[0] / c[0].hypot(c[1])];
        let q = [(c[0] + 2.9 * SIGMA_T * tang[0]) as f32, (c[1] + 2.9 * SIGMA_T * tang[1]) as f32];
        assert_eq!(t.label(&q, RowContext::none()), l as u32);
        assert!(!Toy2d::is_spurious(&q));
        // 3.1 sigma out along the short (radial) axis is spurious.
        let s = 1.0 + 3.1 * SIGMA_R / c[0].hypot(c[1]);
        assert!(Toy2d::is_spurious(&[(c[0] * s) as f32, (c[1] * s) as f32]));
    }
    // Between modes: edge midpoints, the origin, and points between two neighbours.
    for p in
        [[0.0, 2.0], [-2.0, 0.0], [0.0, -2.0], [2.0, 0.0], [0.0, 0.0], [0.0, 3.0], [1.0, 1.0], [4.0, 4.0]]
    {
        assert!(Toy2d::is_spurious(&p), "{p:?} should be spurious");
    }
}

#[test]
fn mode_regions_are_separated_by_empty_space() {
    // The smallest distance between points of different 3-sigma ellipses, by dense sampling.
    let ellipse = |l: usize| -> Vec<[f64; 2]> {
        let c = CENTRES[l];
        let n = c[0].hypot(c[1]);
        let (r, t) = ([c[0] / n, c[1] / n], [-c[1] / n, c[0] / n]);
        (0..2000)
            .map(|i| {
                let a = i as f64 / 2000.0 * std::f64::consts::TAU;
                let (u, v) = (REGION * SIGMA_R * a.cos(), REGION * SIGMA_T * a.sin());
                [c[0] + u * r[0] + v * t[0], c[1] + u * r[1] + v * t[1]]
            })
            .collect()
    };
    let mut gap = f64::INFINITY;
    for a in 0..4 {
        for b in a + 1..4 {
            for p in ellipse(a) {
                for q in ellipse(b) {
                    gap = gap.min((p[0] - q[0]).hypot(p[1] - q[1]));
                }
            }
        }
    }
    assert!(gap > 1.5, "closest points of two mode regions are {gap} apart");
}

#[test]
fn soft_posterior_agrees_with_the_labeller_and_its_gradient_is_exact() {
    let t = Toy2d::new();
    let d = t.generate(500, 9).unwrap();
    for (row, &l) in d.x.chunks_exact(2).zip(&d.labels) {
        let x = [row[0] as f64, row[1] as f64];
        let best = (0..4u32)
            .map(|m| (m, t.soft_log_posterior(&x, m, RowContext::none()).0))
            .fold((0, f64::NEG_INFINITY), |a, b| if b.1 > a.1 { b } else { a });
        assert_eq!(best.0, l);
    }
    // Posteriors sum to one; the gradient matches central differences.
    for x in [[0.3, 0.7], [2.1, -1.5], [-1.0, 2.5], [0.0, 0.0]] {
        let total: f64 = (0..4).map(|m| t.soft_log_posterior(&x, m, RowContext::none()).0.exp()).sum();
        assert!((total - 1.0).abs() < 1e-12);
        for m in 0..4 {
            let (_, g) = t.soft_log_posterior(&x, m, RowContext::none());
            for i in 0..2 {
                let h = 1e-6;
                let (mut a, mut b) = (x, x);
                a[i] += h;
                b[i] -= h;
                let fd = (t.soft_log_posterior(&a, m, RowContext::none()).0
                    - t.soft_log_posterior(&b, m, RowContext::none()).0)
                    / (2.0 * h);
                assert!(
                    (fd - g[i]).abs() < 1e-5 * (1.0 + fd.abs()),
                    "x {x:?} mode {m} dim {i}: {fd} vs {}",
                    g[i]
                );
            }
        }
    }
}

#[test]
fn evaluating_held_out_data_as_samples_is_perfect() {
    let t = Toy2d::new();
    let (train, held) = t.generate(4000, 1).unwrap().split(0.5, 2).unwrap();
    let m = t.evaluate(&Samples::new(&held.x, &held.labels), &held).unwrap();
    assert_eq!(m.accuracy, 1.0);
    assert_eq!(m.spurious_rate, Some(0.0));
    assert!(m.energy_distance.unwrap() < 1e-9);
    assert_eq!((m.precision, m.recall), (Some(1.0), Some(1.0)));
    for pm in &m.per_mode {
        let r = pm.cov_ratio.as_ref().unwrap();
        assert!((r[0] - 1.0).abs() < 1e-9 && (r[1] - 1.0).abs() < 1e-9, "{}: {r:?}", pm.name);
        assert_eq!(pm.fidelity_rows, pm.held_out);
    }
    // An independent draw of the same distribution is close but not identical.
    let m2 = t.evaluate(&Samples::new(&train.x, &train.labels), &held).unwrap();
    assert!(m2.energy_distance.unwrap() < 0.05, "{m2}");
    assert!(m2.energy_distance.unwrap() > 0.0);
    assert!(m2.precision.unwrap() > 0.9 && m2.recall.unwrap() > 0.9, "{m2}");
    assert!(m2.precision.unwrap() < 1.0, "{m2}");
    for pm in &m2.per_mode {
        let r = pm.cov_ratio.as_ref().unwrap();
        assert!((r[0] - 1.0).abs() < 0.2 && (r[1] - 1.0).abs() < 0.2, "{}: {r:?}", pm.name);
    }
    // Samples squeezed to 1/10 of their spread around each mode's centre: precise, but they
    // recall little of the data and their covariance ratios are 1/100.
    let squeezed: Vec<f32> = train
        .x
        .chunks_exact(2)
        .zip(&train.labels)
        .flat_map(|(p, &l)| {
            let c = dmc::task::toy2d::CENTRES[l as usize];
            [(c[0] + 0.1 * (p[0] as f64 - c[0])) as f32, (c[1] + 0.1 * (p[1] as f64 - c[1])) as f32]
        })
        .collect();
    let m4 = t.evaluate(&Samples::new(&squeezed, &train.labels), &held).unwrap();
    assert!(m4.precision.unwrap() > 0.95 && m4.recall.unwrap() < 0.3, "{m4}");
    let r = m4.cov_ratio.as_ref().unwrap();
    assert!(r.iter().all(|r| (r - 0.01).abs() < 0.003), "{r:?}");
    // Requesting every sample as NE while they come from their own modes: accuracy = NE's share.
    let all_ne = vec![0u32; held.len()];
    let m3 = t.evaluate(&Samples::new(&held.x, &all_ne), &held).unwrap();
    let share = held.mode_counts()[0] as f64 / held.len() as f64;
    assert!((m3.per_mode[0].accuracy.unwrap() - share).abs() < 1e-12);
    assert_eq!(m3.confusion[0].iter().sum::<u64>(), held.len() as u64);
    assert!(m3.per_mode[0].energy_distance.unwrap() > 1.0);
    assert!(m3.to_string().contains("NE"));
}

#[test]
fn the_data_reference_is_a_second_draw_scored_like_samples() {
    let t = Toy2d::new();
    let held = t.generate(2000, 1).unwrap();
    let r = dmc::eval::reference_metrics(&t, &held, 2, &[100, 50, 0, 0]).unwrap();
    // rates on the whole draw; distances on the first rows of each mode, the model's counts
    assert_eq!((r.samples, r.accuracy, r.spurious_rate), (2000, 1.0, Some(0.0)));
    assert_eq!(r.per_mode[0].held_out, held.mode_counts()[0]);
    assert_eq!((r.per_mode[0].fidelity_rows, r.per_mode[1].fidelity_rows), (100, 50));
    assert_eq!((r.per_mode[2].fidelity_rows, r.per_mode[2].precision), (0, None), "not compared");
    assert_eq!(r.per_mode[2].energy_distance, None);
    assert!(r.per_mode[2].accuracy == Some(1.0) && r.per_mode[2].count > 0);
    assert!(r.precision.unwrap() > 0.85 && r.recall.unwrap() > 0.85, "{r}");
    assert!(r.energy_distance.unwrap() > 0.0, "another draw, not a copy: {r}");
    assert_eq!(r, dmc::eval::reference_metrics(&t, &held, 2, &[100, 50, 0, 0]).unwrap());
}

#[test]
fn a_nan_sample_makes_its_modes_distances_nan_not_zero() {
    let t = Toy2d::new();
    let held = t.generate(800, 1).unwrap();
    let mut x = held.x.clone();
    x[0] = f32::NAN; // row 0, of mode held.labels[0]
    let m = t.evaluate(&Samples::new(&x, &held.labels), &held).unwrap();
    let l = held.labels[0] as usize;
    let pm = &m.per_mode[l];
    assert!(pm.energy_distance.unwrap().is_nan(), "{m}");
    assert!(pm.precision.unwrap().is_nan() && pm.recall.unwrap().is_nan(), "{m}");
    assert!(pm.cov_ratio.as_ref().unwrap().iter().all(|r| r.is_nan()), "{m}");
    assert!(m.energy_distance.unwrap().is_nan() && m.precision.unwrap().is_nan(), "means carry it");
    assert!(m.energy_distance_all.unwrap().is_nan());
    assert!(pm.spurious_rate.unwrap() > 0.0, "a NaN point is in no mode's region");
    // the other modes are untouched
    let other = &m.per_mode[(l + 1) % 4];
    assert_eq!((other.precision, other.recall), (Some(1.0), Some(1.0)));
    assert!(m.to_string().contains("NaN"));
}

#[test]
fn evaluate_rejects_bad_shapes() {
    let t = Toy2d::new();
    let held = t.generate(100, 1).unwrap();
    assert!(t.evaluate(&Samples::new(&[0.0; 3], &[0, 1]), &held).is_err());
    assert!(t.evaluate(&Samples::new(&[0.0; 4], &[0, 4]), &held).is_err());
}

#[test]
fn task_by_name_lists_known_tasks() {
    assert_eq!(task_by_name("toy2d").unwrap().dim(), 2);
    let e = task_by_name("nope").err().unwrap().to_string();
    assert!(e.contains("nope") && e.contains("toy2d"), "{e}");
}

#[test]
fn plot_writes_a_png() {
    let t = Toy2d::new();
    let data = t.generate(2000, 4).unwrap();
    // "Samples": data points plus a few spurious ones between modes, requested as mode 1.
    let mut x = t.generate(400, 5).unwrap().x;
    x.extend([0.0, 0.0, 0.1, 2.0, -2.0, 0.2]);
    let mut req: Vec<u32> = (0..400).map(|i| (i % 4) as u32).collect();
    req.extend([1, 1, 1]);
    let dir = tempfile::tempdir().unwrap();
    let path =
        std::env::var("DMC_PLOT_OUT").map(std::path::PathBuf::from).unwrap_or(dir.path().join("toy2d.png"));
    t.plot(&path, &data, &Samples::new(&x, &req)).unwrap();
    let bytes = std::fs::read(&path).unwrap();
    assert_eq!(&bytes[1..4], b"PNG");
    assert!(bytes.len() > 5000);
}
