//! Evaluating a model on a task: sample every mode, score the samples with the task's labeller
//! and metrics against held-out data (`dmc eval`; docs/architecture.md, "How `dmc eval` and `dmc bench`
//! flow").

use serde::Serialize;

use crate::backend::Backend;
use crate::data::Dataset;
use crate::error::Result;
use crate::guidance::TaskSurrogate;
use crate::model::ModelFile;
use crate::process::SamplerKind;
use crate::sampler::{Method, ModelSpec, Modes, Request, Sampler, Summary};
use crate::schedule::Spacing;
use crate::task::{compare, Metrics, Samples, Task};

/// Seed of the held-out data `dmc eval` generates (training defaults to data seed 0).
pub const HELD_OUT_SEED: u64 = 0x00e7_a15e_ed00;
/// The second held-out draw (the data reference) uses seed `held_out_seed ^ REFERENCE_SEED_XOR`.
pub const REFERENCE_SEED_XOR: u64 = 0x005e_ed0f_da7a;

/// Which scenes an evaluation samples (tasks with scene context or a global condition).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, serde::Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum EvalSet {
    /// The first `scenes` held-out rows, every mode each admits.
    #[default]
    HeldOut,
    /// The task's controllability set (drive, the paper's Table II): held-out scenes at a junction
    /// whose reference future is one mode while others are feasible; only those off-reference
    /// modes are requested, `per_mode` samples each.
    Controllability,
    /// The first `scenes` held-out rows, each asked for its reference mode only (the mode of its
    /// logged future, `per_mode` samples): the protocol under which minADE/minFDE against the
    /// logged future measure what they say (the paper's Table I), the metrics then averaged
    /// across modes as always.
    Reference,
}

/// What to sample for an evaluation.
#[derive(Clone, Debug, Serialize)]
pub struct EvalOptions {
    /// The sampling method (coupled, unimodal, conditional, cfg, cg).
    pub method: Method,
    /// The sampler (ddpm, ddim, dpm++2m, dpm++2m-sde).
    pub sampler: SamplerKind,
    /// Sampling steps (`None`: every training step).
    pub steps: Option<usize>,
    /// How the steps are placed in 1..=T.
    pub spacing: Spacing,
    /// DDIM's eta (0: deterministic).
    pub eta_ddim: f64,
    /// lambda of `--method cfg`, eta of `--method cg`.
    pub guidance_scale: f64,
    /// `--method cg`: the step window guidance acts in (`None`: every move).
    pub guidance_window: Option<(usize, usize)>,
    /// Guidance iterations per guided move.
    pub guidance_iters: usize,
    /// Inpaint the task's conditioned coordinates (maze: start and goal).
    pub inpaint: bool,
    /// Samples per mode.
    pub per_mode: usize,
    /// Seed of the sampling noise.
    pub seed: u64,
    /// Held-out data set size and seed.
    pub held_out: usize,
    /// Seed of the held-out data.
    pub held_out_seed: u64,
    /// Held-out scenes sampled for tasks with context or a global condition.
    pub scenes: usize,
    /// Also score a second held-out draw as if it were the samples ([`reference_metrics`]).
    pub reference: bool,
    /// The scenes sampled ([`EvalSet`]).
    #[serde(skip_serializing_if = "is_held_out")]
    pub set: EvalSet,
    /// Sample and score this mode only (with scenes: only the held-out scenes that admit it; a
    /// per-maze baseline against one maze of a coupled model).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub only_mode: Option<u32>,
}

fn is_held_out(s: &EvalSet) -> bool {
    *s == EvalSet::HeldOut
}

impl Default for EvalOptions {
    fn default() -> Self {
        Self {
            method: Method::Coupled,
            sampler: SamplerKind::Ddpm,
            steps: None,
            spacing: Spacing::Trailing,
            eta_ddim: 0.0,
            guidance_scale: 1.0,
            guidance_window: None,
            guidance_iters: 1,
            inpaint: false,
            per_mode: 1000,
            seed: 0,
            held_out: 4000,
            held_out_seed: HELD_OUT_SEED,
            scenes: 32,
            reference: true,
            set: EvalSet::HeldOut,
            only_mode: None,
        }
    }
}

/// The result of an evaluation.
pub struct EvalReport {
    /// The scores of the samples against the held-out data.
    pub metrics: Metrics,
    /// The held-out data the samples were scored against.
    pub held_out: Dataset,
    /// `[N, D]` samples in data units and the mode each was requested as.
    pub samples: Vec<f32>,
    /// The mode each sample was requested as, `[N]`.
    pub requested: Vec<u32>,
    /// The held-out row each sample was conditioned on (tasks with scenes).
    pub scene_rows: Option<Vec<usize>>,
    /// What the sampling run did (passes, time).
    pub summary: Summary,
}

/// Held-out row `row` as a one-scene context for the sampler.
fn scene_of(d: &Dataset, row: usize) -> crate::sampler::Scenes {
    let (tokens, features, ctx, mask) = match (&d.ctx, &d.ctx_mask) {
        (Some((m, c, v)), Some(mask)) => {
            (*m, *c, v[row * m * c..(row + 1) * m * c].to_vec(), mask[row * m..(row + 1) * m].to_vec())
        }
        _ => (0, 0, Vec::new(), Vec::new()),
    };
    let cond = d.cond.as_ref().map(|(c, v)| v[row * c..(row + 1) * c].to_vec());
    crate::sampler::Scenes { count: 1, tokens, features, ctx, mask, cond }
}

/// Check that `model` has the task's number of modes and data dimension.
pub fn check_fit(model: &ModelFile, task: &dyn Task) -> Result<()> {
    let (k, d) = (model.prior.k, model.meta.arch.dim());
    if k != task.modes() || d != task.dim() {
        return Err(crate::Error::invalid(format!(
            "the model (k = {k}, D = {d}) does not fit task {} (k = {}, D = {})",
            task.name(),
            task.modes(),
            task.dim()
        )));
    }
    Ok(())
}

/// The sampling request of an evaluation, for `modes`.
fn request_of(task: &dyn Task, o: &EvalOptions, modes: Modes) -> Request {
    let mut req = Request::new(modes);
    req.method = o.method;
    req.sampler = o.sampler;
    req.steps = o.steps;
    req.spacing = o.spacing;
    req.eta_ddim = o.eta_ddim;
    req.guidance_scale = o.guidance_scale;
    req.guidance_window = o.guidance_window;
    req.guidance_iters = o.guidance_iters;
    if o.inpaint {
        req.inpaint = task.inpaint_pairs();
    }
    req.seed = o.seed;
    req
}

/// Check an evaluation before any work: the model fits the task, the method fits the model
/// (labels for `cfg`/`conditional`, a noisy guided move for `cg`), the steps fit the schedule
/// and `--inpaint` has something to pin. [`evaluate`] calls it; a batch of evaluations (`dmc
/// bench`) calls it for every line first, so a bad line fails before the first one runs.
pub fn check_options(model: &ModelFile, task: &dyn Task, o: &EvalOptions) -> Result<()> {
    check_fit(model, task)?;
    if o.inpaint && task.inpaint_pairs().is_none() {
        return Err(crate::Error::invalid(format!(
            "--inpaint: task {} has no condition to inpaint",
            task.name()
        )));
    }
    if o.per_mode == 0 {
        return Err(crate::Error::invalid("--per-mode must be at least 1"));
    }
    if let Some(m) = o.only_mode {
        if m as usize >= task.modes() {
            return Err(crate::Error::invalid(format!(
                "--only-mode {m}: task {} has modes 0..{} ({})",
                task.name(),
                task.modes(),
                task.label_names().join(", ")
            )));
        }
    }
    if o.set == EvalSet::Controllability && !task.has_controllability_set() {
        return Err(crate::Error::invalid(format!(
            "--set controllability: task {} has no controllability set (drive has)",
            task.name()
        )));
    }
    if o.set == EvalSet::Reference && task.context_shape().is_none() && task.cond_dim().is_none() {
        return Err(crate::Error::invalid(format!(
            "--set reference: task {} has no scenes to take a reference mode from (drive and maze have)",
            task.name()
        )));
    }
    crate::task::check_data_size(task, o.held_out, "--held-out")?;
    let samples = crate::limits::bytes_of(&[o.per_mode, model.prior.k, task.dim() + 2], 4);
    crate::limits::check_memory(&format!("--per-mode {}: the samples", o.per_mode), samples)?;
    let spec = ModelSpec::from_model(model)?;
    let req = request_of(task, o, Modes::Counts(vec![o.per_mode; spec.prior.k]));
    let moves = crate::sampler::plan_of(&spec, &req)?;
    crate::sampler::check_method(&spec, &req, &moves)
}

/// Sample `per_mode` trajectories of every mode of `model` and score them on `task` (`--method cg`
/// is guided by the task's own surrogate classifier).
pub fn evaluate(
    model: &ModelFile,
    task: &dyn Task,
    backend: &mut dyn Backend,
    o: &EvalOptions,
) -> Result<EvalReport> {
    check_options(model, task, o)?;
    let spec = ModelSpec::from_model(model)?;
    let k = spec.prior.k;
    let base = |modes: Modes| request_of(task, o, modes);
    let held_out = task.generate(o.held_out, o.held_out_seed)?;
    let (mut x, mut requested) = (Vec::new(), Vec::new());
    let mut collect = |b: crate::sampler::Block| {
        x.extend_from_slice(b.samples);
        requested.extend(b.modes.iter().map(|&m| m as u32));
        Ok(())
    };
    let with_scenes = task.context_shape().is_some() || task.cond_dim().is_some();
    let wanted = |m: u32| o.only_mode.is_none_or(|only| only == m);
    let (summary, scene_rows) = if !with_scenes {
        let counts = (0..k as u32).map(|m| if wanted(m) { o.per_mode } else { 0 }).collect();
        let req = base(Modes::Counts(counts));
        let surrogate = TaskSurrogate::new(task);
        (Sampler::new(&spec, backend).with_classifier(&surrogate).run(&req, &mut collect, &mut |_| {})?, None)
    } else {
        // one request per held-out scene, for the modes that scene admits
        let mut rows = Vec::new();
        let mut total: Option<Summary> = None;
        for (row, modes) in scene_plan(task, &held_out, o)? {
            let mut counts = vec![0usize; k];
            for m in modes {
                counts[m as usize] = o.per_mode;
            }
            let n: usize = counts.iter().sum();
            if n == 0 {
                continue; // a scene that admits no mode (drive: nothing feasible) is skipped
            }
            let mut req = base(Modes::Counts(counts));
            req.scenes = Some(scene_of(&held_out, row));
            let surrogate = TaskSurrogate { task, scenes: Some(&held_out), first_scene: row };
            let s = Sampler::new(&spec, backend).with_classifier(&surrogate).run(
                &req,
                &mut collect,
                &mut |_| {},
            )?;
            rows.extend(std::iter::repeat_n(row, n));
            total = Some(match total {
                None => s,
                Some(mut t) => {
                    t.trajectories += s.trajectories;
                    t.forward_rows += s.forward_rows;
                    t.backward_rows += s.backward_rows;
                    t.seconds += s.seconds;
                    for (a, b) in t.counts_per_mode.iter_mut().zip(&s.counts_per_mode) {
                        *a += b;
                    }
                    t
                }
            });
        }
        let t = total.ok_or_else(|| crate::Error::invalid("the evaluation has no held-out scenes"))?;
        (t, Some(rows))
    };
    let samples = Samples { x: &x, requested: &requested, scenes: scene_rows.as_deref() };
    let mut metrics = task.evaluate(&samples, &held_out)?;
    if o.reference {
        let rows: Vec<usize> = metrics.per_mode.iter().map(|m| m.count).collect();
        let seed = o.held_out_seed ^ REFERENCE_SEED_XOR;
        metrics.reference = Some(Box::new(reference_metrics(task, &held_out, seed, &rows)?));
    }
    Ok(EvalReport { metrics, held_out, samples: x, requested, scene_rows, summary })
}

/// The held-out scenes of an evaluation and the modes requested in each: the first `o.scenes`
/// rows (with `only_mode`, the first `o.scenes` rows that admit it), the first `o.scenes`
/// entries of the task's controllability set, its off-reference modes in each, or the first
/// `o.scenes` rows each with its own reference mode.
fn scene_plan(task: &dyn Task, held_out: &Dataset, o: &EvalOptions) -> Result<Vec<(usize, Vec<u32>)>> {
    let keep = |modes: Vec<u32>| -> Vec<u32> {
        modes.into_iter().filter(|&m| o.only_mode.is_none_or(|only| only == m)).collect()
    };
    Ok(match o.set {
        EvalSet::HeldOut if o.only_mode.is_none() => {
            (0..o.scenes.min(held_out.len())).map(|r| (r, task.scene_modes(held_out, r))).collect()
        }
        EvalSet::HeldOut => (0..held_out.len())
            .map(|r| (r, keep(task.scene_modes(held_out, r))))
            .filter(|(_, m)| !m.is_empty())
            .take(o.scenes)
            .collect(),
        EvalSet::Controllability => task
            .controllability_set(held_out)?
            .into_iter()
            .map(|(r, m)| (r, keep(m)))
            .filter(|(_, m)| !m.is_empty())
            .take(o.scenes)
            .collect(),
        EvalSet::Reference => (0..held_out.len())
            .map(|r| (r, keep(vec![held_out.labels[r]])))
            .filter(|(_, m)| !m.is_empty())
            .take(o.scenes)
            .collect(),
    })
}

/// The data's own metrics, the target a model should reach: a second draw of the task's data
/// (`held_out.len()` rows, `seed`) scored as if it were the samples, each row requested as its
/// label and conditioned on its own scene ([`Task::score`] on every row: the data's collision,
/// off-road or wall-crossing rates), then compared with `held_out` ([`compare`]) on its first
/// `max_rows[L]` rows of each mode L, a model's per-mode sample counts, so the energy distance
/// and precision/recall face the same sample size as the model's (0: the mode is not compared).
pub fn reference_metrics(
    task: &dyn Task,
    held_out: &Dataset,
    seed: u64,
    max_rows: &[usize],
) -> Result<Metrics> {
    let data = task.generate(held_out.len(), seed)?;
    let rows: Vec<usize> = (0..data.len()).collect();
    let s = Samples { x: &data.x, requested: &data.labels, scenes: Some(&rows) };
    let m = task.score(&s, &data)?;
    Ok(compare(task, m, &s, &data, held_out, Some(max_rows)))
}
