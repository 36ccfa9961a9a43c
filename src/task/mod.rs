//! Built-in tasks (docs/tasks.md): each generates a labelled data set deterministically
//! from a seed and provides the labeller g(x), a differentiable surrogate of it for
//! classifier guidance, metrics and a plot.
//!
//! Tasks with scenes (drive, maze) need more than a sample to label it: the scene's tokens,
//! condition or task tensors. They reach the labeller as a [`RowContext`] of the data set row
//! the sample was generated for ([`Samples::scenes`]).

pub mod drive;
pub mod fidelity;
pub mod maze;
pub mod metrics;
pub mod plot;
pub mod toy2d;
pub mod user;

use std::path::Path;

use rayon::prelude::*;

use crate::data::{Dataset, RowContext};
use crate::error::{Error, Result};

pub use drive::Drive;
pub use fidelity::{precision_recall, PrecisionRecall, PR_K};
pub use metrics::{energy_distance, energy_distance_bounded, Metrics, ModeMetrics};
pub use toy2d::Toy2d;

/// Refuse `n` generated rows of `task` whose arrays (x, labels, context, condition, counted
/// twice: the generator's and the caller's copy) exceed the memory budget (docs/reliability.md, "One memory
/// budget, free space, threads, file reads (`src/limits.rs`)").
pub fn check_data_size(task: &dyn Task, n: usize, flag: &str) -> Result<()> {
    let (m, c) = task.context_shape().unwrap_or((0, 0));
    let per_row =
        task.dim() as u128 + 1 + m as u128 * c as u128 + m as u128 + task.cond_dim().unwrap_or(0) as u128;
    let what = format!("{flag} {n}: {n} rows of task {}", task.name());
    crate::limits::check_memory(&what, (n as u128).checked_mul(per_row * 8))
}

/// Names accepted by [`task_by_name`].
pub const TASK_NAMES: &[&str] = &[
    "toy2d",
    "drive",
    "drive-xy",
    "drive-smooth",
    "drive-states",
    "drive-routes",
    "drive-xy-routes",
    "drive-smooth-routes",
    "drive-states-routes",
    "drive-yield",
    "drive-xy-yield",
    "drive-smooth-yield",
    "drive-states-yield",
    "drive-routes-yield",
    "drive-xy-routes-yield",
    "drive-smooth-routes-yield",
    "drive-states-routes-yield",
    "maze",
];

/// Generated samples to evaluate or plot, in data units.
#[derive(Clone, Copy, Debug)]
pub struct Samples<'a> {
    /// `[N, D]`, row-major.
    pub x: &'a [f32],
    /// The mode each sample was requested as, `[N]`.
    pub requested: &'a [u32],
    /// For tasks with scenes: the row of the scene data set each sample belongs to, `[N]`.
    pub scenes: Option<&'a [usize]>,
}

impl<'a> Samples<'a> {
    /// Samples without scenes.
    pub fn new(x: &'a [f32], requested: &'a [u32]) -> Self {
        Self { x, requested, scenes: None }
    }

    /// Number of samples N.
    pub fn len(&self) -> usize {
        self.requested.len()
    }

    /// True when there are none.
    pub fn is_empty(&self) -> bool {
        self.requested.is_empty()
    }

    /// The context of sample i: its scene's row of `scenes_data`, or none.
    pub fn context<'d>(&self, i: usize, scenes_data: &'d Dataset) -> RowContext<'d> {
        match self.scenes {
            Some(s) => scenes_data.row_context(s[i]),
            None => RowContext::none(),
        }
    }

    /// Check the shapes against a task: `x` is `N x dim`, modes `< k`, scene rows `< rows`.
    pub fn check(&self, dim: usize, k: usize, rows: usize) -> Result<()> {
        let n = self.len();
        if self.x.len() != n * dim {
            return Err(Error::invalid(format!(
                "samples have {} values, expected {n} requested modes x D = {dim}",
                self.x.len()
            )));
        }
        if let Some(i) = self.requested.iter().position(|&m| m as usize >= k) {
            return Err(Error::invalid(format!("sample {i} requests mode {} of k = {k}", self.requested[i])));
        }
        if let Some(s) = self.scenes {
            if s.len() != n {
                return Err(Error::invalid(format!("{} scene indices for {n} samples", s.len())));
            }
            if let Some(i) = s.iter().position(|&r| r >= rows) {
                return Err(Error::invalid(format!("sample {i} names scene {} of {rows}", s[i])));
            }
        }
        Ok(())
    }
}

/// A built-in task (docs/tasks.md).
pub trait Task: Send + Sync {
    /// The name used on the command line (`toy2d`, `drive`, `maze`).
    fn name(&self) -> &'static str;

    /// Sample dimension D.
    fn dim(&self) -> usize;

    /// Number of modes k.
    fn modes(&self) -> usize;

    /// One name per mode, in mode order.
    fn label_names(&self) -> Vec<String>;

    /// Context tokens `(M, C)` per sample, for tasks with scenes.
    fn context_shape(&self) -> Option<(usize, usize)> {
        None
    }

    /// Width of the global condition per sample, for tasks that have one.
    fn cond_dim(&self) -> Option<usize> {
        None
    }

    /// The modes worth requesting for held-out scene `row` in an evaluation (default: all); a task
    /// whose conditioning fixes the mode (maze: the start and goal belong to one maze) narrows it.
    fn scene_modes(&self, held_out: &Dataset, row: usize) -> Vec<u32> {
        let _ = (held_out, row);
        (0..self.modes() as u32).collect()
    }

    /// `n` labelled rows, a pure function of `(n, seed)`; labels are `label(x)`.
    fn generate(&self, n: usize, seed: u64) -> Result<Dataset>;

    /// Whether the task has a controllability set ([`Task::controllability_set`]).
    fn has_controllability_set(&self) -> bool {
        false
    }

    /// The controllability set of `held_out` (the paper's Table II): scenes whose reference
    /// future is one mode while others are feasible, each with those off-reference modes, as
    /// (row, modes). Empty for tasks without one.
    fn controllability_set(&self, held_out: &Dataset) -> Result<Vec<(usize, Vec<u32>)>> {
        let _ = held_out;
        Ok(Vec::new())
    }

    /// Inpainting for tasks with a global condition (`dmc sample --inpaint`): pairs `(j, c)` that
    /// pin sample coordinate `x[j]` to condition column `cond[c]` throughout the reverse chain
    /// (maze: the first and last positions to the start and goal).
    fn inpaint_pairs(&self) -> Option<Vec<(usize, usize)>> {
        None
    }

    /// The deterministic labeller g(x) on one sample in data units.
    fn label(&self, x: &[f32], ctx: RowContext<'_>) -> u32;

    /// The differentiable surrogate of g for classifier guidance: `log p(target | x)` and its
    /// gradient with respect to x (data units).
    fn soft_log_posterior(&self, x: &[f64], target: u32, ctx: RowContext<'_>) -> (f64, Vec<f64>);

    /// A loss on what sample `x` does in the task's world, against the data row `x_ref` (both in
    /// data units, `ctx` the row's context), for `dmc train --state-loss`: its value, with its
    /// gradient with respect to `x` written into `grad`. `None` (the default): the task has
    /// none. drive: the mean squared distance of the rolled-out paths (m^2).
    fn state_loss(&self, x: &[f64], x_ref: &[f64], ctx: RowContext<'_>, grad: &mut [f64]) -> Option<f64> {
        let _ = (x, x_ref, ctx, grad);
        None
    }

    /// The task's own metrics of `samples` whose scenes (when `samples.scenes` is set) are rows
    /// of `scenes`: classification, spurious rate and the task-specific rates, nothing compared
    /// with held-out data ([`compare`] adds that).
    fn score(&self, samples: &Samples<'_>, scenes: &Dataset) -> Result<Metrics>;

    /// Whether evaluations report the energy distance on the raw samples (default yes).
    fn has_energy(&self) -> bool {
        true
    }

    /// Values per row of the space fidelity is measured in (docs/tasks.md, "Fidelity: precision and recall";
    /// default D).
    fn fidelity_dim(&self) -> usize {
        self.dim()
    }

    /// One sample in the space fidelity is measured in, `fidelity_dim()` values (default: the
    /// sample itself; drive: the rolled-out path positions; maze: the plan positions).
    fn fidelity_points(&self, x: &[f32], ctx: RowContext<'_>) -> Vec<f32> {
        let _ = ctx;
        x.to_vec()
    }

    /// Whether evaluations report the covariance eigenvalue ratios (2-D fidelity spaces; toy2d).
    fn has_covariance_ratios(&self) -> bool {
        false
    }

    /// The task's metrics of `samples` against `held_out` (which also holds the scenes when
    /// `samples.scenes` is set): [`Task::score`], then [`compare`] with `held_out`. For an
    /// uncontrolled baseline pass the labeller's own labels as `requested`.
    fn evaluate(&self, samples: &Samples<'_>, held_out: &Dataset) -> Result<Metrics> {
        let m = self.score(samples, held_out)?;
        Ok(compare(self, m, samples, held_out, held_out, None))
    }

    /// A PNG figure of `data` and `samples` at `path`.
    fn plot(&self, path: &Path, data: &Dataset, samples: &Samples<'_>) -> Result<()>;

    /// The labeller on every sample.
    fn label_all(&self, samples: &Samples<'_>, scenes_data: &Dataset) -> Vec<u32> {
        let d = self.dim();
        samples
            .x
            .chunks_exact(d)
            .enumerate()
            .map(|(i, x)| self.label(x, samples.context(i, scenes_data)))
            .collect()
    }
}

/// Every sample of `samples` in `task`'s fidelity space, `[N, fidelity_dim]`, each with its
/// scene's context from `scenes`.
pub fn fidelity_points_of<T: Task + ?Sized>(task: &T, samples: &Samples<'_>, scenes: &Dataset) -> Vec<f32> {
    let d = task.dim();
    let rows: Vec<Vec<f32>> = samples
        .x
        .par_chunks_exact(d)
        .enumerate()
        .map(|(i, x)| task.fidelity_points(x, samples.context(i, scenes)))
        .collect();
    rows.concat()
}

/// Fill in what compares `samples` (scenes from `scenes`) with the held-out rows of
/// `reference`, per requested mode against the rows labelled that mode: the energy distance on
/// raw samples (tasks that report it), precision and recall in the fidelity space
/// ([`Metrics::with_fidelity`]) and the covariance ratios (toy2d). With `max_rows`, only the
/// first `max_rows[L]` samples requested as L enter these (a data reference sized like a model's
/// evaluation, so both face the same sample-size bias); the task's own rates in `m` are untouched.
pub fn compare<T: Task + ?Sized>(
    task: &T,
    m: Metrics,
    samples: &Samples<'_>,
    scenes: &Dataset,
    reference: &Dataset,
    max_rows: Option<&[usize]>,
) -> Metrics {
    let d = task.dim();
    let kept: Option<Vec<usize>> = max_rows.map(|cap| {
        let mut seen = vec![0usize; task.modes()];
        (0..samples.len())
            .filter(|&i| {
                let l = samples.requested[i] as usize;
                seen[l] += 1;
                seen[l] <= cap.get(l).copied().unwrap_or(0)
            })
            .collect()
    });
    let (x, requested, rows): (Vec<f32>, Vec<u32>, Option<Vec<usize>>) = match &kept {
        Some(k) => (
            k.iter().flat_map(|&i| samples.x[i * d..(i + 1) * d].iter().copied()).collect(),
            k.iter().map(|&i| samples.requested[i]).collect(),
            samples.scenes.map(|s| k.iter().map(|&i| s[i]).collect()),
        ),
        None => (Vec::new(), Vec::new(), None),
    };
    let samples = match &kept {
        Some(_) => Samples { x: &x, requested: &requested, scenes: rows.as_deref() },
        None => *samples,
    };
    let mut m = m;
    if task.has_energy() {
        m = m.with_energy(samples.x, samples.requested, &reference.x, &reference.labels, d);
    }
    let fd = task.fidelity_dim();
    let points = fidelity_points_of(task, &samples, scenes);
    let all: Vec<usize> = (0..reference.len()).collect();
    let data = fidelity_points_of(
        task,
        &Samples { x: &reference.x, requested: &reference.labels, scenes: Some(&all) },
        reference,
    );
    m = m.with_fidelity(&points, samples.requested, &data, &reference.labels, fd);
    if task.has_covariance_ratios() && fd == 2 {
        m = m.with_covariance_2d(&points, samples.requested, &data, &reference.labels);
    }
    m
}

/// The built-in task called `name`; an unknown name is a usage error listing the known ones.
pub fn task_by_name(name: &str) -> Result<Box<dyn Task>> {
    task_with(name, None)
}

/// [`task_by_name`] with the maze plan horizon H (`--horizon`, default
/// [`maze::DEFAULT_HORIZON`]); a horizon for another task is a usage error.
pub fn task_with(name: &str, horizon: Option<usize>) -> Result<Box<dyn Task>> {
    match (name, horizon) {
        ("maze", Some(h)) => {
            if !(2..=4096).contains(&h) {
                return Err(Error::invalid(format!(
                    "--horizon {h}: the maze plan needs 2 <= H <= 4096 steps"
                )));
            }
            return Ok(Box::new(maze::Maze::new(h)));
        }
        (_, Some(_)) if TASK_NAMES.contains(&name) => {
            return Err(Error::invalid(format!("--horizon applies to the maze task only, not {name}")))
        }
        _ => {}
    }
    match name {
        "toy2d" => Ok(Box::new(Toy2d::new())),
        "maze" => Ok(Box::new(maze::Maze::new(maze::DEFAULT_HORIZON))),
        // Every representation of drive, with and without routes and yielding ego, by the name it gives
        // itself.
        _ => [Drive::new(), Drive::positions(), Drive::smooth(), Drive::states()]
            .into_iter()
            .flat_map(|d| [d, d.with_routes()])
            .flat_map(|d| [d, d.yielding()])
            .find(|d| d.name() == name)
            .map(|d| Box::new(d) as Box<dyn Task>)
            .ok_or_else(|| {
                Error::invalid(format!("unknown task `{name}`; known tasks: {}", TASK_NAMES.join(", ")))
            }),
    }
}
