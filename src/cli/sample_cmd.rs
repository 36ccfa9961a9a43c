use std::path::PathBuf;

use clap::{Args as ClapArgs, ValueEnum};
use dmc::backend::Backend;
use dmc::gpu::{AdapterChoice, GpuBackend, Precision, NO_ADAPTER};
use dmc::guidance::TaskSurrogate;
use dmc::model::{LoadedModel, ModelFile};
use dmc::nn::Denoiser;
use dmc::output::OutputFormat;
use dmc::process::SamplerKind;
use dmc::sampler::{parse_scenes, CpuBackend, Method, ModelSpec, Modes, Request, Sampler};
use dmc::schedule::Spacing;
use dmc::task::{task_with, Task};
use dmc::{Error, Result};
use serde_json::json;
use sha2::{Digest, Sha256};

use super::progress::{LogFlags, Progress};
use super::sample_out;

/// The embedded default model (a small toy2d mlp), so `dmc sample` runs with no arguments.
pub const DEFAULT_MODEL: &[u8] =
    include_bytes!(concat!(env!("CARGO_MANIFEST_DIR"), "/assets/default-toy2d.safetensors"));

#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum BackendArg {
    /// A real GPU if there is one, else the CPU engine.
    Auto,
    /// The CPU engine.
    Cpu,
    /// A GPU adapter (any, software ones included); an error when there is none.
    Gpu,
}

#[derive(ClapArgs, Debug)]
pub struct Args {
    /// Model file (.safetensors) [default: the embedded toy2d model].
    #[arg(long)]
    model: Option<PathBuf>,
    /// How modes are controlled.
    #[arg(long, value_enum, default_value_t = Method::Coupled)]
    method: Method,
    #[command(flatten)]
    guidance: GuidanceFlags,
    /// Reverse update rule.
    #[arg(long, value_enum, default_value_t = SamplerKind::Ddpm)]
    sampler: SamplerKind,
    /// Sampling steps S (1..=T) [default: all T].
    #[arg(long)]
    steps: Option<usize>,
    /// Placement of the S steps in 1..=T.
    #[arg(long, value_enum, default_value_t = Spacing::Trailing)]
    spacing: Spacing,
    /// DDIM's eta in [0, 1] (0: deterministic).
    #[arg(long, default_value_t = 0.0)]
    eta_ddim: f64,
    /// One mode index I, or `all` for every mode [default: a mixture by the model's weights].
    #[arg(long)]
    mode: Option<String>,
    /// Trajectories (per scene): of mode I with --mode I, per mode with --mode all, else of the mixture.
    #[arg(short = 'n', long, default_value_t = 1000)]
    n: usize,
    /// Per-mode counts: one number for every mode, or a list `c0,c1,..` (one per mode).
    #[arg(long, conflicts_with_all = ["mode", "weights", "stratified"], allow_hyphen_values = true)]
    per_mode: Option<String>,
    /// Mixture weights `w1,w2,..` (normalised) [default: the model's label frequencies].
    #[arg(long, conflicts_with = "mode", allow_hyphen_values = true)]
    weights: Option<String>,
    /// Exact stratified quotas of the mixture instead of a random draw per trajectory.
    #[arg(long, conflicts_with = "mode")]
    stratified: bool,
    /// Scenes: safetensors with `ctx [S,M,C]`, `ctx_mask [S,M]` (and/or `cond [S,C]`).
    #[arg(long)]
    context: Option<PathBuf>,
    /// Pin the coordinates the model's task ties to the global condition (maze: the first and last
    /// positions to the start and goal of `cond`) after every reverse move.
    #[arg(long)]
    inpaint: bool,
    /// Clamp the network's xhat_0 to [-V, V] in normalised space.
    #[arg(long, allow_negative_numbers = true)]
    clip_x0: Option<f32>,
    /// Seed of all noise (Philox key).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Largest number of trajectories per engine call (memory use; never changes results).
    #[arg(long, default_value_t = 8192)]
    batch_size: usize,
    #[command(flatten)]
    engine: EngineFlags,
    /// Print per-kernel device times (GPU adapters with timestamp queries).
    #[arg(long)]
    profile: bool,
    /// This run's shard `I/N` of the global trajectory index space (concatenated shards equal one
    /// run), or `auto`: from the scheduler (SLURM_ARRAY_TASK_ID with SLURM_ARRAY_TASK_COUNT or
    /// MIN/MAX, JOB_COMPLETION_INDEX with --shard-count, or DMC_SHARD=I/N; docs/cluster.md).
    #[arg(long, value_name = "I/N|auto")]
    shard: Option<String>,
    /// --shard auto: the number of shards (Kubernetes Indexed Jobs; a resubmitted Slurm task);
    /// the variable DMC_SHARD_COUNT says the same.
    #[arg(long, value_name = "N")]
    shard_count: Option<usize>,
    /// Output file: .safetensors (samples, modes, scene, metadata) or .npy (+ sidecars).
    #[arg(short, long, default_value = "samples.safetensors")]
    output: PathBuf,
    /// Do not keep resumable state: no journal beside the output, no "already complete" check;
    /// an interrupted run leaves nothing and starts from zero.
    #[arg(long)]
    no_resume: bool,
    /// Print a JSON summary on stdout.
    #[arg(long)]
    json: bool,
    #[command(flatten)]
    log: LogFlags,
}

pub fn parse_list<T: std::str::FromStr>(flag: &str, s: &str) -> Result<Vec<T>> {
    s.split(',')
        .map(|p| p.trim().parse::<T>().map_err(|_| Error::invalid(format!("{flag}: `{p}` is not a number"))))
        .collect()
}

/// The shard of `--shard` (by hand or `auto`) and where it came from.
fn resolve_shard(a: &Args) -> Result<Option<((usize, usize), String)>> {
    match a.shard.as_deref() {
        Some("auto") => dmc::shard::from_env(&|k| std::env::var(k).ok(), a.shard_count).map(Some),
        _ if a.shard_count.is_some() => Err(Error::invalid("--shard-count goes with --shard auto")),
        Some(s) => Ok(Some((dmc::shard::parse("--shard", s)?, format!("--shard {s}")))),
        None => Ok(None),
    }
}

/// Guidance flags shared by `dmc sample` and `dmc eval` (SPEC §1.7).
#[derive(ClapArgs, Debug, Clone)]
pub struct GuidanceFlags {
    /// Guidance scale: lambda for --method cfg (1: the conditional model, 0: unconditional), eta for --method cg.
    #[arg(long, default_value_t = 1.0, allow_negative_numbers = true)]
    pub guidance_scale: f64,
    /// --method cg: guide only the moves from diffusion steps t in A..=B (1 <= A <= B <= T) [default: all].
    #[arg(long, value_name = "A:B")]
    pub guidance_window: Option<String>,
    /// --method cg: gradient iterations per guided move (each one forward and one backward pass).
    #[arg(long, default_value_t = 1)]
    pub guidance_iters: usize,
    /// --method cg: the task whose differentiable classifier guides [default: the model's task].
    #[arg(long)]
    pub classifier: Option<String>,
}

impl GuidanceFlags {
    /// Copy the flags into `req`.
    pub fn apply(&self, req: &mut Request) -> Result<()> {
        req.guidance_scale = self.guidance_scale;
        req.guidance_iters = self.guidance_iters;
        req.guidance_window = self.guidance_window.as_deref().map(parse_window).transpose()?;
        Ok(())
    }

    /// The classifier of `--method cg`: the named task's surrogate, else the model's task's.
    pub fn classifier_task(&self, model: &ModelFile) -> Result<Box<dyn Task>> {
        let task = match &self.classifier {
            Some(name) => task_with(name, None)?,
            None => model_task(model, "--method cg needs a classifier:")
                .map_err(|e| Error::invalid(format!("{e}; give --classifier TASK")))?,
        };
        let name = task.name();
        if task.dim() != model.meta.arch.dim() || task.modes() != model.prior.k {
            return Err(Error::invalid(format!(
                "--classifier {name}: the task has D = {} and {} modes, the model D = {} and {} modes",
                task.dim(),
                task.modes(),
                model.meta.arch.dim(),
                model.prior.k
            )));
        }
        Ok(task)
    }
}

pub fn parse_window(s: &str) -> Result<(usize, usize)> {
    let bad =
        || Error::invalid(format!("--guidance-window `{s}`: expected A:B, diffusion steps with A <= B"));
    let (a, b) = s.split_once(':').ok_or_else(bad)?;
    let (a, b) = (a.trim().parse().map_err(|_| bad())?, b.trim().parse().map_err(|_| bad())?);
    if a > b {
        return Err(bad());
    }
    Ok((a, b))
}

/// The built-in task a model was trained on (maze at the model's horizon).
pub fn model_task(model: &ModelFile, flag: &str) -> Result<Box<dyn Task>> {
    let name = model
        .meta
        .task
        .as_deref()
        .ok_or_else(|| Error::invalid(format!("{flag}: the model names no built-in task")))?;
    super::eval_cmd::task_for(name, None, model)
}

/// Load the model named on the command line or the embedded one.
pub fn load_model(path: Option<&PathBuf>) -> Result<(LoadedModel, String)> {
    match path {
        Some(p) => Ok((ModelFile::load(p)?, p.display().to_string())),
        None => Ok((ModelFile::from_bytes(DEFAULT_MODEL)?, "<embedded toy2d>".into())),
    }
}

/// Engine flags shared by `dmc sample` and `dmc eval`.
#[derive(ClapArgs, Debug, Clone)]
pub struct EngineFlags {
    /// Engine: `auto` takes a real GPU if there is one, else the CPU engine.
    #[arg(long, value_enum, default_value_t = BackendArg::Auto)]
    pub backend: BackendArg,
    /// GPU adapter whose name contains this text (see `dmc devices`); implies a GPU backend.
    #[arg(long)]
    pub adapter: Option<String>,
    /// GPU arithmetic precision.
    #[arg(long, value_enum, default_value_t = PrecisionArg::F32)]
    pub precision: PrecisionArg,
    /// CPU threads [default: one per core].
    #[arg(long)]
    pub threads: Option<usize>,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum PrecisionArg {
    F32,
    F16,
}

/// The engine the flags name; says on stderr which one `auto` took (unless `quiet`).
pub fn make_backend(f: &EngineFlags, model: &ModelFile, quiet: bool) -> Result<Box<dyn Backend>> {
    dmc::limits::check_threads(f.threads)?;
    let cpu = || -> Result<Box<dyn Backend>> {
        if f.precision == PrecisionArg::F16 {
            return Err(Error::invalid(
                "--precision f16 needs a GPU adapter; the CPU engine computes in f32",
            ));
        }
        Ok(Box::new(CpuBackend::new(Denoiser::<f32>::new(&model.meta.arch, &model.weights)?, f.threads)?))
    };
    let precision = match f.precision {
        PrecisionArg::F32 => Precision::F32,
        PrecisionArg::F16 => Precision::F16,
    };
    let gpu = |choice: AdapterChoice| GpuBackend::open(&choice, &model.meta.arch, &model.weights, precision);
    if let Some(name) = &f.adapter {
        if f.backend == BackendArg::Cpu {
            return Err(Error::invalid("--adapter names a GPU; it cannot go with --backend cpu"));
        }
        let b = gpu(AdapterChoice::Named(name.clone()))?
            .ok_or_else(|| Error::Gpu(format!("no adapter matches `{name}`")))?;
        return Ok(Box::new(b));
    }
    match f.backend {
        BackendArg::Cpu => cpu(),
        BackendArg::Gpu => {
            Ok(Box::new(gpu(AdapterChoice::Any)?.ok_or_else(|| Error::Gpu(NO_ADAPTER.into()))?))
        }
        BackendArg::Auto => match gpu(AdapterChoice::Auto)? {
            Some(g) => {
                if !quiet {
                    eprintln!("backend: {} (auto)", g.describe());
                }
                Ok(Box::new(g))
            }
            None => {
                let b = cpu()?;
                if !quiet {
                    eprintln!("backend: {} (auto: no real GPU adapter)", b.describe());
                }
                Ok(b)
            }
        },
    }
}

/// The process's peak resident memory (Linux `VmHWM`).
pub fn peak_rss_bytes() -> Option<u64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = s.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb * 1024)
}

pub fn run(a: Args) -> Result<()> {
    let (loaded, model_name) = load_model(a.model.as_ref())?;
    let model = &loaded.model;
    let k = model.prior.k;
    let modes = if let Some(pm) = &a.per_mode {
        let v: Vec<usize> = parse_list("--per-mode", pm)?;
        Modes::Counts(if v.len() == 1 { vec![v[0]; k] } else { v })
    } else {
        match a.mode.as_deref() {
            Some("all") => Modes::Counts(vec![a.n; k]),
            Some(s) => {
                let i: usize = s
                    .parse()
                    .map_err(|_| Error::invalid(format!("--mode `{s}`: expected a mode index or `all`")))?;
                if i >= k {
                    return Err(Error::invalid(format!(
                        "--mode {i} out of range: the model has {k} modes (0..{})",
                        k - 1
                    )));
                }
                let mut c = vec![0; k];
                c[i] = a.n;
                Modes::Counts(c)
            }
            None => Modes::Mixture {
                n: a.n,
                weights: a.weights.as_deref().map(|w| parse_list("--weights", w)).transpose()?,
                stratified: a.stratified,
            },
        }
    };
    let mut req = Request::new(modes);
    req.method = a.method;
    a.guidance.apply(&mut req)?;
    req.sampler = a.sampler;
    req.steps = a.steps;
    req.spacing = a.spacing;
    req.eta_ddim = a.eta_ddim;
    req.seed = a.seed;
    req.clip_x0 = a.clip_x0;
    req.batch_size = a.batch_size;
    if a.inpaint {
        req.inpaint = Some(model_task(model, "--inpaint")?.inpaint_pairs().ok_or_else(|| {
            Error::invalid("--inpaint: the model's task has no condition to inpaint (only maze has)")
        })?);
    }
    a.log.check()?;
    let shard = resolve_shard(&a)?;
    req.shard = shard.as_ref().map(|(s, _)| *s);
    let mut context_hash = None;
    if let Some(p) = &a.context {
        let bytes = dmc::limits::read_safetensors(p)?;
        context_hash = Some(format!("sha256:{:x}", Sha256::digest(&bytes)));
        req.scenes = Some(parse_scenes(&bytes, &p.display().to_string())?);
    }
    let spec = ModelSpec::from_model(model)?;
    // check the whole request before creating anything
    let lay = dmc::sampler::validate(&spec, &req)?;
    let format = OutputFormat::from_path(&a.output)?;
    let classifier_task = match a.method {
        Method::Cg => Some(a.guidance.classifier_task(model)?),
        _ => None,
    };
    let classifier = classifier_task.as_deref().map(TaskSurrogate::new);
    let mut backend = make_backend(&a.engine, model, a.log.quiet)?;
    backend.set_profiling(a.profile);
    let engine = match (backend.describe().starts_with("cpu"), a.engine.precision) {
        (true, _) => "cpu",
        (false, PrecisionArg::F32) => "gpu f32",
        (false, PrecisionArg::F16) => "gpu f16",
    };
    let meta = sample_out::metadata(&sample_out::Described {
        model_name: &model_name,
        model_hash: &loaded.hash,
        label_names: &model.meta.label_names,
        req: &req,
        lay: &lay,
        engine,
        context: a.context.as_deref().zip(context_hash.as_deref()),
    });
    let out = sample_out::Output {
        path: &a.output,
        format,
        rows: lay.len() as usize,
        dim: spec.dim,
        resumable: !a.no_resume,
    };
    if let Some((s, source)) = &shard {
        a.log.detail(format!(
            "shard {}/{} (from {source}): trajectories {}..{} of {}",
            s.0,
            s.1,
            lay.start,
            lay.end,
            lay.total()
        ));
    }
    if out.resumable && out.complete(&meta)? {
        a.log.info(format!(
            "{}: already complete for this request ({} trajectories); nothing to do",
            a.output.display(),
            lay.len()
        ));
        if a.json {
            let v = json!({ "output": a.output, "already_complete": true, "trajectories": lay.len(),
                "shard": req.shard.map(|(i, n)| format!("{i}/{n}")), "model_hash": loaded.hash });
            super::out::line(format_args!("{v}"));
        }
        return Ok(());
    }
    let (mut writer, resumed) = out.open(meta, &a.log)?;
    let progress = Progress::new(&a.log, a.json, "trajectories", lay.len(), resumed.rows as u64);
    let mut sampler = Sampler::new(&spec, backend.as_mut());
    if let Some(c) = &classifier {
        sampler = sampler.with_classifier(c);
    }
    let result = sampler.run_from(
        &req,
        resumed.rows as u64,
        &mut |b| writer.write_rows(b.start, b.samples, b.modes, b.scene),
        &mut |done| progress.set(done),
    );
    progress.finish();
    let summary = match result {
        Ok(s) => s,
        Err(e) => return Err(sample_out::failed(writer, e, &a.log)),
    };
    let bookkeeping = writer.bookkeeping_seconds();
    writer.finish()?;
    let profile = backend.take_profile();
    if a.profile && !a.json {
        match &profile {
            Some(p) => {
                eprintln!("{:<28} {:>10} {:>12}", "kernel", "calls", "device ms");
                for (k, calls, ms) in p {
                    eprintln!("{k:<28} {calls:>10} {ms:>12.3}");
                }
            }
            None => eprintln!("--profile: {} has no device timers", backend.describe()),
        }
    }
    let per_traj = |x: u64| x as f64 / summary.trajectories.max(1) as f64;
    if a.json {
        let v = json!({
            "output": a.output,
            "model": model_name,
            "model_hash": loaded.hash,
            "trajectories": summary.trajectories,
            "resumed_trajectories": resumed.rows,
            "already_complete": false,
            "counts_per_mode": summary.counts_per_mode,
            "steps": summary.steps,
            "network_evaluations": { "forward_rows": summary.forward_rows, "backward_rows": summary.backward_rows },
            "seconds": summary.seconds,
            "seconds_per_trajectory": summary.seconds / summary.trajectories.max(1) as f64,
            "trajectory_steps_per_second": summary.trajectory_steps_per_second,
            "resume_bookkeeping_seconds": bookkeeping,
            "backend": summary.backend,
            "shard": req.shard.map(|(i, n)| format!("{i}/{n}")),
            "peak_rss_bytes": peak_rss_bytes(),
            "profile": profile,
        });
        super::out::line(format_args!("{v}"));
    } else {
        let resumed_note = match resumed.rows {
            0 => String::new(),
            r => format!(" (after {r} kept from an earlier run)"),
        };
        a.log.info(format!(
            "wrote {} trajectories{resumed_note} x {} steps to {} in {:.2} s ({:.3e} trajectory-steps/s; model {} {})",
            summary.trajectories,
            summary.steps,
            a.output.display(),
            summary.seconds,
            summary.trajectory_steps_per_second,
            model_name,
            loaded.hash
        ));
        a.log.info(format!(
            "network evaluations: {} forward rows, {} backward rows ({:.2} + {:.2} per trajectory); {:.3} ms per trajectory",
            summary.forward_rows,
            summary.backward_rows,
            per_traj(summary.forward_rows),
            per_traj(summary.backward_rows),
            1e3 * summary.seconds / summary.trajectories.max(1) as f64
        ));
    }
    if out.resumable {
        a.log.detail(format!(
            "resume bookkeeping: {bookkeeping:.3} s of {:.2} s ({:.2}%)",
            summary.seconds,
            100.0 * bookkeeping / summary.seconds.max(1e-9)
        ));
    }
    Ok(())
}
