//! The teacher of a distillation round: its network, prediction type and prior, and its clean
//! predictions `xhat_0` of a batch, evaluated in jobs whose split never changes a bit.

use std::collections::BTreeMap;

use crate::data::Dataset;
use crate::error::Result;
use crate::model::ModelFile;
use crate::nn::{Denoiser, Extra, Workspace};
use crate::process::Prediction;
use crate::schedule::Schedule;

/// Rows per teacher evaluation job (the split never changes a row's bits).
const TEACHER_ROWS: usize = 64;

/// The teacher of a round: its network, how its output becomes `xhat_0`, and the prior
/// components rows are noised towards.
pub struct Teacher<'a> {
    /// The teacher's network.
    pub net: Denoiser<f32>,
    /// What its output means.
    pub prediction: Prediction,
    /// The spread an `edm` teacher is preconditioned for.
    pub sigma_data: f64,
    /// The diffusion schedule (the student's too).
    pub schedule: &'a Schedule,
    /// `mu_L` of each mode (normalised space; zero for unimodal and conditional models).
    pub means: Vec<Vec<f64>>,
    /// `sigma_L` of each mode.
    pub sigmas: Vec<f64>,
}

impl<'a> Teacher<'a> {
    /// The teacher a model file describes (its network, prediction type and prior).
    pub fn of(model: &ModelFile, schedule: &'a Schedule) -> Result<Self> {
        let p = &model.prior;
        Ok(Self {
            net: Denoiser::new(&model.meta.arch, &model.weights)?,
            prediction: model.meta.prediction,
            sigma_data: model.meta.sigma_data(),
            schedule,
            means: (0..p.k).map(|l| p.mean(l).iter().map(|&v| v as f64).collect()).collect(),
            sigmas: p.sigmas.iter().map(|&s| s as f64).collect(),
        })
    }
}

/// Per-row inputs of one batch besides `x_t` and t.
pub(super) struct BatchRows<'b> {
    pub(super) data: &'b Dataset,
    pub(super) rows_of: &'b [usize],
    /// The network's label per row (conditional models).
    pub(super) labels: Option<&'b [u32]>,
}

impl<'a> Teacher<'a> {
    /// `xhat_0` (normalised x-space, f64) of every row of `x` (f32 network inputs) at its step
    /// `ts[r]`, mode `modes[r]`. Rows are evaluated in jobs of equal steps; each row's output
    /// depends on its own inputs only, so the split (and the thread count) changes no bit.
    pub(super) fn x0(
        &self,
        x: &[f32],
        ts: &[usize],
        modes: &[usize],
        rows: &BatchRows<'_>,
        out: &mut [f64],
    ) -> Result<()> {
        use rayon::prelude::*;
        let d = self.net.dim();
        let data = rows.data;
        let mut by_t: BTreeMap<usize, Vec<usize>> = BTreeMap::new();
        for (r, &t) in ts.iter().enumerate() {
            by_t.entry(t).or_default().push(r);
        }
        let per_job = if data.ctx.is_some() { 1 } else { TEACHER_ROWS };
        let jobs: Vec<(usize, &[usize])> =
            by_t.iter().flat_map(|(&t, rs)| rs.chunks(per_job).map(move |c| (t, c))).collect();
        let cd = data.cond.as_ref().map_or(0, |c| c.0);
        let results: Vec<Result<Vec<f32>>> = jobs
            .par_iter()
            .map(|&(t, rs)| {
                let n = rs.len();
                let xs: Vec<f32> = rs.iter().flat_map(|&r| x[r * d..(r + 1) * d].iter().copied()).collect();
                let cond: Option<Vec<f32>> = data.cond.as_ref().map(|(_, cv)| {
                    rs.iter()
                        .flat_map(|&r| cv[rows.rows_of[r] * cd..(rows.rows_of[r] + 1) * cd].iter().copied())
                        .collect()
                });
                let labels: Option<Vec<u32>> = rows.labels.map(|l| rs.iter().map(|&r| l[r]).collect());
                let scene = match (&data.ctx, &data.ctx_mask) {
                    (Some((m, c, cv)), Some(mv)) => {
                        let i = rows.rows_of[rs[0]];
                        Some(self.net.encode_context(
                            &cv[i * m * c..(i + 1) * m * c],
                            &mv[i * m..(i + 1) * m],
                            *m,
                        )?)
                    }
                    _ => None,
                };
                let extra = Extra { cond: cond.as_deref(), labels: labels.as_deref(), ctx: scene.as_ref() };
                self.net.check(n, &extra)?;
                let table = self.net.step_table(t);
                let mut ws = Workspace::new();
                let mut f = vec![0f32; n * d];
                self.net.forward(&xs, n, &table, &extra, &mut ws, &mut f);
                Ok(f)
            })
            .collect();
        for ((t, rs), f) in jobs.iter().zip(results) {
            let f = f?;
            let conv = self.prediction.to_x0(self.schedule, *t, self.sigma_data);
            for (j, &r) in rs.iter().enumerate() {
                let o = &mut out[r * d..(r + 1) * d];
                for (oi, &v) in o.iter_mut().zip(&f[j * d..(j + 1) * d]) {
                    *oi = v as f64;
                }
                if let Some(c) = conv {
                    let x_t: Vec<f64> = x[r * d..(r + 1) * d].iter().map(|&v| v as f64).collect();
                    c.apply(&x_t, &self.means[modes[r]], self.sigmas[modes[r]], o);
                }
            }
        }
        Ok(())
    }
}
