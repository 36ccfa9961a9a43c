//! drive (docs/tasks.md, "drive"): the labeller at its thresholds, the guidance surrogate,
//! generation (determinism, mode coverage, speed), the references' own metrics, hand-made
//! metric cases, tokens, the controllability set and the plot.

use std::time::Instant;

use dmc::data::{Dataset, RowContext};
use dmc::task::drive::dynamics::{
    self, label, mode_of, rollout, soft_log_posterior, speed_of, steer_of, summary, Speed, State, Steer,
    ACCEL_THRESHOLD, DIM, MODE_NAMES, STEPS, TAU_ACCEL, TAU_HEADING, TURN_THRESHOLD,
};
use dmc::task::drive::geom::{box_corners, boxes_overlap, Area, Polyline};
use dmc::task::drive::scene::{on_road, RoadLayout, Scene, LANE_WIDTH};
use dmc::task::drive::{
    controllability_requests, controllability_set, outcome, scene_of, tokens, Drive, BLIND_FUTURES,
    BLIND_TRIES, FEATURES, F_SPEED, F_TYPE, TOKENS,
};
use dmc::task::{task_by_name, Samples, Task};

/// The step length, as a literal.
const DT_TEST: f64 = 0.1;

/// Constant controls: acceleration `a`, yaw rate `w` at every step.
fn constant(a: f64, w: f64) -> Vec<f32> {
    (0..STEPS).flat_map(|_| [a as f32, w as f32]).collect()
}

/// A yaw rate whose 8-s total is `heading` rad.
fn yaw_for(heading: f64) -> f64 {
    heading / 8.0
}

#[test]
fn mode_order_is_steer_major() {
    assert_eq!(mode_of(Steer::Left, Speed::Accelerate), 0);
    assert_eq!(mode_of(Steer::Left, Speed::Maintain), 2);
    assert_eq!(mode_of(Steer::Right, Speed::Decelerate), 4);
    assert_eq!(mode_of(Steer::Straight, Speed::Maintain), 8);
    assert_eq!(MODE_NAMES[mode_of(Steer::Right, Speed::Accelerate) as usize], "right-accelerate");
    assert_eq!(Drive::new().label_names().len(), 9);
}

#[test]
fn labeller_is_exact_at_and_around_the_thresholds() {
    // The classifications themselves, exactly at the thresholds.
    assert_eq!(steer_of(TURN_THRESHOLD), Steer::Left);
    assert_eq!(steer_of(-TURN_THRESHOLD), Steer::Right);
    assert_eq!(steer_of(TURN_THRESHOLD.next_down()), Steer::Straight);
    assert_eq!(steer_of((-TURN_THRESHOLD).next_up()), Steer::Straight);
    assert_eq!(speed_of(ACCEL_THRESHOLD), Speed::Accelerate);
    assert_eq!(speed_of(-ACCEL_THRESHOLD), Speed::Decelerate);
    assert_eq!(speed_of(ACCEL_THRESHOLD.next_down()), Speed::Maintain);
    assert_eq!(speed_of((-ACCEL_THRESHOLD).next_up()), Speed::Maintain);
    // Control sequences just either side (f32 controls resolve about 1e-7 relative).
    let v0 = Some(5.0);
    let d = 1e-4;
    let cases = [
        (0.0, TURN_THRESHOLD + d, Steer::Left, Speed::Maintain),
        (0.0, TURN_THRESHOLD - d, Steer::Straight, Speed::Maintain),
        (0.0, -TURN_THRESHOLD - d, Steer::Right, Speed::Maintain),
        (0.0, -TURN_THRESHOLD + d, Steer::Straight, Speed::Maintain),
        (ACCEL_THRESHOLD + d, 0.0, Steer::Straight, Speed::Accelerate),
        (ACCEL_THRESHOLD - d, 0.0, Steer::Straight, Speed::Maintain),
        (-ACCEL_THRESHOLD - d, 0.0, Steer::Straight, Speed::Decelerate),
        (-ACCEL_THRESHOLD + d, 0.0, Steer::Straight, Speed::Maintain),
        (1.0, std::f64::consts::FRAC_PI_2, Steer::Left, Speed::Accelerate),
        (-0.55, -1.0, Steer::Right, Speed::Decelerate),
    ];
    for (a, h, st, sp) in cases {
        let x = constant(a, yaw_for(h));
        assert_eq!(label(&x, v0), mode_of(st, sp), "a = {a}, heading = {h}");
        let (hh, aa) = summary(&x, v0);
        assert!((hh - h).abs() < 1e-5 && (aa - a).abs() < 1e-5, "{hh} {aa}");
    }
    // The speed is the rolled-out one: braking past a stop clamps at v = 0.
    let brake = constant(-2.0, 0.0);
    assert_eq!(label(&brake, Some(1.0)), mode_of(Steer::Straight, Speed::Maintain));
    assert_eq!(label(&brake, Some(20.0)), mode_of(Steer::Straight, Speed::Decelerate));
    assert_eq!(rollout(&brake, 1.0)[STEPS].v, 0.0);
}

#[test]
fn the_task_labeller_reads_v0_from_the_row() {
    let t = Drive::new();
    let brake = constant(-2.0, 0.0);
    let mut d = Dataset::new(DIM, brake.clone(), vec![8], 9);
    d.extra.insert("v0".into(), (vec![1], vec![1.0]));
    assert_eq!(t.label(&brake, d.row_context(0)), mode_of(Steer::Straight, Speed::Maintain));
    d.extra.insert("v0".into(), (vec![1], vec![20.0]));
    assert_eq!(t.label(&brake, d.row_context(0)), mode_of(Steer::Straight, Speed::Decelerate));
    // Without v0 the clamp is dropped.
    assert_eq!(t.label(&brake, RowContext::none()), mode_of(Steer::Straight, Speed::Decelerate));
}

#[test]
fn unicycle_rollout_matches_the_definition() {
    let x = constant(1.0, 0.2);
    let s = rollout(&x, 3.0);
    assert_eq!(s.len(), STEPS + 1);
    assert_eq!(s[0], State { p: [0.0, 0.0], theta: 0.0, v: 3.0 });
    let v1 = 3.0 + 0.1;
    let th1 = 0.02f64;
    assert!((s[1].v - v1).abs() < 1e-12 && (s[1].theta - th1).abs() < 1e-9);
    assert!((s[1].p[0] - v1 * th1.cos() * 0.1).abs() < 1e-9);
    assert!((s[1].p[1] - v1 * th1.sin() * 0.1).abs() < 1e-9);
    assert!((s[STEPS].v - 11.0).abs() < 1e-5 && (s[STEPS].theta - 1.6).abs() < 1e-5);
}

/// A small deterministic generator for test inputs (fresh per test via the seed).
fn normals(seed: u64, n: usize) -> Vec<f64> {
    let mut r = dmc::rng::PhiloxStream::new(seed, 7);
    (0..n).map(|_| r.normal()).collect()
}

/// Controls whose sums land near the thresholds: heading `h`, mean acceleration `a`, noisy.
fn near(seed: u64, h: f64, a: f64) -> Vec<f64> {
    let z = normals(seed, DIM);
    (0..STEPS).flat_map(|t| [a + 0.3 * z[2 * t], yaw_for(h) + 0.05 * z[2 * t + 1]]).collect()
}

#[test]
fn surrogate_gradient_matches_finite_differences() {
    let mut worst = 0.0f64;
    for (i, (h, a)) in
        [(0.5, 0.5), (-0.52, -0.48), (0.1, 0.0), (0.6, -0.6), (-0.9, 1.2)].into_iter().enumerate()
    {
        let x = near(100 + i as u64, h, a);
        for target in 0..9u32 {
            let (lp, g) = soft_log_posterior(&x, target, TAU_HEADING, TAU_ACCEL);
            assert!(lp.is_finite() && lp <= 1e-12);
            for j in 0..DIM {
                let e = 1e-5;
                let (mut xp, mut xm) = (x.clone(), x.clone());
                xp[j] += e;
                xm[j] -= e;
                let fd = (soft_log_posterior(&xp, target, TAU_HEADING, TAU_ACCEL).0
                    - soft_log_posterior(&xm, target, TAU_HEADING, TAU_ACCEL).0)
                    / (2.0 * e);
                let err = (fd - g[j]).abs() / (g[j].abs().max(1e-3));
                worst = worst.max(err);
                assert!(err < 1e-4, "target {target}, coordinate {j}: fd {fd} vs analytic {}", g[j]);
            }
        }
    }
    println!("worst relative gradient error {worst:.2e}");
    // Far in a tail the straight class keeps its precision (no 1 - 1 cancellation).
    let x = near(7, -3.0, 3.0);
    let (lp, g) = soft_log_posterior(&x, mode_of(Steer::Straight, Speed::Maintain), TAU_HEADING, TAU_ACCEL);
    let (h, a) = summary(&x, None);
    let expect = -(-h - TURN_THRESHOLD) / TAU_HEADING - (a - ACCEL_THRESHOLD) / TAU_ACCEL;
    assert!((lp - expect).abs() < 1e-6 * expect.abs(), "{lp} vs {expect}");
    assert!((g[1] - DT_TEST / TAU_HEADING).abs() < 1e-9 && (g[0] + DT_TEST / 8.0 / TAU_ACCEL).abs() < 1e-9);
}

#[test]
fn surrogate_probabilities_sum_to_one_and_decide_like_the_labeller_away_from_thresholds() {
    let margin = 4.0;
    let mut checked = 0;
    for seed in 0..400u64 {
        let z = normals(10_000 + seed, 2);
        let x = near(seed, 1.2 * z[0], 1.2 * z[1]);
        let (h, a) = summary(&x, None);
        let p: Vec<f64> = (0..9).map(|m| soft_log_posterior(&x, m, TAU_HEADING, TAU_ACCEL).0.exp()).collect();
        assert!((p.iter().sum::<f64>() - 1.0).abs() < 1e-9);
        let far = (h.abs() - TURN_THRESHOLD).abs() > margin * TAU_HEADING
            && (a.abs() - ACCEL_THRESHOLD).abs() > margin * TAU_ACCEL;
        if far {
            let arg = (0..9).max_by(|&i, &j| p[i].total_cmp(&p[j])).unwrap() as u32;
            let xf: Vec<f32> = x.iter().map(|&v| v as f32).collect();
            assert_eq!(arg, label(&xf, None), "h = {h}, a = {a}");
            checked += 1;
        }
    }
    assert!(checked > 200, "{checked}");
    // And on generated references (whose speed never clamps on the way, or clamps the same).
    let t = Drive::new();
    let d = t.generate(500, 3).unwrap();
    let mut agree = 0;
    for i in 0..d.len() {
        let x: Vec<f64> = d.row(i).iter().map(|&v| v as f64).collect();
        let (h, a) = summary(d.row(i), Some(d.row_context(i).extra("v0").unwrap()[0] as f64));
        if (h.abs() - TURN_THRESHOLD).abs() > margin * TAU_HEADING
            && (a.abs() - ACCEL_THRESHOLD).abs() > margin * TAU_ACCEL
            && label(d.row(i), None) == d.labels[i]
        {
            let arg = (0..9u32)
                .max_by(|&i, &j| {
                    t.soft_log_posterior(&x, i, RowContext::none())
                        .0
                        .total_cmp(&t.soft_log_posterior(&x, j, RowContext::none()).0)
                })
                .unwrap();
            assert_eq!(arg, d.labels[i]);
            agree += 1;
        }
    }
    assert!(agree > 250, "{agree}");
}

#[test]
fn generation_is_deterministic_a_prefix_and_fast() {
    let t = task_by_name("drive").unwrap();
    assert_eq!(t.dim(), 160);
    assert_eq!(t.context_shape(), Some((TOKENS, FEATURES)));
    let a = t.generate(300, 11).unwrap();
    assert_eq!(a, t.generate(300, 11).unwrap());
    let short = t.generate(100, 11).unwrap();
    assert_eq!(short, a.subset(&(0..100).collect::<Vec<_>>()));
    assert_ne!(a.x, t.generate(300, 12).unwrap().x);
    let n = 4000;
    let start = Instant::now();
    let d = t.generate(n, 5).unwrap();
    let rate = n as f64 / start.elapsed().as_secs_f64();
    println!("generation: {rate:.0} scenes/s");
    assert!(rate > 500.0, "{rate} scenes/s");
    d.validate_for(160, 9).unwrap();
}

#[test]
fn generated_data_cover_all_nine_modes() {
    let n = 20_000;
    let d = Drive::new().generate(n, 1).unwrap();
    let counts = d.mode_counts();
    println!("mode frequencies over {n} scenes:");
    for (m, &c) in counts.iter().enumerate() {
        println!("  {:>2} {:<20} {:>6} ({:.2}%)", m, MODE_NAMES[m], c, 100.0 * c as f64 / n as f64);
    }
    let layouts = &d.extra["layout"].1;
    for l in 0..4 {
        let c = layouts.iter().filter(|&&v| v == l as f32).count();
        println!("  layout {l}: {c}");
        assert!(c > 0);
    }
    for (m, &c) in counts.iter().enumerate() {
        assert!(c > 0, "mode {m} ({}) never generated", MODE_NAMES[m]);
    }
}

#[test]
fn references_have_zero_error_and_are_on_road_and_collision_free() {
    let t = Drive::new();
    let d = t.generate(1500, 21).unwrap();
    let rows: Vec<usize> = (0..d.len()).collect();
    let s = Samples { x: &d.x, requested: &d.labels, scenes: Some(&rows) };
    let m = t.evaluate(&s, &d).unwrap();
    println!("{m}");
    assert_eq!(m.extra["offroad_rate"], 0.0);
    assert_eq!(m.extra["collision_rate"], 0.0);
    assert_eq!(m.extra["min_ade"], 0.0);
    assert_eq!(m.extra["min_fde"], 0.0);
    assert_eq!(m.extra["acc_st"], 1.0);
    assert_eq!(m.extra["acc_sp"], 1.0);
    assert_eq!(m.accuracy, 1.0);
    // fidelity on the rolled-out paths: the data against itself is the ceiling, 1 / 1
    assert_eq!((m.precision, m.recall), (Some(1.0), Some(1.0)), "{m}");
    assert_eq!(m.energy_distance, None, "drive reports no energy distance on controls");
    for pm in m.per_mode.iter().filter(|p| p.count > 0) {
        assert_eq!(pm.extra["offroad_rate"], 0.0, "{}", pm.name);
        assert_eq!(pm.extra["collision_rate"], 0.0, "{}", pm.name);
    }
    // Agents are there to collide with.
    let agents: usize = (0..200).map(|r| scene_of(&d, r).unwrap().agents.len()).sum();
    assert!(agents > 200, "{agents}");
}

#[test]
fn min_ade_takes_the_best_of_k_and_averages_per_mode() {
    let t = Drive::new();
    let d = t.generate(40, 4).unwrap();
    // Two samples for scene 0 requested as its own mode: the reference and a shifted copy.
    let mut x = d.row(0).to_vec();
    let mut worse = d.row(0).to_vec();
    worse[0] += 1.0; // +0.1 m/s from step 1 on: positions drift ahead
    x.extend(&worse);
    let req = [d.labels[0], d.labels[0]];
    let rows = [0usize, 0];
    let m = t.evaluate(&Samples { x: &x, requested: &req, scenes: Some(&rows) }, &d).unwrap();
    let pm = &m.per_mode[d.labels[0] as usize];
    assert_eq!(pm.extra["min_ade"], 0.0);
    assert_eq!(pm.extra["groups"], 1.0);
    // The worse one alone has a positive ADE close to its analytic drift.
    let v0 = d.row_context(0).extra("v0").unwrap()[0] as f64;
    let o = outcome(&worse, v0, &scene_of(&d, 0).unwrap(), d.row_context(0).extra("ref_xy").unwrap());
    assert!(o.ade > 0.3 && o.ade < 0.5 && (o.fde - 0.8).abs() < 0.05, "{o:?}");
    // A NaN control keeps the path NaN (not a stopped car), so minADE and fidelity say NaN.
    let mut broken = d.row(0).to_vec();
    broken[10] = f32::NAN;
    let m = t.evaluate(&Samples { x: &broken, requested: &req[..1], scenes: Some(&rows[..1]) }, &d).unwrap();
    assert!(m.per_mode[d.labels[0] as usize].extra["min_ade"].is_nan(), "{m}");
    assert!(m.extra["min_fde"].is_nan());
    // Without scenes the drive metrics refuse.
    assert!(t.evaluate(&Samples::new(&x, &req), &d).is_err());
}

#[test]
fn overlapping_boxes_collide_and_touching_ones_do_not() {
    let a = box_corners([0.0, 0.0], 0.0, 4.5, 2.0);
    assert!(boxes_overlap(&a, &box_corners([4.4, 0.0], 0.0, 4.5, 2.0)));
    assert!(!boxes_overlap(&a, &box_corners([4.5, 0.0], 0.0, 4.5, 2.0)), "touching end to end");
    assert!(!boxes_overlap(&a, &box_corners([0.0, 2.0], 0.0, 4.5, 2.0)), "touching side by side");
    assert!(boxes_overlap(&a, &box_corners([0.0, 1.99], 0.0, 4.5, 2.0)));
    // Rotated: a box turned 45 deg whose corner pokes 1 cm into the other's front face.
    // Its half-extent along x is (2.25 + 1.0) cos 45 deg, reached at a corner with y = -0.88.
    let h = 3.25 * std::f64::consts::FRAC_1_SQRT_2;
    assert!(boxes_overlap(&a, &box_corners([2.25 + h - 0.01, 0.0], std::f64::consts::FRAC_PI_4, 4.5, 2.0)));
    assert!(!boxes_overlap(&a, &box_corners([2.25 + h + 0.01, 0.0], std::f64::consts::FRAC_PI_4, 4.5, 2.0)));
    // SAT finds separation along the rotated box's axis too (corners near but boxes apart).
    assert!(!boxes_overlap(&a, &box_corners([3.9, 2.9], std::f64::consts::FRAC_PI_4, 4.5, 2.0)));
}

#[test]
fn a_sample_driving_into_an_agent_collides() {
    let d = Drive::new().generate(10, 8).unwrap();
    let mut scene = scene_of(&d, 0).unwrap();
    let ctx = d.row_context(0);
    let (v0, reference) = (ctx.extra("v0").unwrap()[0] as f64, ctx.extra("ref_xy").unwrap());
    assert!(!outcome(d.row(0), v0, &scene, reference).collision);
    // An agent parked on the reference at step 40 (and only there is it touched).
    let s = rollout(d.row(0), v0);
    let mut parked =
        scene.agents.first().cloned().unwrap_or_else(|| scene_of(&d, 1).unwrap().agents[0].clone());
    parked.states = vec![(s[40].p, s[40].theta); STEPS + 1];
    scene.agents.push(parked);
    assert!(outcome(d.row(0), v0, &scene, reference).collision);
}

#[test]
fn a_corner_just_outside_the_drivable_area_is_off_road() {
    let mut area = Area::default();
    area.push(vec![[-10.0, -2.0], [100.0, -2.0], [100.0, 2.0], [-10.0, 2.0]]);
    let at = |y: f64| -> Vec<State> {
        (0..=STEPS)
            .map(|t| State { p: [t as f64 * 0.5, if t == 50 { y } else { 0.0 }], theta: 0.0, v: 5.0 })
            .collect()
    };
    assert!(on_road(&at(0.0), &area));
    assert!(on_road(&at(0.99), &area), "corner 1 cm inside");
    assert!(!on_road(&at(1.01), &area), "corner 1 cm outside at one step");
    // A corner outside at step 0 does not count (the sample's steps are 1..=80).
    let mut s = at(0.0);
    s[0].p[1] = 5.0;
    assert!(on_road(&s, &area));
    // Rotated: heading 30 deg at the edge lifts the front-left corner outside.
    let mut r = at(0.0);
    r[10] = State { p: [5.0, 0.0], theta: 30f64.to_radians(), v: 5.0 };
    let c = box_corners([5.0, 0.0], 30f64.to_radians(), 4.5, 2.0);
    assert_eq!(on_road(&r, &area), c.iter().all(|p| p[1].abs() < 2.0));
}

#[test]
fn tokens_follow_the_documented_layout() {
    let d = Drive::new().generate(200, 9).unwrap();
    let (m, c, ctx) = d.ctx.as_ref().unwrap();
    assert_eq!((*m, *c), (TOKENS, FEATURES));
    let mask = d.ctx_mask.as_ref().unwrap();
    for r in 0..d.len() {
        let scene = scene_of(&d, r).unwrap();
        let row = &ctx[r * m * c..(r + 1) * m * c];
        let tok = |i: usize| &row[i * c..(i + 1) * c];
        assert_eq!(&tok(0)[F_TYPE..F_TYPE + 3], &[0.0, 0.0, 1.0]);
        assert!((tok(0)[F_SPEED] * 10.0 - d.row_context(r).extra("v0").unwrap()[0]).abs() < 1e-5);
        for i in 0..scene.agents.len() {
            assert_eq!(&tok(1 + i)[F_TYPE..F_TYPE + 3], &[0.0, 1.0, 0.0]);
        }
        let real = mask[r * m..(r + 1) * m].iter().filter(|&&b| b).count();
        assert!(real > 1 + scene.agents.len(), "row {r}: lanes missing");
        for i in 0..*m {
            let lane = tok(i)[F_TYPE] == 1.0;
            if i > scene.agents.len() && mask[r * m + i] {
                assert!(lane);
            }
            if !mask[r * m + i] {
                assert!(tok(i).iter().all(|&v| v == 0.0));
            }
        }
        assert_eq!(tokens(&scene).0, row);
    }
}

#[test]
fn controllability_set_lists_feasible_off_reference_modes_at_junctions() {
    let d = Drive::new().generate(600, 13).unwrap();
    let set = controllability_set(&d).unwrap();
    println!("controllability set: {} of {} scenes", set.len(), d.len());
    assert!(set.len() > 60);
    let mut straight_ref_with_turn = 0;
    for (r, off) in &set {
        let scene = scene_of(&d, *r).unwrap();
        assert!(matches!(scene.layout, RoadLayout::Intersection | RoadLayout::TJunction));
        assert!(!off.is_empty() && !off.contains(&d.labels[*r]));
        assert!(off.iter().all(|&m| scene.feasible[m as usize]));
        let (st, _) = dynamics::split_mode(d.labels[*r]);
        if st == Steer::Straight && off.iter().any(|&m| dynamics::split_mode(m).0 != Steer::Straight) {
            straight_ref_with_turn += 1;
        }
    }
    assert!(straight_ref_with_turn > 10, "{straight_ref_with_turn}");
    let (rows, modes) = controllability_requests(&set, 8);
    let total: usize = set.iter().map(|(_, off)| off.len()).sum();
    assert_eq!((rows.len(), modes.len()), (8 * total, 8 * total));
    assert_eq!(rows[..8], [set[0].0; 8]);
}

#[test]
fn scenes_regenerate_from_their_seed() {
    let d = Drive::new().generate(50, 2).unwrap();
    for r in 0..d.len() {
        let s: Scene = scene_of(&d, r).unwrap();
        assert_eq!(s.controls, d.row(r));
        assert_eq!(s.v0 as f32, d.row_context(r).extra("v0").unwrap()[0]);
    }
    let mut bad = d.clone();
    bad.extra.remove("scene_seed");
    assert!(scene_of(&bad, 0).is_err());
    let mut edited = d.clone();
    edited.x[3] += 0.5;
    assert!(scene_of(&edited, 0).is_err(), "a reference that is not the seed's is refused");
}

#[test]
fn plot_writes_a_png() {
    let t = Drive::new();
    let d = t.generate(30, 6).unwrap();
    let mut x = Vec::new();
    let mut req = Vec::new();
    for k in 0..9u32 {
        let mut row = d.row(2).to_vec();
        for c in row.chunks_exact_mut(2) {
            c[1] += (k as f32 - 4.0) * 0.02;
        }
        x.extend(row);
        req.push(k);
    }
    let rows = vec![2usize; 9];
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("drive.png");
    t.plot(&p, &d, &Samples { x: &x, requested: &req, scenes: Some(&rows) }).unwrap();
    let bytes = std::fs::read(&p).unwrap();
    assert_eq!(&bytes[1..4], b"PNG");
}

#[test]
fn polylines_interpolate_extrapolate_and_project() {
    let l = Polyline::new(vec![[0.0, 0.0], [10.0, 0.0], [10.0, 0.0], [10.0, 5.0]]);
    assert_eq!(l.pts.len(), 3, "repeated points are dropped");
    assert_eq!(l.length(), 15.0);
    assert_eq!(l.at(4.0), ([4.0, 0.0], 0.0));
    assert_eq!(l.at(12.0).0, [10.0, 2.0]);
    assert_eq!(l.at(-2.0).0, [-2.0, 0.0]);
    assert_eq!(l.at(17.0).0, [10.0, 7.0]);
    assert!((l.project([11.0, 3.0], 0.0, 100.0) - 13.0).abs() < 1e-12);
    // Not behind s_min, and not beyond the window.
    assert!((l.project([2.0, 1.0], 5.0, 100.0) - 5.0).abs() < 1e-12);
    assert!(l.project([10.5, 4.0], 0.0, 3.0) <= 10.0 + 1e-12);
    assert_eq!(l.resample(0.0, 15.0, 4)[1], [5.0, 0.0]);
}

/// A path representation of drive (`task`, named `name`) on `n` rows of seed `seed`: the same
/// labels, context and reference paths as drive's, and its own data score as the references do
/// (every label right, no off-road path, no collision, displacement below `ade_tol` m). Returns
/// drive's data, the task's and the scene rows.
fn reads_back_as_drive(
    task: &Drive,
    name: &str,
    n: usize,
    seed: u64,
    ade_tol: f64,
) -> (Dataset, Dataset, Vec<usize>) {
    assert_eq!(task.name(), name);
    assert_eq!(task_by_name(name).unwrap().name(), name);
    let (dc, dt) = (Drive::new().generate(n, seed).unwrap(), task.generate(n, seed).unwrap());
    assert_eq!(dc.labels, dt.labels);
    assert_eq!(dc.ctx, dt.ctx);
    assert_eq!(dc.extra["ref_xy"], dt.extra["ref_xy"]);
    let rows: Vec<usize> = (0..dt.len()).collect();
    let m = task.evaluate(&Samples { x: &dt.x, requested: &dt.labels, scenes: Some(&rows) }, &dt).unwrap();
    assert_eq!(m.accuracy, 1.0, "{m}");
    for key in ["offroad_rate", "collision_rate"] {
        assert_eq!(m.extra[key], 0.0, "{key}: {m}");
    }
    for key in ["min_ade", "min_fde"] {
        assert!(m.extra[key] < ade_tol, "{key}: {m}");
    }
    (dc, dt, rows)
}

/// `drive-xy`: the same scenes as `drive` with the path as the sample; its data are
/// the rolled-out references, every control read back from them labels and scores as the
/// original controls do, and the guidance surrogate on positions agrees with the one on
/// controls in value.
#[test]
fn drive_xy_is_drive_with_the_path_as_the_sample() {
    let (c, p) = (Drive::new(), Drive::positions());
    // the controls read back from f32 positions roll out to them within f32 rounding
    let (dc, dp, rows) = reads_back_as_drive(&p, "drive-xy", 400, 9, 1e-3);
    assert_eq!(dp.x, dp.extra["ref_xy"].1, "the sample is the reference path");
    for r in 0..50 {
        let (xc, xp) = (dc.row(r), dp.row(r));
        assert_eq!(p.label(xp, dp.row_context(r)), c.label(xc, dc.row_context(r)), "row {r}");
        let x64: Vec<f64> = xp.iter().map(|&v| v as f64).collect();
        let c64: Vec<f64> = xc.iter().map(|&v| v as f64).collect();
        // the control surrogate sums the accelerations without the speed's clamp at 0, the
        // path's reads the true speed: they agree where the speed never clamps
        let v0 = dc.row_context(r).extra("v0").unwrap()[0] as f64;
        if (summary(&c64, Some(v0)).1 - summary(&c64, None).1).abs() > 1e-9 {
            continue;
        }
        for target in [0, 4, 8] {
            let (lp, g) = p.soft_log_posterior(&x64, target, dp.row_context(r));
            let (lc, _) = c.soft_log_posterior(&c64, target, dc.row_context(r));
            assert!((lp - lc).abs() <= 1e-3 * (1.0 + lc.abs()), "row {r} target {target}: {lp} vs {lc}");
            assert!(g.iter().all(|v| v.is_finite()));
        }
    }
    // a path is scored where it is: moved 8 m to the ego's right, it leaves the road
    let mut off = dp.x.clone();
    for r in off.chunks_exact_mut(DIM) {
        for q in r.chunks_exact_mut(2) {
            q[1] -= 8.0;
        }
    }
    let m = p.evaluate(&Samples { x: &off, requested: &dp.labels, scenes: Some(&rows) }, &dp).unwrap();
    assert!(m.extra["offroad_rate"] > 0.9, "{m}");
}

/// `onroad_collision_rate`: collisions among the paths that stay on the road. The data's own
/// futures score 0. An ego that stands still at its start stays on the road and is hit by what
/// drives through it, so there both rates agree; the same samples joined by copies moved a
/// kilometre off the road keep their on-road rate, while the plain collision rate counts the
/// moved copies (which hit nothing) and halves.
#[test]
fn the_on_road_collision_rate_counts_only_the_paths_on_the_road() {
    let p = Drive::positions();
    let d = p.generate(300, 9).unwrap();
    let rows: Vec<usize> = (0..d.len()).collect();
    let eval = |x: &[f32], req: &[u32], rows: &[usize]| {
        p.evaluate(&Samples { x, requested: req, scenes: Some(rows) }, &d).unwrap()
    };
    assert_eq!(eval(&d.x, &d.labels, &rows).extra["onroad_collision_rate"], 0.0);
    let still = vec![0f32; d.x.len()];
    let s = eval(&still, &d.labels, &rows);
    assert_eq!(s.extra["offroad_rate"], 0.0, "{s}");
    assert!(s.extra["collision_rate"] > 0.0, "something drives through a standing ego: {s}");
    assert_eq!(s.extra["onroad_collision_rate"], s.extra["collision_rate"]);
    let far: Vec<f32> = d.x.iter().map(|v| v + 1000.0).collect();
    let both = [still.clone(), far].concat();
    let (req, rows2) = ([d.labels.clone(), d.labels.clone()].concat(), [rows.clone(), rows.clone()].concat());
    let m = eval(&both, &req, &rows2);
    for (pm, ps) in m.per_mode.iter().zip(&s.per_mode).filter(|(pm, _)| pm.count > 0) {
        assert_eq!(pm.extra["offroad_rate"], 0.5, "{}", pm.name);
        assert_eq!(pm.extra["onroad_collision_rate"], ps.extra["onroad_collision_rate"], "{}", pm.name);
        assert!((pm.extra["collision_rate"] - ps.extra["collision_rate"] / 2.0).abs() < 1e-12, "{}", pm.name);
    }
    // every path off the road: no on-road rate at all
    let gone = eval(&both[still.len()..], &d.labels, &rows);
    assert!(gone.per_mode.iter().all(|pm| !pm.extra.contains_key("onroad_collision_rate")), "{gone}");
    assert!(!gone.extra.contains_key("onroad_collision_rate"), "{gone}");
}

/// `drive-smooth`: the path in an orthonormal smooth basis. Its data read back to
/// the reference paths (labels, zero off-road and collisions, displacement within f32
/// rounding), and the guidance surrogate's gradient in coefficients matches central
/// differences.
#[test]
fn drive_smooth_is_drive_with_the_path_in_a_smooth_basis() {
    let s = Drive::smooth();
    let (_, ds, _) = reads_back_as_drive(&s, "drive-smooth", 300, 4, 1e-2);
    // the coefficients fall with frequency: the last ten hold a tiny part of the path
    let (mut low, mut high) = (0.0f64, 0.0f64);
    for r in ds.x.chunks_exact(DIM) {
        low += r[..20].iter().map(|&v| (v as f64).powi(2)).sum::<f64>();
        high += r[DIM - 20..].iter().map(|&v| (v as f64).powi(2)).sum::<f64>();
    }
    assert!(high < 1e-6 * low, "low {low}, high {high}");
    for r in [0, 7, 31] {
        let x: Vec<f64> = ds.row(r).iter().map(|&v| v as f64).collect();
        for target in [1, 5, 8] {
            let (lp, g) = s.soft_log_posterior(&x, target, ds.row_context(r));
            assert!(lp.is_finite());
            for i in [0, 1, 2, 9, 40, 159] {
                let h = 1e-4;
                let (mut a, mut b) = (x.clone(), x.clone());
                a[i] += h;
                b[i] -= h;
                let fd = (s.soft_log_posterior(&a, target, ds.row_context(r)).0
                    - s.soft_log_posterior(&b, target, ds.row_context(r)).0)
                    / (2.0 * h);
                assert!(
                    (fd - g[i]).abs() <= 1e-4 * (1.0 + fd.abs()),
                    "row {r} target {target} i {i}: {fd} vs {}",
                    g[i]
                );
            }
        }
    }
}

/// `drive-states`: the sample is the rolled-out speed changes and headings. Its data
/// read back to the reference paths; the states of any controls read back to controls with the
/// same rollout (a stop included); the surrogate and the state loss read the states through the
/// linear differencing, so on the data they equal the controls' values, and their gradients match
/// central differences.
#[test]
fn drive_states_is_drive_with_the_rolled_out_states_as_the_sample() {
    let (c, s) = (Drive::new(), Drive::states());
    let (dc, ds, _) = reads_back_as_drive(&s, "drive-states", 300, 6, 1e-3);
    // hand-made controls that brake to a stop and then turn and accelerate
    let mut stop = constant(-3.0, 0.1);
    for t in 40..STEPS {
        stop[2 * t] = 1.0;
        stop[2 * t + 1] = -0.2;
    }
    for (x, v0) in [(&stop, 6.0), (&constant(0.5, yaw_for(1.0)), 4.0)] {
        let st = dynamics::states_of_controls(x, v0);
        let want = rollout(x, v0);
        let back = rollout(&dynamics::controls_of_states(&st, v0), v0);
        for (t, (a, b)) in want.iter().zip(&back).enumerate() {
            assert!((a.v - b.v).abs() < 1e-9 && (a.theta - b.theta).abs() < 1e-9, "step {t}: {a:?} vs {b:?}");
            assert!((a.p[0] - b.p[0]).abs() < 1e-9 && (a.p[1] - b.p[1]).abs() < 1e-9, "step {t}");
        }
        assert_eq!(label(&dynamics::controls_of_states(&st, v0), Some(v0)), label(x, Some(v0)));
    }
    for r in [0, 3, 17, 40] {
        let (xc, xs) = (dc.row(r), ds.row(r));
        let ctx = ds.row_context(r);
        assert_eq!(s.label(xs, ctx), c.label(xc, dc.row_context(r)), "row {r}");
        let x: Vec<f64> = xs.iter().map(|&v| v as f64).collect();
        let c64: Vec<f64> = xc.iter().map(|&v| v as f64).collect();
        let v0 = dc.row_context(r).extra("v0").unwrap()[0] as f64;
        let clamps = (summary(&c64, Some(v0)).1 - summary(&c64, None).1).abs() > 1e-9;
        for target in [0, 4, 8] {
            let (lp, g) = s.soft_log_posterior(&x, target, ctx);
            if !clamps {
                let (lc, _) = c.soft_log_posterior(&c64, target, dc.row_context(r));
                assert!((lp - lc).abs() <= 1e-3 * (1.0 + lc.abs()), "row {r} target {target}: {lp} vs {lc}");
            }
            for i in [0, 1, 2, 77, 158, 159] {
                let h = 1e-5;
                let (mut a, mut b) = (x.clone(), x.clone());
                a[i] += h;
                b[i] -= h;
                let fd = (s.soft_log_posterior(&a, target, ctx).0 - s.soft_log_posterior(&b, target, ctx).0)
                    / (2.0 * h);
                assert!(
                    (fd - g[i]).abs() <= 1e-4 * (1.0 + fd.abs()),
                    "row {r} target {target} i {i}: {fd} vs {}",
                    g[i]
                );
            }
        }
        // the state loss: 0 on the row itself, and a moved row's gradient by central differences
        let mut g = vec![0.0; DIM];
        assert!(s.state_loss(&x, &x, ctx, &mut g).unwrap().abs() < 1e-12, "row {r}");
        let moved: Vec<f64> = x.iter().enumerate().map(|(i, &v)| v + 0.02 * ((i % 7) as f64 - 3.0)).collect();
        let loss = |y: &[f64]| s.state_loss(y, &x, ctx, &mut vec![0.0; DIM]).unwrap();
        s.state_loss(&moved, &x, ctx, &mut g).unwrap();
        assert!(loss(&moved) > 0.0);
        for i in [0, 1, 40, 81, 159] {
            let h = 1e-6;
            let (mut a, mut b) = (moved.clone(), moved.clone());
            a[i] += h;
            b[i] -= h;
            let fd = (loss(&a) - loss(&b)) / (2.0 * h);
            assert!(
                (fd - g[i]).abs() <= 1e-4 * (1.0 + fd.abs()),
                "state loss row {r} i {i}: {fd} vs {}",
                g[i]
            );
        }
    }
}

/// The collision-free test of the test below: the ego's box under `x` from `v0` against the
/// scene's agents, written out here.
fn hits_an_agent(x: &[f32], v0: f64, scene: &Scene) -> bool {
    let states = rollout(x, v0);
    (1..=STEPS).any(|t| {
        let s = states[t];
        let ego = box_corners(s.p, s.theta, 4.5, 2.0);
        scene.agents.iter().any(|a| boxes_overlap(&ego, &a.corners(t)))
    })
}

/// The agent-blind driver (the drive metrics' collision target): every future it returns is labelled as
/// asked and stays on the road; it is the same with or without the scene's agents (it never
/// looks at them), deterministic in its seed and different across seeds; it reaches the
/// reference's own mode in nearly every scene, most feasible modes, and no turn on a straight
/// road.
#[test]
fn the_blind_driver_drives_the_asked_mode_on_the_road_and_ignores_the_agents() {
    let (mut reached, mut asked, mut own) = (0usize, 0usize, 0usize);
    let mut hit_some = false;
    for seed in 0..60u64 {
        let scene = Scene::generate(9000 + seed);
        let reference = label(&scene.controls, Some(scene.v0));
        let mut bare = scene.clone();
        bare.agents.clear();
        own += usize::from(!scene.blind_futures(reference, 4, 48, seed).is_empty());
        for mode in 0..9u32 {
            let f = scene.blind_futures(mode, 4, 48, seed);
            if !scene.feasible[mode as usize] {
                let (st, _) = dynamics::split_mode(mode);
                if st != Steer::Straight && scene.layout == RoadLayout::Straight {
                    assert!(
                        f.is_empty(),
                        "scene {seed}: no {} route on a straight road",
                        MODE_NAMES[mode as usize]
                    );
                }
                continue;
            }
            asked += 1;
            reached += usize::from(!f.is_empty());
            assert!(f.len() <= 4);
            for x in &f {
                assert_eq!(label(x, Some(scene.v0)), mode, "scene {seed}");
                assert!(on_road(&rollout(x, scene.v0), &scene.area), "scene {seed} mode {mode}");
                hit_some |= hits_an_agent(x, scene.v0, &scene);
            }
            assert_eq!(bare.blind_futures(mode, 4, 48, seed), f, "the agents changed the blind driver");
            assert_eq!(scene.blind_futures(mode, 4, 48, seed), f);
            if !f.is_empty() {
                assert_ne!(scene.blind_futures(mode, 4, 48, seed + 1000), f, "scene {seed} mode {mode}");
            }
        }
    }
    assert!(own >= 57, "the reference's own mode reached in {own} of 60 scenes");
    assert!(reached * 10 >= asked * 8, "{reached} of {asked} feasible (scene, mode) pairs reached");
    assert!(hit_some, "the agents were cleared from the reference only: some blind future must hit one");
}

/// `blind_collision_rate` is the mean over a mode's (scene, mode) groups of the fraction of
/// [`Scene::blind_futures`] (`BLIND_FUTURES`, seeded by the scene's seed and the mode) that hit an agent; it
/// depends on what was asked, not on the samples.
#[test]
fn the_blind_collision_rate_is_the_blind_driver_s_hits_per_asked_mode() {
    let p = Drive::new();
    let d = p.generate(120, 3).unwrap();
    let (x, req, rows) = every_scene_mode(&p, &d);
    let m = p.evaluate(&Samples { x: &x, requested: &req, scenes: Some(&rows) }, &d).unwrap();
    let still = vec![0f32; x.len()];
    let s = p.evaluate(&Samples { x: &still, requested: &req, scenes: Some(&rows) }, &d).unwrap();
    assert_ne!(m.extra["collision_rate"], s.extra["collision_rate"]);
    assert_eq!(
        m.extra["blind_collision_rate"], s.extra["blind_collision_rate"],
        "it must not read the samples"
    );
    let mut some = false;
    for pm in m.per_mode.iter().filter(|pm| pm.count > 0) {
        let mut groups: Vec<usize> = (0..req.len()).filter(|&i| req[i] == pm.mode).map(|i| rows[i]).collect();
        groups.dedup();
        let rates: Vec<f64> = groups
            .iter()
            .filter_map(|&r| {
                let scene = scene_of(&d, r).unwrap();
                let seed = dmc::task::drive::row_seed(3, r as u64);
                let f = scene.blind_futures(
                    pm.mode,
                    BLIND_FUTURES,
                    BLIND_TRIES,
                    seed ^ (u64::from(pm.mode) << 56),
                );
                let hits = f.iter().filter(|x| hits_an_agent(x, scene.v0, &scene)).count();
                (!f.is_empty()).then(|| hits as f64 / f.len() as f64)
            })
            .collect();
        let want = rates.iter().sum::<f64>() / rates.len() as f64;
        assert!((pm.extra["blind_collision_rate"] - want).abs() < 1e-12, "{}: {want}", pm.name);
        some |= want > 0.0;
    }
    assert!(some, "no mode's blind driver hit anything: {m}");
}

/// Every mode each row's scene admits, each answered by the row's own future: the samples,
/// their requested modes and their scene rows.
fn every_scene_mode(t: &dyn Task, d: &Dataset) -> (Vec<f32>, Vec<u32>, Vec<usize>) {
    let (mut x, mut req, mut rows) = (Vec::new(), Vec::new(), Vec::new());
    for r in 0..d.len() {
        for m in t.scene_modes(d, r) {
            x.extend_from_slice(d.row(r));
            req.push(m);
            rows.push(r);
        }
    }
    (x, req, rows)
}

/// Distance from `p` to the polyline `line`.
fn distance_to(line: &Polyline, p: [f64; 2]) -> f64 {
    let (q, _) = line.at(line.project(p, 0.0, f64::INFINITY));
    (q[0] - p[0]).hypot(q[1] - p[1])
}

#[test]
fn route_tokens_are_the_lanes_the_reference_can_follow() {
    use dmc::task::drive::{tokens_with, Context, F_ROUTE, ROUTE_AHEAD, ROUTE_FEATURES};
    // Every built-in name resolves to the task that gives itself that name.
    for name in dmc::task::TASK_NAMES {
        assert_eq!(task_by_name(name).unwrap().name(), *name);
    }
    let plain = Drive::new().generate(300, 21).unwrap();
    let t = task_by_name("drive-routes").unwrap();
    assert_eq!(t.name(), "drive-routes");
    assert_eq!(t.context_shape(), Some((TOKENS, ROUTE_FEATURES)));
    assert_eq!(task_by_name("drive-states-routes").unwrap().context_shape(), Some((TOKENS, ROUTE_FEATURES)));
    let d = t.generate(300, 21).unwrap();
    // The same rows, labels and extras; only the context differs.
    assert_eq!((&d.x, &d.labels, &d.extra), (&plain.x, &plain.labels, &plain.extra));
    let (m, c, ctx) = d.ctx.as_ref().unwrap();
    assert_eq!((*m, *c), (TOKENS, ROUTE_FEATURES));
    let mask = d.ctx_mask.as_ref().unwrap();
    let (mut junction_refs, mut worst) = (0, 0.0f64);
    for r in 0..d.len() {
        let scene = scene_of(&d, r).unwrap();
        let row = &ctx[r * m * c..(r + 1) * m * c];
        assert_eq!(tokens_with(&scene, Context::Routes).0, row);
        let tok = |i: usize| &row[i * c..(i + 1) * c];
        let kinds = |i: usize| tok(i)[F_TYPE..F_TYPE + 4].to_vec();
        assert_eq!(kinds(0), [0.0, 0.0, 1.0, 0.0]);
        let routes = scene.candidate_routes(ROUTE_AHEAD);
        let want = match scene.layout {
            RoadLayout::Straight | RoadLayout::Curve => 1..=1,
            RoadLayout::TJunction => 2..=3,
            RoadLayout::Intersection => 3..=3,
        };
        assert!(want.contains(&routes.len()), "row {r}: {:?} with {} routes", scene.layout, routes.len());
        // Each route starts at the ego, heads forward (its first metre may lie on a curve's arc,
        // of radius 25 m or more) and reaches at most ROUTE_AHEAD on.
        for route in &routes {
            let (p, h) = route.at(0.0);
            assert!(p[0].hypot(p[1]) < 1e-9 && h.abs() < 0.05, "row {r}: a route starts at {p:?}, {h}");
            assert!(route.length() <= ROUTE_AHEAD + 1e-6);
        }
        // The route pieces follow the agents, flagged as routes, and chain into the routes.
        let first = 1 + scene.agents.len();
        let pieces: Vec<usize> = (first..*m).take_while(|&i| tok(i)[F_ROUTE] == 1.0).collect();
        let starts = pieces.iter().filter(|&&i| tok(i)[0].abs() < 1e-6 && tok(i)[1].abs() < 1e-6).count();
        assert_eq!(starts, routes.len(), "row {r}");
        for &i in &pieces {
            assert_eq!(kinds(i), [0.0, 0.0, 0.0, 1.0]);
            let on = |j: usize| {
                let p = [tok(i)[2 * j] as f64 * 50.0, tok(i)[2 * j + 1] as f64 * 50.0];
                routes.iter().any(|l| distance_to(l, p) < 1e-3)
            };
            assert!((0..10).all(on), "row {r}: piece {i} is off every route");
        }
        for i in first + pieces.len()..*m {
            assert!(!mask[r * m + i] || kinds(i) == [1.0, 0.0, 0.0, 0.0], "row {r}: token {i}");
        }
        // At a junction (no lane changes there) the reference keeps within the lane of one of the
        // routes (half a lane width), as far as they reach: the tracker cuts a turn by up to
        // about 1.6 m.
        if matches!(scene.layout, RoadLayout::Intersection | RoadLayout::TJunction) {
            junction_refs += 1;
            let xy = d.row_context(r).extra("ref_xy").unwrap();
            let off = routes
                .iter()
                .map(|l| {
                    xy.chunks(2)
                        .map(|p| [p[0] as f64, p[1] as f64])
                        .filter(|p| p[0].hypot(p[1]) < ROUTE_AHEAD - 10.0)
                        .map(|p| distance_to(l, p))
                        .fold(0.0, f64::max)
                })
                .fold(f64::INFINITY, f64::min);
            worst = worst.max(off);
        }
    }
    println!("{junction_refs} junction references, farthest from their route {worst:.3} m");
    assert!(junction_refs > 100);
    assert!(worst < LANE_WIDTH / 2.0, "a reference leaves every route's lane: {worst} m from it");
}

/// The `-yield` tasks: the same layouts, labels and metrics on scenes whose agents are placed
/// first and yielded to. Generation is deterministic and marks its rows (`traffic` = 1, from
/// which the scenes regenerate; without it they are not the rows' scenes, with a bad value they
/// are refused by name); every reference is exact, on the road and collision-free; and the
/// traffic is in the reference's way: the agent-blind driver, asked for the reference's own
/// mode, runs into it far more often than in cleared scenes, where the agents were dropped
/// from the reference's path.
#[test]
fn yield_scenes_keep_the_traffic_in_the_way_and_the_reference_clear_of_it() {
    use dmc::task::drive::scene::Traffic;
    for name in ["drive-yield", "drive-states-yield", "drive-states-routes-yield"] {
        assert_eq!(task_by_name(name).unwrap().name(), name);
    }
    let t = task_by_name("drive-yield").unwrap();
    let n = 400;
    let d = t.generate(n, 21).unwrap();
    assert_eq!(d, t.generate(n, 21).unwrap());
    assert_eq!(d.extra["traffic"], (vec![n], vec![1.0; n]));
    let cleared = Drive::new().generate(n, 21).unwrap();
    assert!(!cleared.extra.contains_key("traffic"), "cleared data keep their tensors");
    let states = task_by_name("drive-states-yield").unwrap().generate(50, 21).unwrap();
    assert_eq!(states.labels, d.labels[..50], "one scene per row whatever the sample is");

    let rows: Vec<usize> = (0..n).collect();
    let m = t.evaluate(&Samples { x: &d.x, requested: &d.labels, scenes: Some(&rows) }, &d).unwrap();
    for key in ["collision_rate", "offroad_rate", "min_ade"] {
        assert_eq!(m.extra[key], 0.0, "{key}: {m}");
    }
    assert_eq!(m.accuracy, 1.0);

    let mut regenerated = 0;
    let blind_hits = |d: &Dataset, traffic: Traffic, regenerated: &mut usize| {
        let (mut hits, mut futures) = (0, 0);
        for r in 0..d.len() {
            let scene = scene_of(d, r).unwrap();
            assert_eq!((scene.traffic, scene.controls.as_slice()), (traffic, d.row(r)), "row {r}");
            *regenerated += 1;
            let f = scene.blind_futures(d.labels[r], 8, 128, r as u64);
            hits += f.iter().filter(|x| hits_an_agent(x, scene.v0, &scene)).count();
            futures += f.len();
        }
        hits as f64 / futures as f64
    };
    let (yielding, clear) = (
        blind_hits(&d, Traffic::Yield, &mut regenerated),
        blind_hits(&cleared, Traffic::Cleared, &mut regenerated),
    );
    println!("the blind driver on the reference's mode hits an agent in {yielding:.3} (yield) / {clear:.3} (cleared)");
    assert_eq!(regenerated, 2 * n);
    assert!(yielding > 1.5 * clear && yielding > 0.05, "{yielding} against {clear}");

    // The mark survives a file (stored as an integer tensor) and still regenerates the scenes.
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("yield.safetensors");
    d.subset(&(0..20).collect::<Vec<_>>()).save(&file).unwrap();
    let back = Dataset::load(&file).unwrap();
    for r in 0..back.len() {
        assert_eq!(scene_of(&back, r).unwrap(), scene_of(&d, r).unwrap(), "row {r} after a file");
    }

    let mut unmarked = d.clone();
    unmarked.extra.remove("traffic");
    let refused = (0..50).filter(|&r| scene_of(&unmarked, r).is_err()).count();
    assert!(refused > 25, "only {refused} of 50 rows refused as cleared scenes");
    let mut bad = d.clone();
    bad.extra.get_mut("traffic").unwrap().1[0] = 2.0;
    let e = scene_of(&bad, 0).unwrap_err().to_string();
    assert!(e.contains("row 0") && e.contains("traffic"), "{e}");
}

/// `traffic_allowed_rate` is the fraction of a mode's (scene, mode) groups where the yielding
/// driver reaches the mode ([`Scene::yielding_futures`]: labelled, on the road, clear of every
/// agent), and `acc_traffic` ACC over the samples of those groups alone. On yield scenes the
/// data's own futures are allowed by construction; some requests the layout allows are not.
#[test]
fn acc_traffic_counts_only_the_requests_a_yielding_driver_can_realise() {
    let t = task_by_name("drive-yield").unwrap();
    let d = t.generate(60, 5).unwrap();
    let rows: Vec<usize> = (0..d.len()).collect();
    let own = t.evaluate(&Samples { x: &d.x, requested: &d.labels, scenes: Some(&rows) }, &d).unwrap();
    assert_eq!((own.extra["traffic_allowed_rate"], own.extra["acc_traffic"]), (1.0, 1.0), "{own}");

    // every mode the layout admits, answered by the row's own future: right only where asked
    let (x, req, at) = every_scene_mode(t.as_ref(), &d);
    let m = t.evaluate(&Samples { x: &x, requested: &req, scenes: Some(&at) }, &d).unwrap();
    let mut forbidden = 0;
    for pm in m.per_mode.iter().filter(|pm| pm.count > 0) {
        let (mut open, mut groups, mut hit, mut within) = (0, 0, 0, 0);
        for r in 0..d.len() {
            let idx: Vec<usize> = (0..req.len()).filter(|&i| req[i] == pm.mode && at[i] == r).collect();
            if idx.is_empty() {
                continue;
            }
            groups += 1;
            let scene = scene_of(&d, r).unwrap();
            let seed = dmc::task::drive::row_seed(5, r as u64) ^ (u64::from(pm.mode) << 56);
            let f = scene.yielding_futures(pm.mode, 4, BLIND_TRIES, seed);
            for x in &f {
                let states = rollout(x, scene.v0);
                assert_eq!(label(x, Some(scene.v0)), pm.mode);
                assert!(on_road(&states, &scene.area) && !hits_an_agent(x, scene.v0, &scene), "row {r}");
            }
            // the search behind the metric stops at the first future: the same verdict
            let allowed = !scene.yielding_futures(pm.mode, 1, BLIND_TRIES, seed).is_empty();
            assert_eq!(allowed, !f.is_empty());
            if allowed {
                open += 1;
                within += idx.len();
                hit += idx.iter().filter(|&&i| d.labels[at[i]] == pm.mode).count();
            }
        }
        forbidden += groups - open;
        assert_eq!(pm.extra["traffic_allowed_rate"], open as f64 / groups as f64, "{}", pm.name);
        match pm.extra.get("acc_traffic") {
            Some(&a) => assert_eq!(a, hit as f64 / within as f64, "{}", pm.name),
            None => assert_eq!(open, 0, "{}", pm.name),
        }
    }
    assert!(forbidden > 0, "the traffic forbade none of the layout's modes: {m}");
    assert!(m.extra["acc_traffic"] > m.accuracy, "{m}");
}
