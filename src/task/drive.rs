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
mod figure;
pub mod geom;
mod layout;
mod metrics;
pub mod scene;
mod tokens;
mod vehicles;

use std::borrow::Cow;
use std::collections::BTreeMap;
use std::path::Path;

use rayon::prelude::*;

use self::dynamics::{rollout, DIM, MODE_NAMES};
use self::scene::{Scene, Traffic};
use super::metrics::Metrics;
use super::{Samples, Task};
use crate::data::{Dataset, RowContext};
use crate::error::{Error, Result};
use crate::rng::{philox4x32_10, seed_key};

pub use self::metrics::{
    controllability_requests, controllability_set, outcome, Outcome, BLIND_FUTURES, BLIND_TRIES,
};
pub use self::tokens::{tokens, tokens_with};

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

/// The reference positions `[160]` (steps 1..=80, f32) of controls from `v0`.
pub fn reference_xy(x: &[f32], v0: f64) -> Vec<f32> {
    rollout(x, v0).iter().skip(1).flat_map(|s| [s.p[0] as f32, s.p[1] as f32]).collect()
}

fn v0_of(ctx: &RowContext<'_>) -> Option<f64> {
    if let Some(v) = ctx.extra("v0") {
        return v.first().map(|&v| v as f64);
    }
    let c = ctx.ctx()?;
    (c.len() >= FEATURES && c[F_TYPE + 2] == 1.0).then(|| c[F_SPEED] as f64 * SPEED_SCALE)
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
        self.metrics(samples, held_out)
    }

    /// One scene: the first sample's (row 0 without scenes) drivable-area outline, lanes,
    /// agents (box at step 0 and future path), reference, and the paths of the samples of
    /// that scene coloured by requested mode.
    fn plot(&self, path: &Path, data: &Dataset, samples: &Samples<'_>) -> Result<()> {
        self.plot_scene(path, data, samples)
    }
}
