//! `drive` (stand-in for the Waymo experiment, paper Tables I–II; docs/tasks.md, "drive").
//!
//! **Sample** (D = 160): the ego's controls for 8 s at 10 Hz, interleaved per step as
//! `[a_0, w_0, a_1, w_1, ...]` (acceleration m/s^2, yaw rate rad/s), rolled out by the
//! unicycle of [`dynamics`] from the origin heading +x at the row's initial speed v0.
//!
//! **Labels** (9 modes): steering from the total heading change (`left >= +30 deg`,
//! `right <= -30 deg`, else `straight`), speed from `(v_80 - v_0) / 8 s` (`accelerate >= +0.5`,
//! `decelerate <= -0.5`, else `maintain`); mode = `3 * steer + speed` with steer order
//! (left, right, straight) and speed order (accelerate, decelerate, maintain), i.e.
//! 0 left-accelerate, 1 left-decelerate, 2 left-maintain, 3 right-accelerate, ...,
//! 8 straight-maintain. The labeller reads v0 from `extra["v0"]` (else from the ego token;
//! without either it drops the `v >= 0` clamp). Surrogate for guidance: the same thresholds
//! as sigmoids of temperature `tau` on the plain control sums (see [`dynamics::soft_class`]).
//!
//! **Context** `ctx [N, M = 48, C = 28]`, `ctx_mask [N, 48]`: token 0 is the ego, then the
//! agents (up to 8), then lane segments (each lane cut into equal pieces of at most 30 m,
//! resampled to 10 points; the segments nearest to the ego first, as many as fit). Features:
//! - `0..20`: points `(x, y) / 50 m` (lanes: the 10 points; ego and agents: the box centre in
//!   0..2, the rest 0);
//! - `20, 21`: heading cos, sin (lanes: first to last point);
//! - `22`: speed / 10 m/s (lanes 0);
//! - `23, 24`: length, width / 5 m (lanes: the segment's length and the lane width);
//! - `25, 26, 27`: type one-hot lane, vehicle, ego.
//!
//! The `-routes` tasks ([`Context::Routes`], `C = 29`) put the ego's candidate routes
//! ([`Scene::candidate_routes`], up to [`ROUTE_AHEAD`] from the ego) between the agents and the
//! lane segments, cut and written like lane segments, with feature `28` ([`F_ROUTE`], a fourth
//! type: route) set.
//!
//! **Extra tensors**: `v0 [N]`; `ref_xy [N, 160]` the reference positions at steps 1..=80
//! (the rollout of `x`, rounded to f32); `scene_seed [N, 4]` the row's 64-bit scene seed in
//! 16-bit pieces (low first): metrics and plots regenerate lanes, drivable area and agents'
//! futures from it with [`scene::Scene::generate`] instead of storing them; `layout [N]`
//! (0 straight, 1 intersection, 2 T-junction, 3 curve); the `-yield` tasks ([`Drive::yielding`],
//! [`scene::Traffic::Yield`]) also `traffic [N]` = 1, under which [`scene_of`] regenerates
//! their scenes.
//!
//! **Metrics** (per requested mode, then averaged across the requested modes): minADE /
//! minFDE (m) over the samples of each (scene, requested mode) against the scene's reference,
//! on f32 positions; collision rate (the ego box overlaps an agent's box at the same step,
//! steps 1..=80); off-road rate (a corner of the ego box outside the drivable area at a step
//! 1..=80); ACC\[ST\], ACC\[SP\] and ACC. Keys of `ModeMetrics::extra` and `Metrics::extra`:
//! `min_ade`, `min_fde`, `collision_rate`, `offroad_rate`, `onroad_collision_rate` (the
//! collision rate among the paths that never leave the road; absent for a mode none of whose
//! paths stays on it), `blind_collision_rate` (the target beside it: the collision rate of the
//! generator's own driver, blind to the agents, asked for the same mode in the same scene,
//! [`BLIND_FUTURES`] futures per (scene, mode) from [`Scene::blind_futures`]; the scene's agents
//! were cleared from its reference only, so a mode other than the reference's may have no
//! collision-free future at all), `traffic_allowed_rate` (the fraction of a mode's (scene,
//! mode) groups the traffic allows: the generator's driver yielding to the agents reaches the
//! mode there on the road and clear of them in one of [`BLIND_TRIES`] draws,
//! [`Scene::yielding_futures`]; the layout and v0 alone decide which modes are asked),
//! `acc_traffic` (ACC over the samples of the groups the traffic allows: a model that
//! declines a request the traffic forbids, as a yielding driver does, is not counted against
//! it there), `acc_st`, `acc_sp` (per mode also `groups`, the number of (scene, mode)
//! groups); ACC is `accuracy`. The ego's box is
//! 4.5 x 2.0 m centred on the rolled-out position.
//!
//! **Controllability set** (Table II): [`controllability_set`] lists the junction scenes with
//! at least two feasible steering classes and their feasible off-reference modes;
//! [`controllability_requests`] expands it to K samples per (scene, mode).

pub mod basis;
mod driver;
pub mod dynamics;
pub mod geom;
mod layout;
pub mod scene;
mod vehicles;

use std::borrow::Cow;
use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use rayon::prelude::*;

use self::dynamics::{rollout, split_mode, DIM, MODE_NAMES, STEPS};
use self::geom::{box_corners, Polyline, P2};
use self::scene::{on_road, Layout, Scene, Traffic, VEHICLE_LENGTH, VEHICLE_WIDTH};
use super::metrics::Metrics;
use super::plot::{mode_color, Figure, Mark, LIGHT_GREY};
use super::{Samples, Task};
use crate::data::{Dataset, RowContext};
use crate::error::{Error, Result};
use crate::rng::{philox4x32_10, seed_key};

/// Context tokens per row, M.
pub const TOKENS: usize = 48;
/// Features per token, C.
pub const FEATURES: usize = 28;
/// Points per lane-segment token.
pub const LANE_POINTS: usize = 10;
/// Longest lane segment of one token (m).
pub const SEGMENT_LENGTH: f64 = 30.0;
/// Positions are divided by this (m).
pub const POS_SCALE: f64 = 50.0;
/// Speeds are divided by this (m/s).
pub const SPEED_SCALE: f64 = 10.0;
/// Sizes are divided by this (m).
pub const SIZE_SCALE: f64 = 5.0;
/// Feature index of heading cos (sin follows).
pub const F_HEADING: usize = 2 * LANE_POINTS;
/// Feature index of speed.
pub const F_SPEED: usize = F_HEADING + 2;
/// Feature index of length (width follows).
pub const F_SIZE: usize = F_SPEED + 1;
/// Feature index of the type one-hot (lane, vehicle, ego).
pub const F_TYPE: usize = F_SIZE + 2;
/// Feature index of the route flag of the `-routes` tasks (the type one-hot's fourth entry).
pub const F_ROUTE: usize = F_TYPE + 3;
/// Features per token of the `-routes` tasks, C: [`FEATURES`] and the route flag.
pub const ROUTE_FEATURES: usize = F_ROUTE + 1;
/// How far ahead of the ego the route tokens of the `-routes` tasks reach (m): the longest
/// 8-s path (from 15 m/s, accelerating to 20) is 160 m.
pub const ROUTE_AHEAD: f64 = 150.0;
/// Number of modes.
pub const MODES: usize = 9;
/// Philox tag of the per-row scene seeds.
const TAG_ROWS: u32 = 0x4452_4f57;

/// The drive task; see the module documentation for its definition.
#[derive(Clone, Copy, Debug)]
pub struct Drive {
    /// Surrogate temperature of the heading threshold (rad).
    pub tau_heading: f64,
    /// Surrogate temperature of the mean-acceleration threshold (m/s^2).
    pub tau_accel: f64,
    /// What the 160 numbers of a sample are.
    pub repr: Representation,
    /// What the context tokens hold.
    pub context: Context,
    /// How the agents and the reference share the road: cleared away from the reference, or
    /// yielded to by it (the `-yield` tasks, [`Traffic::Yield`]).
    pub traffic: Traffic,
}

/// What a `drive` row's context tokens hold besides the ego and the agents.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Context {
    /// The lane segments nearest the ego, `C = 28` ([`FEATURES`]): the tasks `drive`,
    /// `drive-xy`, `drive-smooth` and `drive-states`.
    Lanes,
    /// The ego's candidate routes ([`Scene::candidate_routes`], cut into segments like the
    /// lanes and flagged by [`F_ROUTE`]) before the nearest lane segments, `C = 29`
    /// ([`ROUTE_FEATURES`]): the tasks `drive-routes`, `drive-xy-routes`,
    /// `drive-smooth-routes` and `drive-states-routes`. The network
    /// then reads where each exit goes from the map's lane graph instead of finding it among
    /// unconnected lane pieces.
    Routes,
}

impl Context {
    /// Features per token, C.
    pub fn features(self) -> usize {
        match self {
            Context::Lanes => FEATURES,
            Context::Routes => ROUTE_FEATURES,
        }
    }
}

/// What a `drive` sample holds; labels, metrics and plots read every one back to controls.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Representation {
    /// Task `drive`: the controls `[a_0, w_0, ...]` themselves.
    Controls,
    /// Task `drive-xy`: the path `[x_1, y_1, ..., x_80, y_80]` in metres, the positions the
    /// controls roll out to, read back with [`dynamics::controls_of_positions`] (exact: their
    /// rollout is the path). A model's error then stays where it is made instead of growing
    /// by integration.
    Positions,
    /// Task `drive-smooth`: the path in the smooth orthonormal basis of [`basis`], so that a
    /// model's error is smooth along the path as well.
    Smooth,
    /// Task `drive-states`: the states `[dv_1, theta_1, ..., dv_80, theta_80]` the controls roll
    /// out to (speed change from `v0` and heading after each step,
    /// [`dynamics::states_of_controls`]), read back by differencing. The heading a path must get
    /// right to about a degree is then a coordinate of the sample, not a sum of 80.
    States,
}

impl Default for Drive {
    fn default() -> Self {
        Self {
            tau_heading: dynamics::TAU_HEADING,
            tau_accel: dynamics::TAU_ACCEL,
            repr: Representation::Controls,
            context: Context::Lanes,
            traffic: Traffic::Cleared,
        }
    }
}

/// The scene seed of row `row` of `generate(_, seed)`.
pub fn row_seed(seed: u64, row: u64) -> u64 {
    let w = philox4x32_10(seed_key(seed), [row as u32, TAG_ROWS, (row >> 32) as u32, 0]);
    w[0] as u64 | (w[1] as u64) << 32
}

fn seed_to_f32(s: u64) -> [f32; 4] {
    [0, 16, 32, 48].map(|b| ((s >> b) & 0xffff) as f32)
}

fn seed_from_f32(v: &[f32]) -> Option<u64> {
    let mut s = 0u64;
    for (i, &x) in v.iter().take(4).enumerate() {
        if !(0.0..65536.0).contains(&x) || x.fract() != 0.0 {
            return None;
        }
        s |= (x as u64) << (16 * i);
    }
    (v.len() == 4).then_some(s)
}

/// The scene of row `row` of a drive data set, regenerated from `extra["scene_seed"]`.
pub fn scene_of(data: &Dataset, row: usize) -> Result<Scene> {
    let v = data.row_context(row).extra("scene_seed").ok_or_else(|| {
        Error::data("drive data needs the tensor `scene_seed` [N, 4] (from `dmc data drive`)")
    })?;
    let seed = seed_from_f32(v).ok_or_else(|| Error::data(format!("row {row}: bad scene_seed {v:?}")))?;
    let traffic = match data.row_context(row).extra("traffic") {
        None | Some([0.0]) => Traffic::Cleared,
        Some([1.0]) => Traffic::Yield,
        Some(v) => {
            return Err(Error::data(format!(
                "row {row}: bad traffic {v:?} (0: cleared, 1: the ego yields, the -yield tasks)"
            )))
        }
    };
    let scene = Scene::generate_with(seed, traffic);
    // The stored reference must be the regenerated one (it would not be on a platform whose
    // libm rounds differently enough to flip one of the generator's decisions).
    // (The row holds the controls, or for drive-xy their rolled-out positions, or for
    // drive-smooth those positions' coefficients, or for drive-states their states.)
    let matches = |x: &[f32]| {
        scene.controls == x || {
            let xy = reference_xy(&scene.controls, scene.v0);
            let same = |v: Vec<f64>| v.iter().zip(x).all(|(&c, &v)| c as f32 == v);
            xy == x
                || same(basis::coefficients_of_positions(&xy))
                || same(dynamics::states_of_controls(&scene.controls, scene.v0))
        }
    };
    if data.dim == DIM && !matches(data.row(row)) {
        return Err(Error::data(format!("row {row}: scene_seed does not regenerate this row's reference")));
    }
    Ok(scene)
}

/// The context tokens `[M * C]` and mask `[M]` of a scene for the tasks without routes (module
/// docs give the layout).
pub fn tokens(scene: &Scene) -> (Vec<f32>, Vec<bool>) {
    tokens_with(scene, Context::Lanes)
}

/// Lane (or route) pieces of at most [`SEGMENT_LENGTH`], each as its distance to the ego, its
/// [`LANE_POINTS`] points and its length.
fn segments<'l>(lines: impl Iterator<Item = &'l Polyline>) -> Vec<(f64, Vec<P2>, f64)> {
    let mut segs = Vec::new();
    for lane in lines {
        let l = lane.length();
        let n = (l / SEGMENT_LENGTH).ceil().max(1.0) as usize;
        for k in 0..n {
            let pts = lane.resample(l * k as f64 / n as f64, l * (k + 1) as f64 / n as f64, LANE_POINTS);
            let d = pts.iter().map(|p| p[0].hypot(p[1])).fold(f64::INFINITY, f64::min);
            segs.push((d, pts, l / n as f64));
        }
    }
    segs
}

/// The context tokens `[M * C]` (C = `context.features()`) and mask `[M]` of a scene (module
/// docs give the layout).
pub fn tokens_with(scene: &Scene, context: Context) -> (Vec<f32>, Vec<bool>) {
    let c = context.features();
    let mut ctx = vec![0.0f32; TOKENS * c];
    let mut mask = vec![false; TOKENS];
    let mut put = |i: usize, pts: &[P2], heading: (f64, f64), speed: f64, size: (f64, f64), kind: usize| {
        let t = &mut ctx[i * c..(i + 1) * c];
        for (j, p) in pts.iter().enumerate().take(LANE_POINTS) {
            t[2 * j] = (p[0] / POS_SCALE) as f32;
            t[2 * j + 1] = (p[1] / POS_SCALE) as f32;
        }
        t[F_HEADING] = heading.0 as f32;
        t[F_HEADING + 1] = heading.1 as f32;
        t[F_SPEED] = (speed / SPEED_SCALE) as f32;
        t[F_SIZE] = (size.0 / SIZE_SCALE) as f32;
        t[F_SIZE + 1] = (size.1 / SIZE_SCALE) as f32;
        t[F_TYPE + kind] = 1.0;
        mask[i] = true;
    };
    put(0, &[[0.0, 0.0]], (1.0, 0.0), scene.v0, (VEHICLE_LENGTH, VEHICLE_WIDTH), 2);
    for (i, a) in scene.agents.iter().enumerate() {
        let (c, h) = a.states[0];
        put(1 + i, &[c], (h.cos(), h.sin()), a.speed, (a.length, a.width), 1);
    }
    let mut piece = |i: usize, pts: &[P2], len: f64, kind: usize| {
        let d = geom::sub(pts[LANE_POINTS - 1], pts[0]);
        let n = geom::norm(d).max(1e-9);
        put(i, pts, (d[0] / n, d[1] / n), 0.0, (len, scene::LANE_WIDTH), kind);
    };
    let mut first = 1 + scene.agents.len();
    if context == Context::Routes {
        // In route order, each from the ego on: at most 3 routes of 5 pieces.
        let segs = segments(scene.candidate_routes(ROUTE_AHEAD).iter());
        for (i, (_, pts, len)) in segs.iter().take(TOKENS - first).enumerate() {
            piece(first + i, pts, *len, 3);
        }
        first = (first + segs.len()).min(TOKENS);
    }
    let mut segs = segments(scene.lanes.iter());
    segs.sort_by(|a, b| a.0.total_cmp(&b.0));
    for (i, (_, pts, len)) in segs.iter().take(TOKENS - first).enumerate() {
        piece(first + i, pts, *len, 0);
    }
    (ctx, mask)
}

/// Per-sample outcome for the metrics.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Outcome {
    /// The labeller's mode.
    pub label: u32,
    /// Average displacement to the reference (m).
    pub ade: f64,
    /// Final displacement to the reference (m).
    pub fde: f64,
    /// The ego box overlaps an agent at some step.
    pub collision: bool,
    /// A corner of the ego box leaves the drivable area at some step.
    pub offroad: bool,
}

/// The outcome of controls `x` in `scene` from `v0` against reference positions `ref_xy`
/// (`[80 * 2]`, steps 1..=80).
pub fn outcome(x: &[f32], v0: f64, scene: &Scene, ref_xy: &[f32]) -> Outcome {
    let states = rollout(x, v0);
    let (mut ade, mut fde) = (0.0, 0.0);
    for (t, s) in states.iter().skip(1).enumerate() {
        let d = ((s.p[0] as f32 - ref_xy[2 * t]) as f64).hypot((s.p[1] as f32 - ref_xy[2 * t + 1]) as f64);
        ade += d / STEPS as f64;
        fde = d;
    }
    let collision = scene.collides(&states);
    Outcome {
        label: dynamics::label(x, Some(v0)),
        ade,
        fde,
        collision,
        offroad: !on_road(&states, &scene.area),
    }
}

/// Futures per (scene, requested mode) behind `blind_collision_rate`.
pub const BLIND_FUTURES: usize = 8;
/// Tries of [`Scene::blind_futures`] behind `blind_collision_rate`.
pub const BLIND_TRIES: usize = 128;

/// The fraction of [`Scene::blind_futures`] of `mode` in the scene of held-out row `row` that
/// hit an agent (`None` when the generator's driver reaches no future of that mode there).
fn blind_collision_rate(scene: &Scene, data: &Dataset, row: usize, mode: u32) -> Option<f64> {
    let futures = scene.blind_futures(mode, BLIND_FUTURES, BLIND_TRIES, request_seed(data, row, mode)?);
    let hits = futures.iter().filter(|x| scene.collides(&rollout(x, scene.v0))).count();
    (!futures.is_empty()).then(|| hits as f64 / futures.len() as f64)
}

/// Whether the traffic of the scene of held-out row `row` allows `mode`: some of
/// [`Scene::yielding_futures`] (the generator's driver yielding to the agents, [`BLIND_TRIES`]
/// draws) carries its label, stays on the road and clear of every agent (`None` without the
/// row's scene seed).
fn traffic_allows(scene: &Scene, data: &Dataset, row: usize, mode: u32) -> Option<bool> {
    Some(!scene.yielding_futures(mode, 1, BLIND_TRIES, request_seed(data, row, mode)?).is_empty())
}

/// The seed of the driver's futures asked for `mode` in the scene of held-out row `row`: the
/// row's scene seed with the mode in its top byte (`None` without the scene seed).
fn request_seed(data: &Dataset, row: usize, mode: u32) -> Option<u64> {
    let seed = data.row_context(row).extra("scene_seed").and_then(seed_from_f32)?;
    Some(seed ^ (u64::from(mode) << 56))
}

/// The reference positions `[160]` (steps 1..=80, f32) of controls from `v0`.
pub fn reference_xy(x: &[f32], v0: f64) -> Vec<f32> {
    rollout(x, v0).iter().skip(1).flat_map(|s| [s.p[0] as f32, s.p[1] as f32]).collect()
}

/// The controllability set (paper Table II): the rows at a junction with at least two
/// feasible steering classes, each with its feasible modes other than its reference label
/// (feasibility: [`Scene`]'s `feasible`, a documented heuristic on the layout and v0).
pub fn controllability_set(data: &Dataset) -> Result<Vec<(usize, Vec<u32>)>> {
    let rows: Vec<Option<(usize, Vec<u32>)>> = (0..data.len())
        .into_par_iter()
        .map(|r| -> Result<Option<(usize, Vec<u32>)>> {
            let s = scene_of(data, r)?;
            if !matches!(s.layout, Layout::Intersection | Layout::TJunction) {
                return Ok(None);
            }
            let steers = (0..3).filter(|st| (0..3).any(|sp| s.feasible[3 * st + sp])).count();
            let off: Vec<u32> =
                (0..MODES as u32).filter(|&m| s.feasible[m as usize] && m != data.labels[r]).collect();
            Ok((steers >= 2 && !off.is_empty()).then_some((r, off)))
        })
        .collect::<Result<_>>()?;
    Ok(rows.into_iter().flatten().collect())
}

/// The request of a controllability evaluation: `k` samples of every off-reference mode
/// of every listed scene, as (scene rows, requested modes).
pub fn controllability_requests(set: &[(usize, Vec<u32>)], k: usize) -> (Vec<usize>, Vec<u32>) {
    let mut rows = Vec::new();
    let mut modes = Vec::new();
    for (r, off) in set {
        for &m in off {
            rows.extend(std::iter::repeat_n(*r, k));
            modes.extend(std::iter::repeat_n(m, k));
        }
    }
    (rows, modes)
}

fn v0_of(ctx: &RowContext<'_>) -> Option<f64> {
    if let Some(v) = ctx.extra("v0") {
        return v.first().map(|&v| v as f64);
    }
    let c = ctx.ctx()?;
    (c.len() >= FEATURES && c[F_TYPE + 2] == 1.0).then(|| c[F_SPEED] as f64 * SPEED_SCALE)
}

/// The smaller of two numbers, NaN if either is (`f64::min` would drop a NaN sample).
fn nan_min(a: f64, b: f64) -> f64 {
    if a.is_nan() || b.is_nan() {
        f64::NAN
    } else {
        a.min(b)
    }
}

fn mean(v: impl Iterator<Item = f64>) -> Option<f64> {
    let (s, n) = v.fold((0.0, 0usize), |(s, n), x| (s + x, n + 1));
    (n > 0).then(|| s / n as f64)
}

impl Drive {
    /// The task with the default surrogate temperatures.
    pub fn new() -> Self {
        Self::default()
    }

    /// `drive-xy`: the same scenes, labels and metrics, the sample the path's positions.
    pub fn positions() -> Self {
        Self { repr: Representation::Positions, ..Self::default() }
    }

    /// `drive-smooth`: the same scenes, labels and metrics, the sample the path in a smooth
    /// basis ([`basis`]).
    pub fn smooth() -> Self {
        Self { repr: Representation::Smooth, ..Self::default() }
    }

    /// `drive-states`: the same scenes, labels and metrics, the sample the rolled-out speed
    /// changes and headings.
    pub fn states() -> Self {
        Self { repr: Representation::States, ..Self::default() }
    }

    /// The same task with the ego's candidate routes in its context ([`Context::Routes`]): the
    /// task name gains `-routes` (`drive-routes`, `drive-xy-routes`, `drive-smooth-routes`,
    /// `drive-states-routes`).
    pub fn with_routes(self) -> Self {
        Self { context: Context::Routes, ..self }
    }

    /// The same task on scenes whose ego yields to the traffic ([`Traffic::Yield`]): the task
    /// name gains `-yield` (`drive-yield`, `drive-states-yield`, `drive-states-routes-yield`,
    /// ...). The data then carries the extra tensor `traffic [N]` (1), from which
    /// [`scene_of`] regenerates the scenes.
    pub fn yielding(self) -> Self {
        Self { traffic: Traffic::Yield, ..self }
    }

    /// The path's positions `[x_1, y_1, ...]` of sample `x`, for the representations that
    /// hold a path (None for controls and states).
    fn path<'x>(&self, x: &'x [f32]) -> Option<Cow<'x, [f32]>> {
        match self.repr {
            Representation::Controls | Representation::States => None,
            Representation::Positions => Some(Cow::Borrowed(&x[..DIM])),
            Representation::Smooth => Some(Cow::Owned(
                basis::positions_of_coefficients(&x[..DIM]).into_iter().map(|v| v as f32).collect(),
            )),
        }
    }

    /// The controls of sample `x` (itself, or read back from its path or states).
    fn controls<'x>(&self, x: &'x [f32], v0: f64) -> Cow<'x, [f32]> {
        if self.repr == Representation::States {
            return Cow::Owned(dynamics::controls_of_states(x, v0).into_iter().map(|v| v as f32).collect());
        }
        match self.path(x) {
            Some(xy) => {
                Cow::Owned(dynamics::controls_of_positions(&xy, v0).into_iter().map(|v| v as f32).collect())
            }
            None => Cow::Borrowed(x),
        }
    }

    fn check_data(data: &Dataset) -> Result<()> {
        if data.dim != DIM || data.k != MODES {
            return Err(Error::data(format!(
                "data has D = {}, k = {}; drive needs D = {DIM}, k = {MODES}",
                data.dim, data.k
            )));
        }
        for (name, per) in [("v0", 1usize), ("ref_xy", DIM), ("scene_seed", 4)] {
            match data.extra.get(name) {
                Some((shape, _)) if shape[1..].iter().product::<usize>() == per => {}
                _ => {
                    return Err(Error::data(format!(
                        "drive data needs the tensor `{name}` with {per} values per row"
                    )))
                }
            }
        }
        Ok(())
    }
}

impl Task for Drive {
    fn name(&self) -> &'static str {
        // [representation][context][traffic]
        const NAMES: [[[&str; 2]; 2]; 4] = [
            [["drive", "drive-yield"], ["drive-routes", "drive-routes-yield"]],
            [["drive-xy", "drive-xy-yield"], ["drive-xy-routes", "drive-xy-routes-yield"]],
            [["drive-smooth", "drive-smooth-yield"], ["drive-smooth-routes", "drive-smooth-routes-yield"]],
            [["drive-states", "drive-states-yield"], ["drive-states-routes", "drive-states-routes-yield"]],
        ];
        let repr = match self.repr {
            Representation::Controls => 0,
            Representation::Positions => 1,
            Representation::Smooth => 2,
            Representation::States => 3,
        };
        NAMES[repr][(self.context == Context::Routes) as usize][(self.traffic == Traffic::Yield) as usize]
    }

    fn dim(&self) -> usize {
        DIM
    }

    fn modes(&self) -> usize {
        MODES
    }

    fn label_names(&self) -> Vec<String> {
        MODE_NAMES.iter().map(|s| s.to_string()).collect()
    }

    fn context_shape(&self) -> Option<(usize, usize)> {
        Some((TOKENS, self.context.features()))
    }

    /// The modes feasible in the scene (its layout's exits and the ego's speed; [`Scene`]'s
    /// `feasible`), so an evaluation never asks for a left turn on a straight road.
    fn scene_modes(&self, held_out: &Dataset, row: usize) -> Vec<u32> {
        match scene_of(held_out, row) {
            Ok(s) => (0..MODES as u32).filter(|&m| s.feasible[m as usize]).collect(),
            Err(_) => (0..MODES as u32).collect(),
        }
    }

    fn has_controllability_set(&self) -> bool {
        true
    }

    fn controllability_set(&self, held_out: &Dataset) -> Result<Vec<(usize, Vec<u32>)>> {
        controllability_set(held_out)
    }

    fn generate(&self, n: usize, seed: u64) -> Result<Dataset> {
        let rows: Vec<(u64, Scene)> = (0..n as u64)
            .into_par_iter()
            .map(|r| row_seed(seed, r))
            .map(|s| (s, Scene::generate_with(s, self.traffic)))
            .collect();
        let mut x = Vec::with_capacity(n * DIM);
        let (mut labels, mut ctx, mut mask) = (Vec::with_capacity(n), Vec::new(), Vec::new());
        let (mut v0, mut refs, mut seeds, mut layout) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        for (s, scene) in &rows {
            labels.push(dynamics::label(&scene.controls, Some(scene.v0)));
            let xy = reference_xy(&scene.controls, scene.v0);
            match self.repr {
                Representation::Controls => x.extend_from_slice(&scene.controls),
                Representation::Positions => x.extend_from_slice(&xy),
                Representation::Smooth => {
                    x.extend(basis::coefficients_of_positions(&xy).into_iter().map(|v| v as f32))
                }
                Representation::States => x.extend(
                    dynamics::states_of_controls(&scene.controls, scene.v0).into_iter().map(|v| v as f32),
                ),
            }
            let (c, m) = tokens_with(scene, self.context);
            ctx.extend(c);
            mask.extend(m);
            v0.push(scene.v0 as f32);
            refs.extend(xy);
            seeds.extend(seed_to_f32(*s));
            layout.push(scene.layout as u32 as f32);
        }
        let mut d = Dataset::new(DIM, x, labels, MODES);
        d.label_names = self.label_names();
        d.ctx = Some((TOKENS, self.context.features(), ctx));
        d.ctx_mask = Some(mask);
        d.extra = BTreeMap::from([
            ("v0".to_string(), (vec![n], v0)),
            ("ref_xy".to_string(), (vec![n, DIM], refs)),
            ("scene_seed".to_string(), (vec![n, 4], seeds)),
            ("layout".to_string(), (vec![n], layout)),
        ]);
        d.integer_extra = ["scene_seed".to_string(), "layout".to_string()].into();
        if self.traffic == Traffic::Yield {
            d.extra.insert("traffic".to_string(), (vec![n], vec![1.0; n]));
            d.integer_extra.insert("traffic".to_string());
        }
        Ok(d)
    }

    fn label(&self, x: &[f32], ctx: RowContext<'_>) -> u32 {
        if self.repr != Representation::Controls {
            let v0 = v0_of(&ctx).unwrap_or(0.0);
            return dynamics::label(&self.controls(x, v0), Some(v0));
        }
        dynamics::label(x, v0_of(&ctx))
    }

    fn soft_log_posterior(&self, x: &[f64], target: u32, ctx: RowContext<'_>) -> (f64, Vec<f64>) {
        let v0 = v0_of(&ctx).unwrap_or(0.0);
        match self.repr {
            Representation::Controls => {}
            Representation::Positions => {
                return dynamics::soft_log_posterior_positions(
                    x,
                    v0,
                    target,
                    self.tau_heading,
                    self.tau_accel,
                )
            }
            Representation::Smooth => {
                // orthogonal: the coefficients' gradient is the transform of the positions'
                let xy = basis::positions_of_coefficients(x);
                let (lp, g) =
                    dynamics::soft_log_posterior_positions(&xy, v0, target, self.tau_heading, self.tau_accel);
                return (lp, basis::coefficients_of_positions(&g));
            }
            Representation::States => {
                // the control surrogate through the linear differencing, its gradient back
                let c = dynamics::controls_of_states_linear(x);
                let (lp, g) = dynamics::soft_log_posterior(&c, target, self.tau_heading, self.tau_accel);
                return (lp, dynamics::states_grad_of_controls_grad(&g));
            }
        }
        dynamics::soft_log_posterior(x, target, self.tau_heading, self.tau_accel)
    }

    /// The rolled-out paths' mean squared distance from the scene's v0 ([`dynamics::path_loss`];
    /// `drive-states` reads its controls by the linear differencing and takes the gradient back
    /// through it); `drive-xy` and `drive-smooth` have none (their denoising loss is already on
    /// the path).
    fn state_loss(&self, x: &[f64], x_ref: &[f64], ctx: RowContext<'_>, grad: &mut [f64]) -> Option<f64> {
        let v0 = v0_of(&ctx).unwrap_or(0.0);
        match self.repr {
            Representation::Controls => Some(dynamics::path_loss(x, x_ref, v0, grad)),
            Representation::States => {
                let (c, c_ref) =
                    (dynamics::controls_of_states_linear(x), dynamics::controls_of_states_linear(x_ref));
                let mut gc = vec![0.0; DIM];
                let loss = dynamics::path_loss(&c, &c_ref, v0, &mut gc);
                grad[..DIM].copy_from_slice(&dynamics::states_grad_of_controls_grad(&gc));
                Some(loss)
            }
            Representation::Positions | Representation::Smooth => None,
        }
    }

    /// No energy distance: on controls it mostly measures the speed profile, not the path.
    fn has_energy(&self) -> bool {
        false
    }

    /// The rolled-out positions at steps 1..=80 from the scene's v0 (0 when the context has
    /// none), `[x_1, y_1, ..., x_80, y_80]` in metres (docs/tasks.md, "Fidelity: precision and recall").
    fn fidelity_points(&self, x: &[f32], ctx: RowContext<'_>) -> Vec<f32> {
        let v0 = v0_of(&ctx).unwrap_or(0.0);
        match self.path(x) {
            Some(xy) => xy.into_owned(),
            None => reference_xy(&self.controls(x, v0), v0),
        }
    }

    fn score(&self, samples: &Samples<'_>, held_out: &Dataset) -> Result<Metrics> {
        samples.check(DIM, MODES, held_out.len())?;
        Self::check_data(held_out)?;
        let rows = samples.scenes.ok_or_else(|| {
            Error::invalid("drive metrics need the scene row of every sample (Samples::scenes)")
        })?;
        let mut distinct: Vec<usize> = rows.to_vec();
        distinct.sort_unstable();
        distinct.dedup();
        let scenes: HashMap<usize, Scene> =
            distinct.par_iter().map(|&r| scene_of(held_out, r).map(|s| (r, s))).collect::<Result<_>>()?;
        let out: Vec<Outcome> = samples
            .x
            .par_chunks_exact(DIM)
            .zip(rows.par_iter())
            .map(|(x, &r)| {
                let ctx = held_out.row_context(r);
                let v0 = ctx.extra("v0").expect("checked")[0] as f64;
                outcome(&self.controls(x, v0), v0, &scenes[&r], ctx.extra("ref_xy").expect("checked"))
            })
            .collect();
        let labels: Vec<u32> = out.iter().map(|o| o.label).collect();
        let mut m = Metrics::classify(self.name(), &self.label_names(), samples.requested, &labels, None)?;
        // the agent-blind driver's collision rate per (requested mode, scene)
        let mut asked: Vec<(u32, usize)> =
            samples.requested.iter().copied().zip(rows.iter().copied()).collect();
        asked.sort_unstable();
        asked.dedup();
        let blind: BTreeMap<(u32, usize), Option<f64>> = asked
            .par_iter()
            .map(|&(mode, r)| ((mode, r), blind_collision_rate(&scenes[&r], held_out, r, mode)))
            .collect();
        // whether a driver who yields to the agents can realise the request at all
        let allowed: BTreeMap<(u32, usize), bool> = asked
            .par_iter()
            .filter_map(|&(mode, r)| traffic_allows(&scenes[&r], held_out, r, mode).map(|a| ((mode, r), a)))
            .collect();
        // minADE / minFDE per (scene, requested mode).
        let mut groups: BTreeMap<(u32, usize), (f64, f64)> = BTreeMap::new();
        for ((o, &req), &r) in out.iter().zip(samples.requested).zip(rows) {
            let g = groups.entry((req, r)).or_insert((f64::INFINITY, f64::INFINITY));
            *g = (nan_min(g.0, o.ade), nan_min(g.1, o.fde));
        }
        for pm in m.per_mode.iter_mut().filter(|pm| pm.count > 0) {
            let idx: Vec<usize> = (0..out.len()).filter(|&i| samples.requested[i] == pm.mode).collect();
            let n = idx.len() as f64;
            let (st, sp) = split_mode(pm.mode);
            let frac = |f: &dyn Fn(&Outcome) -> bool| idx.iter().filter(|&&i| f(&out[i])).count() as f64 / n;
            let g: Vec<(f64, f64)> = groups.range((pm.mode, 0)..(pm.mode + 1, 0)).map(|(_, v)| *v).collect();
            let e = &mut pm.extra;
            e.insert("acc_st".into(), frac(&|o| split_mode(o.label).0 == st));
            e.insert("acc_sp".into(), frac(&|o| split_mode(o.label).1 == sp));
            e.insert("min_ade".into(), mean(g.iter().map(|v| v.0)).unwrap_or(f64::NAN));
            e.insert("min_fde".into(), mean(g.iter().map(|v| v.1)).unwrap_or(f64::NAN));
            e.insert("collision_rate".into(), frac(&|o| o.collision));
            e.insert("offroad_rate".into(), frac(&|o| o.offroad));
            // collisions among the paths that stay on the road: a path off the road has left
            // the agents behind, so the plain rate rewards leaving it
            let on_road = idx.iter().filter(|&&i| !out[i].offroad).count();
            if on_road > 0 {
                let hits = idx.iter().filter(|&&i| !out[i].offroad && out[i].collision).count();
                e.insert("onroad_collision_rate".into(), hits as f64 / on_road as f64);
            }
            let b: Vec<f64> = blind.range((pm.mode, 0)..(pm.mode + 1, 0)).filter_map(|(_, v)| *v).collect();
            if let Some(v) = mean(b.iter().copied()) {
                e.insert("blind_collision_rate".into(), v);
            }
            let open: Vec<bool> = allowed.range((pm.mode, 0)..(pm.mode + 1, 0)).map(|(_, &a)| a).collect();
            if !open.is_empty() {
                e.insert(
                    "traffic_allowed_rate".into(),
                    open.iter().filter(|&&a| a).count() as f64 / open.len() as f64,
                );
            }
            let within: Vec<usize> =
                idx.iter().copied().filter(|&i| allowed.get(&(pm.mode, rows[i])) == Some(&true)).collect();
            if !within.is_empty() {
                let hit = within.iter().filter(|&&i| out[i].label == pm.mode).count();
                e.insert("acc_traffic".into(), hit as f64 / within.len() as f64);
            }
            e.insert("groups".into(), g.len() as f64);
        }
        for key in [
            "acc_st",
            "acc_sp",
            "acc_traffic",
            "traffic_allowed_rate",
            "min_ade",
            "min_fde",
            "collision_rate",
            "offroad_rate",
            "onroad_collision_rate",
            "blind_collision_rate",
        ] {
            if let Some(v) = mean(m.per_mode.iter().filter_map(|pm| pm.extra.get(key).copied())) {
                m.extra.insert(key.to_string(), v);
            }
        }
        Ok(m)
    }

    /// One scene: the first sample's (row 0 without scenes) drivable-area outline, lanes,
    /// agents (box at step 0 and future path), reference, and the paths of the samples of
    /// that scene coloured by requested mode.
    fn plot(&self, path: &Path, data: &Dataset, samples: &Samples<'_>) -> Result<()> {
        samples.check(DIM, MODES, data.len())?;
        Self::check_data(data)?;
        if data.is_empty() {
            return Err(Error::invalid("drive plot needs at least one scene"));
        }
        let row = samples.scenes.and_then(|s| s.first().copied()).unwrap_or(0);
        let scene = scene_of(data, row)?;
        let ctx = data.row_context(row);
        let v0 = ctx.extra("v0").expect("checked")[0] as f64;
        let reference = ctx.extra("ref_xy").expect("checked");
        let mut paths: Vec<(u32, Vec<(f64, f64)>)> = Vec::new();
        for (i, x) in samples.x.chunks_exact(DIM).enumerate() {
            if samples.scenes.is_none_or(|s| s[i] == row) {
                let x = self.controls(x, v0);
                paths
                    .push((samples.requested[i], rollout(&x, v0).iter().map(|s| (s.p[0], s.p[1])).collect()));
            }
        }
        let mut pts: Vec<(f64, f64)> =
            reference.chunks_exact(2).map(|p| (p[0] as f64, p[1] as f64)).collect();
        pts.push((0.0, 0.0));
        pts.extend(
            paths
                .iter()
                .flat_map(|(_, p)| p.iter().copied())
                .filter(|p| p.0.abs() < 400.0 && p.1.abs() < 400.0),
        );
        // Agents near the ego, so that the view shows what the ego might hit.
        pts.extend(
            scene
                .agents
                .iter()
                .map(|a| (a.states[0].0[0], a.states[0].0[1]))
                .filter(|p| p.0.hypot(p.1) < scene::NEAR),
        );
        let (lo, hi) = geom::bounds(&pts.iter().map(|p| [p.0, p.1]).collect::<Vec<_>>());
        let c = [(lo[0] + hi[0]) / 2.0, (lo[1] + hi[1]) / 2.0];
        let half = ((hi[0] - lo[0]).max(hi[1] - lo[1]) / 2.0 + 15.0).max(30.0);
        let mut f = Figure::new(1300, 900, (c[0] - half, c[0] + half), (c[1] - half, c[1] + half));
        f.reserve_legend(420);
        f.axes("x (m)", "y (m)");
        let road_grey = [150, 150, 150];
        for poly in &scene.area.polys {
            let mut p: Vec<(f64, f64)> = poly.iter().map(|q| (q[0], q[1])).collect();
            p.push(p[0]);
            f.polyline(&p, road_grey, 1.0);
        }
        for lane in &scene.lanes {
            f.polyline(&lane.pts.iter().map(|q| (q[0], q[1])).collect::<Vec<_>>(), LIGHT_GREY, 1.0);
        }
        for a in &scene.agents {
            let fut: Vec<(f64, f64)> = a.states.iter().map(|(q, _)| (q[0], q[1])).collect();
            f.polyline(&fut, [90, 90, 90], 1.0);
            let mut b: Vec<(f64, f64)> = a.corners(0).iter().map(|q| (q[0], q[1])).collect();
            b.push(b[0]);
            f.polyline(&b, [0, 0, 0], 2.0);
        }
        let mut legend = vec![
            ("road edge".to_string(), road_grey, Mark::Line),
            ("lanes".to_string(), LIGHT_GREY, Mark::Line),
            (format!("agents ({})", scene.agents.len()), [0, 0, 0], Mark::Line),
        ];
        for l in 0..MODES as u32 {
            let mine: Vec<&Vec<(f64, f64)>> = paths.iter().filter(|(m, _)| *m == l).map(|(_, p)| p).collect();
            for p in &mine {
                f.polyline(p, mode_color(l as usize), 1.5);
            }
            if !mine.is_empty() {
                legend.push((
                    format!("{} ({})", MODE_NAMES[l as usize], mine.len()),
                    mode_color(l as usize),
                    Mark::Line,
                ));
            }
        }
        let r: Vec<(f64, f64)> = std::iter::once((0.0, 0.0))
            .chain(reference.chunks_exact(2).map(|p| (p[0] as f64, p[1] as f64)))
            .collect();
        f.polyline(&r, [0, 0, 0], 3.0);
        legend.push(("reference".to_string(), [0, 0, 0], Mark::Line));
        let mut ego: Vec<(f64, f64)> = box_corners([0.0, 0.0], 0.0, VEHICLE_LENGTH, VEHICLE_WIDTH)
            .iter()
            .map(|q| (q[0], q[1]))
            .collect();
        ego.push(ego[0]);
        f.polyline(&ego, [214, 39, 40], 2.0);
        f.legend(&legend);
        let name = MODE_NAMES[data.labels[row] as usize];
        f.title(&format!("drive scene {row}: {:?}, v0 {v0:.1} m/s, ref. {name}", scene.layout));
        f.save(path)
    }
}
