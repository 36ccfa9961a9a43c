//! Classifier guidance (docs/method.md, "Methods and guidance", `cg`): the differentiable classifier a guided
//! run follows and the per-request settings the engines read.
//!
//! At every guided reverse move from step t (inside the step window, with a variance: a noise-free
//! move would add exactly zero and runs plain), with `xhat_0 = f(x_t)` the denoiser's clean
//! prediction, the reverse mean is shifted by `eta Var_t grad_{x_t} log p(L | xhat_0)`, where
//! `Var_t = (noise_t sigma_L)^2` is the move's own variance and the gradient flows through the
//! whole denoiser by a vector-Jacobian product. With `iters = N > 1` the shift is refined N times,
//! each gradient taken at the shifted point `x_t + delta` (N forward and N backward passes per
//! move); the mean itself always uses `f(x_t)`.
//!
//! Samplers other than DDPM (DDIM, DPM-Solver++) correct the clean prediction instead
//! (docs/method.md, "Methods and guidance"; Dhariwal & Nichol's DDIM form): `xhat_0 += eta sigma_L^2 (s_t^2 /
//! a_t) grad_{x_t} log p(L | xhat_0)` at every move inside the window (one iteration), the same gradient.

use crate::data::{Dataset, RowContext};
use crate::model::Normalizer;
use crate::nn::Scalar;
use crate::process::StepCoeffs;
use crate::task::Task;

/// A differentiable classifier of clean samples: `log p(target | x)` and its gradient with respect
/// to `x`, one sample in data units. Implement it to guide with your own classifier.
pub trait Classifier: Send + Sync {
    /// `(log p(target | x), d log p / d x)` for one sample `x [D]` (data units) of scene `scene`
    /// (the request's scene index, `None` without scenes).
    fn log_prob_grad(&self, x: &[f64], target: u32, scene: Option<usize>) -> (f64, Vec<f64>);
}

/// A built-in task's differentiable surrogate (`Task::soft_log_posterior`) as a [`Classifier`].
/// `scenes` holds the request's scenes as data set rows (scene s of the request is row
/// `first_scene + s`) when the surrogate reads per-scene values.
#[derive(Clone, Copy)]
pub struct TaskSurrogate<'a> {
    /// The task whose surrogate guides.
    pub task: &'a dyn Task,
    /// The request's scenes as data set rows (`None`: a task without scenes).
    pub scenes: Option<&'a Dataset>,
    /// The row of scene 0 of the request in `scenes`.
    pub first_scene: usize,
}

impl<'a> TaskSurrogate<'a> {
    /// The surrogate of `task` without per-scene data.
    pub fn new(task: &'a dyn Task) -> Self {
        Self { task, scenes: None, first_scene: 0 }
    }
}

impl Classifier for TaskSurrogate<'_> {
    fn log_prob_grad(&self, x: &[f64], target: u32, scene: Option<usize>) -> (f64, Vec<f64>) {
        let ctx = match (self.scenes, scene) {
            (Some(d), Some(s)) if self.first_scene + s < d.len() => d.row_context(self.first_scene + s),
            _ => RowContext::none(),
        };
        self.task.soft_log_posterior(x, target, ctx)
    }
}

/// What a guided run shares across chunks (docs/method.md, "Methods and guidance", `cg`). The target label of
/// a row is its chunk mode.
#[derive(Clone, Copy)]
pub struct Guidance<'a> {
    /// The scale eta.
    pub scale: f64,
    /// Guide the moves from steps t with `lo <= t <= hi` only (diffusion steps, 1..=T).
    pub window: (usize, usize),
    /// Inner iterations N >= 1 per guided move.
    pub iters: usize,
    /// The classifier whose log-likelihood of the target label is followed.
    pub classifier: &'a dyn Classifier,
    /// Maps the engine's normalised space to the classifier's data units.
    pub normalizer: &'a Normalizer,
    /// Trajectories per scene: the scene of a chunk is `first_index / per_scene`.
    pub per_scene: u64,
    /// Whether the request has scenes.
    pub has_scenes: bool,
    /// Samplers other than DDPM: per move of the plan, `s_t^2 / a_t` of the step the network is
    /// evaluated at, and the guidance corrects `xhat_0` (docs/method.md, "Methods and guidance"); `None`:
    /// DDPM's mean shift.
    pub correct_x0: Option<&'a [f64]>,
}

impl std::fmt::Debug for Guidance<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Guidance")
            .field("scale", &self.scale)
            .field("window", &self.window)
            .field("iters", &self.iters)
            .finish_non_exhaustive()
    }
}

impl Guidance<'_> {
    /// True when move `c` is guided: it starts inside the window and, under DDPM's mean shift,
    /// has a variance to scale the gradient by (a noise-free move, DDPM's last one, would add
    /// exactly zero, so it runs as a plain move and costs no backward pass). Under the
    /// clean-prediction correction every move inside the window is guided.
    pub fn guides(&self, c: &StepCoeffs) -> bool {
        self.window.0 <= c.t && c.t <= self.window.1 && (self.correct_x0.is_some() || c.noise > 0.0)
    }

    /// Gradient evaluations per guided move: `iters` for DDPM's mean shift, one for the
    /// clean-prediction correction (docs/method.md, "Methods and guidance").
    pub fn iters_per_move(&self) -> usize {
        if self.correct_x0.is_some() {
            1
        } else {
            self.iters
        }
    }

    /// The scene index of a chunk starting at global index `first_index`.
    pub fn scene_of(&self, first_index: u64) -> Option<usize> {
        self.has_scenes.then(|| (first_index / self.per_scene.max(1)) as usize)
    }

    /// The cotangent `d log p(target | xhat_0) / d xhat_0` in normalised space for one row
    /// (`xhat0` normalised), written to `g`; returns the log-probability. Non-finite gradient
    /// entries become 0 (a saturated surrogate never poisons a trajectory).
    pub fn cotangent<F: Scalar>(&self, xhat0: &[F], target: u32, scene: Option<usize>, g: &mut [F]) -> f64 {
        surrogate_cotangent(self.classifier, self.normalizer, xhat0, target, scene, g)
    }
}

/// [`Guidance::cotangent`] without a request: `d log p(target | denorm(xhat0)) / d xhat0`.
pub fn surrogate_cotangent<F: Scalar>(
    classifier: &dyn Classifier,
    normalizer: &Normalizer,
    xhat0: &[F],
    target: u32,
    scene: Option<usize>,
    g: &mut [F],
) -> f64 {
    let mut x: Vec<f64> = xhat0.iter().map(|&v| v.to_f64()).collect();
    normalizer.denormalize_row_f64(&mut x);
    let (lp, grad) = classifier.log_prob_grad(&x, target, scene);
    for j in 0..g.len() {
        let v = grad[j] * normalizer.scale[j] as f64;
        g[j] = if v.is_finite() && v.abs() >= NEGLIGIBLE_COTANGENT { F::from_f64(v) } else { F::zero() };
    }
    lp
}

/// Cotangent entries below this magnitude are flushed to zero. A confident classifier's gradient
/// underflows towards f32's subnormal range (`p(L | x) = 1 - 1e-40` has a gradient ~1e-40), and
/// subnormal arithmetic through the whole backward pass is one to two orders of magnitude slower
/// on x86 CPUs; a shift of `eta Var 1e-30` cannot move an f32 sample anyway.
pub const NEGLIGIBLE_COTANGENT: f64 = 1e-30;
