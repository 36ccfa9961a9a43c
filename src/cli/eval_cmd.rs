use std::path::PathBuf;

use clap::Args as ClapArgs;
use dmc::eval::{check_options, evaluate, EvalOptions, EvalReport, HELD_OUT_SEED};
use dmc::model::ModelFile;
use dmc::process::SamplerKind;
use dmc::sampler::Method;
use dmc::schedule::Spacing;
use dmc::task::{task_with, Samples, Task};
use dmc::Result;
use serde_json::json;

use super::sample_cmd::{load_model, make_backend, EngineFlags, GuidanceFlags};

#[derive(ClapArgs, Debug)]
pub struct Args {
    /// Model file [default: the embedded toy2d model].
    #[arg(long)]
    model: Option<PathBuf>,
    /// Built-in task whose labeller and metrics score the samples.
    #[arg(long)]
    task: String,
    /// maze: plan horizon H [default: the model's D / 6].
    #[arg(long)]
    horizon: Option<usize>,
    /// How modes are controlled.
    #[arg(long, value_enum, default_value_t = Method::Coupled)]
    method: Method,
    #[command(flatten)]
    guidance: GuidanceFlags,
    #[command(flatten)]
    sampling: EvalFlags,
    #[command(flatten)]
    engine: EngineFlags,
    /// Draw held-out data and samples coloured by mode to this PNG.
    #[arg(long)]
    plot: Option<PathBuf>,
    /// Print the metrics as JSON.
    #[arg(long)]
    json: bool,
}

/// What an evaluation samples and scores against (shared by `dmc eval` and `dmc bench`).
#[derive(ClapArgs, Debug)]
pub struct EvalFlags {
    /// Reverse update rule.
    #[arg(long, value_enum, default_value_t = SamplerKind::Ddpm)]
    pub sampler: SamplerKind,
    /// Sampling steps [default: all T].
    #[arg(long)]
    pub steps: Option<usize>,
    /// Placement of the sampling steps.
    #[arg(long, value_enum, default_value_t = Spacing::Trailing)]
    pub spacing: Spacing,
    /// DDIM's eta.
    #[arg(long, default_value_t = 0.0)]
    pub eta_ddim: f64,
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
}

impl EvalFlags {
    /// The evaluation these flags ask for, with a method and its guidance settings.
    pub fn options(
        &self,
        method: Method,
        scale: f64,
        window: Option<(usize, usize)>,
        iters: usize,
    ) -> EvalOptions {
        EvalOptions {
            method,
            sampler: self.sampler,
            steps: self.steps,
            spacing: self.spacing,
            eta_ddim: self.eta_ddim,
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
        }
    }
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

/// The `--json` line of one evaluation.
pub fn report_json(name: &str, hash: &str, o: &EvalOptions, r: &EvalReport) -> serde_json::Value {
    json!({
        "model": name,
        "model_hash": hash,
        "options": o,
        "metrics": serde_json::from_str::<serde_json::Value>(&r.metrics.to_json()).unwrap_or_default(),
        "network_evaluations": { "forward_rows": r.summary.forward_rows, "backward_rows": r.summary.backward_rows },
        "seconds": r.summary.seconds,
        "seconds_per_trajectory": r.summary.seconds / r.summary.trajectories.max(1) as f64,
    })
}

pub fn run(a: Args) -> Result<()> {
    let (loaded, name) = load_model(a.model.as_ref())?;
    let task = task_for(&a.task, a.horizon, &loaded.model)?;
    if a.guidance.classifier.is_some() {
        return Err(dmc::Error::invalid(
            "dmc eval guides --method cg with --task's own classifier; drop --classifier",
        ));
    }
    let mut req = dmc::sampler::Request::new(dmc::sampler::Modes::Counts(Vec::new()));
    a.guidance.apply(&mut req)?;
    let o = a.sampling.options(a.method, a.guidance.guidance_scale, req.guidance_window, req.guidance_iters);
    // before opening an engine, so the error stays one line
    check_options(&loaded.model, task.as_ref(), &o)?;
    let mut backend = make_backend(&a.engine, &loaded.model, false)?;
    let r = evaluate(&loaded.model, task.as_ref(), backend.as_mut(), &o)?;
    if let Some(p) = &a.plot {
        task.plot(
            p,
            &r.held_out,
            &Samples { x: &r.samples, requested: &r.requested, scenes: r.scene_rows.as_deref() },
        )?;
    }
    if a.json {
        let v = report_json(&name, &loaded.hash, &o, &r);
        super::out::line(v);
    } else {
        super::out::line(format_args!(
            "model {name} ({}), {:?} {:?}, {} per mode",
            loaded.hash, o.method, o.sampler, o.per_mode
        ));
        super::out::line(&r.metrics);
        let n = r.summary.trajectories.max(1) as f64;
        super::out::line(format_args!(
            "cost: {:.1} forward + {:.1} backward network rows and {:.3} ms per trajectory ({})",
            r.summary.forward_rows as f64 / n,
            r.summary.backward_rows as f64 / n,
            1e3 * r.summary.seconds / n,
            r.summary.backend
        ));
        if let Some(p) = &a.plot {
            eprintln!("plot written to {}", p.display());
        }
    }
    Ok(())
}
