//! Labelled training and evaluation data (docs/formats.md, "Data files (`dmc data`, `dmc train --data`)"): `x
//! [N,D]`, integer `labels [N]`, optional context tokens `ctx [N,M,C]` with `ctx_mask [N,M]`, an optional
//! global condition `cond [N,C]`, and task-specific per-row tensors (`extra`).
//!
//! Files: one `.safetensors` file, or a directory of `.npy` files named after the tensors
//! (`x.npy`, `labels.npy`, ...). Mode count and label names travel in the safetensors
//! metadata under `dmc_data` (or `meta.json` in a directory); without them `k` is
//! `max(label) + 1`.

mod io;
pub mod npy;

use std::collections::{BTreeMap, BTreeSet};

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::rng::PhiloxStream;

/// Metadata key of a data set's JSON (`k`, `label_names`) in a safetensors file.
pub const META_KEY: &str = "dmc_data";
/// Tensor names with a fixed meaning; every other tensor is kept in [`Dataset::extra`].
pub const RESERVED: [&str; 5] = ["x", "labels", "ctx", "ctx_mask", "cond"];
/// Philox tag of [`Dataset::split`]'s shuffles.
const TAG_SPLIT: u32 = 0x5350_4c54;

/// A labelled data set in data units. Every per-row tensor has N rows in the same order.
#[derive(Clone, Debug, PartialEq, Default)]
pub struct Dataset {
    /// Sample dimension D.
    pub dim: usize,
    /// `x [N, D]`, row-major.
    pub x: Vec<f32>,
    /// `labels [N]`, each `< k`.
    pub labels: Vec<u32>,
    /// Number of modes k.
    pub k: usize,
    /// Context tokens `(M, C, ctx [N, M, C])`.
    pub ctx: Option<(usize, usize, Vec<f32>)>,
    /// `ctx_mask [N, M]`, true = a real token (absent: all tokens real).
    pub ctx_mask: Option<Vec<bool>>,
    /// Global condition `(C, cond [N, C])`.
    pub cond: Option<(usize, Vec<f32>)>,
    /// One name per mode (`"mode 0"`, ... when the file has none).
    pub label_names: Vec<String>,
    /// Task-specific tensors with a leading N axis: name -> (shape `[N, ...]`, values).
    pub extra: BTreeMap<String, (Vec<usize>, Vec<f32>)>,
    /// The names of the `extra` tensors that hold integers (ids, seeds, categories): files store
    /// them as I64 (`<i8` in .npy); a file's integer tensors come back in this set.
    pub integer_extra: BTreeSet<String>,
}

/// The JSON kept under [`META_KEY`].
#[derive(Serialize, Deserialize, Default)]
struct DataMeta {
    #[serde(default)]
    k: Option<usize>,
    #[serde(default)]
    label_names: Vec<String>,
}

/// Everything about one row besides `x`, for labellers and metrics that need its scene
/// (drive's initial speed, maze's start and goal); [`RowContext::none`] for tasks without.
#[derive(Clone, Copy, Debug, Default)]
pub struct RowContext<'a> {
    data: Option<&'a Dataset>,
    row: usize,
}

impl<'a> RowContext<'a> {
    /// No context (toy2d).
    pub fn none() -> Self {
        Self::default()
    }

    /// The row index in its data set, if any.
    pub fn row(&self) -> Option<usize> {
        self.data.map(|_| self.row)
    }

    /// `ctx [M, C]` of this row.
    pub fn ctx(&self) -> Option<&'a [f32]> {
        let d = self.data?;
        let (m, c, v) = d.ctx.as_ref()?;
        Some(&v[self.row * m * c..(self.row + 1) * m * c])
    }

    /// `ctx_mask [M]` of this row.
    pub fn ctx_mask(&self) -> Option<&'a [bool]> {
        let d = self.data?;
        let m = d.ctx.as_ref()?.0;
        Some(&d.ctx_mask.as_ref()?[self.row * m..(self.row + 1) * m])
    }

    /// `cond [C]` of this row.
    pub fn cond(&self) -> Option<&'a [f32]> {
        let d = self.data?;
        let (c, v) = d.cond.as_ref()?;
        Some(&v[self.row * c..(self.row + 1) * c])
    }

    /// This row of the extra tensor `name` (its trailing dimensions, flattened).
    pub fn extra(&self, name: &str) -> Option<&'a [f32]> {
        let d = self.data?;
        let (shape, v) = d.extra.get(name)?;
        let per: usize = shape[1..].iter().product();
        Some(&v[self.row * per..(self.row + 1) * per])
    }
}

/// Default label names `"mode 0"`, `"mode 1"`, ...
pub fn default_label_names(k: usize) -> Vec<String> {
    (0..k).map(|i| format!("mode {i}")).collect()
}

impl Dataset {
    /// A data set of `x [N, dim]` and labels with `k` modes and default label names; no
    /// context. Call [`Dataset::validate`] before use.
    pub fn new(dim: usize, x: Vec<f32>, labels: Vec<u32>, k: usize) -> Self {
        Self { dim, x, labels, k, label_names: default_label_names(k), ..Default::default() }
    }

    /// Number of rows N.
    pub fn len(&self) -> usize {
        self.labels.len()
    }

    /// True when there are no rows.
    pub fn is_empty(&self) -> bool {
        self.labels.is_empty()
    }

    /// Row i of `x`.
    pub fn row(&self, i: usize) -> &[f32] {
        &self.x[i * self.dim..(i + 1) * self.dim]
    }

    /// The context of row i.
    pub fn row_context(&self, i: usize) -> RowContext<'_> {
        RowContext { data: Some(self), row: i }
    }

    /// Rows per mode, length k.
    pub fn mode_counts(&self) -> Vec<usize> {
        let mut c = vec![0usize; self.k];
        for &l in &self.labels {
            if let Some(s) = c.get_mut(l as usize) {
                *s += 1;
            }
        }
        c
    }

    /// Indices of the rows labelled `mode`, in order.
    pub fn indices_of(&self, mode: u32) -> Vec<usize> {
        self.labels.iter().enumerate().filter(|(_, &l)| l == mode).map(|(i, _)| i).collect()
    }

    /// `x` rows of `mode`, concatenated (`[n_mode, D]`).
    pub fn rows_of(&self, mode: u32) -> Vec<f32> {
        self.indices_of(mode).into_iter().flat_map(|i| self.row(i).iter().copied()).collect()
    }

    /// The rows `idx` (in that order) of every per-row tensor.
    pub fn subset(&self, idx: &[usize]) -> Dataset {
        let take = |v: &[f32], per: usize| -> Vec<f32> {
            idx.iter().flat_map(|&i| v[i * per..(i + 1) * per].iter().copied()).collect()
        };
        Dataset {
            dim: self.dim,
            x: take(&self.x, self.dim),
            labels: idx.iter().map(|&i| self.labels[i]).collect(),
            k: self.k,
            ctx: self.ctx.as_ref().map(|(m, c, v)| (*m, *c, take(v, m * c))),
            ctx_mask: self.ctx_mask.as_ref().map(|mask| {
                let m = self.ctx.as_ref().map_or(0, |c| c.0);
                idx.iter().flat_map(|&i| mask[i * m..(i + 1) * m].iter().copied()).collect()
            }),
            cond: self.cond.as_ref().map(|(c, v)| (*c, take(v, *c))),
            label_names: self.label_names.clone(),
            extra: self
                .extra
                .iter()
                .map(|(name, (shape, v))| {
                    let per: usize = shape[1..].iter().product();
                    let mut s = shape.clone();
                    s[0] = idx.len();
                    (name.clone(), (s, take(v, per)))
                })
                .collect(),
            integer_extra: self.integer_extra.clone(),
        }
    }

    /// A seeded split into (train, held-out), stratified by mode: in every mode with at least
    /// two rows, `round(held_out * n_mode)` rows (at least 1, at most `n_mode - 1`) go to the
    /// held-out set. Both keep the original row order. Deterministic in `seed`.
    pub fn split(&self, held_out: f64, seed: u64) -> Result<(Dataset, Dataset)> {
        if !(held_out > 0.0 && held_out < 1.0) {
            return Err(Error::invalid(format!("held-out fraction must be inside (0, 1), got {held_out}")));
        }
        let mut rng = PhiloxStream::new(seed, TAG_SPLIT);
        let mut is_held = vec![false; self.len()];
        for mode in 0..self.k as u32 {
            let mut idx = self.indices_of(mode);
            let n = idx.len();
            if n < 2 {
                continue;
            }
            let h = ((held_out * n as f64).round() as usize).clamp(1, n - 1);
            // Partial Fisher–Yates: the first h entries are a uniform random h-subset.
            for i in 0..h {
                let j = i + ((rng.uniform() * (n - i) as f64) as usize).min(n - i - 1);
                idx.swap(i, j);
            }
            idx[..h].iter().for_each(|&i| is_held[i] = true);
        }
        let (held, train): (Vec<usize>, Vec<usize>) = (0..self.len()).partition(|&i| is_held[i]);
        Ok((self.subset(&train), self.subset(&held)))
    }

    /// Check the data set is usable: consistent lengths, finite values, labels in range,
    /// at least two modes and none empty. Each problem is an [`Error::Data`] naming it.
    pub fn validate(&self) -> Result<()> {
        let n = self.len();
        let bad = |m: String| Err(Error::data(m));
        if self.k < 2 {
            return bad(format!("need at least 2 modes, the data has k = {}", self.k));
        }
        if self.dim == 0 {
            return bad("x has dimension D = 0".into());
        }
        if self.x.len() != n * self.dim {
            return bad(format!(
                "x has {} values, expected {n} rows (one per label) x D = {}",
                self.x.len(),
                self.dim
            ));
        }
        if n == 0 {
            return bad("the data set is empty".into());
        }
        if let Some(i) = self.x.iter().position(|v| !v.is_finite()) {
            return bad(format!("x has {} at row {}, column {}", self.x[i], i / self.dim, i % self.dim));
        }
        if let Some(i) = self.labels.iter().position(|&l| l as usize >= self.k) {
            return bad(format!("label {} at row {i} is out of range 0..{}", self.labels[i], self.k));
        }
        if let Some((m, c, v)) = &self.ctx {
            if v.len() != n * m * c {
                return bad(format!("ctx has {} values, expected N x M x C = {n} x {m} x {c}", v.len()));
            }
            if let Some(i) = v.iter().position(|v| !v.is_finite()) {
                return bad(format!("ctx has {} at row {}", v[i], i / (m * c).max(1)));
            }
        }
        if let Some(mask) = &self.ctx_mask {
            let Some((m, _, _)) = &self.ctx else {
                return bad("ctx_mask is given without ctx".into());
            };
            if mask.len() != n * m {
                return bad(format!("ctx_mask has {} values, expected N x M = {n} x {m}", mask.len()));
            }
        }
        if let Some((c, v)) = &self.cond {
            if v.len() != n * c {
                return bad(format!("cond has {} values, expected N x C = {n} x {c}", v.len()));
            }
            if let Some(i) = v.iter().position(|v| !v.is_finite()) {
                return bad(format!("cond has {} at row {}", v[i], i / (*c).max(1)));
            }
        }
        for (name, (shape, v)) in &self.extra {
            if shape.first() != Some(&n) || shape.iter().product::<usize>() != v.len() {
                return bad(format!(
                    "tensor `{name}` has shape {shape:?} and {} values; expected [N = {n}, ...]",
                    v.len()
                ));
            }
        }
        if self.label_names.len() != self.k {
            return bad(format!("{} label names for k = {} modes", self.label_names.len(), self.k));
        }
        Ok(())
    }

    /// Every mode has at least one sample (what training needs; scene files need not).
    pub fn check_all_modes(&self) -> Result<()> {
        let counts = self.mode_counts();
        if let Some(l) = counts.iter().position(|&c| c == 0) {
            return Err(Error::data(format!(
                "mode {l} ({}) has no samples (k = {})",
                self.label_names[l], self.k
            )));
        }
        Ok(())
    }

    /// [`Dataset::validate_shape`] and every mode present (training data).
    pub fn validate_for(&self, dim: usize, k: usize) -> Result<()> {
        self.validate_shape(dim, k)?;
        self.check_all_modes()
    }

    /// [`Dataset::validate`], with D and k equal to what a task or model expects (modes may be
    /// absent: the unimodal objective ignores labels).
    pub fn validate_shape(&self, dim: usize, k: usize) -> Result<()> {
        if self.dim != dim {
            return Err(Error::data(format!("x has D = {} columns, expected D = {dim}", self.dim)));
        }
        if self.k != k {
            return Err(Error::data(format!("the data has k = {} modes, expected k = {k}", self.k)));
        }
        self.validate()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn toy(n_per: usize) -> Dataset {
        let mut x = Vec::new();
        let mut labels = Vec::new();
        for l in 0..3u32 {
            for i in 0..n_per {
                x.extend([l as f32, i as f32]);
                labels.push(l);
            }
        }
        Dataset::new(2, x, labels, 3)
    }

    #[test]
    fn split_is_stratified_and_seeded() {
        let d = toy(10);
        let (a, b) = d.split(0.3, 7).unwrap();
        assert_eq!((a.len(), b.len()), (21, 9));
        assert_eq!(b.mode_counts(), vec![3, 3, 3]);
        assert_eq!(d.split(0.3, 7).unwrap(), (a.clone(), b.clone()));
        assert_ne!(d.split(0.3, 8).unwrap().1, b);
        // Every row lands in exactly one part.
        let mut all: Vec<(u32, i32)> =
            a.x.chunks(2).chain(b.x.chunks(2)).map(|r| (r[0] as u32, r[1] as i32)).collect();
        all.sort();
        assert_eq!(all.len(), 30);
        all.dedup();
        assert_eq!(all.len(), 30);
    }

    #[test]
    fn row_context_slices_rows() {
        let mut d = toy(2);
        d.ctx = Some((2, 1, (0..12).map(|v| v as f32).collect()));
        d.ctx_mask = Some([true, false].repeat(6));
        d.cond = Some((1, (0..6).map(|v| v as f32 * 10.0).collect()));
        d.extra.insert("v0".into(), (vec![6, 2], (0..12).map(|v| -(v as f32)).collect()));
        d.validate().unwrap();
        let r = d.row_context(3);
        assert_eq!(r.ctx().unwrap(), &[6.0, 7.0]);
        assert_eq!(r.ctx_mask().unwrap(), &[true, false]);
        assert_eq!(r.cond().unwrap(), &[30.0]);
        assert_eq!(r.extra("v0").unwrap(), &[-6.0, -7.0]);
        let s = d.subset(&[3]);
        assert_eq!(s.row_context(0).extra("v0").unwrap(), &[-6.0, -7.0]);
        assert!(RowContext::none().ctx().is_none());
    }
}
