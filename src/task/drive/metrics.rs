//! The drive metrics (defined in the [`super`] module docs): each sample's outcome against its
//! scene, the generator's own drivers as the targets beside a model's collision rate and
//! accuracy, the score per requested mode, and the controllability set of paper Table II.

use std::collections::{BTreeMap, HashMap};

use rayon::prelude::*;

use super::dynamics::{self, rollout, split_mode, DIM, STEPS};
use super::scene::{on_road, RoadLayout, Scene};
use super::{scene_of, seed_from_f32, Drive, MODES};
use crate::data::Dataset;
use crate::error::{Error, Result};
use crate::task::metrics::Metrics;
use crate::task::{Samples, Task};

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

/// The controllability set (paper Table II): the rows at a junction with at least two
/// feasible steering classes, each with its feasible modes other than its reference label
/// (feasibility: [`Scene`]'s `feasible`, a documented heuristic on the layout and v0).
pub fn controllability_set(data: &Dataset) -> Result<Vec<(usize, Vec<u32>)>> {
    let rows: Vec<Option<(usize, Vec<u32>)>> = (0..data.len())
        .into_par_iter()
        .map(|r| -> Result<Option<(usize, Vec<u32>)>> {
            let s = scene_of(data, r)?;
            if !matches!(s.layout, RoadLayout::Intersection | RoadLayout::TJunction) {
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
    /// The drive metrics of `samples` against the scenes of `held_out` ([`Task::score`]).
    pub(super) fn metrics(&self, samples: &Samples<'_>, held_out: &Dataset) -> Result<Metrics> {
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
}
