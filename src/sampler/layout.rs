//! The index space of a request (docs/method.md, "Determinism"): how many trajectories each scene gets, which
//! mode each global index n samples, and the contiguous slice of n that a `--shard I/N` runs.

use super::{ModelSpec, Modes, Request};
use crate::error::{Error, Result};
use crate::prior::{stratified_quotas, Prior};
use crate::rng::seed_key;

/// The resolved layout of a request: sizes, the index range of this shard and mode assignment.
#[derive(Clone, Debug)]
pub struct RequestLayout {
    /// Trajectories per scene.
    pub per_scene: u64,
    /// Scenes (1 without context).
    pub scenes: u64,
    /// First global index of this shard.
    pub start: u64,
    /// One past the end of this shard's global index range.
    pub end: u64,
    assign: Assign,
    key: [u32; 2],
}

#[derive(Clone, Debug)]
enum Assign {
    /// Cumulative counts per mode within a scene.
    Blocks(Vec<u64>),
    /// Each trajectory draws its mode from these weights.
    Drawn(Vec<f64>),
}

impl RequestLayout {
    /// Total trajectories over all shards.
    pub fn total(&self) -> u64 {
        self.per_scene * self.scenes
    }
    /// Trajectories in this shard.
    pub fn len(&self) -> u64 {
        self.end - self.start
    }
    /// True when this shard is empty.
    pub fn is_empty(&self) -> bool {
        self.end == self.start
    }
    /// The mode of trajectory n.
    pub fn mode_of(&self, n: u64) -> u32 {
        match &self.assign {
            Assign::Blocks(cum) => {
                let j = n % self.per_scene;
                cum.partition_point(|&c| c <= j) as u32
            }
            Assign::Drawn(w) => Prior::draw_mode(w, self.key, n) as u32,
        }
    }
    /// The scene of trajectory n.
    pub fn scene_of(&self, n: u64) -> u64 {
        n / self.per_scene
    }
}

/// Resolve a request against a model: check every parameter and lay out the index space.
pub fn layout(spec: &ModelSpec, req: &Request) -> Result<RequestLayout> {
    let k = spec.prior.k;
    let (per_scene, assign) = match &req.modes {
        Modes::Counts(c) => {
            if c.len() != k {
                return Err(Error::invalid(format!("per-mode counts: {} given for {k} modes", c.len())));
            }
            let mut cum = Vec::with_capacity(k);
            let mut acc = 0u64;
            for &v in c {
                acc = acc.checked_add(v as u64).ok_or_else(|| {
                    Error::invalid(format!("per-mode counts {c:?} sum past {} trajectories", u64::MAX))
                })?;
                cum.push(acc);
            }
            (acc, Assign::Blocks(cum))
        }
        Modes::Mixture { n, weights, stratified } => {
            let w = weights.clone().unwrap_or_else(|| spec.prior_weights.clone());
            if w.len() != k {
                return Err(Error::invalid(format!("--weights: {} given for {k} modes", w.len())));
            }
            if *stratified {
                let q = stratified_quotas(*n, &w)?;
                let cum = q.iter().scan(0u64, |a, &v| {
                    *a += v as u64;
                    Some(*a)
                });
                (*n as u64, Assign::Blocks(cum.collect()))
            } else {
                let normal = w
                    .iter()
                    .all(|&x| x >= 0.0 && x.is_finite())
                    .then(|| crate::prior::normalized(&w))
                    .flatten();
                let Some(normal) = normal else {
                    return Err(Error::invalid("--weights must be finite, non-negative with a positive sum"));
                };
                (*n as u64, Assign::Drawn(normal))
            }
        }
    };
    if per_scene == 0 {
        return Err(Error::invalid(
            "the request asks for no trajectories (-n / --per-mode must be at least 1)",
        ));
    }
    if req.batch_size == 0 {
        return Err(Error::invalid("--batch-size must be at least 1"));
    }
    let scenes = match &req.scenes {
        Some(s) => {
            if s.count == 0 {
                return Err(Error::invalid("the context file holds no scenes"));
            }
            s.count as u64
        }
        None => 1,
    };
    match (&req.scenes, spec.ctx_dim) {
        (Some(s), Some(c)) if s.features != c && s.tokens > 0 => {
            return Err(Error::invalid(format!(
                "context tokens have {} features, the model expects {c}",
                s.features
            )))
        }
        (Some(s), Some(_)) if s.tokens == 0 => {
            return Err(Error::invalid(
                "the context file has no context tokens (no `ctx`, or M = 0 tokens per scene); \
                 this model needs at least one",
            ))
        }
        (None, Some(_)) => return Err(Error::invalid("this model needs scene context (--context FILE)")),
        _ => {}
    }
    if let Some(cd) = spec.cond_dim {
        match req.scenes.as_ref().and_then(|s| s.cond.as_ref()) {
            Some(c) if c.len() == scenes as usize * cd => {}
            Some(c) => {
                return Err(Error::invalid(format!(
                    "cond holds {} numbers, expected {scenes} scenes x {cd}",
                    c.len()
                )))
            }
            None => {
                return Err(Error::invalid(
                    "this model needs a global condition (`cond [S, C]` in --context FILE)",
                ))
            }
        }
    }
    let total = per_scene.checked_mul(scenes).ok_or_else(|| {
        Error::invalid(format!("{per_scene} trajectories x {scenes} scenes is more than {}", u64::MAX))
    })?;
    let (start, end) = match req.shard {
        None => (0, total),
        Some((i, n)) => {
            if n == 0 || i >= n {
                return Err(Error::invalid(format!("--shard {i}/{n}: need 0 <= I < N")));
            }
            let lo = (total as u128 * i as u128 / n as u128) as u64;
            let hi = (total as u128 * (i as u128 + 1) / n as u128) as u64;
            (lo, hi)
        }
    };
    Ok(RequestLayout { per_scene, scenes, start, end, assign, key: seed_key(req.seed) })
}
