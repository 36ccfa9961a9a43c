//! The generator's driver of the drive task's scenes (see [`super::scene`]): pure pursuit on
//! a route with a proportional speed controller toward a speed goal under the route's turn and
//! stop caps, AR(1) noise on both controls, and, for a driver that yields
//! ([`Traffic::Yield`](super::scene::Traffic::Yield)), the cap and the brake the vehicles on
//! its route ahead impose. Builds on `layout` (the routes) and `vehicles` (the agents' boxes
//! and futures), never on `scene`, which draws its references and futures with it.

use super::dynamics::{step, Speed, State, DT, STEPS};
use super::geom::{dir, dot, norm, sub, Polyline};
use super::layout::{uni, RouteOption, BEHIND, HALF};
use super::vehicles::{Agent, VEHICLE_LENGTH, VEHICLE_WIDTH};
use crate::rng::PhiloxStream;

/// Speed limit of the generator (m/s).
pub const V_MAX: f64 = 20.0;
/// Comfortable deceleration for speed caps (m/s^2).
const BRAKE: f64 = 2.0;
/// [`Traffic::Yield`](super::scene::Traffic::Yield): the gap (m, bumper to bumper) the ego's driver
/// keeps to a vehicle on its route ahead.
pub const MIN_GAP: f64 = 2.0;
/// [`Traffic::Yield`](super::scene::Traffic::Yield): how far ahead along its route (m) the ego's
/// driver looks for vehicles.
const FOLLOW_RANGE: f64 = 100.0;
/// [`Traffic::Yield`](super::scene::Traffic::Yield): a vehicle whose centre is within this distance
/// (m) of the ego's route is on it (half a lane plus half a car).
const ON_ROUTE: f64 = HALF + VEHICLE_WIDTH / 2.0;

/// Speed cap along a route.
#[derive(Clone, Copy, Debug)]
enum Cap {
    /// At most `v` on `[s0, s1]`, braking at [`BRAKE`] before.
    Arc { s0: f64, s1: f64, v: f64 },
    /// Stop at `s`.
    Stop { s: f64 },
}

impl Cap {
    fn at(&self, s: f64) -> f64 {
        match *self {
            Cap::Arc { s0, s1, v } => {
                if s < s0 {
                    (v * v + 2.0 * BRAKE * (s0 - s)).sqrt()
                } else if s <= s1 {
                    v
                } else {
                    f64::INFINITY
                }
            }
            Cap::Stop { s: stop } => (2.0 * BRAKE * (stop - s).max(0.0)).sqrt(),
        }
    }
}

/// The ego's speed profile: from v0 toward `goal` at `rate` from time `start`.
#[derive(Clone, Copy, Debug)]
struct Profile {
    v0: f64,
    goal: f64,
    rate: f64,
    start: f64,
}

impl Profile {
    fn at(&self, t: f64) -> f64 {
        let moved = self.rate * (t - self.start).max(0.0);
        if self.goal >= self.v0 {
            (self.v0 + moved).min(self.goal)
        } else {
            (self.v0 - moved).max(self.goal)
        }
    }
}

/// Pure pursuit on `route` with a proportional speed controller toward `min(profile, caps)`
/// and, for a driver that yields, [`follow`] of `traffic`; AR(1) noise on both controls.
fn track(
    route: &Polyline,
    profile: Profile,
    caps: &[Cap],
    traffic: &[Agent],
    rng: &mut PhiloxStream,
) -> Vec<f32> {
    let (k_look, k_v) = (uni(rng, 0.4, 0.7), uni(rng, 0.8, 1.5));
    let (rho, sa, sw) = (0.95f64, uni(rng, 0.05, 0.2), uni(rng, 0.002, 0.015));
    let q = (1.0 - rho * rho).sqrt();
    let (mut na, mut nw) = (0.0, 0.0);
    let mut s = State { p: [0.0, 0.0], theta: 0.0, v: profile.v0 };
    let mut s_prev = 0.0;
    let mut out = Vec::with_capacity(2 * STEPS);
    for t in 0..STEPS {
        let sc = route.project(s.p, (s_prev - 1.0f64).max(0.0), 40.0);
        s_prev = sc;
        let look = (3.0 + k_look * s.v).clamp(3.0, 15.0);
        let target = route.at(sc + look).0;
        let d = sub(target, s.p);
        let (c, sn) = (s.theta.cos(), s.theta.sin());
        let rel = [c * d[0] + sn * d[1], -sn * d[0] + c * d[1]];
        let dist = rel[0].hypot(rel[1]).max(1e-6);
        let kappa = 2.0 * rel[1] / (dist * dist);
        na = rho * na + q * sa * rng.normal();
        nw = rho * nw + q * sw * rng.normal();
        let w = (kappa * s.v).clamp(-1.0, 1.0) + nw;
        let ahead = sc + 0.5 * s.v;
        let (follow_cap, follow_brake) = follow(route, sc, s.v, traffic, t);
        let cap = caps.iter().map(|c| c.at(ahead)).fold(follow_cap, f64::min);
        let v_des = profile.at((t + 1) as f64 * DT).min(cap);
        let a = (k_v * (v_des - s.v)).min(follow_brake).clamp(-4.0, 3.0) + na;
        // Stopped behind a vehicle, the driver holds the brake (the noise does not creep it on).
        let a = if follow_cap < 0.5 { a.min(0.0) } else { a };
        s = step(s, a, w);
        out.push(a as f32);
        out.push(w as f32);
    }
    out
}

/// What the agents on the ego's route ahead allow the ego at arc length `sc` of `route`, speed
/// `v`, step `t`: a speed cap (m/s), the speed from which it could still brake at [`BRAKE`] to
/// [`MIN_GAP`] behind the nearest such agent, plus that agent's speed along the route (a car
/// driving away needs less room), and an acceleration bound (m/s^2), the constant deceleration
/// that brings it to that agent's speed at [`MIN_GAP`] behind it (when it is faster), which
/// the speed controller's lag alone would not. Both infinite when no agent is within
/// [`FOLLOW_RANGE`] ahead. An agent is on the route when its centre is within [`ON_ROUTE`] of
/// the centre line, ahead of the ego's own position.
fn follow(route: &Polyline, sc: f64, v: f64, traffic: &[Agent], t: usize) -> (f64, f64) {
    traffic
        .iter()
        .filter_map(|a| {
            let (c, _) = a.states[t];
            let sa = route.project(c, sc, FOLLOW_RANGE);
            let (q, heading) = route.at(sa);
            if sa <= sc + 0.5 || norm(sub(c, q)) > ON_ROUTE {
                return None;
            }
            let lead = (dot(sub(a.states[t + 1].0, c), dir(heading)) / DT).max(0.0);
            let gap = sa - sc - VEHICLE_LENGTH - MIN_GAP;
            let cap = (lead * lead + 2.0 * BRAKE * gap).max(0.0).sqrt();
            let brake = if v > lead { -(v * v - lead * lead) / (2.0 * gap.max(0.5)) } else { f64::INFINITY };
            Some((cap, brake))
        })
        .fold((f64::INFINITY, f64::INFINITY), |(c, b), (c2, b2)| (c.min(c2), b.min(b2)))
}

/// The generator's driver on `route` from `v0`: a speed goal of class `speed` (accelerate:
/// `v0 + U(3, 10)`, at most [`V_MAX`]; decelerate: `v0 - U(3, 12)`, at least 0; maintain:
/// `v0 U(0.95, 1.05)`), reached at `U(0.8, 2.5)` m/s^2 from `U(0, 2)` s, under the route's turn
/// and stop caps, tracked by [`track`]; it yields to `traffic` ([`follow`]), and with none it
/// never looks at the other agents.
pub(super) fn drive(
    route: &RouteOption,
    v0: f64,
    speed: Speed,
    traffic: &[Agent],
    rng: &mut PhiloxStream,
) -> Vec<f32> {
    let goal = match speed {
        Speed::Accelerate => (v0 + uni(rng, 3.0, 10.0)).min(V_MAX),
        Speed::Decelerate => (v0 - uni(rng, 3.0, 12.0)).max(0.0),
        Speed::Maintain => v0 * uni(rng, 0.95, 1.05),
    };
    let profile = Profile { v0, goal, rate: uni(rng, 0.8, 2.5), start: uni(rng, 0.0, 2.0) };
    let mut caps = Vec::new();
    if let Some((s0, s1, r)) = route.arc {
        let v = (uni(rng, 1.5, 3.0) * r).sqrt();
        caps.push(Cap::Arc { s0: s0 + BEHIND, s1: s1 + BEHIND, v });
    }
    if let Some(stop) = route.stop {
        caps.push(Cap::Stop { s: stop });
    }
    track(&route.line, profile, &caps, traffic, rng)
}

/// One of `routes` (non-empty) drawn by their weights from one uniform (the first when the
/// weights sum to nothing).
pub(super) fn pick_route<'r>(routes: &'r [RouteOption], rng: &mut PhiloxStream) -> &'r RouteOption {
    let total: f64 = routes.iter().map(|r| r.weight).sum();
    let mut u = rng.uniform() * total;
    routes
        .iter()
        .find(|r| {
            u -= r.weight;
            u < 0.0
        })
        .unwrap_or(&routes[0])
}

#[cfg(test)]
mod tests {
    use super::super::dynamics::rollout;
    use super::super::geom::boxes_overlap;
    use super::super::layout::road;
    use super::super::vehicles::{drive_agent, ego_boxes};
    use super::*;

    /// Whether the ego, driving `controls` from `v0`, overlaps `car` at some step.
    fn hits(controls: &[f32], v0: f64, car: &Agent) -> bool {
        ego_boxes(&rollout(controls, v0))
            .iter()
            .enumerate()
            .skip(1)
            .any(|(t, b)| boxes_overlap(b, &car.corners(t)))
    }

    /// On a one-lane road with a car in the ego's lane ahead, the yielding driver ends behind
    /// it, at most [`MIN_GAP`] plus a little from it and never touching it (stopped behind a
    /// standing car, at the car's speed behind a moving one), where the same draws without
    /// the car (the blind driver) run into it; with no car in the way both drive alike.
    #[test]
    fn the_yielding_driver_stops_or_follows_behind_a_car_the_blind_one_hits() {
        let g = road(1, 1, 0, None, &mut PhiloxStream::new(3, 1));
        let route = g.routes.iter().find(|r| !r.lane_change && r.stop.is_none()).unwrap();
        let line = &route.line;
        let s_ego = line.project([0.0, 0.0], 0.0, 100.0);
        for (ahead, speed) in [(40.0, 0.0), (25.0, 0.0), (30.0, 4.0)] {
            let car = drive_agent(line, s_ego + ahead, speed);
            for seed in 0..16 {
                let v0 = 12.0;
                let draws = || PhiloxStream::new(seed, 9);
                let blind = drive(route, v0, Speed::Maintain, &[], &mut draws());
                let yielding = drive(route, v0, Speed::Maintain, std::slice::from_ref(&car), &mut draws());
                assert!(
                    hits(&blind, v0, &car),
                    "car {ahead} m ahead at {speed} m/s, seed {seed}: the blind driver"
                );
                assert!(!hits(&yielding, v0, &car), "car {ahead} m ahead at {speed} m/s, seed {seed}");
                let end = *rollout(&yielding, v0).last().unwrap();
                let gap = line.project(car.states[STEPS].0, 0.0, 400.0)
                    - line.project(end.p, 0.0, 400.0)
                    - VEHICLE_LENGTH;
                // about two seconds' headway at most behind a moving car
                let most = MIN_GAP + 3.0 + 2.0 * speed;
                assert!((0.0..=most).contains(&gap), "gap {gap} m behind a car at {speed} m/s, seed {seed}");
                assert!(
                    (end.v - speed).abs() < 1.0,
                    "speed {} behind a car at {speed} m/s, seed {seed}",
                    end.v
                );
                // A car behind the ego, or in no lane of its route, changes nothing.
                let behind = drive_agent(line, (s_ego - 15.0).max(0.0), 0.0);
                let unbothered =
                    drive(route, v0, Speed::Maintain, std::slice::from_ref(&behind), &mut draws());
                assert_eq!(unbothered, blind);
            }
        }
    }
}
