//! Seeds and intervals of `dmc bench`'s tables: lines of one configuration (same method, scale,
//! sampler, steps, model name, mode and sampling options; any training and sampling seed) are
//! one row, each metric the mean with a 95% Student t interval; and the matched control, a
//! guidance sweep's metrics interpolated at the coupled model's accuracy.
//!
//! A line's training seed is its model's (`training.config.seed` of the model file, which `dmc
//! eval --json` and `dmc bench --json` write as `training_seed`; a line without one is told
//! apart by its `model_hash`, [`RunId::replicate`]); its sampling seed is `options.seed`. Models of one configuration trained with other seeds share their file name
//! (`seed1/drive-d1.safetensors`, `seed2/drive-d1.safetensors`), so the name identifies the
//! configuration and the seed the replicate.
//!
//! Per metric and configuration: each training seed's lines (its sampling seeds) are averaged,
//! then the mean of those per-seed means is the row's value and, with R >= 2 training seeds,
//! `t_{0.975, R-1} s / sqrt(R)` over them its interval (this spread holds the sampling noise of
//! each seed's mean too). The sampling part alone is the pooled within-seed spread: `s_p` over
//! `sum (n_r - 1)` degrees of freedom, `t_{0.975, dof} s_p / sqrt(N)` for the N lines' mean; the
//! stored lines carry no per-scene values, so this is a t interval over sampling seeds, not a
//! bootstrap over scenes. A configuration of one line is its line, as before.

use std::collections::BTreeMap;

use super::{metric_of, BenchLine};
use crate::sampler::Method;
use crate::stats::{t_interval, MeanInterval};

/// What identifies a line's run within its configuration, and the rest of its configuration.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct RunId {
    /// The model's training seed (`training_seed` of the line; `None` for lines written before it
    /// was recorded, or a model without training metadata: one unknown seed).
    pub training_seed: Option<u64>,
    /// The model's hash (`model_hash`): tells the models of lines without a training seed apart.
    pub model_hash: String,
    /// The sampling seed (`options.seed`).
    pub sampling_seed: Option<u64>,
    /// The line's sampling options without the seed and the guidance scale, as JSON text: lines
    /// of one configuration share it.
    pub options: String,
}

impl RunId {
    /// The identity of a line with `options` (an `EvalOptions` as JSON) from the model with
    /// hash `model_hash` trained with `training_seed`.
    pub fn new(options: &serde_json::Value, training_seed: Option<u64>, model_hash: &str) -> Self {
        let sampling_seed = options.get("seed").and_then(|s| s.as_u64());
        let mut rest = options.clone();
        if let Some(o) = rest.as_object_mut() {
            o.remove("seed");
            o.remove("guidance_scale");
        }
        Self { training_seed, model_hash: model_hash.to_string(), sampling_seed, options: rest.to_string() }
    }

    /// Which training replicate the line is: its training seed, or for a line without one its
    /// model's hash (lines written before `training_seed` was recorded: two models of one
    /// name are two replicates, not one).
    pub fn replicate(&self) -> Replicate {
        match self.training_seed {
            Some(s) => (Some(s), String::new()),
            None => (None, self.model_hash.clone()),
        }
    }
}

/// A training replicate: `(Some(seed), "")`, or `(None, model hash)` when the seed is unknown.
pub type Replicate = (Option<u64>, String);

/// The configuration key of a line: everything but its seeds.
fn key(l: &BenchLine) -> (Method, Option<u64>, String, Option<usize>, &str, Option<&str>, &str) {
    let sampler = l.sampler.map_or(String::new(), super::sampler_name);
    (l.method, l.scale.map(f64::to_bits), sampler, l.steps, &l.model, l.only_mode.as_deref(), &l.run.options)
}

/// The lines grouped by configuration, in the order of each configuration's first line.
pub fn configurations(lines: &[BenchLine]) -> Vec<Vec<&BenchLine>> {
    let mut groups: Vec<Vec<&BenchLine>> = Vec::new();
    for l in lines {
        match groups.iter_mut().find(|g| key(g[0]) == key(l)) {
            Some(g) => g.push(l),
            None => groups.push(vec![l]),
        }
    }
    groups
}

/// The distinct values of `f` over `lines`, in order of appearance.
fn distinct<T: PartialEq + Copy>(lines: &[&BenchLine], f: impl Fn(&BenchLine) -> T) -> Vec<T> {
    let mut v: Vec<T> = Vec::new();
    for l in lines {
        let x = f(l);
        if !v.contains(&x) {
            v.push(x);
        }
    }
    v
}

/// The training replicates of a configuration's lines, in order of appearance.
pub fn replicates(lines: &[&BenchLine]) -> Vec<Replicate> {
    let mut v: Vec<Replicate> = Vec::new();
    for l in lines {
        let r = l.run.replicate();
        if !v.contains(&r) {
            v.push(r);
        }
    }
    v
}

/// The training seeds of a configuration's replicates (`None`: unrecorded), in order of
/// appearance.
pub fn training_seeds(lines: &[&BenchLine]) -> Vec<Option<u64>> {
    replicates(lines).into_iter().map(|r| r.0).collect()
}

/// The sampling seeds of a configuration's lines, in order of appearance.
pub fn sampling_seeds(lines: &[&BenchLine]) -> Vec<Option<u64>> {
    distinct(lines, |l| l.run.sampling_seed)
}

/// Which spread a shown interval is over.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Over {
    /// The t interval over the training seeds' means.
    TrainingSeeds,
    /// The t interval over one training seed's sampling seeds.
    SamplingSeeds,
}

impl Over {
    /// How the table's note names it.
    pub fn name(self) -> &'static str {
        match self {
            Over::TrainingSeeds => "training seeds",
            Over::SamplingSeeds => "sampling seeds",
        }
    }
}

/// One metric of one configuration over its seeds.
#[derive(Clone, Debug, PartialEq)]
pub struct SeedStat {
    /// The mean of the training seeds' means (one line: its value).
    pub mean: f64,
    /// The interval the table shows: over training seeds when there are two or more, else over
    /// the sampling seeds when one seed has two or more lines, else none.
    pub half_width: Option<f64>,
    /// The number of values `half_width` is over (training seeds, or lines).
    pub n: usize,
    /// What `half_width` is over.
    pub over: Option<Over>,
    /// The t interval over the training seeds' means (`half_width: None` with one seed).
    pub training: MeanInterval,
    /// The sampling part: `t_{0.975, dof} s_p / sqrt(N)` with `s_p` the pooled spread of the
    /// lines around their training seed's mean, over `sampling_dof` degrees of freedom (`None`
    /// when no training seed has two lines).
    pub sampling_half_width: Option<f64>,
    /// The degrees of freedom of the sampling part.
    pub sampling_dof: usize,
    /// The lines with the metric.
    pub lines: usize,
}

/// Metric `get` of a configuration's `lines` over their seeds; `None` when no line has it.
/// A NaN value (a broken sample) makes the mean NaN.
pub fn seed_stat(lines: &[&BenchLine], get: impl Fn(&BenchLine) -> Option<f64>) -> Option<SeedStat> {
    let mut by_seed: Vec<(Replicate, Vec<f64>)> = Vec::new();
    for l in lines {
        let Some(v) = get(l) else { continue };
        let r = l.run.replicate();
        match by_seed.iter_mut().find(|(s, _)| *s == r) {
            Some((_, vs)) => vs.push(v),
            None => by_seed.push((r, vec![v])),
        }
    }
    if by_seed.is_empty() {
        return None;
    }
    let means: Vec<f64> = by_seed.iter().map(|(_, v)| v.iter().sum::<f64>() / v.len() as f64).collect();
    let training = t_interval(&means)?;
    let total: usize = by_seed.iter().map(|(_, v)| v.len()).sum();
    let dof: usize = by_seed.iter().map(|(_, v)| v.len() - 1).sum();
    let sampling_half_width = (dof > 0).then(|| {
        let ss: f64 = by_seed
            .iter()
            .zip(&means)
            .map(|((_, v), m)| v.iter().map(|x| (x - m).powi(2)).sum::<f64>())
            .sum();
        let t = crate::stats::student_t_quantile(dof as f64, 0.975);
        t * (ss / dof as f64).sqrt() / (total as f64).sqrt()
    });
    let (half_width, n, over) = if training.n >= 2 {
        (training.half_width, training.n, Some(Over::TrainingSeeds))
    } else if sampling_half_width.is_some() {
        (sampling_half_width, total, Some(Over::SamplingSeeds))
    } else {
        (None, 1, None)
    };
    Some(SeedStat {
        mean: training.mean,
        half_width,
        n,
        over,
        training,
        sampling_half_width,
        sampling_dof: dof,
        lines: total,
    })
}

/// Linear interpolation of a sweep at `target`: `points` are (scale, x, y); the points are taken
/// in the order of their scale and `y` is interpolated where `x` (the control metric) meets
/// `target`. `x` need not be monotone in the scale: the target must be met exactly once, by
/// one segment between neighbouring scales or at one scale, and that segment (a monotone part)
/// is used; a target met more than once or not at all is an error naming the scales. Returns
/// `y` and the two scales that bracket the target (equal at an exact hit).
pub fn interpolate_at(points: &[(f64, f64, f64)], target: f64) -> Result<(f64, (f64, f64)), String> {
    let mut p: Vec<(f64, f64, f64)> = points.to_vec();
    p.sort_by(|a, b| a.0.total_cmp(&b.0));
    let scales = p.iter().map(|q| format!("{}", q.0)).collect::<Vec<_>>().join(", ");
    if p.len() < 2 {
        return Err(format!("the sweep has {} scale(s) ({scales}); matching needs two", p.len()));
    }
    if !target.is_finite() || p.iter().any(|q| !q.1.is_finite() || !q.2.is_finite()) {
        return Err(format!("a value of the sweep (scales {scales}) or the target {target} is not finite"));
    }
    // exact hits at a scale, and strict crossings between neighbouring scales
    let mut hits: Vec<(f64, (f64, f64))> = Vec::new();
    for (i, q) in p.iter().enumerate() {
        if q.1 == target {
            hits.push((q.2, (q.0, q.0)));
        }
        if let Some(r) = p.get(i + 1) {
            if (q.1 - target) * (r.1 - target) < 0.0 {
                let w = (target - q.1) / (r.1 - q.1);
                hits.push((q.2 + w * (r.2 - q.2), (q.0, r.0)));
            }
        }
    }
    let at = |b: &(f64, f64)| {
        if b.0 == b.1 {
            format!("at {}", b.0)
        } else {
            format!("between {} and {}", b.0, b.1)
        }
    };
    match hits.len() {
        1 => Ok(hits[0]),
        0 => {
            let (lo, hi) = p.iter().fold((f64::MAX, f64::MIN), |(lo, hi), q| (lo.min(q.1), hi.max(q.1)));
            Err(format!("the target {target:.4} is outside the sweep's {lo:.4}..{hi:.4} (scales {scales})"))
        }
        _ => Err(format!(
            "the control metric is not monotone in the scale and meets the target {target:.4} more than once \
             (scales {scales}): {}",
            hits.iter().map(|h| at(&h.1)).collect::<Vec<_>>().join(", ")
        )),
    }
}

/// One matched-control row: a baseline sweep's metric at the coupled configuration's accuracy.
#[derive(Clone, Debug)]
pub struct Matched {
    /// The coupled configuration's model name.
    pub coupled: String,
    /// The baseline's guided method (cg, cfg) and model name.
    pub baseline: Method,
    /// The baseline's model name.
    pub baseline_model: String,
    /// The metric matched.
    pub metric: String,
    /// The result, or why there is none (the scales named).
    pub outcome: Result<MatchedValue, String>,
}

/// The numbers of a matched row, over the training seeds both sides have.
#[derive(Clone, Debug)]
pub struct MatchedValue {
    /// The coupled configuration's accuracy (mean over the paired seeds).
    pub accuracy: f64,
    /// The baseline's interpolated metric and the coupled one's (means over the paired seeds).
    pub baseline: f64,
    /// The coupled configuration's metric.
    pub coupled: f64,
    /// coupled - baseline: the mean and its t interval over the paired seeds (none with one).
    pub difference: MeanInterval,
    /// The bracketing scales each seed interpolated between.
    pub brackets: Vec<(f64, f64)>,
    /// The paired training seeds (the coupled side's).
    pub seeds: Vec<Option<u64>>,
}

/// The realism metrics matched by default: every metric the coupled lines have besides the
/// control (accuracy and the task's `acc_*` rates), in table order.
pub fn default_matched_metrics(lines: &[BenchLine]) -> Vec<String> {
    let mut names: Vec<String> = Vec::new();
    for l in lines.iter().filter(|l| l.method == Method::Coupled) {
        let m = &l.metrics;
        let fixed = [
            ("spurious", m.spurious_rate),
            ("energy", m.energy_distance),
            ("precision", m.precision),
            ("recall", m.recall),
        ];
        for (k, v) in fixed {
            if v.is_some() && !names.iter().any(|n| n == k) {
                names.push(k.into());
            }
        }
        for k in m.extra.keys() {
            if !k.starts_with("acc") && !names.contains(k) {
                names.push(k.clone());
            }
        }
    }
    names
}

/// The mean of `get` over a training replicate's lines, `None` when one lacks it.
fn seed_mean(lines: &[&BenchLine], rep: &Replicate, get: &dyn Fn(&BenchLine) -> Option<f64>) -> Option<f64> {
    let v: Option<Vec<f64>> = lines.iter().filter(|l| l.run.replicate() == *rep).map(|l| get(l)).collect();
    let v = v?;
    (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64)
}

/// The matched control of `lines`: for every coupled configuration and every guidance
/// sweep (the `cg` or `cfg` lines of one model over their scales, with the same sampler, steps
/// and mode; the plain `unimodal` line counts as `cg` at 0 and `conditional` as `cfg` at 1 when
/// the sweep lacks that scale), each metric of `metrics` of the baseline linearly interpolated
/// at the coupled configuration's accuracy ([`interpolate_at`]), per training seed both have
/// (each side's sampling seeds averaged; with one training seed a side, those two), and
/// coupled - baseline over those seeds.
pub fn matched_control(lines: &[BenchLine], metrics: &[String]) -> Vec<Matched> {
    let groups = configurations(lines);
    let side = |l: &BenchLine| (l.sampler, l.steps, l.only_mode.clone());
    // sweeps: (guided method, model, side, options) -> lines
    type SweepKey = (String, String, String, String);
    let mut sweeps: BTreeMap<SweepKey, (Method, Vec<&BenchLine>)> = BTreeMap::new();
    let mut order: Vec<SweepKey> = Vec::new();
    for l in lines.iter().filter(|l| matches!(l.method, Method::Cg | Method::Cfg)) {
        let k =
            (super::method_name(l.method), l.model.clone(), format!("{:?}", side(l)), l.run.options.clone());
        if !sweeps.contains_key(&k) {
            order.push(k.clone());
        }
        sweeps.entry(k).or_insert((l.method, Vec::new())).1.push(l);
    }
    let mut out = Vec::new();
    for c in groups.iter().filter(|g| g[0].method == Method::Coupled) {
        for k in &order {
            let (method, sweep) = &sweeps[k];
            if side(sweep[0]) != side(c[0]) {
                continue;
            }
            let (plain, at) = match method {
                Method::Cg => (Method::Unimodal, 0.0),
                _ => (Method::Conditional, 1.0),
            };
            let mut sweep = sweep.clone();
            if !sweep.iter().any(|l| l.scale == Some(at)) {
                let model = sweep[0].model.clone();
                sweep.extend(
                    lines.iter().filter(|l| l.method == plain && l.model == model && side(l) == side(c[0])),
                );
            }
            let scale_of = |l: &BenchLine| l.scale.unwrap_or(at);
            let mut scales: Vec<u64> = sweep.iter().map(|l| scale_of(l).to_bits()).collect();
            scales.sort();
            scales.dedup();
            for metric in metrics {
                let get = |l: &BenchLine| metric_of(&l.metrics, metric);
                let acc = |l: &BenchLine| Some(l.metrics.accuracy);
                // (coupled seed, baseline seed): the seeds both have; one seed a side pairs
                // those two whatever they are (two single models, as in a one-seed table)
                let (c_reps, b_reps) = (replicates(c), replicates(&sweep));
                let seeds: Vec<(Replicate, Replicate)> = match (&c_reps[..], &b_reps[..]) {
                    ([a], [b]) => vec![(a.clone(), b.clone())],
                    _ => c_reps
                        .iter()
                        .filter(|r| r.0.is_some() && b_reps.contains(r))
                        .map(|r| (r.clone(), r.clone()))
                        .collect(),
                };
                let outcome = (|| {
                    if c.iter().all(|l| get(l).is_none()) {
                        return Err(format!("the coupled lines have no `{metric}`"));
                    }
                    if seeds.is_empty() {
                        return Err("no training seed in common with the coupled lines".to_string());
                    }
                    let (mut a, mut cv, mut bv, mut brackets) =
                        (Vec::new(), Vec::new(), Vec::new(), Vec::new());
                    for (s, bs) in &seeds {
                        let target = seed_mean(c, s, &acc).unwrap_or(f64::NAN);
                        let coupled = seed_mean(c, s, &get)
                            .ok_or_else(|| format!("a coupled line lacks `{metric}`"))?;
                        let mut pts = Vec::new();
                        for &bits in &scales {
                            let here: Vec<&BenchLine> =
                                sweep.iter().copied().filter(|l| scale_of(l).to_bits() == bits).collect();
                            let (Some(x), Some(y)) = (seed_mean(&here, bs, &acc), seed_mean(&here, bs, &get))
                            else {
                                continue;
                            };
                            pts.push((f64::from_bits(bits), x, y));
                        }
                        let (b, br) = interpolate_at(&pts, target).map_err(|e| match seeds.len() {
                            1 => e,
                            _ => format!("training seed {}: {e}", s.0.map_or("-".into(), |s| s.to_string())),
                        })?;
                        a.push(target);
                        cv.push(coupled);
                        bv.push(b);
                        if !brackets.contains(&br) {
                            brackets.push(br);
                        }
                    }
                    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
                    let diffs: Vec<f64> = cv.iter().zip(&bv).map(|(c, b)| c - b).collect();
                    Ok(MatchedValue {
                        accuracy: mean(&a),
                        baseline: mean(&bv),
                        coupled: mean(&cv),
                        difference: t_interval(&diffs).ok_or("no paired training seed")?,
                        brackets,
                        seeds: seeds.iter().map(|p| p.0 .0).collect(),
                    })
                })();
                out.push(Matched {
                    coupled: c[0].model.clone(),
                    baseline: *method,
                    baseline_model: sweep[0].model.clone(),
                    metric: metric.clone(),
                    outcome,
                });
            }
        }
    }
    out
}

#[cfg(test)]
mod tests;
