use super::*;
use crate::sampler::Summary;
use crate::task::Metrics;

/// A line of `method` (scale `scale`, model `model`) from training seed `r` and sampling
/// seed `s` with accuracy `acc` and the task metric `offroad_rate` = `off`.
fn line(method: Method, scale: Option<f64>, model: &str, r: u64, s: u64, acc: f64, off: f64) -> BenchLine {
    BenchLine {
        method,
        scale,
        sampler: None,
        steps: Some(10),
        metrics: Metrics {
            samples: 10,
            accuracy: acc,
            extra: [("offroad_rate".to_string(), off)].into_iter().collect(),
            ..Metrics::default()
        },
        summary: Summary {
            trajectories: 10,
            counts_per_mode: vec![10],
            steps: 10,
            forward_rows: 100,
            backward_rows: 0,
            seconds: 0.01,
            trajectory_steps_per_second: 0.0,
            backend: String::new(),
        },
        model: model.into(),
        only_mode: None,
        run: RunId {
            training_seed: Some(r),
            model_hash: format!("sha256:{model}{r}"),
            sampling_seed: Some(s),
            options: "{}".into(),
        },
    }
}

fn stat(lines: &[BenchLine]) -> SeedStat {
    let refs: Vec<&BenchLine> = lines.iter().collect();
    seed_stat(&refs, |l| Some(l.metrics.accuracy)).unwrap()
}

#[test]
fn configurations_group_by_everything_but_the_seeds() {
    let c = |r, s| line(Method::Coupled, None, "m", r, s, 0.5, 0.1);
    let mut other = c(0, 0);
    other.run.options = "{\"per_mode\":3}".into();
    let lines = [c(0, 0), c(1, 0), line(Method::Cg, Some(1.0), "u", 0, 0, 0.4, 0.2), c(2, 1), other];
    let groups = configurations(&lines);
    assert_eq!(groups.iter().map(Vec::len).collect::<Vec<_>>(), [3, 1, 1]);
    assert_eq!(training_seeds(&groups[0]), [Some(0), Some(1), Some(2)]);
    assert_eq!(sampling_seeds(&groups[0]), [Some(0), Some(1)]);
}

#[test]
fn constant_lines_have_zero_width_and_one_line_none() {
    let lines: Vec<BenchLine> =
        (0..3).flat_map(|r| (0..2).map(move |s| line(Method::Coupled, None, "m", r, s, 0.25, 0.0))).collect();
    let st = stat(&lines);
    assert_eq!((st.mean, st.half_width, st.n, st.over), (0.25, Some(0.0), 3, Some(Over::TrainingSeeds)));
    assert_eq!((st.sampling_half_width, st.sampling_dof, st.lines), (Some(0.0), 3, 6));
    let one = stat(&lines[..1]);
    assert_eq!((one.mean, one.half_width, one.n, one.over), (0.25, None, 1, None));
}

#[test]
fn seeds_give_exactly_the_t_interval() {
    // two training seeds, accuracies 0.4 and 0.6: mean 0.5, s = 0.1 sqrt(2), half width
    // t_(0.975, 1) s / sqrt(2) = 12.7062 * 0.1
    let two =
        [line(Method::Coupled, None, "m", 0, 0, 0.4, 0.0), line(Method::Coupled, None, "m", 1, 0, 0.6, 0.0)];
    let st = stat(&two);
    assert!((st.mean - 0.5).abs() < 1e-15);
    assert!((st.half_width.unwrap() - 1.2706204736174707).abs() < 1e-9, "{st:?}");
    assert_eq!((st.n, st.over, st.sampling_half_width), (2, Some(Over::TrainingSeeds), None));
    // three training seeds 1, 2, 6: mean 3, s^2 = 7, half width 4.302653 sqrt(7 / 3)
    let three: Vec<BenchLine> = [1.0, 2.0, 6.0]
        .iter()
        .enumerate()
        .map(|(r, &a)| line(Method::Coupled, None, "m", r as u64, 0, a, 0.0))
        .collect();
    let st = stat(&three);
    assert!((st.mean - 3.0).abs() < 1e-15);
    assert!((st.half_width.unwrap() - 4.302652729749464 * (7.0f64 / 3.0).sqrt()).abs() < 1e-9);
    // each training seed's sampling seeds are averaged first: seeds (1, 3) and (5, 7) are
    // means 2 and 6, the interval theirs; the sampling part pools (1, 3) and (5, 7) around
    // them: s_p^2 = (2 + 2) / 2 = 2 over 2 dof, t_(0.975, 2) sqrt(2) / sqrt(4)
    let nested: Vec<BenchLine> = [(0, 0, 1.0), (0, 1, 3.0), (1, 0, 5.0), (1, 1, 7.0)]
        .iter()
        .map(|&(r, s, a)| line(Method::Coupled, None, "m", r, s, a, 0.0))
        .collect();
    let st = stat(&nested);
    assert!((st.mean - 4.0).abs() < 1e-15);
    assert!((st.half_width.unwrap() - 12.706204736174707 * 2.0).abs() < 1e-9, "{st:?}");
    assert!((st.sampling_half_width.unwrap() - 4.302652729749464 * 2f64.sqrt() / 2.0).abs() < 1e-9);
    assert_eq!(st.sampling_dof, 2);
    // one training seed, nine sampling seeds: the t interval over them (8 dof: 2.306004)
    let nine: Vec<BenchLine> =
        (0..9).map(|s| line(Method::Coupled, None, "m", 0, s, s as f64, 0.0)).collect();
    let st = stat(&nine);
    assert_eq!((st.n, st.over), (9, Some(Over::SamplingSeeds)));
    // values 0..8: mean 4, s^2 = 60 / 8 = 7.5
    assert!((st.half_width.unwrap() - 2.306004135204166 * (7.5f64 / 9.0).sqrt()).abs() < 1e-9, "{st:?}");
}

#[test]
fn lines_without_a_training_seed_are_told_apart_by_their_model() {
    // two models of one name, seeds unrecorded, one sampling seed: two training replicates
    let mut two =
        [line(Method::Coupled, None, "m", 0, 0, 0.4, 0.0), line(Method::Coupled, None, "m", 1, 0, 0.6, 0.0)];
    for l in &mut two {
        l.run.training_seed = None;
    }
    let st = stat(&two);
    assert_eq!((st.n, st.over, st.sampling_dof), (2, Some(Over::TrainingSeeds), 0));
    assert!((st.half_width.unwrap() - 1.2706204736174707).abs() < 1e-9, "{st:?}");
    let refs: Vec<&BenchLine> = two.iter().collect();
    assert_eq!(training_seeds(&refs), [None, None]);
    // the same model file twice (another sampling seed): one replicate
    two[1].run.model_hash = two[0].run.model_hash.clone();
    two[1].run.sampling_seed = Some(1);
    let st = stat(&two);
    assert_eq!((st.n, st.over, st.sampling_dof), (2, Some(Over::SamplingSeeds), 1));
}

#[test]
fn interpolation_recovers_a_linear_sweep_and_refuses_an_ambiguous_one() {
    // y = 2 - 3 x along a sweep whose x rises with the scale: any target inside is exact
    let pts: Vec<(f64, f64, f64)> =
        [(100.0, 0.9), (1.0, 0.3), (10.0, 0.6)].iter().map(|&(s, x)| (s, x, 2.0 - 3.0 * x)).collect();
    for (target, bracket) in [(0.45, (1.0, 10.0)), (0.8, (10.0, 100.0)), (0.6, (10.0, 10.0))] {
        let (y, b) = interpolate_at(&pts, target).unwrap();
        assert!((y - (2.0 - 3.0 * target)).abs() < 1e-12, "{target}: {y}");
        assert_eq!(b, bracket);
    }
    let e = interpolate_at(&pts, 0.95).unwrap_err();
    assert!(e.contains("outside") && e.contains("scales 1, 10, 100"), "{e}");
    // non-monotone: x = 0.3, 0.7, 0.5 over scales 1, 10, 100; 0.4 is met once (on the
    // rising part), 0.6 twice (rising and falling), so it is refused with both brackets
    let bent = [(1.0, 0.3, 1.0), (10.0, 0.7, 3.0), (100.0, 0.5, 5.0)];
    let (y, b) = interpolate_at(&bent, 0.4).unwrap();
    assert!((y - 1.5).abs() < 1e-12 && b == (1.0, 10.0), "{y} {b:?}");
    let e = interpolate_at(&bent, 0.6).unwrap_err();
    assert!(
        e.contains("not monotone") && e.contains("between 1 and 10") && e.contains("between 10 and 100"),
        "{e}"
    );
    assert!(interpolate_at(&bent[..1], 0.3).unwrap_err().contains("needs two"));
}

#[test]
fn the_matched_control_pairs_training_seeds() {
    // cg sweep: offroad = 0.5 - 0.5 acc exactly, acc rising with the scale; two training
    // seeds; the coupled model's acc 0.6 / 0.7 and offroad 0.1 / 0.1
    let mut lines = Vec::new();
    for r in 0..2u64 {
        let acc_c = 0.6 + 0.1 * r as f64;
        lines.push(line(Method::Coupled, None, "c", r, 0, acc_c, 0.1));
        lines.push(line(Method::Unimodal, None, "u", r, 0, 0.2, 0.4));
        for (s, a) in [(1.0, 0.4), (10.0, 0.8)] {
            lines.push(line(Method::Cg, Some(s), "u", r, 0, a, 0.5 - 0.5 * a));
        }
    }
    let rows = matched_control(&lines, &["offroad_rate".to_string()]);
    assert_eq!(rows.len(), 1);
    let v = rows[0].outcome.as_ref().unwrap();
    // baseline at 0.6: 0.2, at 0.7: 0.15; differences -0.1 and -0.05
    assert!((v.baseline - 0.175).abs() < 1e-12 && (v.coupled - 0.1).abs() < 1e-12, "{v:?}");
    assert!((v.difference.mean + 0.075).abs() < 1e-12);
    let want = 12.706204736174707 * (0.025f64.powi(2) * 2.0).sqrt() / 2f64.sqrt();
    assert!((v.difference.half_width.unwrap() - want).abs() < 1e-9, "{v:?}");
    assert_eq!(v.brackets, [(1.0, 10.0)]);
    assert_eq!(v.seeds, [Some(0), Some(1)]);
    // one seed: no interval; the unimodal line stands in for cg at 0 (acc 0.2)
    let one: Vec<BenchLine> = lines.iter().filter(|l| l.run.training_seed == Some(0)).cloned().collect();
    let mut low = one.clone();
    low[0].metrics.accuracy = 0.3;
    let rows = matched_control(&low, &["offroad_rate".to_string()]);
    let v = rows[0].outcome.as_ref().unwrap();
    assert_eq!(v.difference.half_width, None);
    assert_eq!(v.brackets, [(0.0, 1.0)]);
    // between (0.2, 0.4) and (0.4, 0.3): 0.35; coupled 0.1
    assert!((v.baseline - 0.35).abs() < 1e-12, "{v:?}");
    // one training seed a side pairs them whatever their values; several with none in
    // common are refused
    let mut other = low.clone();
    other[0].run.training_seed = Some(5);
    let rows = matched_control(&other, &["offroad_rate".to_string()]);
    let v = rows[0].outcome.as_ref().unwrap();
    assert!((v.baseline - 0.35).abs() < 1e-12 && v.seeds == [Some(5)], "{v:?}");
    let mut apart = lines.clone();
    for l in apart.iter_mut().filter(|l| l.method == Method::Coupled) {
        l.run.training_seed = l.run.training_seed.map(|s| s + 2);
    }
    let rows = matched_control(&apart, &["offroad_rate".to_string()]);
    assert!(rows[0].outcome.as_ref().unwrap_err().contains("no training seed in common"));
    // outside the sweep: refused, naming the scales
    let mut high = one;
    high[0].metrics.accuracy = 0.95;
    let rows = matched_control(&high, &["offroad_rate".to_string()]);
    let e = rows[0].outcome.as_ref().unwrap_err();
    assert!(e.contains("outside") && e.contains("scales 0, 1, 10"), "{e}");
}
