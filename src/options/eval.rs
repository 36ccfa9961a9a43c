//! `dmc eval`'s options ([`EvalCommand`]) and the evaluation flags `dmc bench` shares
//! ([`EvalFlags`]); the Python package's `dmc.eval` parses the same flags.

use std::path::PathBuf;

use clap::{Args, Parser, ValueEnum};
use serde_json::json;

use super::{load_model, ChainFlags, EngineFlags, GuidanceFlags};
use crate::error::{Error, Result};
use crate::eval::{check_options, evaluate, EvalOptions, EvalReport, EvalSet, HELD_OUT_SEED};
use crate::model::{LoadedModel, ModelFile};
use crate::sampler::{Method, Modes, Request};
use crate::task::{task_with, Task};

/// What an evaluation samples and scores against (shared by `dmc eval` and `dmc bench`).
#[derive(Args, Debug, Clone)]
pub struct EvalFlags {
    /// The sampler, steps, spacing and DDIM eta of the chain.
    #[command(flatten)]
    pub chain: ChainFlags,
    /// Inpaint the coordinates the task ties to its condition (maze: start and goal).
    #[arg(long)]
    pub inpaint: bool,
    /// Samples per mode.
    #[arg(long, default_value_t = 1000)]
    pub per_mode: usize,
    /// Sampling seed.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Size of the held-out data set generated for the energy distance and precision/recall.
    #[arg(long, default_value_t = 4000)]
    pub held_out: usize,
    /// Seed of the held-out data (differs from training's default data seed 0).
    #[arg(long, default_value_t = HELD_OUT_SEED)]
    pub held_out_seed: u64,
    /// Held-out scenes to sample (tasks with scene context or a start/goal condition).
    #[arg(long, default_value_t = 32)]
    pub scenes: usize,
    /// Skip the data reference (a second held-out draw scored like the samples: the data's own
    /// rates and the precision/recall ceiling, the `data` row).
    #[arg(long)]
    pub no_reference: bool,
    /// Which scenes to sample: the first --scenes held-out rows (every mode each admits), the
    /// task's controllability set (drive: junction scenes whose reference future is one mode
    /// while others are feasible; only those off-reference modes are requested, --per-mode
    /// samples each), or the first --scenes rows each asked for its reference mode only (the
    /// mode of its logged future: minADE/minFDE as the paper's Table I scores them).
    #[arg(long, value_enum, default_value_t = EvalSet::HeldOut)]
    pub set: EvalSet,
    /// Sample and score one mode only, by index or name (e.g. `umaze`); with scenes, the first
    /// --scenes held-out scenes that admit it (a per-maze baseline against one maze).
    #[arg(long, value_name = "MODE")]
    pub only_mode: Option<String>,
}

impl EvalFlags {
    /// The evaluation these flags ask for on `task`, with a method and its guidance settings.
    /// The chain's fields not given by a flag come from `model`'s recorded sampler.
    #[allow(clippy::too_many_arguments)]
    pub fn options(
        &self,
        model: &ModelFile,
        task: &dyn Task,
        method: Method,
        scale: f64,
        window: Option<(usize, usize)>,
        iters: usize,
    ) -> Result<EvalOptions> {
        let only_mode = self.only_mode.as_deref().map(|m| mode_index(task, m)).transpose()?;
        let chain = self.chain.resolve(model);
        Ok(EvalOptions {
            method,
            sampler: chain.sampler,
            steps: chain.steps,
            spacing: chain.spacing,
            eta_ddim: chain.eta_ddim,
            guidance_scale: scale,
            guidance_window: window,
            guidance_iters: iters,
            inpaint: self.inpaint,
            per_mode: self.per_mode,
            seed: self.seed,
            held_out: self.held_out,
            held_out_seed: self.held_out_seed,
            scenes: self.scenes,
            reference: !self.no_reference,
            set: self.set,
            only_mode,
        })
    }
}

/// Mode `m` of `task`, by index or label name.
fn mode_index(task: &dyn Task, m: &str) -> Result<u32> {
    let names = task.label_names();
    names.iter().position(|n| n == m).map(|i| i as u32).or_else(|| m.parse::<u32>().ok()).ok_or_else(|| {
        Error::invalid(format!(
            "--only-mode `{m}`: task {} has modes {} (or their indices 0..{})",
            task.name(),
            names.join(", "),
            names.len()
        ))
    })
}

/// The task `name` sized for `model` (maze: the horizon is D / 6 unless given).
pub fn task_for(name: &str, horizon: Option<usize>, model: &ModelFile) -> Result<Box<dyn Task>> {
    let d = model.meta.arch.dim();
    let horizon = match (name, horizon) {
        ("maze", None) if d % 6 == 0 => Some(d / 6),
        (_, h) => h,
    };
    task_with(name, horizon)
}

/// The `--json` line of one evaluation (what `dmc.eval` returns as a dict), with the model's
/// training seed ([`training_seed`], `null` when unknown).
pub fn report_json(
    name: &str,
    loaded: &LoadedModel,
    labels: &[String],
    o: &EvalOptions,
    r: &EvalReport,
) -> serde_json::Value {
    json!({
        "model": name,
        "model_hash": loaded.hash,
        "training_seed": training_seed(&loaded.model),
        "labels": labels,
        "options": o,
        "metrics": serde_json::from_str::<serde_json::Value>(&r.metrics.to_json()).unwrap_or_default(),
        "network_evaluations": { "forward_rows": r.summary.forward_rows, "backward_rows": r.summary.backward_rows },
        "seconds": r.summary.seconds,
        "seconds_per_trajectory": r.summary.seconds / r.summary.trajectories.max(1) as f64,
    })
}

/// The seed a model was trained with (`training.config.seed` of its metadata, what `dmc train
/// --seed` set); `None` for a model without training metadata. `dmc eval --json` writes it as
/// `training_seed`, which `dmc bench` groups replicate lines by.
pub fn training_seed(m: &ModelFile) -> Option<u64> {
    m.meta.training.as_ref()?.get("config")?.get("seed")?.as_u64()
}

/// The name a value of a clap enum goes by on the command line (`coupled`, `dpm++2m`).
pub fn flag_name<T: ValueEnum>(v: &T) -> String {
    v.to_possible_value().map_or_else(String::new, |p| p.get_name().to_string())
}

/// `dmc eval`'s flags: a model, a task, a method and what to sample.
#[derive(Args, Debug, Clone)]
pub struct EvalCommand {
    /// Model file [default: the embedded toy2d model].
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// Built-in task whose labeller and metrics score the samples.
    #[arg(long, required_unless_present = "data", conflicts_with = "data")]
    pub task: Option<String>,
    /// Your own held-out data instead of a task (the layout `dmc train --data` reads): samples
    /// are compared with its even rows, its odd rows are the `data` row, and a sample's label is
    /// that of its nearest row (docs/guide.md, "Evaluate").
    #[arg(long, value_name = "FILE")]
    pub data: Option<PathBuf>,
    /// maze: plan horizon H [default: the model's D / 6].
    #[arg(long)]
    pub horizon: Option<usize>,
    /// How modes are controlled.
    #[arg(long, value_enum, default_value_t = Method::Coupled)]
    pub method: Method,
    /// Guidance scale, window and iterations.
    #[command(flatten)]
    pub guidance: GuidanceFlags,
    /// What is sampled and scored.
    #[command(flatten)]
    pub sampling: EvalFlags,
    /// Which engine runs it.
    #[command(flatten)]
    pub engine: EngineFlags,
}

/// [`EvalCommand`] as a command line of its own (the Python package's `dmc.eval`).
#[derive(Parser, Debug)]
#[command(name = "dmc eval", no_binary_name = true, disable_help_flag = true)]
pub struct EvalCommandLine {
    /// The flags.
    #[command(flatten)]
    pub flags: EvalCommand,
}

/// One finished evaluation.
pub struct EvalRun {
    /// The model evaluated, with its hash.
    pub loaded: LoadedModel,
    /// The model's name (its path, or the embedded model's name).
    pub name: String,
    /// The task that scored the samples.
    pub task: Box<dyn Task>,
    /// What was sampled.
    pub options: EvalOptions,
    /// The scores and the samples.
    pub report: EvalReport,
    /// Which engine `--backend auto` took, when it chose.
    pub backend_note: Option<String>,
    /// The chain's settings, when some came from the model's recorded sampler.
    pub chain_note: Option<String>,
}

impl EvalRun {
    /// The `--json` line of this evaluation.
    pub fn json(&self) -> serde_json::Value {
        report_json(&self.name, &self.loaded, &self.task.label_names(), &self.options, &self.report)
    }
}

impl EvalCommand {
    /// Check everything, open the engine, sample and score.
    pub fn run(&self) -> Result<EvalRun> {
        let (loaded, name) = load_model(self.model.as_deref())?;
        let task: Box<dyn Task> = match (&self.task, &self.data) {
            (_, Some(path)) => {
                if self.method == Method::Cg {
                    return Err(Error::invalid(
                        "--method cg needs a built-in task's differentiable classifier; --data has none",
                    ));
                }
                if self.horizon.is_some() {
                    return Err(Error::invalid("--horizon applies to --task maze, not to --data"));
                }
                let data = crate::data::Dataset::load(path)?;
                let reference = self.sampling.held_out_seed ^ crate::eval::REFERENCE_SEED_XOR;
                Box::new(crate::task::user::UserData::new(data, reference)?)
            }
            (Some(t), None) => task_for(t, self.horizon, &loaded.model)?,
            (None, None) => return Err(Error::invalid("dmc eval needs --task NAME or --data FILE")),
        };
        if self.guidance.classifier.is_some() {
            return Err(Error::invalid(
                "dmc eval guides --method cg with --task's own classifier; drop --classifier",
            ));
        }
        let mut req = Request::new(Modes::Counts(Vec::new()));
        self.guidance.apply(&mut req)?;
        let o = self.sampling.options(
            &loaded.model,
            task.as_ref(),
            self.method,
            self.guidance.guidance_scale,
            req.guidance_window,
            req.guidance_iters,
        )?;
        // before opening an engine, so the error stays one line
        check_options(&loaded.model, task.as_ref(), &o)?;
        let (mut backend, backend_note) = self.engine.open(&loaded.model)?;
        let report = evaluate(&loaded.model, task.as_ref(), backend.as_mut(), &o)?;
        let chain_note = self.sampling.chain.resolve(&loaded.model).note();
        Ok(EvalRun { loaded, name, task, options: o, report, backend_note, chain_note })
    }
}
