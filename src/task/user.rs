//! Your own labelled data as an evaluation task (`dmc eval --data FILE`): the file's rows are the
//! held-out data, so a model trained on other rows is scored the way the built-in tasks are,
//! with the data's own `data` row as the target (docs/guide.md, "Evaluate").
//!
//! - The file's rows are split by index parity: the even rows are the held-out data the samples
//!   are compared with, the odd rows the second draw scored as if they were samples (the `data`
//!   row, the ceiling at the model's sample size). The split is fixed, so every evaluation of the
//!   same file compares against the same rows.
//! - Fidelity (precision, recall; covariance ratios when D = 2) is measured on the data
//!   standardised per dimension by the even rows' spread, so that no coordinate dominates by its
//!   units; energy distances are on the raw values.
//! - There is no labeller to call: a sample's label is the label of its nearest even row in the
//!   same standardised space (1-nearest-neighbour), so accuracy says whether a sample lies among
//!   its requested mode's data rather than another's. A data set whose modes overlap caps it.
//! - There is no differentiable classifier either, so classifier guidance (`--method cg`) needs a
//!   built-in task.
//! - With context (`ctx`, `cond`), each held-out row is a scene and is asked for its own mode.

use std::path::Path;

use crate::data::{Dataset, RowContext};
use crate::error::{Error, Result};
use crate::task::{Metrics, Samples, Task};

/// The name user data goes by in reports.
pub const NAME: &str = "data";

/// A data file's rows as the held-out data of an evaluation.
pub struct UserData {
    /// The even rows: what samples are compared with.
    held_out: Dataset,
    /// The odd rows: the `data` row's draw.
    reference: Dataset,
    /// The seed [`Task::generate`] answers with the reference rows.
    reference_seed: u64,
    /// Per-dimension mean and 1 / spread of the held-out rows.
    centre: Vec<f32>,
    inv_scale: Vec<f32>,
    /// The held-out rows standardised, `[N, D]` (the 1-NN labeller's index).
    points: Vec<f32>,
}

impl UserData {
    /// `data` (validated) split into held-out and reference rows; `generate(_, reference_seed)`
    /// returns the reference rows, any other seed the held-out ones.
    pub fn new(data: Dataset, reference_seed: u64) -> Result<Self> {
        data.validate()?;
        if data.len() < 4 {
            return Err(Error::data(format!(
                "--data: {} rows; an evaluation needs at least 4 (half compared with, half as the data row)",
                data.len()
            )));
        }
        let even: Vec<usize> = (0..data.len()).step_by(2).collect();
        let odd: Vec<usize> = (1..data.len()).step_by(2).collect();
        let (held_out, reference) = (data.subset(&even), data.subset(&odd));
        let d = data.dim;
        let n = held_out.len() as f64;
        let mut centre = vec![0f32; d];
        let mut inv_scale = vec![1f32; d];
        for j in 0..d {
            let mean = held_out.x.chunks_exact(d).map(|r| r[j] as f64).sum::<f64>() / n;
            let var = held_out.x.chunks_exact(d).map(|r| (r[j] as f64 - mean).powi(2)).sum::<f64>() / n;
            centre[j] = mean as f32;
            // a constant coordinate carries no information; leave it unscaled
            inv_scale[j] = if var > 0.0 { (1.0 / var.sqrt()) as f32 } else { 1.0 };
        }
        let mut u = Self { held_out, reference, reference_seed, centre, inv_scale, points: Vec::new() };
        u.points = u.held_out.x.chunks_exact(d).flat_map(|r| u.standardise(r)).collect();
        Ok(u)
    }

    fn standardise(&self, x: &[f32]) -> Vec<f32> {
        x.iter().zip(&self.centre).zip(&self.inv_scale).map(|((&v, &c), &s)| (v - c) * s).collect()
    }
}

impl Task for UserData {
    fn name(&self) -> &'static str {
        NAME
    }
    fn dim(&self) -> usize {
        self.held_out.dim
    }
    fn modes(&self) -> usize {
        self.held_out.k
    }
    fn label_names(&self) -> Vec<String> {
        self.held_out.label_names.clone()
    }
    fn context_shape(&self) -> Option<(usize, usize)> {
        self.held_out.ctx.as_ref().map(|(m, c, _)| (*m, *c))
    }
    fn cond_dim(&self) -> Option<usize> {
        self.held_out.cond.as_ref().map(|(c, _)| *c)
    }
    /// A held-out row is asked for its own mode.
    fn scene_modes(&self, held_out: &Dataset, row: usize) -> Vec<u32> {
        vec![held_out.labels[row]]
    }
    /// The held-out rows (the reference rows for the reference seed), at most `n` of them.
    fn generate(&self, n: usize, seed: u64) -> Result<Dataset> {
        let rows = if seed == self.reference_seed { &self.reference } else { &self.held_out };
        let take: Vec<usize> = (0..rows.len().min(n)).collect();
        Ok(rows.subset(&take))
    }
    /// The label of the nearest held-out row in the standardised space.
    fn label(&self, x: &[f32], _: RowContext<'_>) -> u32 {
        let (d, p) = (self.dim(), self.standardise(x));
        let nearest = self
            .points
            .chunks_exact(d)
            .map(|r| r.iter().zip(&p).map(|(a, b)| (a - b) * (a - b)).sum::<f32>())
            .enumerate()
            .min_by(|a, b| a.1.total_cmp(&b.1))
            .map_or(0, |(i, _)| i);
        self.held_out.labels[nearest]
    }
    /// User data has no differentiable classifier: nothing guides (the CLI refuses `cg` first).
    fn soft_log_posterior(&self, x: &[f64], _: u32, _: RowContext<'_>) -> (f64, Vec<f64>) {
        (0.0, vec![0.0; x.len()])
    }
    fn score(&self, samples: &Samples<'_>, scenes: &Dataset) -> Result<Metrics> {
        samples.check(self.dim(), self.modes(), scenes.len())?;
        let labels = self.label_all(samples, scenes);
        Metrics::classify(NAME, &self.label_names(), samples.requested, &labels, None)
    }
    fn fidelity_points(&self, x: &[f32], _: RowContext<'_>) -> Vec<f32> {
        self.standardise(x)
    }
    fn has_covariance_ratios(&self) -> bool {
        self.dim() == 2
    }
    fn plot(&self, _: &Path, _: &Dataset, _: &Samples<'_>) -> Result<()> {
        Err(Error::invalid(
            "--plot draws a built-in task's world; with --data, plot the output file yourself",
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn two_blobs() -> Dataset {
        // mode 0 near (0, 0), mode 1 near (10, 100): different units per coordinate
        let mut x = Vec::new();
        let mut labels = Vec::new();
        for i in 0..40 {
            let e = (i as f32 * 0.37).sin();
            let l = (i % 2) as u32 ^ ((i / 2) % 2) as u32;
            let (cx, cy) = if l == 0 { (0.0, 0.0) } else { (10.0, 100.0) };
            x.extend([cx + e, cy + 10.0 * e]);
            labels.push(l);
        }
        Dataset::new(2, x, labels, 2)
    }

    #[test]
    fn even_rows_are_compared_with_and_odd_rows_are_the_data_row() {
        let d = two_blobs();
        let u = UserData::new(d.clone(), 7).unwrap();
        let h = u.generate(1000, 1).unwrap();
        let r = u.generate(1000, 7).unwrap();
        assert_eq!(h.x, d.subset(&(0..40).step_by(2).collect::<Vec<_>>()).x);
        assert_eq!(r.x, d.subset(&(1..40).step_by(2).collect::<Vec<_>>()).x);
        assert_eq!(u.generate(3, 1).unwrap().len(), 3);
    }

    #[test]
    fn the_nearest_row_labels_in_standardised_units() {
        let u = UserData::new(two_blobs(), 7).unwrap();
        assert_eq!(u.label(&[0.5, 3.0], RowContext::none()), 0);
        assert_eq!(u.label(&[9.0, 90.0], RowContext::none()), 1);
        // raw distance picks mode 0 (41 against 60, y's units dominate); standardised, mode 1
        assert_eq!(u.label(&[9.5, 40.0], RowContext::none()), 1);
        let s = Samples::new(&[0.0, 0.0, 10.0, 100.0, 0.0, 1.0], &[0, 1, 1]);
        let m = u.score(&s, &u.held_out).unwrap();
        assert_eq!(m.per_mode[0].accuracy, Some(1.0));
        assert_eq!(m.per_mode[1].accuracy, Some(0.5));
    }

    #[test]
    fn too_few_rows_are_refused() {
        let e = UserData::new(Dataset::new(1, vec![0.0, 1.0, 2.0], vec![0, 1, 0], 2), 7).err().unwrap();
        assert!(e.to_string().contains("at least 4"), "{e}");
    }
}
