//! Road layouts of the drive task (see [`super::scene`] for their definitions): lane centre
//! lines, agent paths, the drivable area as a union of polygons, and the ego's route options.
//! Junctions are built in a frame centred on the junction with the ego's arm pointing -x
//! (the other arms are it turned by quarter turns, exactly) and shifted into the ego frame.
//!
//! The dependency goes one way, `scene` -> `layout`: this module owns the road's dimensions
//! ([`LANE_WIDTH`], [`KERB_RADIUS`] and the lengths of the arms and roads) and its types
//! ([`Geometry`], [`RouteOption`]), and imports nothing from the scene generator, which builds
//! its scenes on them (and re-exports the public dimensions).

use super::dynamics::Steer;
use super::geom::{add, dir, rot90, scale, Area, Polyline, P2};
use crate::rng::PhiloxStream;

/// Lane width (m).
pub const LANE_WIDTH: f64 = 3.7;
/// Kerb radius at junction corners (m).
pub const KERB_RADIUS: f64 = 10.0;
pub(super) const HALF: f64 = LANE_WIDTH / 2.0;
/// Half the junction box (one lane each way).
pub(super) const JBOX: f64 = LANE_WIDTH;
/// Length of the junction arms beyond the box (m).
pub(super) const ARM: f64 = 170.0;
/// Road behind the ego (m).
pub(super) const BEHIND: f64 = 30.0;
/// Road ahead of a curve's end or of a straight road's start (m).
pub(super) const AHEAD: f64 = 200.0;

/// A route the ego may take: its centre line, steering class and turn geometry.
#[derive(Clone, Debug, PartialEq)]
pub(super) struct RouteOption {
    pub(super) line: Polyline,
    pub(super) steer: Steer,
    /// Arc start (arc length from the ego) and radius of a turn or curve.
    pub(super) arc: Option<(f64, f64, f64)>,
    /// Stop line (arc length along `line`), for stop routes.
    pub(super) stop: Option<f64>,
    pub(super) weight: f64,
    /// A lane change (a path across lanes, not along one).
    pub(super) lane_change: bool,
}

/// Lanes, agent paths, drivable area and ego routes of a layout.
pub(super) struct Geometry {
    pub(super) lanes: Vec<Polyline>,
    pub(super) agent_paths: Vec<Polyline>,
    pub(super) area: Area,
    pub(super) routes: Vec<RouteOption>,
}

pub(super) fn uni(rng: &mut PhiloxStream, lo: f64, hi: f64) -> f64 {
    lo + (hi - lo) * rng.uniform()
}

fn arc_points(centre: P2, r: f64, from: f64, to: f64) -> Vec<P2> {
    let n = ((r * (to - from).abs()).ceil() as usize).max(4);
    (0..=n).map(|i| add(centre, scale(dir(from + (to - from) * i as f64 / n as f64), r))).collect()
}

/// A junction; `arms[k]` says whether arm k exists (0 west = the ego's, 1 south, 2 east,
/// 3 north; arm k is arm 0 turned by k quarter turns). `c`: distance to the centre.
pub(super) fn junction(arms: [bool; 4], c: f64) -> Geometry {
    let shift = [c, HALF];
    let to_ego = |p: P2| add(p, shift);
    let line = |pts: Vec<P2>| Polyline::new(pts.into_iter().map(to_ego).collect());
    let len = |k: usize| if k == 0 { c - JBOX + BEHIND } else { ARM };
    let (rc, e) = (KERB_RADIUS, 0.05);
    let mut g = Geometry { lanes: vec![], agent_paths: vec![], area: Area::default(), routes: vec![] };
    let arc_r = |k: usize| {
        arc_points([-JBOX - rc, -JBOX - rc], rc + HALF, std::f64::consts::FRAC_PI_2, 0.0)
            .into_iter()
            .map(|p| rot90(p, k))
            .collect::<Vec<_>>()
    };
    let arc_l = |k: usize| {
        arc_points([-JBOX - rc, JBOX + rc], rc + 3.0 * HALF, -std::f64::consts::FRAC_PI_2, 0.0)
            .into_iter()
            .map(|p| rot90(p, k))
            .collect::<Vec<_>>()
    };
    g.area
        .push([[-JBOX, -JBOX], [JBOX, -JBOX], [JBOX, JBOX], [-JBOX, JBOX]].into_iter().map(to_ego).collect());
    for k in (0..4).filter(|&k| arms[k]) {
        let l = len(k);
        let r = |p: P2| rot90(p, k);
        let inc = vec![r([-JBOX - l, -HALF]), r([-JBOX, -HALF])];
        let out = vec![r([-JBOX, HALF]), r([-JBOX - l, HALF])];
        g.lanes.push(line(inc.clone()));
        g.lanes.push(line(out.clone()));
        g.agent_paths.push(line(out));
        if arms[(k + 2) % 4] {
            g.lanes.push(line(vec![r([-JBOX, -HALF]), r([JBOX, -HALF])]));
            g.agent_paths.push(line(vec![r([-JBOX - l, -HALF]), r([JBOX + len((k + 2) % 4), -HALF])]));
        } else {
            g.agent_paths.push(line(inc));
        }
        if arms[(k + 1) % 4] {
            g.lanes.push(line(arc_r(k)));
        }
        if arms[(k + 3) % 4] {
            g.lanes.push(line(arc_l(k)));
        }
        let rect = [[-JBOX - l, -JBOX], [-JBOX + 0.1, -JBOX], [-JBOX + 0.1, JBOX], [-JBOX - l, JBOX]];
        g.area.push(rect.into_iter().map(|p| to_ego(r(p))).collect());
        if arms[(k + 1) % 4] {
            // Kerb fillet between arm k and the next: the corner square minus the kerb disc.
            let mut poly = vec![[-JBOX + e, -JBOX + e], [-JBOX - rc, -JBOX + e]];
            poly.extend(arc_points([-JBOX - rc, -JBOX - rc], rc, std::f64::consts::FRAC_PI_2, 0.0));
            poly.push([-JBOX + e, -JBOX - rc]);
            g.area.push(poly.into_iter().map(|p| to_ego(r(p))).collect());
        }
    }
    let start = [-JBOX - len(0), -HALF];
    let turn_s0 = len(0) - rc;
    if arms[2] {
        g.routes.push(RouteOption {
            line: line(vec![start, [JBOX + ARM, -HALF]]),
            steer: Steer::Straight,
            arc: None,
            stop: None,
            weight: 1.0,
            lane_change: false,
        });
    }
    for (k, steer, arc, end, radius) in [
        (1, Steer::Right, arc_r(0), [-HALF, -JBOX - ARM], rc + HALF),
        (3, Steer::Left, arc_l(0), [HALF, JBOX + ARM], rc + 3.0 * HALF),
    ] {
        if arms[k] {
            let mut pts = vec![start];
            pts.extend(arc);
            pts.push(end);
            let s1 = turn_s0 + radius * std::f64::consts::FRAC_PI_2;
            g.routes.push(RouteOption {
                line: line(pts),
                steer,
                arc: Some((turn_s0 - BEHIND, s1 - BEHIND, radius)),
                stop: None,
                weight: 1.0,
                lane_change: false,
            });
        }
    }
    g.routes.push(RouteOption {
        line: line(vec![start, [JBOX + ARM, -HALF]]),
        steer: Steer::Straight,
        arc: None,
        stop: Some(len(0) - 1.0),
        weight: if arms[2] { 0.25 } else { 0.5 },
        lane_change: false,
    });
    g
}

/// Spine samples (point, heading) of a road: straight to `s0` ahead, an arc of radius `r`
/// turning by `phi` (signed, left positive), then straight.
fn spine(y0: f64, s0: f64, r: f64, phi: f64) -> Vec<(P2, f64)> {
    let mut pts: Vec<(P2, f64)> = Vec::new();
    let n0 = ((s0 + BEHIND) / 10.0).ceil().max(1.0) as usize;
    for i in 0..=n0 {
        pts.push(([-BEHIND + (s0 + BEHIND) * i as f64 / n0 as f64, y0], 0.0));
    }
    let mut last = pts.last().copied().expect("non-empty");
    if phi != 0.0 {
        let sg = phi.signum();
        let centre = add(last.0, [0.0, sg * r]);
        let n = ((r * phi.abs()).ceil() as usize).max(4);
        for i in 1..=n {
            let h = phi * i as f64 / n as f64;
            pts.push((add(centre, scale(dir(h - sg * std::f64::consts::FRAC_PI_2), r)), h));
        }
        last = *pts.last().expect("non-empty");
    }
    for i in 1..=20 {
        pts.push((add(last.0, scale(dir(last.1), AHEAD * i as f64 / 20.0)), last.1));
    }
    pts
}

fn offset(sp: &[(P2, f64)], o: f64) -> Vec<P2> {
    sp.iter().map(|&(p, h)| add(p, scale(dir(h + std::f64::consts::FRAC_PI_2), o))).collect()
}

/// A road of `same` lanes in the ego's direction (the ego on lane `ego`, 0 = rightmost) and
/// `opposite` oncoming lanes; `curve = (s0, r, phi)` bends it.
pub(super) fn road(
    same: usize,
    opposite: usize,
    ego: usize,
    curve: Option<(f64, f64, f64)>,
    rng: &mut PhiloxStream,
) -> Geometry {
    let o_of = |i: usize| -(i as f64 + 0.5) * LANE_WIDTH;
    let (s0, r, phi) = curve.unwrap_or((AHEAD, 1.0, 0.0));
    let sp = spine(-o_of(ego), s0, r, phi);
    let mut g = Geometry { lanes: vec![], agent_paths: vec![], area: Area::default(), routes: vec![] };
    for i in 0..same {
        g.lanes.push(Polyline::new(offset(&sp, o_of(i))));
    }
    for j in 0..opposite {
        let mut pts = offset(&sp, (j as f64 + 0.5) * LANE_WIDTH);
        pts.reverse();
        g.lanes.push(Polyline::new(pts));
    }
    g.agent_paths = g.lanes.clone();
    let mut poly = offset(&sp, opposite as f64 * LANE_WIDTH);
    let mut right = offset(&sp, -(same as f64) * LANE_WIDTH);
    right.reverse();
    poly.extend(right);
    g.area.push(poly);
    let ego_lane = g.lanes[ego].clone();
    // The ego lane's radius: the centre is on the turning side, offsets are positive left.
    let arc = curve.map(|(s0, r, phi)| {
        let lane_r = r - phi.signum() * o_of(ego);
        (s0, s0 + lane_r * phi.abs(), lane_r)
    });
    let steer = if phi > 0.0 {
        Steer::Left
    } else if phi < 0.0 {
        Steer::Right
    } else {
        Steer::Straight
    };
    g.routes.push(RouteOption { line: ego_lane, steer, arc, stop: None, weight: 1.0, lane_change: false });
    if curve.is_none() {
        // Lane changes to a neighbour: a smoothstep in the lateral offset.
        let spine_line = Polyline::new(sp.iter().map(|&(p, _)| p).collect());
        for target in [ego.wrapping_sub(1), ego + 1].into_iter().filter(|&t| t < same) {
            let (start, dur) = (uni(rng, 5.0, 35.0), uni(rng, 30.0, 60.0));
            let pts: Vec<P2> = (0..=((AHEAD + BEHIND) as usize))
                .map(|i| {
                    let s = i as f64;
                    let (p, h) = spine_line.at(s);
                    let f = ((s - BEHIND - start) / dur).clamp(0.0, 1.0);
                    let o = o_of(ego) + (o_of(target) - o_of(ego)) * f * f * (3.0 - 2.0 * f);
                    add(p, scale(dir(h + std::f64::consts::FRAC_PI_2), o))
                })
                .collect();
            g.routes.push(RouteOption {
                line: Polyline::new(pts),
                steer: Steer::Straight,
                arc: None,
                stop: None,
                weight: 0.5,
                lane_change: true,
            });
        }
    }
    g
}
