//! maze (docs/tasks.md, "maze"): layouts, the point-mass simulator, expert data, the
//! labeller and its surrogate, the executor's metrics (wall crossings, normalised score) and
//! the plot.

use dmc::data::{Dataset, RowContext};
use dmc::task::maze::expert::{dist, expert_episode, random_episode, EPISODE_STEPS, GOAL_RADIUS};
use dmc::task::maze::layout::{layouts, MazeLayout};
use dmc::task::maze::sim::{PointMass, DT, MASS, RADIUS, VMAX};
use dmc::task::maze::{Maze, DEFAULT_HORIZON, NAMES, REF_PAIRS, STEP};
use dmc::task::{task_by_name, Samples, Task};

/// An open 9 x 9 room (7 x 7 free cells) for simulator tests.
fn room() -> MazeLayout {
    let mut rows = vec!["#########".to_string()];
    rows.extend((0..7).map(|_| "#OOOOOOO#".to_string()));
    rows.push("#########".to_string());
    MazeLayout::parse(&rows.join("\\"))
}

/// True when the ball's footprint (the square of half-width r) at p overlaps no wall cell.
fn footprint_clear(l: &MazeLayout, p: [f64; 2]) -> bool {
    let e = RADIUS - 1e-7;
    [[-e, -e], [-e, e], [e, -e], [e, e]].iter().all(|d| !l.in_wall([p[0] + d[0], p[1] + d[1]]))
}

fn positions(x: &[f32]) -> Vec<[f64; 2]> {
    x.chunks_exact(STEP).map(|s| [s[0] as f64, s[1] as f64]).collect()
}

#[test]
fn layouts_parse_with_the_d4rl_sizes_and_goals() {
    let [u, m, l] = layouts();
    assert_eq!((u.rows, u.cols, u.free_cells().len(), u.d4rl_goal), (5, 5, 7, (1, 1)));
    assert_eq!((m.rows, m.cols, m.d4rl_goal), (8, 8, (6, 6)));
    assert_eq!((l.rows, l.cols, l.d4rl_goal), (9, 12, (7, 9)));
    // Cell (i, j) spans [i-0.5, i+0.5] x [j-0.5, j+0.5]; outside the grid is wall.
    assert!(!u.in_wall([1.0, 1.0]) && !u.in_wall([1.49, 1.49]) && u.in_wall([1.51, 1.0]));
    assert!(u.is_wall(-1, 2) && u.is_wall(2, 9));
    // U-maze: from the goal corner (1,1) to (3,1) around the U, 7 cells.
    let p = u.shortest_path((1, 1), (3, 1)).unwrap();
    assert_eq!(p, vec![(1, 1), (1, 2), (1, 3), (2, 3), (3, 3), (3, 2), (3, 1)]);
    assert!(u.shortest_path((1, 1), (2, 1)).is_none());
}

#[test]
fn simulator_damping_response_and_semi_implicit_euler() {
    let l = room();
    // Control response from rest: v1 = dt * 100 u / m, and x1 = x0 + dt v1.
    let mut b = PointMass::at([4.0, 4.0]);
    b.step(&l, [0.5, -1.0]);
    let v1 = [DT * 50.0 / MASS, -DT * 100.0 / MASS];
    assert!((b.vel[0] - v1[0]).abs() < 1e-12 && (b.vel[1] - v1[1]).abs() < 1e-12);
    assert!((b.pos[0] - (4.0 + DT * v1[0])).abs() < 1e-12 && (b.pos[1] - (4.0 + DT * v1[1])).abs() < 1e-12);
    // Damping: with u = 0 the velocity decays by (1 - dt/m) per step.
    let mut b = PointMass { pos: [2.0, 4.0], vel: [2.0, 0.0] };
    for _ in 0..100 {
        b.step(&l, [0.0, 0.0]);
    }
    let expect = 2.0 * (1.0 - DT / MASS).powi(100);
    assert!((b.vel[0] - expect).abs() < 1e-12, "{} vs {expect}", b.vel[0]);
    assert!((b.vel[0] - 2.0 * (-100.0 * DT / MASS).exp()).abs() < 1e-3);
}

#[test]
fn simulator_clips_control_and_velocity() {
    let l = room();
    let mut a = PointMass::at([4.0, 4.0]);
    let mut b = a;
    a.step(&l, [7.0, -3.0]);
    b.step(&l, [1.0, -1.0]);
    assert_eq!(a, b, "controls are clipped to [-1, 1]");
    // Full thrust across the room: the speed reaches and stays at the limit 5.
    let mut c = PointMass::at([1.0, 1.0]);
    let mut top: f64 = 0.0;
    for _ in 0..100 {
        c.step(&l, [1.0, 0.0]);
        top = top.max(c.vel[0]);
        if c.pos[0] > 5.0 {
            break;
        }
    }
    assert_eq!(top, VMAX);
    assert!(c.vel[0] <= VMAX);
}

#[test]
fn simulator_wall_contact_stops_the_normal_velocity_only() {
    let l = room();
    // Push diagonally into the +x wall (cell row 8 spans [7.5, 8.5]).
    let mut b = PointMass { pos: [7.0, 3.0], vel: [4.0, 1.0] };
    let mut touched = false;
    for _ in 0..40 {
        b.step(&l, [1.0, 0.3]);
        assert!(footprint_clear(&l, b.pos), "ball entered the wall at {:?}", b.pos);
        if (b.pos[0] - (7.5 - RADIUS)).abs() < 1e-9 {
            touched = true;
            assert_eq!(b.vel[0], 0.0, "normal velocity stops at contact");
            assert!(b.vel[1] > 1.0, "tangential velocity slides on: {:?}", b.vel);
        }
    }
    assert!(touched, "never reached the wall: {:?}", b.pos);
    assert!(b.pos[1] > 3.4, "slid along the wall: {:?}", b.pos);
    // Pushing further into the corner keeps the ball outside both walls.
    for _ in 0..200 {
        b.step(&l, [1.0, 1.0]);
        assert!(footprint_clear(&l, b.pos));
    }
    assert!(b.pos.iter().all(|&c| (c - (7.5 - RADIUS)).abs() < 1e-9), "{:?}", b.pos);
    // And the -x / -y walls.
    let mut c = PointMass { pos: [1.0, 1.0], vel: [-5.0, -5.0] };
    for _ in 0..50 {
        c.step(&l, [-1.0, -1.0]);
        assert!(footprint_clear(&l, c.pos));
    }
    assert!(c.pos.iter().all(|&v| (v - (0.5 + RADIUS)).abs() < 1e-9), "{:?}", c.pos);
    assert_eq!(c.vel, [0.0, 0.0]);
    // An inner wall: the U-maze's middle bar (cells (2, 1), (2, 2)) stops a ball from (1, 1).
    let [u, _, _] = layouts();
    let mut d = PointMass::at([1.0, 1.2]);
    for _ in 0..100 {
        d.step(&u, [1.0, 0.0]);
        assert!(footprint_clear(&u, d.pos));
    }
    assert!((d.pos[0] - (1.5 - RADIUS)).abs() < 1e-9 && d.pos[1] == 1.2 && d.vel[0] == 0.0, "{d:?}");
}

#[test]
fn expert_paths_never_cross_walls_and_reach_their_goals() {
    let t = Maze::new(DEFAULT_HORIZON);
    for m in 0..3 {
        let l = t.layout(m);
        let pairs = t.reference_pairs(m);
        assert_eq!(pairs.len(), REF_PAIRS);
        for (k, &(s, g)) in pairs.iter().enumerate() {
            let ep = expert_episode(l, m, s, g);
            assert_eq!(ep.path.len(), EPISODE_STEPS[m] + 1);
            assert!(!l.crosses_wall(&ep.path), "{}: pair {k} crosses a wall", NAMES[m]);
            assert!(
                ep.path.iter().all(|&p| footprint_clear(l, p)),
                "{}: pair {k} touches into a wall",
                NAMES[m]
            );
            assert!(ep.success, "{}: pair {k} {s:?} -> {g:?} ends {:?}", NAMES[m], ep.path.last());
            assert!(ep.reward > 0.0);
        }
    }
    // The data's windows stay out of the walls of their maze too.
    let d = t.generate(300, 4).unwrap();
    for (i, x) in d.x.chunks_exact(t.dim()).enumerate() {
        let l = t.layout(d.labels[i] as usize);
        let p = positions(x);
        assert!(!l.crosses_wall(&p) && p.iter().all(|&q| footprint_clear(l, q)), "row {i}");
    }
}

#[test]
fn generated_data_cover_all_three_mazes_with_their_conditions() {
    let t = Maze::new(DEFAULT_HORIZON);
    let n = 600;
    let d = t.generate(n, 7).unwrap();
    d.validate_for(6 * DEFAULT_HORIZON, 3).unwrap();
    assert_eq!(d.label_names, NAMES.to_vec());
    let counts = d.mode_counts();
    assert!(counts.iter().all(|&c| c > n / 4), "{counts:?}");
    assert_eq!(d, t.generate(n, 7).unwrap());
    assert_ne!(d.x, t.generate(n, 8).unwrap().x);
    let short = t.generate(100, 7).unwrap();
    assert_eq!(short.x[..], d.x[..100 * t.dim()]);
    let (c, cond) = d.cond.as_ref().unwrap();
    assert_eq!((*c, t.cond_dim()), (4, Some(4)));
    let last = (DEFAULT_HORIZON - 1) * STEP;
    for i in 0..n {
        let x = d.row(i);
        assert_eq!(cond[4 * i..4 * i + 4], [x[0], x[1], x[last], x[last + 1]]);
        assert_eq!(d.row_context(i).extra("maze").unwrap(), &[d.labels[i] as f32]);
        assert_eq!(t.label(x, d.row_context(i)), d.labels[i], "row {i}");
        // Controls are within [-1, 1] and velocities within the limit.
        for s in x.chunks_exact(STEP) {
            assert!(s[2].abs() <= 5.0 && s[3].abs() <= 5.0 && s[4].abs() <= 1.0 && s[5].abs() <= 1.0);
        }
    }
    assert_eq!(d.extra["episode_goal"].0, vec![n, 2]);
    // The windows move: the mean start-goal distance is well above a cell.
    let mean: f64 = (0..n)
        .map(|i| {
            dist(
                [cond[4 * i] as f64, cond[4 * i + 1] as f64],
                [cond[4 * i + 2] as f64, cond[4 * i + 3] as f64],
            )
        })
        .sum::<f64>()
        / n as f64;
    assert!(mean > 1.0, "mean start-goal distance {mean}");
    let b = task_by_name("maze").unwrap();
    assert_eq!((b.name(), b.dim(), b.modes(), b.cond_dim()), ("maze", 6 * DEFAULT_HORIZON, 3, Some(4)));
}

/// A plan of H steps along the polyline `pts`, evenly in time, zero velocity and control.
fn plan_along(t: &Maze, pts: &[[f64; 2]]) -> Vec<f32> {
    let h = t.horizon();
    let segs = pts.len() - 1;
    (0..h)
        .flat_map(|k| {
            let f = k as f64 / (h - 1) as f64 * segs as f64;
            let s = (f.floor() as usize).min(segs - 1);
            let r = f - s as f64;
            let p =
                [pts[s][0] + r * (pts[s + 1][0] - pts[s][0]), pts[s][1] + r * (pts[s + 1][1] - pts[s][1])];
            [p[0] as f32, p[1] as f32, 0.0, 0.0, 0.0, 0.0]
        })
        .collect()
}

/// A one-row held-out set of maze m with the given start and goal.
fn scene(t: &Maze, m: usize, start: [f64; 2], goal: [f64; 2]) -> Dataset {
    let x = plan_along(t, &[start, goal]);
    let mut d = Dataset::new(t.dim(), x, vec![m as u32], 3);
    d.label_names = t.label_names();
    d.cond = Some((4, [start[0], start[1], goal[0], goal[1]].map(|v| v as f32).to_vec()));
    d.extra.insert("maze".into(), (vec![1, 1], vec![m as f32]));
    d
}

#[test]
fn a_path_through_a_wall_is_counted_and_labelled_elsewhere() {
    let t = Maze::new(64);
    let u = t.layout(0);
    // U-maze (1,1) -> (3,1) straight through the wall cell (2,1): exactly one cell of wall.
    let through = [[1.0, 1.0], [3.0, 1.0]];
    assert!(u.crosses_wall(&through));
    assert!((u.wall_length(&through) - 1.0).abs() < 0.03, "{}", u.wall_length(&through));
    let around = [[1.0, 1.0], [1.0, 3.0], [3.0, 3.0], [3.0, 1.0]];
    assert!(!u.crosses_wall(&around) && u.wall_length(&around) == 0.0);
    // A path that is free in the medium maze ((1,1) -> (2,1) -> (2,2)) crosses U-maze walls.
    let med = plan_along(&t, &[[1.0, 1.0], [2.0, 1.0], [2.0, 2.0]]);
    assert_eq!(t.label(&med, RowContext::none()), 1);
    // Ties go to the conditioning row's maze: (1,1) -> (1,2) is free in all three.
    let all = plan_along(&t, &[[1.0, 1.0], [1.0, 2.0]]);
    assert_eq!(t.label(&all, RowContext::none()), 0);
    for m in 0..3 {
        let d = scene(&t, m, [1.0, 1.0], [1.0, 2.0]);
        assert_eq!(t.label(&all, d.row_context(0)), m as u32);
    }
    // In evaluation: the through-wall plan counts as a wall crossing, the detour does not.
    let held = scene(&t, 0, [1.0, 1.0], [3.0, 1.0]);
    let bad = plan_along(&t, &through);
    let good = plan_along(&t, &around);
    let x: Vec<f32> = [bad.clone(), good.clone(), bad].concat();
    let s = Samples { x: &x, requested: &[0, 0, 0], scenes: Some(&[0, 0, 0]) };
    let m = t.evaluate(&s, &held).unwrap();
    assert!((m.per_mode[0].extra["wall_cross"] - 2.0 / 3.0).abs() < 1e-12, "{m}");
    assert!((m.extra["wall_cross"] - 2.0 / 3.0).abs() < 1e-12);
    // Evaluation without scenes is refused with a clear error.
    assert!(t.evaluate(&Samples::new(&good, &[0]), &held).is_err());
}

#[test]
fn normalised_score_expert_100_random_0_straight_line_between() {
    let t = Maze::new(DEFAULT_HORIZON);
    let refs = t.references();
    for m in 0..3 {
        let l = t.layout(m);
        let pairs = t.reference_pairs(m);
        let n = pairs.len() as f64;
        let e: f64 = pairs.iter().map(|&(s, g)| expert_episode(l, m, s, g).reward).sum::<f64>() / n;
        let r: f64 = pairs
            .iter()
            .enumerate()
            .map(|(k, &(s, g))| random_episode(l, m, s, g, k as u64).reward)
            .sum::<f64>()
            / n;
        assert_eq!((refs[m].r_max, refs[m].r_min), (e, r));
        assert!((refs[m].score(e) - 100.0).abs() < 1e-9 && refs[m].score(r).abs() < 1e-9);
        assert!(e > 2.0 * r + 50.0, "{}: R_max {e} vs R_min {r}", NAMES[m]);
        assert!(e <= EPISODE_STEPS[m] as f64);
        eprintln!("{}: R_min {r:.2} R_max {e:.2}", NAMES[m]);
    }
    // A model-free planner: straight line from start to goal, on fresh held-out rows.
    let held = t.generate(240, 99).unwrap();
    let cond = &held.cond.as_ref().unwrap().1;
    let x: Vec<f32> = (0..held.len())
        .flat_map(|i| {
            let c = &cond[4 * i..4 * i + 4];
            t.straight_line_plan([c[0] as f64, c[1] as f64], [c[2] as f64, c[3] as f64])
        })
        .collect();
    let scenes: Vec<usize> = (0..held.len()).collect();
    let m = t.evaluate(&Samples { x: &x, requested: &held.labels, scenes: Some(&scenes) }, &held).unwrap();
    eprintln!("straight line:\n{m}");
    for pm in &m.per_mode {
        let s = pm.extra["score"];
        assert!(s > 0.0 && s < 100.0, "{}: straight-line score {s}", pm.name);
        assert!(pm.extra["wall_cross"] > 0.0);
    }
    // The expert's own windows, tracked, never cross walls and succeed.
    let m =
        t.evaluate(&Samples { x: &held.x, requested: &held.labels, scenes: Some(&scenes) }, &held).unwrap();
    assert_eq!(m.extra["wall_cross"], 0.0);
    assert!(m.extra["success"] > 0.95, "{m}");
    assert_eq!(m.accuracy, 1.0);
    // fidelity on the plan positions: the windows against themselves, 1 / 1
    assert_eq!((m.precision, m.recall), (Some(1.0), Some(1.0)), "{m}");
}

#[test]
fn surrogate_gradient_matches_finite_differences_and_prefers_the_free_maze() {
    let t = Maze::new(16);
    let x: Vec<f64> =
        plan_along(&t, &[[1.0, 1.0], [2.0, 1.0], [2.0, 2.2]]).iter().map(|&v| v as f64).collect();
    let (lp, g) = t.soft_log_posterior(&x, 1, RowContext::none());
    let (lu, _) = t.soft_log_posterior(&x, 0, RowContext::none());
    assert!(lp > lu, "medium ({lp}) should beat the U-maze ({lu})");
    let z: f64 = (0..3).map(|k| t.soft_log_posterior(&x, k, RowContext::none()).0.exp()).sum();
    assert!((z - 1.0).abs() < 1e-12);
    let h = 1e-6;
    for (i, &gi) in g.iter().enumerate() {
        let mut xp = x.clone();
        xp[i] += h;
        let mut xm = x.clone();
        xm[i] -= h;
        let fd = (t.soft_log_posterior(&xp, 1, RowContext::none()).0
            - t.soft_log_posterior(&xm, 1, RowContext::none()).0)
            / (2.0 * h);
        assert!((fd - gi).abs() < 1e-5 * (1.0 + gi.abs()), "coordinate {i}: fd {fd} vs {gi}");
        if i % STEP >= 2 {
            assert_eq!(gi, 0.0);
        }
    }
}

#[test]
fn plot_writes_a_png() {
    let t = Maze::new(DEFAULT_HORIZON);
    let held = t.generate(60, 3).unwrap();
    let scenes: Vec<usize> = (0..held.len()).collect();
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("maze.png");
    t.plot(&p, &held, &Samples { x: &held.x, requested: &held.labels, scenes: Some(&scenes) }).unwrap();
    let bytes = std::fs::read(&p).unwrap();
    assert_eq!(&bytes[1..4], b"PNG");
    if let Ok(dst) = std::env::var("DMC_MAZE_PLOT") {
        std::fs::copy(&p, dst).unwrap();
    }
    // Without scenes, plans are drawn in their requested maze.
    t.plot(&p, &held, &Samples::new(&held.x, &held.labels)).unwrap();
}

#[test]
fn diverged_plans_are_scored_without_panicking() {
    let t = Maze::new(16);
    let held = t.generate(3, 1).unwrap();
    let mut x = vec![0.0f32; 3 * t.dim()];
    for (i, v) in x.iter_mut().enumerate() {
        *v = match i % 3 {
            0 => f32::NAN,
            1 => 1e30,
            _ => -3e12,
        };
    }
    let m = t.evaluate(&Samples { x: &x, requested: &[0, 1, 2], scenes: Some(&[0, 1, 2]) }, &held).unwrap();
    assert_eq!(m.extra["wall_cross"], 1.0);
    assert_eq!(m.extra["success"], 0.0, "a diverged plan cannot reach its goal");
    // a NaN plan's log posterior is NaN (guidance flushes such cotangents; it must not panic)
    let xf: Vec<f64> = x[..t.dim()].iter().map(|&v| v as f64).collect();
    let (lp, g) = t.soft_log_posterior(&xf, 0, RowContext::none());
    assert!(lp.is_nan(), "NaN plan: log posterior {lp}");
    assert_eq!(g.len(), t.dim());
    // a plan diverged to huge finite values lies outside every maze: no soft wall anywhere, so
    // the three mazes are equally likely (log 1/3) and the gradient is exactly zero
    for far in [1e30, -3e12, 2e4] {
        let xf = vec![far; t.dim()];
        for target in 0..3 {
            let (lp, g) = t.soft_log_posterior(&xf, target, RowContext::none());
            assert!((lp + 3f64.ln()).abs() < 1e-12, "far {far} target {target}: {lp}");
            assert!(g.iter().all(|&v| v == 0.0), "far {far}: gradient {g:?}");
        }
    }
}

#[test]
fn reference_returns_are_pinned() {
    // Multiples of 1/64 (64 pairs, integer returns): exact in f64 on every machine.
    let r = Maze::new(DEFAULT_HORIZON).references();
    let got: Vec<(f64, f64)> = r.iter().map(|r| (r.r_min, r.r_max)).collect();
    assert_eq!(got, vec![(25.859375, 246.640625), (27.0625, 514.78125), (25.21875, 707.515625)]);
}

#[test]
fn goal_radius_is_d4rl() {
    assert_eq!(GOAL_RADIUS, 0.5);
    assert_eq!(EPISODE_STEPS, [300, 600, 800]);
}
