//! Task metrics (SPEC §4): per requested mode the control accuracy and confusion row, the
//! spurious-sample rate, and the energy distance to held-out data of that mode; averages
//! over the requested modes; JSON and a readable table.

use std::collections::BTreeMap;
use std::fmt;

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::rng::PhiloxStream;

/// Largest number of rows of each side used by [`energy_distance_bounded`] (keeps the exact
/// O(n m) statistic within about 12 M pair distances per mode).
pub const ENERGY_MAX_ROWS: usize = 2000;
/// Philox tag of the energy-distance subsamples.
const TAG_ENERGY: u32 = 0x454e_5247;

/// Metrics of the samples requested as one mode.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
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
    /// Task-specific per-mode numbers (drive's minADE, ...).
    #[serde(default)]
    pub extra: BTreeMap<String, f64>,
}

/// Metrics of one evaluation. Averages are over the requested modes that have samples.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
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
    /// Task-specific overall numbers.
    #[serde(default)]
    pub extra: BTreeMap<String, f64>,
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
                    energy_distance: None,
                    held_out: 0,
                    extra: BTreeMap::new(),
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
            energy_distance: None,
            energy_distance_all: None,
            extra: BTreeMap::new(),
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
        let rows_of = |x: &[f32], labels: &[u32], l: u32| -> Vec<f32> {
            x.chunks_exact(dim)
                .zip(labels)
                .filter(|(_, &m)| m == l)
                .flat_map(|(r, _)| r.iter().copied())
                .collect()
        };
        for m in self.per_mode.iter_mut() {
            let h = rows_of(held_out_x, held_out_labels, m.mode);
            m.held_out = h.len() / dim.max(1);
            if m.count > 0 && m.held_out > 0 {
                let s = rows_of(samples, requested, m.mode);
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

    /// Pretty JSON.
    pub fn to_json(&self) -> String {
        serde_json::to_string_pretty(self).expect("metrics are plain JSON")
    }
}

/// Mean Euclidean distance over all pairs (rows of `a`, rows of `b`), in f64. Rows of `a` run in
/// parallel but their sums are added in row order, so the result never depends on the threads.
fn mean_pair_distance(a: &[f32], b: &[f32], d: usize) -> f64 {
    let (na, nb) = (a.len() / d, b.len() / d);
    if na == 0 || nb == 0 {
        return 0.0;
    }
    let per_row: Vec<f64> = a
        .par_chunks_exact(d)
        .map(|ra| {
            b.chunks_exact(d)
                .map(|rb| ra.iter().zip(rb).map(|(&x, &y)| ((x - y) as f64).powi(2)).sum::<f64>().sqrt())
                .sum::<f64>()
        })
        .collect();
    per_row.iter().sum::<f64>() / (na as f64 * nb as f64)
}

/// The energy distance `2 E|X-Y| - E|X-X'| - E|Y-Y'|` between the empirical distributions of
/// the rows of `a` and `b` (`[n, d]`, `[m, d]`), computed exactly over all pairs (the
/// V-statistic: it is >= 0 and 0 for identical sets). O(n m d).
pub fn energy_distance(a: &[f32], b: &[f32], d: usize) -> f64 {
    assert!(d > 0 && a.len() % d == 0 && b.len() % d == 0, "rows of {d} values");
    if a.is_empty() || b.is_empty() {
        return f64::NAN;
    }
    let e = 2.0 * mean_pair_distance(a, b, d) - mean_pair_distance(a, a, d) - mean_pair_distance(b, b, d);
    e.max(0.0)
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

impl fmt::Display for Metrics {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let k = self.label_names.len();
        let w = self.label_names.iter().map(|s| s.len()).max().unwrap_or(4).clamp(4, 24);
        writeln!(f, "{}: {} samples, {k} modes", self.task, self.samples)?;
        write!(
            f,
            "{:<w$}  {:>7}  {:>6}  {:>6}  {:>8}  | labelled as:",
            "mode", "n", "acc", "spur", "energy"
        )?;
        for name in &self.label_names {
            write!(f, " {:>w2$}", name, w2 = w.min(10))?;
        }
        writeln!(f)?;
        for (m, row) in self.per_mode.iter().zip(&self.confusion) {
            write!(
                f,
                "{:<w$}  {:>7}  {:>6}  {:>6}  {:>8}  |             ",
                m.name,
                m.count,
                opt(m.accuracy, 3),
                opt(m.spurious_rate, 3),
                opt(m.energy_distance, 4)
            )?;
            for c in row {
                write!(f, " {:>w2$}", c, w2 = w.min(10))?;
            }
            writeln!(f)?;
        }
        writeln!(
            f,
            "{:<w$}  {:>7}  {:>6}  {:>6}  {:>8}  | pooled acc {:.3}, energy (all) {}",
            "mean",
            self.samples,
            format!("{:.3}", self.accuracy),
            opt(self.spurious_rate, 3),
            opt(self.energy_distance, 4),
            self.pooled_accuracy,
            opt(self.energy_distance_all, 4)
        )?;
        for (key, v) in &self.extra {
            writeln!(f, "{key}: {v:.4}")?;
        }
        Ok(())
    }
}
