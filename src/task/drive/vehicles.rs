//! Vehicles of the drive task's scenes (see [`super::scene`]): the box shared by the ego and
//! the other agents, an agent's lane-following future, and the boxes on which the reference's
//! margin from the agents is checked. Builds on `geom` and `dynamics` alone.

use super::dynamics::{State, DT, STEPS};
use super::geom::{box_corners, boxes_overlap, Polyline, P2};

/// Vehicle box length (m), ego and agents.
pub const VEHICLE_LENGTH: f64 = 4.5;
/// Vehicle box width (m), ego and agents.
pub const VEHICLE_WIDTH: f64 = 2.0;

/// An other agent: its box and its states at steps `0..=80`.
#[derive(Clone, Debug, PartialEq)]
pub struct Agent {
    /// Box centre and heading per step, `81` entries.
    pub states: Vec<(P2, f64)>,
    /// Its (initial) speed, m/s.
    pub speed: f64,
    /// Box length (m).
    pub length: f64,
    /// Box width (m).
    pub width: f64,
}

impl Agent {
    /// Box corners at step t.
    pub fn corners(&self, t: usize) -> [P2; 4] {
        let (c, h) = self.states[t];
        box_corners(c, h, self.length, self.width)
    }
}

/// An agent driving at `speed` along `path` from arc length `s0`, stopping at its end.
pub(super) fn drive_agent(path: &Polyline, s0: f64, speed: f64) -> Agent {
    let end = path.length();
    let (mut s, mut states) = (s0, Vec::with_capacity(STEPS + 1));
    states.push(path.at(s));
    for _ in 0..STEPS {
        let v = speed.min((2.0 * 3.0 * (end - s).max(0.0)).sqrt());
        s += v * DT;
        states.push(path.at(s));
    }
    Agent { states, speed, length: VEHICLE_LENGTH, width: VEHICLE_WIDTH }
}

/// The ego's boxes along `states`.
pub(super) fn ego_boxes(states: &[State]) -> Vec<[P2; 4]> {
    states.iter().map(|s| box_corners(s.p, s.theta, VEHICLE_LENGTH, VEHICLE_WIDTH)).collect()
}

/// The agent's boxes inflated by 1.0 x 0.6 m, so that the reference keeps a margin.
pub(super) fn inflated(a: &Agent) -> Vec<[P2; 4]> {
    a.states.iter().map(|&(c, h)| box_corners(c, h, a.length + 1.0, a.width + 0.6)).collect()
}

/// True when an agent's inflated boxes ([`inflated`]) touch `ego[t]` at a step `t` that `ego`
/// covers.
pub(super) fn near(inflated: &[[P2; 4]], ego: &[[P2; 4]]) -> bool {
    inflated.iter().zip(ego).any(|(b, e)| boxes_overlap(b, e))
}
