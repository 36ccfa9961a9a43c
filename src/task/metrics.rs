//! Task metrics (docs/tasks.md, "Metrics every task reports" and "Fidelity: precision and
//! recall"): per requested mode the control accuracy and confusion row,
//! the spurious-sample rate, the energy distance and the fidelity (precision, recall, toy2d's
//! covariance ratios; [`super::fidelity`]) against held-out data of that mode; averages over
//! the requested modes; the same numbers for a second held-out draw scored as if it were the
//! samples ([`Metrics::reference`], the target a model should reach); JSON and a readable table.
//!
//! NaN is never hidden: a non-finite sample makes the distances it enters NaN, printed `NaN` in
//! the table and written as `null` in JSON (which is also read back).

use std::collections::BTreeMap;
use std::fmt;

use rayon::prelude::*;
use serde::{Deserialize, Deserializer, Serialize};

use super::fidelity::{covariance_ratios_2d, precision_recall, sq_dist, PR_K};

use crate::error::{Error, Result};
use crate::rng::PhiloxStream;

/// Largest number of rows of each side used by [`energy_distance_bounded`] (keeps the exact
/// O(n m) statistic within about 12 M pair distances per mode).
pub const ENERGY_MAX_ROWS: usize = 2000;
/// Fewest rows a side [`Metrics::with_fidelity`] reports precision and recall from: with only a
/// few more rows than k, every k-NN ball spans most of its set and both numbers say nothing.
pub const FIDELITY_MIN_ROWS: usize = 4 * PR_K;
/// Philox tag of the energy-distance subsamples.
const TAG_ENERGY: u32 = 0x454e_5247;

/// A list of numbers whose NaN entries JSON wrote as `null`.
fn nan_vec<'de, D: Deserializer<'de>>(d: D) -> std::result::Result<Option<Vec<f64>>, D::Error> {
    let v: Option<Vec<Option<f64>>> = Option::deserialize(d)?;
    Ok(v.map(|v| v.into_iter().map(|x| x.unwrap_or(f64::NAN)).collect()))
}

/// A map of numbers whose NaN values JSON wrote as `null`.
fn nan_map<'de, D: Deserializer<'de>>(d: D) -> std::result::Result<BTreeMap<String, f64>, D::Error> {
    let m: BTreeMap<String, Option<f64>> = BTreeMap::deserialize(d)?;
    Ok(m.into_iter().map(|(k, v)| (k, v.unwrap_or(f64::NAN))).collect())
}

/// Metrics of the samples requested as one mode.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct ModeMetrics {
    /// The requested mode L.
    pub mode: u32,
    /// Its label name.
    pub name: String,
    /// Samples requested as L.
    pub count: usize,
    /// Fraction of them the labeller gives label L (`None` when `count == 0`).
    pub accuracy: Option<f64>,
    /// Fraction of them outside every mode's support region (tasks that define one).
    pub spurious_rate: Option<f64>,
    /// Energy distance between them and the held-out rows of mode L.
    pub energy_distance: Option<f64>,
    /// Held-out rows of mode L.
    pub held_out: usize,
    /// Improved precision (docs/tasks.md, "Fidelity: precision and recall"): fraction of the samples inside
    /// some held-out point's k-NN ball, in the task's fidelity space (`None` with too few rows on either
    /// side).
    #[serde(default)]
    pub precision: Option<f64>,
    /// Improved recall: fraction of the held-out points inside some sample's k-NN ball.
    #[serde(default)]
    pub recall: Option<f64>,
    /// Rows of each side precision and recall used, `min(samples, held-out)` (0: not measured).
    #[serde(default)]
    pub fidelity_rows: usize,
    /// toy2d: both eigenvalues of the samples' covariance over the held-out data's, largest
    /// first (ideal 1).
    #[serde(default, deserialize_with = "nan_vec")]
    pub cov_ratio: Option<Vec<f64>>,
    /// Task-specific per-mode numbers (drive's minADE, ...).
    #[serde(default, deserialize_with = "nan_map")]
    pub extra: BTreeMap<String, f64>,
}

/// Metrics of one evaluation. Averages are over the requested modes that have samples.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Metrics {
    /// Task name.
    pub task: String,
    /// Number of samples evaluated.
    pub samples: usize,
    /// Label names, one per mode.
    pub label_names: Vec<String>,
    /// One entry per mode 0..k (modes never requested have `count == 0`).
    pub per_mode: Vec<ModeMetrics>,
    /// `confusion[requested][labelled]`: sample counts.
    pub confusion: Vec<Vec<u64>>,
    /// Mean over requested modes of the per-mode accuracy.
    pub accuracy: f64,
    /// Fraction of all samples whose label equals the requested one.
    pub pooled_accuracy: f64,
    /// Mean over requested modes of the spurious rate.
    pub spurious_rate: Option<f64>,
    /// Mean over requested modes of the energy distance.
    pub energy_distance: Option<f64>,
    /// Energy distance between all samples and all held-out rows, modes ignored (for
    /// uncontrolled baselines).
    pub energy_distance_all: Option<f64>,
    /// Mean over requested modes of the precision.
    #[serde(default)]
    pub precision: Option<f64>,
    /// Mean over requested modes of the recall.
    #[serde(default)]
    pub recall: Option<f64>,
    /// Precision and recall of all samples against all held-out rows, modes ignored (the
    /// uncontrolled baselines' fidelity; the held-out rows keep the data's mode weights), on
    /// `n = min` rows of each side spread evenly over it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub precision_all: Option<f64>,
    /// Recall of all samples against all held-out rows, as `precision_all`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub recall_all: Option<f64>,
    /// toy2d: mean over requested modes of each covariance eigenvalue ratio.
    #[serde(default, deserialize_with = "nan_vec")]
    pub cov_ratio: Option<Vec<f64>>,
    /// Task-specific overall numbers.
    #[serde(default, deserialize_with = "nan_map")]
    pub extra: BTreeMap<String, f64>,
    /// The same metrics of a second held-out draw (another seed, same size) scored as if it were
    /// the samples, each row requested as its own label and conditioned on its own scene: the
    /// data's own rates and the precision/recall ceiling (`dmc eval`; absent in older output).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub reference: Option<Box<Metrics>>,
}

fn mean_of(v: impl Iterator<Item = f64>) -> Option<f64> {
    let (s, n) = v.fold((0.0, 0usize), |(s, n), x| (s + x, n + 1));
    (n > 0).then(|| s / n as f64)
}

/// `confusion[requested][labelled]` over k modes; a mode outside `0..k` is an error.
pub fn confusion_matrix(requested: &[u32], labelled: &[u32], k: usize) -> Result<Vec<Vec<u64>>> {
    if requested.len() != labelled.len() {
        return Err(Error::invalid(format!(
            "{} requested modes for {} labelled samples",
            requested.len(),
            labelled.len()
        )));
    }
    let mut c = vec![vec![0u64; k]; k];
    for (i, (&r, &l)) in requested.iter().zip(labelled).enumerate() {
        if r as usize >= k || l as usize >= k {
            return Err(Error::invalid(format!("sample {i}: mode {r} / label {l} out of range 0..{k}")));
        }
        c[r as usize][l as usize] += 1;
    }
    Ok(c)
}

impl Metrics {
    /// Classification metrics from the requested modes, the labeller's labels and (when the
    /// task defines a support region) which samples are spurious. Energy distances are empty
    /// until [`Metrics::with_energy`].
    pub fn classify(
        task: &str,
        label_names: &[String],
        requested: &[u32],
        labelled: &[u32],
        spurious: Option<&[bool]>,
    ) -> Result<Metrics> {
        let k = label_names.len();
        let confusion = confusion_matrix(requested, labelled, k)?;
        if let Some(s) = spurious {
            if s.len() != requested.len() {
                return Err(Error::invalid(format!(
                    "{} spurious flags for {} samples",
                    s.len(),
                    requested.len()
                )));
            }
        }
        let mut spur = vec![0usize; k];
        if let Some(s) = spurious {
            for (&r, &b) in requested.iter().zip(s) {
                spur[r as usize] += b as usize;
            }
        }
        let per_mode: Vec<ModeMetrics> = (0..k)
            .map(|l| {
                let count: u64 = confusion[l].iter().sum();
                let frac = |x: f64| (count > 0).then(|| x / count as f64);
                ModeMetrics {
                    mode: l as u32,
                    name: label_names[l].clone(),
                    count: count as usize,
                    accuracy: frac(confusion[l][l] as f64),
                    spurious_rate: spurious.and_then(|_| frac(spur[l] as f64)),
                    held_out: 0,
                    ..ModeMetrics::default()
                }
            })
            .collect();
        let correct: u64 = (0..k).map(|l| confusion[l][l]).sum();
        let n = requested.len();
        Ok(Metrics {
            task: task.to_string(),
            samples: n,
            label_names: label_names.to_vec(),
            accuracy: mean_of(per_mode.iter().filter_map(|m| m.accuracy)).unwrap_or(0.0),
            pooled_accuracy: if n > 0 { correct as f64 / n as f64 } else { 0.0 },
            spurious_rate: mean_of(per_mode.iter().filter_map(|m| m.spurious_rate)),
            per_mode,
            confusion,
            ..Metrics::default()
        })
    }

    /// Fill in the energy distances: per requested mode L between the samples requested as L
    /// and the held-out rows labelled L (each side subsampled to [`ENERGY_MAX_ROWS`]), their
    /// mean, and the all-samples vs all-held-out distance.
    pub fn with_energy(
        mut self,
        samples: &[f32],
        requested: &[u32],
        held_out_x: &[f32],
        held_out_labels: &[u32],
        dim: usize,
    ) -> Self {
        for m in self.per_mode.iter_mut() {
            let h = rows_of(held_out_x, held_out_labels, m.mode, dim);
            m.held_out = h.len() / dim.max(1);
            let s = rows_of(samples, requested, m.mode, dim);
            if !s.is_empty() && m.held_out > 0 {
                m.energy_distance =
                    Some(energy_distance_bounded(&s, &h, dim, ENERGY_MAX_ROWS, m.mode as u64));
            }
        }
        self.energy_distance = mean_of(self.per_mode.iter().filter_map(|m| m.energy_distance));
        if !samples.is_empty() && !held_out_x.is_empty() {
            self.energy_distance_all =
                Some(energy_distance_bounded(samples, held_out_x, dim, ENERGY_MAX_ROWS, u64::MAX));
        }
        self
    }

    /// Fill in precision and recall (docs/tasks.md, "Fidelity: precision and recall", k = [`PR_K`]): per
    /// requested mode L between the points (the task's fidelity space, `dim` values a row) of the samples
    /// requested as L and of the held-out rows labelled L, on the first `n = min` rows of each side, reported
    /// when `n >= FIDELITY_MIN_ROWS`; and their means.
    pub fn with_fidelity(
        mut self,
        samples: &[f32],
        requested: &[u32],
        held_out_x: &[f32],
        held_out_labels: &[u32],
        dim: usize,
    ) -> Self {
        for m in self.per_mode.iter_mut() {
            let (s, h) =
                (rows_of(samples, requested, m.mode, dim), rows_of(held_out_x, held_out_labels, m.mode, dim));
            m.held_out = h.len() / dim.max(1);
            let pr = precision_recall(&s, &h, dim, PR_K).filter(|p| p.n >= FIDELITY_MIN_ROWS);
            m.precision = pr.map(|p| p.precision);
            m.recall = pr.map(|p| p.recall);
            m.fidelity_rows = pr.map_or(0, |p| p.n);
        }
        self.precision = mean_of(self.per_mode.iter().filter_map(|m| m.precision));
        self.recall = mean_of(self.per_mode.iter().filter_map(|m| m.recall));
        let n = (samples.len() / dim.max(1)).min(held_out_x.len() / dim.max(1));
        let (s, h) = (spread_rows(samples, dim, n), spread_rows(held_out_x, dim, n));
        let pr = precision_recall(&s, &h, dim, PR_K).filter(|p| p.n >= FIDELITY_MIN_ROWS);
        self.precision_all = pr.map(|p| p.precision);
        self.recall_all = pr.map(|p| p.recall);
        self
    }

    /// Fill in the covariance eigenvalue ratios of 2-D points (toy2d): per requested mode L,
    /// every sample requested as L against every held-out row labelled L
    /// ([`covariance_ratios_2d`]), and their means per eigenvalue.
    pub fn with_covariance_2d(
        mut self,
        samples: &[f32],
        requested: &[u32],
        held_out_x: &[f32],
        held_out_labels: &[u32],
    ) -> Self {
        for m in self.per_mode.iter_mut() {
            let (s, h) =
                (rows_of(samples, requested, m.mode, 2), rows_of(held_out_x, held_out_labels, m.mode, 2));
            if !s.is_empty() {
                m.cov_ratio = Some(covariance_ratios_2d(&s, &h).to_vec());
            }
        }
        let ratios: Vec<&Vec<f64>> = self.per_mode.iter().filter_map(|m| m.cov_ratio.as_ref()).collect();
        self.cov_ratio = (!ratios.is_empty())
            .then(|| (0..2).map(|i| mean_of(ratios.iter().map(|r| r[i])).unwrap_or(f64::NAN)).collect());
        self
    }

    /// Pretty JSON.
    pub fn to_json(&self) -> String {
        serde_json::to_string_pretty(self).expect("metrics are plain JSON")
    }
}

/// `n` of the rows of `x` spread evenly over it (row `i len / n` for i in 0..n), so a pooled
/// comparison of samples ordered by mode sees every mode.
fn spread_rows(x: &[f32], dim: usize, n: usize) -> Vec<f32> {
    let len = x.len() / dim.max(1);
    (0..n).flat_map(|i| x[(i * len / n) * dim..(i * len / n + 1) * dim].iter().copied()).collect()
}

/// The rows (`dim` values each) of `x` whose label is `l`, in order.
fn rows_of(x: &[f32], labels: &[u32], l: u32, dim: usize) -> Vec<f32> {
    x.chunks_exact(dim).zip(labels).filter(|(_, &m)| m == l).flat_map(|(r, _)| r.iter().copied()).collect()
}

/// Mean Euclidean distance over all pairs (rows of `a`, rows of `b`): squared distances in f32
/// lanes (the vectorised kernel precision/recall use), their roots summed in f64. Rows of `a` run
/// in parallel but their sums are added in row order, so the result never depends on the threads.
fn mean_pair_distance(a: &[f32], b: &[f32], d: usize) -> f64 {
    let (na, nb) = (a.len() / d, b.len() / d);
    if na == 0 || nb == 0 {
        return 0.0;
    }
    let per_row: Vec<f64> = a
        .par_chunks_exact(d)
        .map(|ra| b.chunks_exact(d).map(|rb| (sq_dist(ra, rb) as f64).sqrt()).sum::<f64>())
        .collect();
    per_row.iter().sum::<f64>() / (na as f64 * nb as f64)
}

/// The energy distance `2 E|X-Y| - E|X-X'| - E|Y-Y'|` between the empirical distributions of
/// the rows of `a` and `b` (`[n, d]`, `[m, d]`), computed exactly over all pairs (the
/// V-statistic: it is >= 0 and 0 for identical sets; rounding below 0 is clamped). O(n m d).
/// NaN when either side is empty or holds a NaN (never 0: a broken sample must show).
pub fn energy_distance(a: &[f32], b: &[f32], d: usize) -> f64 {
    assert!(d > 0 && a.len() % d == 0 && b.len() % d == 0, "rows of {d} values");
    if a.is_empty() || b.is_empty() {
        return f64::NAN;
    }
    let e = 2.0 * mean_pair_distance(a, b, d) - mean_pair_distance(a, a, d) - mean_pair_distance(b, b, d);
    // f64::max would turn NaN into 0
    if e < 0.0 {
        0.0
    } else {
        e
    }
}

/// [`energy_distance`] on seeded random subsets of at most `max_rows` rows of each side (the
/// same index draw for sides of equal size, so identical sets still give 0).
pub fn energy_distance_bounded(a: &[f32], b: &[f32], d: usize, max_rows: usize, seed: u64) -> f64 {
    let pick = |x: &[f32]| -> Vec<f32> {
        let n = x.len() / d;
        if n <= max_rows {
            return x.to_vec();
        }
        let mut rng = PhiloxStream::new(seed, TAG_ENERGY);
        let mut idx: Vec<usize> = (0..n).collect();
        for i in 0..max_rows {
            let j = i + ((rng.uniform() * (n - i) as f64) as usize).min(n - i - 1);
            idx.swap(i, j);
        }
        idx[..max_rows].iter().flat_map(|&i| x[i * d..(i + 1) * d].iter().copied()).collect()
    };
    energy_distance(&pick(a), &pick(b), d)
}

fn opt(v: Option<f64>, prec: usize) -> String {
    v.map_or("-".to_string(), |x| format!("{x:.prec$}"))
}

/// Which optional columns a table has: precision and recall, the covariance ratios.
struct Columns {
    fidelity: bool,
    cov: bool,
}

impl Columns {
    /// n, acc, spur, energy, then the optional columns from `fid` = (precision, recall, ratios).
    fn row(&self, first: [String; 4], fid: (Option<f64>, Option<f64>, Option<&[f64]>)) -> String {
        let [n, acc, spur, energy] = first;
        let mut s = format!("{n:>7}  {acc:>6}  {spur:>6}  {energy:>8}");
        if self.fidelity {
            s += &format!("  {:>6}  {:>6}", opt(fid.0, 3), opt(fid.1, 3));
        }
        if self.cov {
            let c = |i: usize| opt(fid.2.and_then(|v| v.get(i).copied()), 3);
            s += &format!("  {:>6}  {:>6}", c(0), c(1));
        }
        s
    }

    fn head(&self) -> String {
        let mut s = format!("{:>7}  {:>6}  {:>6}  {:>8}", "n", "acc", "spur", "energy");
        if self.fidelity {
            s += &format!("  {:>6}  {:>6}", "prec", "recall");
        }
        if self.cov {
            s += &format!("  {:>6}  {:>6}", "cov1", "cov2");
        }
        s
    }
}

impl fmt::Display for Metrics {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let k = self.label_names.len();
        let w = self.label_names.iter().map(|s| s.len()).max().unwrap_or(4).clamp(4, 24);
        let r = self.reference.as_deref();
        let any = |m: &Metrics, p: &dyn Fn(&ModeMetrics) -> bool| m.per_mode.iter().any(p);
        let cells = Columns {
            fidelity: any(self, &|m| m.precision.is_some()) || r.is_some_and(|r| r.precision.is_some()),
            cov: any(self, &|m| m.cov_ratio.is_some()) || r.is_some_and(|r| r.cov_ratio.is_some()),
        };
        writeln!(f, "{}: {} samples, {k} modes", self.task, self.samples)?;
        write!(f, "{:<w$}  {}  | labelled as:", "mode", cells.head())?;
        for name in &self.label_names {
            write!(f, " {:>w2$}", name, w2 = w.min(10))?;
        }
        writeln!(f)?;
        for (m, row) in self.per_mode.iter().zip(&self.confusion) {
            let left = cells.row(
                [m.count.to_string(), opt(m.accuracy, 3), opt(m.spurious_rate, 3), opt(m.energy_distance, 4)],
                (m.precision, m.recall, m.cov_ratio.as_deref()),
            );
            write!(f, "{:<w$}  {left}  |             ", m.name)?;
            for c in row {
                write!(f, " {:>w2$}", c, w2 = w.min(10))?;
            }
            writeln!(f)?;
        }
        let mean_row = |m: &Metrics| {
            cells.row(
                [
                    m.samples.to_string(),
                    format!("{:.3}", m.accuracy),
                    opt(m.spurious_rate, 3),
                    opt(m.energy_distance, 4),
                ],
                (m.precision, m.recall, m.cov_ratio.as_deref()),
            )
        };
        writeln!(
            f,
            "{:<w$}  {}  | pooled acc {:.3}, energy (all) {}{}",
            "mean",
            mean_row(self),
            self.pooled_accuracy,
            opt(self.energy_distance_all, 4),
            match (self.precision_all, self.recall_all) {
                (Some(p), Some(r)) => format!(", prec/recall (all) {}/{}", opt(Some(p), 3), opt(Some(r), 3)),
                _ => String::new(),
            }
        )?;
        if let Some(r) = r {
            writeln!(f, "{:<w$}  {}  | a second held-out draw scored as samples", "data", mean_row(r))?;
        }
        for (key, v) in &self.extra {
            match r.and_then(|r| r.extra.get(key)) {
                Some(d) => writeln!(f, "{key}: {v:.4} (data {d:.4})")?,
                None => writeln!(f, "{key}: {v:.4}")?,
            }
        }
        Ok(())
    }
}
