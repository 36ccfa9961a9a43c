//! Scene generator of the drive task: road layouts around the ego (ego-centric frame, the
//! ego at the origin heading +x, right-hand traffic), other agents with lane-following
//! futures, and the ego's reference future tracked by pure pursuit and a speed controller.
//!
//! Everything is a pure function of one 64-bit scene seed (one Philox stream), so metrics can
//! regenerate a data set row's scene from the seed stored with it.
//!
//! Layouts (probabilities 0.3 / 0.3 / 0.2 / 0.2):
//! - **straight** road: 1–3 lanes in the ego's direction, 0–2 oncoming; routes: follow the
//!   lane, or a lane change to a neighbouring same-direction lane.
//! - **intersection** (4-way) and **T-junction** (the ego on the stem, or on the through road
//!   with one side road): one lane per direction, the junction centre 16–45 m ahead, kerb
//!   radius 10 m at the corners; routes: straight, left, right where the arms exist, or a
//!   stop at the stop line.
//! - **curve**: 1–2 lanes in the ego's direction and one oncoming, bending left or right by
//!   45–120 deg on a radius of 25–90 m starting 0–30 m ahead; route: follow the lane.
//!
//! The drivable area is a union of polygons (arms, junction box, kerb fillets, road bands).
//! Agents (0–8, boxes 4.5 x 2.0 m, within 80 m of the ego, a fifth of them standing) drive at constant speed along
//! their lane (straight through junctions; stopping at a lane's end); an agent is dropped when
//! its box, inflated by 1.0 x 0.6 m, would touch the ego's reference or another agent at any
//! step, so the reference is collision-free by construction. A reference that leaves the
//! drivable area is redrawn. [`Scene::blind_futures`] draws other futures of a requested mode
//! in the same scene by the same driver, who never looks at the agents (the collision target of
//! the drive metrics).
//!
//! Under [`Traffic::Yield`] (the `-yield` tasks) the agents are placed first, clear only of
//! each other and of the ego's starting box, and the ego's driver looks at them: it follows
//! whatever is on its route ahead (a slower car, a standing one, a car crossing or oncoming in
//! a turn) at the speed from which it could brake to [`MIN_GAP`] behind it at 2 m/s^2 (plus
//! that vehicle's own speed along the route), braking harder where its speed controller would
//! be too slow, and holding the brake once stopped behind it. An agent that still comes near
//! the reference (one that would run into the ego from behind or from the side) is dropped and
//! the reference redrawn without it, so the reference is collision-free here too, but by
//! yielding to the traffic that stays rather than by clearing it away.
//!
//! The generator is layered one way: `layout` (the road geometry, its dimensions and routes),
//! `vehicles` (the vehicle boxes, the agents' futures) and `driver` (the ego's driver) import
//! nothing from this module, which composes them into scenes and re-exports their public items.

use super::driver::{drive, pick_route};
use super::dynamics::{label, rollout, Speed, State, Steer, DT, SPEEDS, STEPS, TURN_THRESHOLD};
use super::geom::{box_corners, boxes_overlap, norm, Area, Polyline, P2};
use super::layout::{junction, road, uni, Geometry, RouteOption, BEHIND};
use super::vehicles::{drive_agent, ego_boxes, inflated, near};
use crate::rng::PhiloxStream;

pub use super::driver::{MIN_GAP, V_MAX};
pub use super::layout::{KERB_RADIUS, LANE_WIDTH};
pub use super::vehicles::{Agent, VEHICLE_LENGTH, VEHICLE_WIDTH};

/// Most other agents per scene.
pub const MAX_AGENTS: usize = 8;
/// Largest lateral acceleration the feasibility rule allows in a turn (m/s^2).
pub const A_LAT_MAX: f64 = 4.0;
/// Philox tag of the scene stream.
const TAG_SCENE: u32 = 0x4452_5643;
/// Philox tag of [`Scene::blind_futures`]' stream.
const TAG_BLIND: u32 = 0x424c_4e44;
/// Philox tag of [`Scene::yielding_futures`]' stream.
const TAG_YIELDING: u32 = 0x5949_4c44;
const ATTEMPTS: usize = 40;
/// Agents start within this distance of the ego (m).
pub const NEAR: f64 = 80.0;
/// [`Traffic::Yield`]: how often the reference is redrawn without the agents that still come
/// near it.
const YIELD_PASSES: usize = 4;

/// How a scene's agents and the ego's reference future share the road.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Traffic {
    /// The reference is drawn first by a driver who never looks at the agents, then every agent
    /// that would come near it is dropped (the tasks without `-yield`).
    #[default]
    Cleared,
    /// The agents are placed first and the ego's driver yields to those on its route ahead
    /// (module docs; the `-yield` tasks).
    Yield,
}

/// Road layout of a scene.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum RoadLayout {
    /// Straight multi-lane road.
    Straight = 0,
    /// 4-way intersection.
    Intersection = 1,
    /// T-junction.
    TJunction = 2,
    /// Curved road.
    Curve = 3,
}

/// One generated scene with its reference future.
#[derive(Clone, Debug, PartialEq)]
pub struct Scene {
    /// Its layout.
    pub layout: RoadLayout,
    /// Lane centre lines (including the junction connectors), in the ego frame.
    pub lanes: Vec<Polyline>,
    /// Drivable area.
    pub area: Area,
    /// Other agents.
    pub agents: Vec<Agent>,
    /// How the agents and the reference share the road.
    pub traffic: Traffic,
    /// Ego initial speed (m/s).
    pub v0: f64,
    /// The route the reference tracked.
    pub route: Polyline,
    /// Reference controls `[a_0, w_0, ...]` (f32, as stored).
    pub controls: Vec<f32>,
    /// Modes the layout and v0 make feasible, a heuristic: the steering classes of the
    /// layout's routes (a turn when 30 deg of its arc lies within the speed class's 8-s reach
    /// and, unless decelerating, `v0 <= sqrt(A_LAT_MAX r)`; a stop route gives
    /// straight-decelerate only) times the speed classes v0 allows (accelerate:
    /// `v0 + 4 <= V_MAX`; decelerate: `v0 >= 4.5`).
    pub feasible: [bool; 9],
    /// Every route of the layout (the reference tracked one of them), for [`Scene::blind_futures`].
    pub(super) routes: Vec<RouteOption>,
}

/// True when every corner of the ego's box lies in `area` at steps `1..=80` of `states`.
pub fn on_road(states: &[State], area: &Area) -> bool {
    states
        .iter()
        .skip(1)
        .all(|s| box_corners(s.p, s.theta, VEHICLE_LENGTH, VEHICLE_WIDTH).iter().all(|&c| area.contains(c)))
}

/// The reach (m) of the ego in 8 s under a speed class, for the feasibility rule.
fn reach(speed: Speed, v0: f64) -> f64 {
    let t = STEPS as f64 * DT;
    match speed {
        Speed::Accelerate => v0 * t + 0.5 * 1.0 * t * t,
        Speed::Maintain => v0 * t,
        Speed::Decelerate => (v0 * t - 0.5 * 0.5 * t * t).max(0.0),
    }
}

fn speed_ok(speed: Speed, v0: f64) -> bool {
    match speed {
        Speed::Accelerate => v0 + 4.0 <= V_MAX,
        Speed::Decelerate => v0 >= 4.5,
        Speed::Maintain => true,
    }
}

impl Scene {
    /// The scene of `seed` with cleared traffic ([`Traffic::Cleared`], deterministic).
    pub fn generate(seed: u64) -> Scene {
        Self::generate_with(seed, Traffic::Cleared)
    }

    /// The scene of `seed` under `traffic` (deterministic). Both kinds draw the layout, starting
    /// speed, route and speed goal from the same distributions (not the same values: the
    /// agents come first under [`Traffic::Yield`]).
    pub fn generate_with(seed: u64, traffic: Traffic) -> Scene {
        let mut rng = PhiloxStream::new(seed, TAG_SCENE);
        for _ in 0..ATTEMPTS {
            if let Some(s) = Self::attempt(&mut rng, traffic) {
                return s;
            }
        }
        Scene { traffic, ..Self::fallback(&mut rng) }
    }

    /// Up to `n` futures of mode `mode` in this scene by the generator's own driver, which is
    /// blind to the other agents: each try draws a route and a speed goal as the generator does
    /// (the layout's routes by their weights, the three speed classes alike), tracks it from
    /// `v0` and keeps the future when it stays on the road and is labelled `mode`. So the
    /// futures are the generator's own futures of that mode in this layout from this start (the
    /// label comes from the rolled-out path: a slow drive along a bend may be straight, a capped
    /// acceleration in a turn may be maintain). At most `tries` tries;
    /// fewer than `n` futures come back when the mode is hard to reach from this start, none
    /// when it is out of reach. Deterministic in `seed`.
    ///
    /// The agents were cleared from the reference future only, so these futures may hit them:
    /// how often they do is the collision rate of a driver that asks for `mode` and ignores the
    /// traffic, the rate a model should beat.
    pub fn blind_futures(&self, mode: u32, n: usize, tries: usize, seed: u64) -> Vec<Vec<f32>> {
        self.futures(mode, n, tries, PhiloxStream::new(seed, TAG_BLIND), &[])
    }

    /// Up to `n` futures of `mode` (its label, on the road, clear of every agent) by the
    /// generator's driver yielding to this scene's agents, as a [`Traffic::Yield`] scene's
    /// reference is drawn, from `tries` draws; none when the layout, v0 or the traffic rule the
    /// mode out. Deterministic in `seed`.
    ///
    /// Whether one exists says whether the traffic allows the mode: a driver that yields asked
    /// for a left turn behind a standing car may only be able to stop.
    pub fn yielding_futures(&self, mode: u32, n: usize, tries: usize, seed: u64) -> Vec<Vec<f32>> {
        self.futures(mode, n, tries, PhiloxStream::new(seed, TAG_YIELDING), &self.agents)
    }

    /// The generator's driver asked for `mode`, yielding to `traffic`: the futures of `tries`
    /// draws from `rng` that carry the label and stay on the road (and, yielding, clear of the
    /// agents), at most `n`.
    fn futures(
        &self,
        mode: u32,
        n: usize,
        tries: usize,
        mut rng: PhiloxStream,
        traffic: &[Agent],
    ) -> Vec<Vec<f32>> {
        let mut out = Vec::new();
        for _ in 0..tries {
            if out.len() >= n || self.routes.is_empty() {
                break;
            }
            let route = pick_route(&self.routes, &mut rng);
            let x = drive(route, self.v0, SPEEDS[rng.index(3)], traffic, &mut rng);
            let states = rollout(&x, self.v0);
            if label(&x, Some(self.v0)) == mode
                && on_road(&states, &self.area)
                && (traffic.is_empty() || !self.collides(&states))
            {
                out.push(x);
            }
        }
        out
    }

    /// True when the ego's box on the rolled-out `states` (steps `0..=80`) overlaps an agent's
    /// box at the same step, some step `1..=80`.
    pub fn collides(&self, states: &[State]) -> bool {
        states.iter().enumerate().skip(1).any(|(t, s)| {
            let ego = box_corners(s.p, s.theta, VEHICLE_LENGTH, VEHICLE_WIDTH);
            self.agents.iter().any(|a| boxes_overlap(&ego, &a.corners(t)))
        })
    }

    /// The ego's candidate routes, as a map's lane graph gives them: the centre lines that
    /// follow the lanes from the ego's lane (on a road its own lane; at a junction each exit's
    /// lane through its connector), each from the ego's position to at most `ahead` metres on.
    /// A lane that ends at the junction (no exit straight on) is cut at its stop line. The
    /// generator's lane changes are not among them: they are paths it draws, not lanes.
    pub fn candidate_routes(&self, ahead: f64) -> Vec<Polyline> {
        let through = |r: &RouteOption| r.stop.is_none() && !r.lane_change;
        self.routes
            .iter()
            .filter(|r| !r.lane_change)
            .filter(|r| r.stop.is_none() || !self.routes.iter().any(|o| through(o) && o.line == r.line))
            .filter_map(|r| {
                let end = r.line.length().min(BEHIND + ahead).min(r.stop.unwrap_or(f64::INFINITY));
                // Resampled every metre or less: exact on the straights, within millimetres on
                // the arcs (radius 10 m or more).
                let n = (end - BEHIND).ceil() as usize + 1;
                (end > BEHIND + 1.0).then(|| Polyline::new(r.line.resample(BEHIND, end, n)))
            })
            .collect()
    }

    fn layout_geometry(rng: &mut PhiloxStream) -> (RoadLayout, Geometry) {
        let u = rng.uniform();
        if u < 0.3 {
            let same = 1 + rng.index(3);
            let opposite = rng.index(3);
            let ego = rng.index(same);
            (RoadLayout::Straight, road(same, opposite, ego, None, rng))
        } else if u < 0.6 {
            (RoadLayout::Intersection, junction([true; 4], uni(rng, 16.0, 45.0)))
        } else if u < 0.8 {
            let arms = match rng.index(3) {
                0 => [true, true, false, true],
                1 => [true, true, true, false],
                _ => [true, false, true, true],
            };
            (RoadLayout::TJunction, junction(arms, uni(rng, 16.0, 45.0)))
        } else {
            let same = 1 + rng.index(2);
            let ego = rng.index(same);
            let sign = if rng.uniform() < 0.5 { 1.0 } else { -1.0 };
            let curve =
                (uni(rng, 0.0, 30.0), uni(rng, 25.0, 90.0), sign * uni(rng, 45.0, 120.0).to_radians());
            (RoadLayout::Curve, road(same, 1, ego, Some(curve), rng))
        }
    }

    /// One try at a scene under `traffic`: a layout, starting speed, route and speed goal, then
    /// the reference and the agents as `traffic` places them; none when the reference leaves
    /// the road.
    fn attempt(rng: &mut PhiloxStream, traffic: Traffic) -> Option<Scene> {
        let (layout, g) = Self::layout_geometry(rng);
        // Rounded to f32 as stored, so the stored reference is exactly this rollout.
        let v0 = uni(rng, 1.0, 15.0) as f32 as f64;
        let route = pick_route(&g.routes, rng).clone();
        let speed = SPEEDS[rng.index(3)];
        let (controls, agents) = Self::place(&g, (&route, v0, speed), traffic, rng)?;
        let feasible = Self::feasibility(&g, v0);
        Some(Scene {
            layout,
            lanes: g.lanes,
            area: g.area,
            agents,
            traffic,
            v0,
            route: route.line,
            controls,
            feasible,
            routes: g.routes,
        })
    }

    /// The reference and the agents as `traffic` places them; none when the reference leaves the
    /// road. [`Traffic::Cleared`]: the reference by the agent-blind driver, then the agents that
    /// keep clear of it. [`Traffic::Yield`]: the agents first (clear of each other and of the
    /// ego's starting box), then the reference by a driver who yields to them; an agent that
    /// still comes near the reference is dropped and the reference redrawn (the same draws)
    /// without it.
    fn place(
        g: &Geometry,
        (route, v0, speed): (&RouteOption, f64, Speed),
        traffic: Traffic,
        rng: &mut PhiloxStream,
    ) -> Option<(Vec<f32>, Vec<Agent>)> {
        match traffic {
            Traffic::Cleared => {
                let controls = drive(route, v0, speed, &[], rng);
                let states = rollout(&controls, v0);
                if !on_road(&states, &g.area) {
                    return None;
                }
                let agents = Self::spawn(g, &ego_boxes(&states), rng);
                Some((controls, agents))
            }
            Traffic::Yield => {
                let start = [box_corners([0.0, 0.0], 0.0, VEHICLE_LENGTH, VEHICLE_WIDTH)];
                let mut agents = Self::spawn(g, &start, rng);
                let mut pass = 0;
                let (controls, states) = loop {
                    let mut driver = rng.clone();
                    let controls = drive(route, v0, speed, &agents, &mut driver);
                    let states = rollout(&controls, v0);
                    let boxes = ego_boxes(&states);
                    let before = agents.len();
                    agents.retain(|a| !near(&inflated(a), &boxes));
                    pass += 1;
                    if agents.len() == before || pass == YIELD_PASSES {
                        *rng = driver;
                        break (controls, states);
                    }
                };
                on_road(&states, &g.area).then_some((controls, agents))
            }
        }
    }

    fn fallback(rng: &mut PhiloxStream) -> Scene {
        let g = road(1, 1, 0, None, rng);
        let v0 = 8.0;
        let controls = vec![0.0f32; 2 * STEPS];
        let feasible = Self::feasibility(&g, v0);
        let route = g.routes[0].line.clone();
        Scene {
            layout: RoadLayout::Straight,
            lanes: g.lanes,
            area: g.area,
            agents: vec![],
            traffic: Traffic::Cleared,
            v0,
            route,
            controls,
            feasible,
            routes: g.routes,
        }
    }

    /// Up to 0–8 agents on the layout's agent paths, none of them near the ego's boxes
    /// `ego[t]` at the steps `ego` covers (all 81 for a reference; the first alone for
    /// [`Traffic::Yield`]) or touching another agent.
    fn spawn(g: &Geometry, ego: &[[P2; 4]], rng: &mut PhiloxStream) -> Vec<Agent> {
        let n = rng.index(MAX_AGENTS + 1);
        let mut agents: Vec<Agent> = Vec::new();
        let mut taken: Vec<Vec<[P2; 4]>> = Vec::new();
        for _ in 0..12 * n {
            if agents.len() >= n {
                break;
            }
            let path = &g.agent_paths[rng.index(g.agent_paths.len())];
            let s0 = uni(rng, 0.0, (path.length() - 3.0).max(0.0));
            if norm(path.at(s0).0) > NEAR {
                continue;
            }
            let speed = if rng.uniform() < 0.2 { 0.0 } else { uni(rng, 2.0, 13.0) };
            let a = drive_agent(path, s0, speed);
            let big = inflated(&a);
            let clash =
                near(&big, ego) || (0..=STEPS).any(|t| taken.iter().any(|o| boxes_overlap(&big[t], &o[t])));
            if !clash {
                taken.push((0..=STEPS).map(|t| a.corners(t)).collect());
                agents.push(a);
            }
        }
        agents
    }

    /// The feasible modes of a layout's routes from `v0` (see [`Scene::feasible`]).
    fn feasibility(g: &Geometry, v0: f64) -> [bool; 9] {
        let mut f = [false; 9];
        for r in &g.routes {
            for speed in super::dynamics::SPEEDS {
                let ok = speed_ok(speed, v0)
                    && match (r.stop, r.arc) {
                        (Some(_), _) => speed == Speed::Decelerate,
                        (None, Some((s0, _, radius))) if r.steer != Steer::Straight => {
                            reach(speed, v0) >= s0 + radius * TURN_THRESHOLD
                                && (speed == Speed::Decelerate || v0 <= (A_LAT_MAX * radius).sqrt())
                        }
                        _ => true,
                    };
                if ok {
                    f[super::dynamics::mode_of(r.steer, speed) as usize] = true;
                }
            }
        }
        f
    }
}
