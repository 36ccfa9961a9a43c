//! Sampling requests (docs/method.md, "Sampling") and the [`Sampler`] that runs them on a [`Backend`] chunk
//! by chunk, streaming results to a sink so memory stays flat in N.
//!
//! The global trajectory index n enumerates (scene, mode, sample) in that order (for drawn
//! mixtures each n draws its own mode); `--shard I/N` takes a contiguous slice of it. A
//! trajectory's output depends only on (model, request, seed, n) (docs/method.md, "Determinism").

pub mod chain;
pub mod cpu;
mod layout;
mod scenes_io;

use std::time::Instant;

use serde::Serialize;

use crate::backend::{Backend, Chunk, Counters, Inpaint, Job, PriorTable, SceneRef};
use crate::error::{Error, Result};
use crate::guidance::{Classifier, Guidance};
use crate::model::{ModelFile, Normalizer};
use crate::prior::Prior;
use crate::process::{reverse_plan, Prediction, SamplerKind, StepCoeffs};
use crate::schedule::{Schedule, Spacing};

pub use cpu::{CpuBackend, CpuNet, BLOCK_ROWS};
pub use layout::{layout, RequestLayout};
pub use scenes_io::{load_scenes, parse_scenes, scenes_from_arrays};

/// How trajectories are steered to modes (docs/method.md, "Methods and guidance").
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, serde::Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Method {
    /// Modal coupling: start from component L of the mixture prior (this paper).
    Coupled,
    /// Plain DDPM from N(0, I): no control (baseline); a conditional model gets the null label.
    Unimodal,
    /// A conditional model given the requested mode as its label, from N(0, I), one pass.
    Conditional,
    /// Classifier-free guidance on a conditional model with scale `--guidance-scale`.
    Cfg,
    /// Classifier guidance: plain DDPM from N(0, I) steered by the task's differentiable
    /// classifier with scale `--guidance-scale` (eta).
    Cg,
}

/// Which modes a request generates, per scene.
#[derive(Clone, Debug, PartialEq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Modes {
    /// `counts[L]` trajectories of mode L, in mode order (`--mode I -n N`, `--per-mode`).
    Counts(Vec<usize>),
    /// `n` trajectories from the mixture `weights` (default: the model's stored weights);
    /// `stratified` gives exact quotas in mode order, else every trajectory draws its mode.
    Mixture {
        /// Number of trajectories.
        n: usize,
        /// Mixture weights (`None`: the model's).
        weights: Option<Vec<f64>>,
        /// Exact quotas instead of a draw per trajectory.
        stratified: bool,
    },
}

/// Context (and global condition) for each scene; a request is repeated for every scene.
#[derive(Clone, Debug, PartialEq)]
pub struct Scenes {
    /// Number of scenes S.
    pub count: usize,
    /// Context tokens per scene M (0 when the model has no context).
    pub tokens: usize,
    /// Features per token C.
    pub features: usize,
    /// `ctx [S, M, C]`.
    pub ctx: Vec<f32>,
    /// `ctx_mask [S, M]`, true = real token.
    pub mask: Vec<bool>,
    /// Global condition per scene `[S, Cg]`, for models with `cond_dim`.
    pub cond: Option<Vec<f32>>,
}

/// A sampling request (docs/method.md, "Sampling").
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Request {
    /// How modes are controlled.
    pub method: Method,
    /// The update rule of each move.
    pub sampler: SamplerKind,
    /// Sampling steps S (`None`: all T).
    pub steps: Option<usize>,
    /// How the steps are placed in 1..=T.
    pub spacing: Spacing,
    /// DDIM's eta (0: deterministic).
    pub eta_ddim: f64,
    /// Seed of every random draw (the Philox key).
    pub seed: u64,
    /// Which modes, and how many of each.
    pub modes: Modes,
    /// Clamp of `xhat_0` in normalised space.
    pub clip_x0: Option<f32>,
    /// `(I, N)`: this run produces shard I of N of the global index space.
    pub shard: Option<(usize, usize)>,
    /// Largest number of trajectories per backend call.
    pub batch_size: usize,
    /// Guidance scale: lambda for `cfg`, eta for `cg`.
    pub guidance_scale: f64,
    /// `cg`: guide only the moves from steps t in `[A, B]` (`None`: every move).
    pub guidance_window: Option<(usize, usize)>,
    /// `cg`: gradient iterations per guided move (>= 1).
    pub guidance_iters: usize,
    /// Inpainting pairs `(j, c)`: pin `x[j]` to the scene's `cond[c]` (a task's
    /// `inpaint_pairs`, e.g. maze's start and goal).
    pub inpaint: Option<Vec<(usize, usize)>>,
    /// Context per scene (`None`: one scene without context).
    #[serde(skip)]
    pub scenes: Option<Scenes>,
}

impl Request {
    /// A request with the CLI's defaults for `modes`: DDPM over all steps, trailing spacing, seed 0.
    pub fn new(modes: Modes) -> Self {
        Self {
            method: Method::Coupled,
            sampler: SamplerKind::Ddpm,
            steps: None,
            spacing: Spacing::Trailing,
            eta_ddim: 0.0,
            seed: 0,
            modes,
            clip_x0: None,
            shard: None,
            batch_size: 8192,
            guidance_scale: 1.0,
            guidance_window: None,
            guidance_iters: 1,
            inpaint: None,
            scenes: None,
        }
    }
}

/// What the sampler needs to know of a model besides its network.
#[derive(Clone, Debug)]
pub struct ModelSpec {
    /// Data dimension D.
    pub dim: usize,
    /// The noise schedule.
    pub schedule: Schedule,
    /// The prior's tables, normalised space.
    pub prior: PriorTable,
    /// Mixture weights of the modes.
    pub prior_weights: Vec<f64>,
    /// The data normaliser.
    pub normalizer: Normalizer,
    /// Width of a global condition, for models that take one.
    pub cond_dim: Option<usize>,
    /// Features per context token, for models that take context.
    pub ctx_dim: Option<usize>,
    /// Labels K of a conditional model.
    pub labels: Option<usize>,
    /// What the network's output means (docs/method.md, "Prediction types").
    pub prediction: Prediction,
    /// The y-space spread an `edm` network's conversion reads (1 for the other types).
    pub sigma_data: f64,
}

impl ModelSpec {
    /// The spec of a loaded model file.
    pub fn from_model(m: &ModelFile) -> Result<Self> {
        let dim = m.meta.arch.dim();
        Ok(Self {
            dim,
            schedule: m.meta.schedule.build()?,
            prior: PriorTable {
                k: m.prior.k,
                dim,
                means: m.prior.means.clone(),
                sigmas: m.prior.sigmas.clone(),
            },
            prior_weights: m.prior.weights.iter().map(|&w| w as f64).collect(),
            normalizer: m.normalizer.clone(),
            cond_dim: m.meta.arch.cond_dim(),
            ctx_dim: m.meta.arch.ctx_dim(),
            labels: m.meta.arch.labels(),
            prediction: m.meta.prediction,
            sigma_data: m.meta.sigma_data(),
        })
    }

    /// The spec of an in-memory prior (tests, analytic models).
    pub fn new(schedule: Schedule, prior: &Prior) -> Self {
        let dim = prior.dim();
        Self {
            dim,
            schedule,
            prior: table_of(prior),
            prior_weights: prior.weights.clone(),
            normalizer: Normalizer::identity(dim),
            cond_dim: None,
            ctx_dim: None,
            labels: None,
            prediction: Prediction::X0,
            sigma_data: 1.0,
        }
    }
}

/// The f32 tables of a prior.
pub fn table_of(p: &Prior) -> PriorTable {
    PriorTable {
        k: p.modes(),
        dim: p.dim(),
        means: p.means.iter().flatten().map(|&v| v as f32).collect(),
        sigmas: p.sigmas.iter().map(|&v| v as f32).collect(),
    }
}

/// The reverse moves of a request.
pub fn plan_of(spec: &ModelSpec, req: &Request) -> Result<Vec<StepCoeffs>> {
    let t = spec.schedule.train_steps();
    let steps = req.steps.unwrap_or(t);
    let ts = if req.sampler.is_multistep() {
        spec.schedule.solver_timesteps(steps, req.spacing)?
    } else {
        spec.schedule.timesteps(steps, req.spacing)?
    };
    reverse_plan(&spec.schedule, req.sampler, &ts, req.eta_ddim)
}

/// Check that the method fits the model (conditional methods need labels, a finite scale) and,
/// for `cg`, its window the request's reverse moves `moves` (its [`plan_of`]).
pub fn check_method(spec: &ModelSpec, req: &Request, moves: &[StepCoeffs]) -> Result<()> {
    if matches!(req.method, Method::Conditional | Method::Cfg) && spec.labels.is_none() {
        return Err(Error::invalid(
            format!(
                "--method {:?} needs a conditional model (trained with --objective conditional)",
                req.method
            )
            .to_lowercase(),
        ));
    }
    if matches!(req.method, Method::Cfg | Method::Cg) && !req.guidance_scale.is_finite() {
        return Err(Error::invalid("--guidance-scale must be finite"));
    }
    if let Some(v) = req.clip_x0 {
        if !(v > 0.0 && v.is_finite()) {
            return Err(Error::invalid(format!("--clip-x0 must be a positive finite number, got {v}")));
        }
    }
    if req.method == Method::Cg {
        if req.guidance_iters == 0 {
            return Err(Error::invalid("--guidance-iters must be at least 1"));
        }
        let t = spec.schedule.train_steps();
        let (lo, hi) = guidance_window(spec, req);
        if lo > hi || lo == 0 || hi > t {
            return Err(Error::invalid(format!(
                "--guidance-window {lo}:{hi}: need 1 <= A <= B <= T = {t} (diffusion steps)"
            )));
        }
        if req.sampler != SamplerKind::Ddpm {
            // the clean-prediction correction (docs/method.md, "Methods and guidance") guides every move in
            // the window, once
            if req.guidance_iters != 1 {
                return Err(Error::invalid(
                    "--guidance-iters > 1 refines DDPM's mean shift; other samplers correct xhat_0 once \
                     per move: use --sampler ddpm or --guidance-iters 1",
                ));
            }
            if !moves.iter().any(|c| lo <= c.t && c.t <= hi) {
                return Err(Error::invalid(format!(
                    "--guidance-window {lo}:{hi} holds none of this sampler's steps"
                )));
            }
        } else if !moves.iter().any(|c| lo <= c.t && c.t <= hi && c.noise > 0.0) {
            return Err(Error::invalid(
                "--method cg with DDPM scales the gradient by each move's variance, and no move in \
                 --guidance-window has any",
            ));
        }
    } else if req.guidance_window.is_some() || req.guidance_iters != 1 {
        return Err(Error::invalid("--guidance-window and --guidance-iters apply to --method cg only"));
    }
    Ok(())
}

/// The `cg` step window of a request (default: every step 1..=T).
pub fn guidance_window(spec: &ModelSpec, req: &Request) -> (usize, usize) {
    req.guidance_window.unwrap_or((1, spec.schedule.train_steps()))
}

/// A request checked against a model and planned, once, by [`validate`]: its index space, its
/// reverse moves, and its method checked against both. [`Sampler::run_from`] runs it as it is.
#[derive(Clone, Debug)]
pub struct Plan<'r> {
    req: &'r Request,
    layout: RequestLayout,
    moves: Vec<StepCoeffs>,
}

impl<'r> Plan<'r> {
    /// The request planned.
    pub fn request(&self) -> &'r Request {
        self.req
    }
    /// Its index space ([`layout`]).
    pub fn layout(&self) -> &RequestLayout {
        &self.layout
    }
    /// Its reverse moves ([`plan_of`]).
    pub fn moves(&self) -> &[StepCoeffs] {
        &self.moves
    }
}

/// Check a whole request against a model before any work (layout, plan and method, in that
/// order: the first failure is the error) and return its [`Plan`].
pub fn validate<'r>(spec: &ModelSpec, req: &'r Request) -> Result<Plan<'r>> {
    let layout = layout(spec, req)?;
    let moves = plan_of(spec, req)?;
    check_method(spec, req, &moves)?;
    Ok(Plan { req, layout, moves })
}

/// Refuse a chunk (trajectories `first..`, `[rows, d]`) holding a value that is not finite:
/// such a sample is never written (docs/reliability.md, "Non-finite values"); the error counts them and names
/// the first.
fn check_finite(out: &[f32], d: usize, first: u64) -> Result<()> {
    let Some(i) = out.iter().position(|v| !v.is_finite()) else { return Ok(()) };
    let bad = out.iter().filter(|v| !v.is_finite()).count();
    let rows = out.len() / d;
    Err(Error::Diverged(format!(
        "sampling produced {bad} non-finite values in trajectories {first}..{} (first: {} in trajectory {}, \
         coordinate {}); nothing was written. Check the model, its prior, --weights and --guidance-scale",
        first + rows as u64,
        out[i],
        first + (i / d) as u64,
        i % d
    )))
}

/// One finished chunk, in data units: rows `start .. start + modes.len()` of this shard.
pub struct Block<'a> {
    /// Row offset within this shard's output.
    pub start: usize,
    /// `[rows, D]` in data units.
    pub samples: &'a [f32],
    /// Each row's mode, `[rows]`.
    pub modes: &'a [i64],
    /// Each row's scene, `[rows]`.
    pub scene: &'a [i64],
}

/// What a run did (docs/method.md, "Methods and guidance": every run counts network passes).
#[derive(Clone, Debug, Serialize)]
pub struct Summary {
    /// Trajectories produced.
    pub trajectories: u64,
    /// Trajectories of each mode.
    pub counts_per_mode: Vec<u64>,
    /// Reverse moves per trajectory.
    pub steps: usize,
    /// Network rows evaluated forward.
    pub forward_rows: u64,
    /// Network rows taken backward (classifier guidance).
    pub backward_rows: u64,
    /// Wall time.
    pub seconds: f64,
    /// Trajectories times moves per second.
    pub trajectory_steps_per_second: f64,
    /// The engine that ran it.
    pub backend: String,
}

/// Runs requests for one model on one backend.
pub struct Sampler<'a> {
    spec: &'a ModelSpec,
    backend: &'a mut dyn Backend,
    classifier: Option<&'a dyn Classifier>,
}

impl<'a> Sampler<'a> {
    /// A sampler for `spec` on `backend`.
    pub fn new(spec: &'a ModelSpec, backend: &'a mut dyn Backend) -> Self {
        Self { spec, backend, classifier: None }
    }

    /// The differentiable classifier `--method cg` follows.
    pub fn with_classifier(mut self, classifier: &'a dyn Classifier) -> Self {
        self.classifier = Some(classifier);
        self
    }

    /// Run `req` ([`validate`], then [`Sampler::run_from`] its plan from row 0), handing each
    /// finished chunk to `sink` in index order; `progress` is told how many trajectories are done
    /// after each chunk.
    pub fn run(
        &mut self,
        req: &Request,
        sink: &mut dyn FnMut(Block) -> Result<()>,
        progress: &mut dyn FnMut(u64),
    ) -> Result<Summary> {
        let planned = validate(self.spec, req)?;
        self.run_from(&planned, 0, sink, progress)
    }

    /// Run the plan [`validate`] made of a request for this sampler's model spec, from row
    /// `first` of the shard on (a resumed output holds the rows before it): the chunks, and the
    /// [`Summary`]'s counts, cover rows `first..` only, and each row is the same as in a whole
    /// run.
    pub fn run_from(
        &mut self,
        planned: &Plan,
        first: u64,
        sink: &mut dyn FnMut(Block) -> Result<()>,
        progress: &mut dyn FnMut(u64),
    ) -> Result<Summary> {
        let t0 = Instant::now();
        let (req, lay, plan) = (planned.request(), planned.layout(), planned.moves());
        let rows = lay.len().checked_sub(first).ok_or_else(|| {
            Error::invalid(format!("resume from row {first}: the shard has only {} rows", lay.len()))
        })?;
        let d = self.spec.dim;
        let standard;
        let prior = match req.method {
            Method::Coupled => &self.spec.prior,
            Method::Unimodal | Method::Conditional | Method::Cfg | Method::Cg => {
                standard = table_of(&Prior::standard(self.spec.prior.k, self.spec.dim));
                &standard
            }
        };
        let cfg_scale = (req.method == Method::Cfg).then_some(req.guidance_scale as f32);
        // samplers other than DDPM correct xhat_0 (docs/method.md, "Methods and guidance"): s_t^2 / a_t of
        // each move's step
        let x0_weights: Option<Vec<f64>> = (req.sampler != SamplerKind::Ddpm).then(|| {
            plan.iter()
                .map(|c| {
                    let ab = self.spec.schedule.abar(c.t);
                    (1.0 - ab) / ab.sqrt()
                })
                .collect()
        });
        let guidance = match (req.method, self.classifier) {
            (Method::Cg, Some(classifier)) => Some(Guidance {
                correct_x0: x0_weights.as_deref(),
                scale: req.guidance_scale,
                window: guidance_window(self.spec, req),
                iters: req.guidance_iters,
                classifier,
                normalizer: &self.spec.normalizer,
                per_scene: lay.per_scene,
                has_scenes: req.scenes.is_some(),
            }),
            (Method::Cg, None) => {
                return Err(Error::invalid(
                    "--method cg needs a classifier (a task's surrogate: --classifier TASK)",
                ))
            }
            _ => None,
        };
        let inpaint = match &req.inpaint {
            Some(pairs) => {
                let cd = self.spec.cond_dim.ok_or_else(|| {
                    Error::invalid("--inpaint needs a model with a global condition (cond_dim)")
                })?;
                if let Some(&(j, c)) = pairs.iter().find(|&&(j, c)| j >= d || c >= cd) {
                    return Err(Error::invalid(format!(
                        "--inpaint pins x[{j}] to cond[{c}], but D = {d} and cond_dim = {cd}"
                    )));
                }
                let n = &self.spec.normalizer;
                Some(Inpaint {
                    pairs: pairs.clone(),
                    shift: pairs.iter().map(|&(j, _)| n.shift[j]).collect(),
                    scale: pairs.iter().map(|&(j, _)| n.scale[j]).collect(),
                })
            }
            None => None,
        };
        let to_x0 = self.spec.prediction.plan_to_x0(&self.spec.schedule, plan, self.spec.sigma_data);
        let job = Job {
            to_x0: to_x0.as_deref(),
            inpaint: inpaint.as_ref(),
            plan,
            prior,
            start_shift: plan.first().map_or(1.0, |c| self.spec.schedule.shift_fraction(c.t)) as f32,
            seed: req.seed,
            clip_x0: req.clip_x0,
            cfg_scale,
            guidance: guidance.as_ref(),
        };
        let labelled = matches!(req.method, Method::Conditional | Method::Cfg);
        let step = req.batch_size.min(self.backend.max_rows()).max(1) as u64;
        let mut counts = vec![0u64; self.spec.prior.k];
        let mut total = Counters::default();
        let mut n = lay.start + first;
        while n < lay.end {
            let scene = lay.scene_of(n);
            let scene_end = (scene + 1) * lay.per_scene;
            let hi = (n + step).min(scene_end).min(lay.end);
            let rows = (hi - n) as usize;
            let modes: Vec<u32> = (n..hi).map(|i| lay.mode_of(i)).collect();
            let context =
                req.scenes.as_ref().filter(|s| s.tokens > 0 && self.spec.ctx_dim.is_some()).map(|s| {
                    let (m, c, si) = (s.tokens, s.features, scene as usize);
                    SceneRef {
                        tokens: m,
                        features: &s.ctx[si * m * c..(si + 1) * m * c],
                        mask: &s.mask[si * m..(si + 1) * m],
                    }
                });
            let cond: Option<Vec<f32>> =
                match (self.spec.cond_dim, req.scenes.as_ref().and_then(|s| s.cond.as_ref())) {
                    (Some(cd), Some(c)) => {
                        let row = &c[scene as usize * cd..(scene as usize + 1) * cd];
                        Some(row.iter().cycle().take(rows * cd).copied().collect())
                    }
                    _ => None,
                };
            let chunk = Chunk {
                first_index: n,
                modes: &modes,
                labels: labelled.then_some(&modes[..]),
                cond: cond.as_deref(),
                context,
            };
            let mut out = vec![0f32; rows * d];
            let c = self.backend.run(&job, &chunk, &mut out)?;
            total.forward_rows += c.forward_rows;
            total.backward_rows += c.backward_rows;
            self.spec.normalizer.denormalize_rows(&mut out);
            check_finite(&out, d, n)?;
            let modes_i: Vec<i64> = modes.iter().map(|&m| m as i64).collect();
            for &m in &modes {
                counts[m as usize] += 1;
            }
            let scenes_i = vec![scene as i64; rows];
            sink(Block {
                start: (n - lay.start) as usize,
                samples: &out,
                modes: &modes_i,
                scene: &scenes_i,
            })?;
            n = hi;
            progress(n - lay.start);
        }
        let seconds = t0.elapsed().as_secs_f64();
        Ok(Summary {
            trajectories: rows,
            counts_per_mode: counts,
            steps: plan.len(),
            forward_rows: total.forward_rows,
            backward_rows: total.backward_rows,
            seconds,
            trajectory_steps_per_second: (rows as f64 * plan.len() as f64) / seconds.max(1e-9),
            backend: self.backend.describe(),
        })
    }
}
