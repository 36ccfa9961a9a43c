//! The ego's controls, their unicycle rollout (TASKS.md drive, VBD's model), the labeller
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
