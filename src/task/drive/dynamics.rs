//! The ego's controls, their unicycle rollout (docs/tasks.md, "drive"; VBD's model), the labeller
//! g(x) and its differentiable surrogate for classifier guidance.
//!
//! A sample is `x = [a_0, w_0, a_1, w_1, ..., a_79, w_79]` (acceleration m/s^2, yaw rate
//! rad/s, interleaved per step). The rollout is semi-implicit, from `(0, 0)`, heading 0,
//! speed `v0`: `v_{t+1} = max(v_t + a_t dt, 0)`, `theta_{t+1} = theta_t + w_t dt`,
//! `p_{t+1} = p_t + v_{t+1} (cos theta_{t+1}, sin theta_{t+1}) dt`.

/// Steps of the horizon.
pub const STEPS: usize = 80;
/// Step length in seconds.
pub const DT: f64 = 0.1;
/// Horizon in seconds.
pub const HORIZON: f64 = STEPS as f64 * DT;
/// Sample dimension D.
pub const DIM: usize = 2 * STEPS;
/// `|heading change| >=` this is a turn (30 deg).
pub const TURN_THRESHOLD: f64 = std::f64::consts::PI / 6.0;
/// `|(v_80 - v_0) / 8 s| >=` this (m/s^2) is accelerate / decelerate.
pub const ACCEL_THRESHOLD: f64 = 0.5;
/// Surrogate temperature of the heading-change threshold (rad, about 2.9 deg).
pub const TAU_HEADING: f64 = 0.05;
/// Surrogate temperature of the mean-acceleration threshold (m/s^2).
pub const TAU_ACCEL: f64 = 0.05;

/// Steering class, in mode order.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Steer {
    /// Total heading change `>= +30 deg`.
    Left = 0,
    /// Total heading change `<= -30 deg`.
    Right = 1,
    /// Anything else (lane changes included).
    Straight = 2,
}

/// Speed class, in mode order.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Speed {
    /// Mean acceleration `>= +0.5 m/s^2`.
    Accelerate = 0,
    /// Mean acceleration `<= -0.5 m/s^2`.
    Decelerate = 1,
    /// Anything else.
    Maintain = 2,
}

/// Steering classes in order.
pub const STEERS: [Steer; 3] = [Steer::Left, Steer::Right, Steer::Straight];
/// Speed classes in order.
pub const SPEEDS: [Speed; 3] = [Speed::Accelerate, Speed::Decelerate, Speed::Maintain];
/// Mode names: `3 * steer + speed`.
pub const MODE_NAMES: [&str; 9] = [
    "left-accelerate",
    "left-decelerate",
    "left-maintain",
    "right-accelerate",
    "right-decelerate",
    "right-maintain",
    "straight-accelerate",
    "straight-decelerate",
    "straight-maintain",
];

/// The mode index `3 * steer + speed`.
pub fn mode_of(steer: Steer, speed: Speed) -> u32 {
    3 * steer as u32 + speed as u32
}

/// The (steer, speed) of a mode index `< 9`.
pub fn split_mode(mode: u32) -> (Steer, Speed) {
    (STEERS[(mode / 3) as usize % 3], SPEEDS[(mode % 3) as usize])
}

/// One rolled-out state.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct State {
    /// Position (m).
    pub p: [f64; 2],
    /// Heading (rad).
    pub theta: f64,
    /// Speed (m/s).
    pub v: f64,
}

/// The states `0..=80` of controls `x` (any float type) from speed `v0`.
pub fn rollout<F: Copy + Into<f64>>(x: &[F], v0: f64) -> Vec<State> {
    let mut s = State { p: [0.0, 0.0], theta: 0.0, v: v0 };
    let mut out = Vec::with_capacity(STEPS + 1);
    out.push(s);
    for c in x.chunks_exact(2).take(STEPS) {
        s = step(s, c[0].into(), c[1].into());
        out.push(s);
    }
    out
}

/// One unicycle step.
pub fn step(s: State, a: f64, w: f64) -> State {
    let v = s.v + a * DT;
    let v = if v < 0.0 { 0.0 } else { v }; // not max(0): a NaN control must stay NaN
    let theta = s.theta + w * DT;
    State { p: [s.p[0] + v * theta.cos() * DT, s.p[1] + v * theta.sin() * DT], theta, v }
}

/// Steering class of a total heading change (rad).
pub fn steer_of(heading_change: f64) -> Steer {
    if heading_change >= TURN_THRESHOLD {
        Steer::Left
    } else if heading_change <= -TURN_THRESHOLD {
        Steer::Right
    } else {
        Steer::Straight
    }
}

/// Speed class of a mean acceleration (m/s^2).
pub fn speed_of(mean_accel: f64) -> Speed {
    if mean_accel >= ACCEL_THRESHOLD {
        Speed::Accelerate
    } else if mean_accel <= -ACCEL_THRESHOLD {
        Speed::Decelerate
    } else {
        Speed::Maintain
    }
}

/// `(total heading change, (v_80 - v_0) / 8 s)` of the rolled-out controls. `v0 = None`
/// drops the `v >= 0` clamp (the plain sums the surrogate uses).
pub fn summary<F: Copy + Into<f64>>(x: &[F], v0: Option<f64>) -> (f64, f64) {
    let heading: f64 = x.chunks_exact(2).take(STEPS).map(|c| c[1].into() * DT).sum();
    let dv = match v0 {
        Some(v0) => {
            let mut v = v0;
            for c in x.chunks_exact(2).take(STEPS) {
                v = (v + c[0].into() * DT).max(0.0);
            }
            v - v0
        }
        None => x.chunks_exact(2).take(STEPS).map(|c| c[0].into() * DT).sum(),
    };
    (heading, dv / HORIZON)
}

/// The labeller g(x): `3 * steer + speed` of the rolled-out controls (see [`summary`]).
pub fn label<F: Copy + Into<f64>>(x: &[F], v0: Option<f64>) -> u32 {
    let (h, a) = summary(x, v0);
    mode_of(steer_of(h), speed_of(a))
}

fn log_sigmoid(z: f64) -> f64 {
    if z >= 0.0 {
        -(-z).exp().ln_1p()
    } else {
        z - z.exp().ln_1p()
    }
}

fn sigmoid(z: f64) -> f64 {
    if z >= 0.0 {
        1.0 / (1.0 + (-z).exp())
    } else {
        let e = z.exp();
        e / (1.0 + e)
    }
}

/// Soft three-way threshold at `+-t` with temperature `tau` on `u`: `(log p, d log p / du)`
/// of class 0 (`u >= t`: `sigmoid((u - t) / tau)`), 1 (`u <= -t`: `sigmoid((-u - t) / tau)`)
/// or 2 (between: `1 - p_0 - p_1`, positive because `t > 0`).
pub fn soft_class(u: f64, t: f64, tau: f64, class: usize) -> (f64, f64) {
    let (z0, z1) = ((u - t) / tau, (-u - t) / tau);
    match class {
        0 => (log_sigmoid(z0), sigmoid(-z0) / tau),
        1 => (log_sigmoid(z1), -sigmoid(-z1) / tau),
        _ => {
            // p_2 = sigmoid(-z0) - sigmoid(z1) = sigmoid(-z0) sigmoid(-z1) (1 - exp(z0 + z1)),
            // and z0 + z1 = -2 t / tau: exact in both tails.
            let c = (-(-2.0 * t / tau).exp()).ln_1p();
            (log_sigmoid(-z0) + log_sigmoid(-z1) + c, (sigmoid(z1) - sigmoid(z0)) / tau)
        }
    }
}

/// The surrogate `log p(target | x)` (steering and speed independent, each a soft threshold
/// on its plain sum) and its gradient with respect to the 160 controls.
pub fn soft_log_posterior(x: &[f64], target: u32, tau_heading: f64, tau_accel: f64) -> (f64, Vec<f64>) {
    let (h, a) = summary(x, None);
    let (steer, speed) = split_mode(target);
    let (lh, dh) = soft_class(h, TURN_THRESHOLD, tau_heading, steer as usize);
    let (la, da) = soft_class(a, ACCEL_THRESHOLD, tau_accel, speed as usize);
    let mut g = vec![0.0; x.len()];
    for c in g.chunks_exact_mut(2).take(STEPS) {
        c[0] = da * DT / HORIZON;
        c[1] = dh * DT;
    }
    (lh + la, g)
}

/// The path loss of `dmc train --state-loss` (docs/method.md, "State loss (`--state-loss W`)"): the mean
/// squared distance (m^2) between the positions of controls `x` and of the reference controls `x_ref`, both
/// rolled out from speed `v0`, over the steps `1..=80`:
/// `L = (1/80) sum_t ||p_t(x) - p_t(x_ref)||^2`. Its gradient with respect to `x` goes into
/// `grad` (overwritten) by the rollout's adjoint, the same semi-implicit unicycle as
/// [`rollout`] (a step whose speed clamps at 0 passes no gradient to its acceleration).
///
/// Why: the sample is controls, the path their double integral, so a squared error on the
/// controls weighs a yaw-rate error early in the horizon like one at its end, though the early
/// one moves the path by metres more. This loss weighs errors by what they do to the path.
pub fn path_loss(x: &[f64], x_ref: &[f64], v0: f64, grad: &mut [f64]) -> f64 {
    assert!(x.len() >= DIM && x_ref.len() >= DIM && grad.len() >= DIM, "path_loss needs 160 controls");
    let states = rollout(&x[..DIM], v0);
    let refs = rollout(&x_ref[..DIM], v0);
    let w = 1.0 / STEPS as f64;
    let mut loss = 0.0;
    // adjoints of the state after the current step: position, heading, speed
    let (mut gp, mut gth, mut gv) = ([0.0f64; 2], 0.0f64, 0.0f64);
    grad[..DIM].iter_mut().for_each(|g| *g = 0.0);
    for t in (0..STEPS).rev() {
        let (s, r) = (&states[t + 1], &refs[t + 1]);
        let e = [s.p[0] - r.p[0], s.p[1] - r.p[1]];
        loss += w * (e[0] * e[0] + e[1] * e[1]);
        gp[0] += 2.0 * w * e[0];
        gp[1] += 2.0 * w * e[1];
        // p' = p + v' (cos th', sin th') dt
        let (c, sn) = (s.theta.cos(), s.theta.sin());
        gv += DT * (c * gp[0] + sn * gp[1]);
        gth += s.v * DT * (-sn * gp[0] + c * gp[1]);
        // th' = th + w dt
        grad[2 * t + 1] = DT * gth;
        // v' = max(v + a dt, 0)
        let prev_v = states[t].v;
        if prev_v + x[2 * t] * DT > 0.0 {
            grad[2 * t] = DT * gv;
        } else {
            grad[2 * t] = 0.0;
            gv = 0.0;
        }
    }
    loss
}

#[cfg(test)]
mod path_loss_tests {
    use super::*;

    /// Seeded controls: accelerations of standard deviation `sa`, yaw rates of `sw`.
    pub(super) fn random_controls(seed: u64, sa: f64, sw: f64) -> Vec<f64> {
        let mut g = crate::rng::PhiloxStream::new(seed, 0);
        (0..DIM).map(|i| if i % 2 == 0 { sa * g.normal() } else { sw * g.normal() }).collect()
    }

    fn controls(seed: u64) -> Vec<f64> {
        random_controls(seed, 0.8, 0.3)
    }

    #[test]
    fn path_loss_is_zero_on_the_reference_and_positive_off_it() {
        let x = controls(1);
        let mut g = vec![0.0; DIM];
        assert_eq!(path_loss(&x, &x, 6.0, &mut g), 0.0);
        assert!(g.iter().all(|&v| v == 0.0));
        let mut y = x.clone();
        y[1] += 0.5; // an early yaw-rate error moves every later position
        let early = path_loss(&y, &x, 6.0, &mut g);
        let mut z = x.clone();
        z[2 * (STEPS - 1) + 1] += 0.5; // the same error at the last step moves one position
        let late = path_loss(&z, &x, 6.0, &mut g);
        assert!(early > 100.0 * late, "early {early}, late {late}");
    }

    #[test]
    fn path_loss_gradient_matches_central_differences() {
        for (seed, v0) in [(2, 5.0), (3, 0.3), (4, 12.0)] {
            let (x, r) = (controls(seed), controls(seed + 100));
            let mut g = vec![0.0; DIM];
            path_loss(&x, &r, v0, &mut g);
            let mut scratch = vec![0.0; DIM];
            for i in 0..DIM {
                let h = 1e-6;
                let (mut a, mut b) = (x.clone(), x.clone());
                a[i] += h;
                b[i] -= h;
                // a step whose speed clamps is not differentiable there; skip those controls
                let clamps = |u: &[f64]| {
                    rollout(u, v0).windows(2).zip(u.chunks(2)).any(|(s, c)| s[0].v + c[0] * DT <= 0.0)
                };
                if clamps(&a) != clamps(&b) {
                    continue;
                }
                let fd =
                    (path_loss(&a, &r, v0, &mut scratch) - path_loss(&b, &r, v0, &mut scratch)) / (2.0 * h);
                let tol = 1e-5 * (1.0 + fd.abs());
                assert!(
                    (g[i] - fd).abs() <= tol,
                    "seed {seed} v0 {v0} control {i}: adjoint {} fd {fd}",
                    g[i]
                );
            }
        }
    }
}

/// The controls whose rollout from speed `v0` passes exactly through the positions
/// `xy = [x_1, y_1, ..., x_80, y_80]` (the inverse of [`rollout`], the sample of `drive-xy`):
/// step t moves by `d = p_{t+1} - p_t` (`p_0` the origin), so `v_{t+1} = |d| / dt`,
/// `theta_{t+1}` the direction of `d` (unwrapped to within pi of `theta_t`; kept when `d = 0`),
/// `a_t = (v_{t+1} - v_t) / dt`, `w_t = (theta_{t+1} - theta_t) / dt`, from `v_0 = v0` and
/// heading 0. Every speed is `|d| / dt >= 0`, so the rollout's clamp never acts and the rollout
/// of the result is `xy` up to rounding. A move shorter than [`MIN_MOVE`] also keeps the
/// heading: a stopped car does not turn on rounding noise (the rollout then ends within that
/// move's length of `xy`).
pub fn controls_of_positions<F: Copy + Into<f64>>(xy: &[F], v0: f64) -> Vec<f64> {
    let mut out = vec![0.0; DIM];
    let (mut p, mut v, mut th) = ([0.0f64; 2], v0, 0.0f64);
    for t in 0..STEPS.min(xy.len() / 2) {
        let q = [xy[2 * t].into(), xy[2 * t + 1].into()];
        let d = [q[0] - p[0], q[1] - p[1]];
        let len = d[0].hypot(d[1]);
        let v1 = len / DT;
        let th1 = if len >= MIN_MOVE { th + wrap_angle(d[1].atan2(d[0]) - th) } else { th };
        out[2 * t] = (v1 - v) / DT;
        out[2 * t + 1] = (th1 - th) / DT;
        (p, v, th) = (q, v1, th1);
    }
    out
}

/// The states of controls `x` rolled out from speed `v0` (the sample of `drive-states`):
/// `[dv_1, theta_1, ..., dv_80, theta_80]`, after each step the speed's change from `v0` (m/s)
/// and the heading (rad), as [`rollout`] computes them (its clamp at speed 0 included).
pub fn states_of_controls<F: Copy + Into<f64>>(x: &[F], v0: f64) -> Vec<f64> {
    rollout(x, v0)[1..].iter().flat_map(|s| [s.v - v0, s.theta]).collect()
}

/// The controls whose rollout from speed `v0` has the states `s` (the inverse of
/// [`states_of_controls`]): `a_t = (v_{t+1} - v_t) / dt` with `v_t = max(v0 + dv_t, 0)` and
/// `w_t = (theta_{t+1} - theta_t) / dt`, from `v_0 = v0` and heading 0. A speed change below
/// `-v0` is a stopped car (the rollout's clamp), so the rollout of the result is `s` up to
/// rounding wherever `v0 + dv_t >= 0`.
pub fn controls_of_states<F: Copy + Into<f64>>(s: &[F], v0: f64) -> Vec<f64> {
    let mut out = vec![0.0; DIM];
    let (mut v, mut th) = (v0, 0.0f64);
    for t in 0..STEPS.min(s.len() / 2) {
        let v1 = v0 + s[2 * t].into();
        let v1 = if v1 < 0.0 { 0.0 } else { v1 }; // not max(0): NaN stays NaN
        let th1 = s[2 * t + 1].into();
        out[2 * t] = (v1 - v) / DT;
        out[2 * t + 1] = (th1 - th) / DT;
        (v, th) = (v1, th1);
    }
    out
}

/// [`controls_of_states`] without the clamp: the linear differencing
/// `a_t = (dv_{t+1} - dv_t) / dt`, `w_t = (theta_{t+1} - theta_t) / dt` (`dv_0 = theta_0 = 0`),
/// through which the guidance surrogate and the state loss read a `drive-states` sample (the
/// rollout clamps the speed itself).
pub fn controls_of_states_linear(s: &[f64]) -> Vec<f64> {
    let mut out = vec![0.0; DIM];
    for t in 0..STEPS.min(s.len() / 2) {
        for j in 0..2 {
            let prev = if t == 0 { 0.0 } else { s[2 * (t - 1) + j] };
            out[2 * t + j] = (s[2 * t + j] - prev) / DT;
        }
    }
    out
}

/// The transpose of [`controls_of_states_linear`]: a gradient with respect to the controls
/// as one with respect to the states.
pub fn states_grad_of_controls_grad(g: &[f64]) -> Vec<f64> {
    let mut out = vec![0.0; DIM];
    for t in 0..STEPS.min(g.len() / 2) {
        for j in 0..2 {
            let next = if t + 1 < STEPS { g[2 * (t + 1) + j] } else { 0.0 };
            out[2 * t + j] = (g[2 * t + j] - next) / DT;
        }
    }
    out
}

/// The shortest move (m, 1 cm/s at 10 Hz) whose direction [`controls_of_positions`] reads as
/// the heading; a shorter one keeps the heading it had.
pub const MIN_MOVE: f64 = 1e-3;

/// An angle in `(-pi, pi]` (NaN stays NaN).
fn wrap_angle(a: f64) -> f64 {
    use std::f64::consts::{PI, TAU};
    let r = a.rem_euclid(TAU);
    if r > PI {
        r - TAU
    } else {
        r
    }
}

/// [`soft_log_posterior`] for a sample of positions (`drive-xy`): the surrogate reads only the
/// total heading change, which is the unwrapped heading of the last move, and the mean
/// acceleration `(|p_80 - p_79| / dt - v0) / 8 s`, so its gradient lies on `p_79` and `p_80`.
pub fn soft_log_posterior_positions(
    xy: &[f64],
    v0: f64,
    target: u32,
    tau_heading: f64,
    tau_accel: f64,
) -> (f64, Vec<f64>) {
    let c = controls_of_positions(xy, v0);
    let (lp, gc) = soft_log_posterior(&c, target, tau_heading, tau_accel);
    // the surrogate's derivatives with respect to the heading change and the mean acceleration
    let (dh, da) = (gc[1] / DT, gc[0] * HORIZON / DT);
    let mut g = vec![0.0; xy.len()];
    let t = STEPS - 1;
    let prev = if t == 0 { [0.0, 0.0] } else { [xy[2 * t - 2], xy[2 * t - 1]] };
    let d = [xy[2 * t] - prev[0], xy[2 * t + 1] - prev[1]];
    let r2 = d[0] * d[0] + d[1] * d[1];
    if r2 > 0.0 {
        let len = r2.sqrt();
        // d theta / d d = (-d_y, d_x) / |d|^2 (0 below MIN_MOVE, where the heading is kept: its
        // gradient from that earlier move is dropped); d A / d d = d / (|d| dt 8 s)
        let dh = if len >= MIN_MOVE { dh } else { 0.0 };
        let gd = [
            dh * (-d[1] / r2) + da * d[0] / (len * DT * HORIZON),
            dh * (d[0] / r2) + da * d[1] / (len * DT * HORIZON),
        ];
        g[2 * t] += gd[0];
        g[2 * t + 1] += gd[1];
        if t > 0 {
            g[2 * t - 2] -= gd[0];
            g[2 * t - 1] -= gd[1];
        }
    }
    (lp, g)
}

#[cfg(test)]
mod positions_tests {
    use super::*;

    fn controls(seed: u64) -> Vec<f64> {
        super::path_loss_tests::random_controls(seed, 0.5, 0.4)
    }

    #[test]
    fn controls_of_positions_inverts_the_rollout() {
        for (seed, v0) in [(1, 8.0), (2, 3.0), (3, 15.0)] {
            let c = controls(seed);
            let s = rollout(&c, v0);
            if s.iter().any(|s| s.v <= 0.0) {
                continue; // a clamped speed loses its acceleration
            }
            let xy: Vec<f64> = s[1..].iter().flat_map(|s| s.p).collect();
            let back = controls_of_positions(&xy, v0);
            for (i, (a, b)) in back.iter().zip(&c).enumerate() {
                assert!((a - b).abs() < 1e-6, "seed {seed} control {i}: {a} vs {b}");
            }
            assert_eq!(label(&back, Some(v0)), label(&c, Some(v0)));
        }
        // a full turn and back: the heading is unwrapped, not folded into (-pi, pi]
        let mut c = vec![0.0; DIM];
        for t in 0..STEPS {
            c[2 * t + 1] = if t < 40 { 1.2 } else { -1.2 };
        }
        let xy: Vec<f64> = rollout(&c, 6.0)[1..].iter().flat_map(|s| s.p).collect();
        let back = controls_of_positions(&xy, 6.0);
        assert!(back.iter().zip(&c).all(|(a, b)| (a - b).abs() < 1e-6));
    }

    #[test]
    fn the_positions_surrogate_gradient_matches_central_differences() {
        let c = controls(5);
        let v0 = 7.0;
        let xy: Vec<f64> = rollout(&c, v0)[1..].iter().flat_map(|s| s.p).collect();
        for target in [0, 4, 8] {
            // temperatures wide enough that the surrogate is not flat at this sample
            let (lp, g) = soft_log_posterior_positions(&xy, v0, target, 0.5, 0.5);
            assert!(lp.is_finite());
            for i in [0, 50, 2 * STEPS - 4, 2 * STEPS - 3, 2 * STEPS - 2, 2 * STEPS - 1] {
                let h = 1e-6;
                let (mut a, mut b) = (xy.clone(), xy.clone());
                a[i] += h;
                b[i] -= h;
                let fd = (soft_log_posterior_positions(&a, v0, target, 0.5, 0.5).0
                    - soft_log_posterior_positions(&b, v0, target, 0.5, 0.5).0)
                    / (2.0 * h);
                assert!(
                    (g[i] - fd).abs() <= 1e-5 * (1.0 + fd.abs()),
                    "target {target} x[{i}]: {} vs {fd}",
                    g[i]
                );
            }
        }
    }
}
