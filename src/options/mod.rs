//! The options of `dmc sample` and `dmc eval` as library types: the command line and the Python
//! package parse the same flags into the same [`Request`], open the same engine and report the
//! same errors, so a request gives the same bits from either.
//!
//! [`SampleFlags`] holds every flag that shapes a sampling request (the model, the modes, the
//! method and its guidance, the sampler, the scenes, the seed and the engine); the CLI adds its
//! output, shard and progress flags around it. [`SampleFlags::sample`] runs a request into
//! memory (the Python package's `dmc.sample`); [`eval::EvalCommand`] is `dmc eval`'s and
//! [`train::TrainFlags`] `dmc train`'s.

pub mod arch;
pub mod eval;
pub mod tables;
pub mod train;

use std::path::{Path, PathBuf};

use clap::{Args, Parser, ValueEnum};

use crate::backend::Backend;
use crate::error::{Error, Result};
use crate::gpu::tune::TunePolicy;
use crate::gpu::{AdapterChoice, GpuBackend, Precision, NO_ADAPTER};
use crate::guidance::TaskSurrogate;
use crate::model::{LoadedModel, ModelFile, ResolvedChain};
use crate::nn::{CpuKernel, Denoiser, Reduced, ReducedGemm};
use crate::process::SamplerKind;
use crate::sampler::{load_scenes, CpuBackend, Method, ModelSpec, Modes, Request, Sampler, Scenes, Summary};
use crate::schedule::Spacing;
use crate::task::{task_with, Task};

/// The embedded default model (the toy2d recipe's), so `dmc sample` runs with no arguments.
pub const DEFAULT_MODEL: &[u8] =
    include_bytes!(concat!(env!("CARGO_MANIFEST_DIR"), "/assets/default-toy2d.safetensors"));

/// The name the default model goes by in summaries and metadata.
pub const DEFAULT_MODEL_NAME: &str = "<embedded toy2d>";

/// Load the model at `path`, or the embedded one; returns it with the name it is reported by.
pub fn load_model(path: Option<&Path>) -> Result<(LoadedModel, String)> {
    match path {
        Some(p) => Ok((ModelFile::load(p)?, p.display().to_string())),
        None => Ok((ModelFile::from_bytes(DEFAULT_MODEL)?, DEFAULT_MODEL_NAME.into())),
    }
}

/// Parse a comma-separated list of numbers given to `flag`.
pub fn parse_list<T: std::str::FromStr>(flag: &str, s: &str) -> Result<Vec<T>> {
    s.split(',')
        .map(|p| p.trim().parse::<T>().map_err(|_| Error::invalid(format!("{flag}: `{p}` is not a number"))))
        .collect()
}

/// Parse `--guidance-window A:B`.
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

/// Which engine runs the chain.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum BackendArg {
    /// A real GPU if there is one, else the CPU engine.
    Auto,
    /// The CPU engine.
    Cpu,
    /// A GPU adapter (any, software ones included); an error when there is none.
    Gpu,
}

/// The engine's arithmetic (docs/method.md, "Reduced precision").
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum PrecisionArg {
    /// f32 weights and arithmetic.
    F32,
    /// GEMM weights and inputs rounded to bfloat16, products summed in f32 (CPU engine only).
    Bf16,
    /// GEMM weights and inputs rounded to f16, products summed in f32 (CPU; GPU with SHADER_F16).
    F16,
}

impl PrecisionArg {
    /// The reduced type, `None` for f32.
    pub fn reduced(self) -> Option<Reduced> {
        match self {
            PrecisionArg::F32 => None,
            PrecisionArg::Bf16 => Some(Reduced::Bf16),
            PrecisionArg::F16 => Some(Reduced::F16),
        }
    }
}

/// `--cpu-kernel NAME` (an unknown name lists the allowed ones).
fn parse_cpu_kernel(s: &str) -> std::result::Result<CpuKernel, String> {
    CpuKernel::parse(s).map_err(|e| e.to_string())
}

/// The error of `--precision bf16` on a GPU.
const BF16_GPU: &str =
    "--precision bf16 runs on the CPU engine only (WGSL has no bf16 type): use --precision f16 on a GPU, or --backend cpu";

/// Engine flags shared by `dmc sample`, `dmc eval` and `dmc bench`.
#[derive(Args, Debug, Clone)]
pub struct EngineFlags {
    /// Engine: `auto` takes a real GPU if there is one, else the CPU engine.
    #[arg(long, value_enum, default_value_t = BackendArg::Auto)]
    pub backend: BackendArg,
    /// GPU adapter whose name contains this text (see `dmc devices`); implies a GPU backend.
    #[arg(long)]
    pub adapter: Option<String>,
    /// Arithmetic: f32, or GEMM weights and inputs rounded to bf16 / f16 with f32 sums (bf16 on the
    /// CPU engine only; `--backend auto` then takes the CPU).
    #[arg(long, value_enum, default_value_t = PrecisionArg::F32)]
    pub precision: PrecisionArg,
    /// CPU engine, --precision bf16 or f16: force this GEMM kernel instead of the CPU's best
    /// (portable, f16c, avx512-bf16, avx512-fp16, amx-bf16; `dmc devices` lists which run here;
    /// env DMC_CPU_KERNEL does the same). Implies the CPU engine.
    #[arg(long, value_name = "KERNEL", value_parser = parse_cpu_kernel)]
    pub cpu_kernel: Option<CpuKernel>,
    /// CPU threads [default: one per core].
    #[arg(long)]
    pub threads: Option<usize>,
    /// GPU engine: take the fixed default tile shapes instead of the adapter's tuned ones (chosen
    /// at first use on a real GPU from a small measured set and cached; `dmc devices --tune`
    /// measures again). Results are the same either way; this makes timings reproducible.
    #[arg(long)]
    pub no_tune: bool,
}

impl EngineFlags {
    /// The engine these flags name, and for `auto` a line saying which one it took.
    pub fn open(&self, model: &ModelFile) -> Result<(Box<dyn Backend>, Option<String>)> {
        crate::limits::check_threads(self.threads)?;
        let reduced = self.precision.reduced();
        if self.precision != PrecisionArg::F32 && matches!(model.meta.arch, crate::nn::ArchConfig::Unet1d(_))
        {
            return Err(Error::invalid(
                "--precision bf16 | f16 rounds the GEMM layers; the unet1d's convolutions have no reduced kernels: use --precision f32",
            ));
        }
        if let Some(k) = self.cpu_kernel {
            if reduced.is_none() {
                return Err(Error::invalid(format!(
                    "--cpu-kernel {k} chooses the CPU engine's bf16 / f16 GEMM: it needs --precision bf16 or f16"
                )));
            }
            if self.adapter.is_some() || self.backend == BackendArg::Gpu {
                return Err(Error::invalid(
                    "--cpu-kernel applies to the CPU engine; it cannot go with a GPU",
                ));
            }
        }
        let cpu = || -> Result<Box<dyn Backend>> {
            let mut net = Denoiser::<f32>::new(&model.meta.arch, &model.weights)?;
            if let Some(ty) = reduced {
                net = net.with_reduced(ReducedGemm::choose(ty, self.cpu_kernel, &|k| std::env::var(k).ok())?);
            }
            Ok(Box::new(CpuBackend::new(net, self.threads)?))
        };
        let precision = match self.precision {
            PrecisionArg::F32 => Precision::F32,
            PrecisionArg::F16 => Precision::F16,
            PrecisionArg::Bf16 if self.adapter.is_some() || self.backend == BackendArg::Gpu => {
                return Err(Error::invalid(BF16_GPU))
            }
            // only the CPU engine has bf16: --backend auto takes it
            PrecisionArg::Bf16 => {
                let b = cpu()?;
                let note = (self.backend == BackendArg::Auto)
                    .then(|| format!("backend: {} (auto: bf16 runs on the CPU engine only)", b.describe()));
                return Ok((b, note));
            }
        };
        if self.cpu_kernel.is_some() {
            return Ok((cpu()?, None));
        }
        let policy = if self.no_tune { TunePolicy::Fixed } else { TunePolicy::Auto };
        let gpu = |choice: AdapterChoice| -> Result<Option<(GpuBackend, Vec<String>)>> {
            let Some(mut b) = GpuBackend::open(&choice, &model.meta.arch, &model.weights, precision)? else {
                return Ok(None);
            };
            let warnings = b.tune(policy)?.warnings;
            Ok(Some((b, warnings)))
        };
        // the tile cache's warnings, one line each, ahead of the auto note
        let with = |warnings: Vec<String>, note: Option<String>| -> Option<String> {
            let lines: Vec<String> = warnings.into_iter().chain(note).collect();
            (!lines.is_empty()).then(|| lines.join("\n"))
        };
        if let Some(name) = &self.adapter {
            if self.backend == BackendArg::Cpu {
                return Err(Error::invalid("--adapter names a GPU; it cannot go with --backend cpu"));
            }
            let (b, w) = gpu(AdapterChoice::Named(name.clone()))?
                .ok_or_else(|| Error::Gpu(format!("no adapter matches `{name}`")))?;
            return Ok((Box::new(b), with(w, None)));
        }
        match self.backend {
            BackendArg::Cpu => Ok((cpu()?, None)),
            BackendArg::Gpu => {
                let (g, w) = gpu(AdapterChoice::Any)?.ok_or_else(|| Error::Gpu(NO_ADAPTER.into()))?;
                Ok((Box::new(g), with(w, None)))
            }
            BackendArg::Auto => match gpu(AdapterChoice::Auto)? {
                Some((g, w)) => {
                    let note = format!("backend: {} (auto)", g.describe());
                    Ok((Box::new(g), with(w, Some(note))))
                }
                None => {
                    let b = cpu()?;
                    let note = format!("backend: {} (auto: no real GPU adapter)", b.describe());
                    Ok((b, Some(note)))
                }
            },
        }
    }
}

/// Guidance flags shared by `dmc sample` and `dmc eval`.
#[derive(Args, Debug, Clone)]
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

/// The built-in task a model was trained on (maze at the model's horizon); `flag` starts the
/// error when the model names none.
pub fn model_task(model: &ModelFile, flag: &str) -> Result<Box<dyn Task>> {
    let name = model
        .meta
        .task
        .as_deref()
        .ok_or_else(|| Error::invalid(format!("{flag}: the model names no built-in task")))?;
    eval::task_for(name, None, model)
}

/// The reverse chain's flags, shared by `dmc sample` and `dmc eval` / `dmc bench`.
#[derive(Args, Debug, Clone)]
pub struct ChainFlags {
    /// Reverse update rule [default: the model's recorded sampler, else ddpm].
    #[arg(long, value_enum)]
    pub sampler: Option<SamplerKind>,
    /// Sampling steps S (1..=T) [default: the model's recorded steps, else all T].
    #[arg(long)]
    pub steps: Option<usize>,
    /// Placement of the S steps in 1..=T [default: the model's recorded spacing, else trailing].
    #[arg(long, value_enum)]
    pub spacing: Option<Spacing>,
    /// DDIM's eta in [0, 1] (0: deterministic) [default: the model's recorded one, else 0].
    #[arg(long)]
    pub eta_ddim: Option<f64>,
}

impl ChainFlags {
    /// The chain these flags ask for on `model`: each field the flag's, else the model's
    /// recorded sampler's (docs/formats.md, "Recorded sampler"), else the built-in default.
    pub fn resolve(&self, model: &ModelFile) -> ResolvedChain {
        ResolvedChain::resolve(
            self.sampler,
            self.steps,
            self.spacing,
            self.eta_ddim,
            model.meta.sampling.as_ref(),
        )
    }
}

/// Every flag that shapes a sampling request, `dmc sample`'s and `dmc.sample`'s.
#[derive(Args, Debug, Clone)]
pub struct SampleFlags {
    /// Model file (.safetensors) [default: the embedded toy2d model].
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// How modes are controlled.
    #[arg(long, value_enum, default_value_t = Method::Coupled)]
    pub method: Method,
    /// Guidance scale, window and iterations.
    #[command(flatten)]
    pub guidance: GuidanceFlags,
    /// The sampler, steps, spacing and DDIM eta of the chain.
    #[command(flatten)]
    pub chain: ChainFlags,
    /// One mode index I, or `all` for every mode [default: a mixture by the model's weights].
    #[arg(long)]
    pub mode: Option<String>,
    /// Trajectories (per scene): of mode I with --mode I, per mode with --mode all, else of the mixture.
    #[arg(short = 'n', long, default_value_t = 1000)]
    pub n: usize,
    /// Per-mode counts: one number for every mode, or a list `c0,c1,..` (one per mode).
    #[arg(long, conflicts_with_all = ["mode", "weights", "stratified"], allow_hyphen_values = true)]
    pub per_mode: Option<String>,
    /// Mixture weights `w1,w2,..` (normalised) [default: the model's label frequencies].
    #[arg(long, conflicts_with = "mode", allow_hyphen_values = true)]
    pub weights: Option<String>,
    /// Exact stratified quotas of the mixture instead of a random draw per trajectory.
    #[arg(long, conflicts_with = "mode")]
    pub stratified: bool,
    /// Scenes: safetensors with `ctx [S,M,C]`, `ctx_mask [S,M]` (and/or `cond [S,C]`), fed to the
    /// network as they are (not normalised); see docs/formats.md.
    #[arg(long)]
    pub context: Option<PathBuf>,
    /// Scenes held in memory instead of a `--context` file (the Python package's arrays,
    /// [`crate::sampler::scenes_from_arrays`]); no flag sets them.
    #[arg(skip)]
    pub scenes: Option<Scenes>,
    /// Pin the coordinates the model's task ties to the global condition (maze: the first and last
    /// positions to the start and goal of `cond`) after every reverse move.
    #[arg(long)]
    pub inpaint: bool,
    /// Clamp the network's xhat_0 to [-V, V] in normalised space.
    #[arg(long, allow_negative_numbers = true)]
    pub clip_x0: Option<f32>,
    /// Seed of all noise (Philox key).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Largest number of trajectories per engine call (memory use; never changes results).
    #[arg(long, default_value_t = 8192)]
    pub batch_size: usize,
    /// Which engine runs the request.
    #[command(flatten)]
    pub engine: EngineFlags,
}

/// [`SampleFlags`] as a command line of their own: how the Python package parses its keyword
/// arguments, so they mean, default and fail exactly as `dmc sample`'s flags do.
#[derive(Parser, Debug)]
#[command(name = "dmc sample", no_binary_name = true, disable_help_flag = true)]
pub struct SampleCommandLine {
    /// The flags.
    #[command(flatten)]
    pub flags: SampleFlags,
}

/// One run held in memory: what `dmc sample` writes to its output file, array by array.
#[derive(Clone, Debug)]
pub struct SampleArrays {
    /// `samples [N, D]` in data units, row-major.
    pub samples: Vec<f32>,
    /// `modes [N]`: each trajectory's mode.
    pub modes: Vec<i64>,
    /// `scene [N]`: each trajectory's scene (0 without context).
    pub scene: Vec<i64>,
    /// D.
    pub dim: usize,
    /// The model's name (its path, or the embedded model's name) and hash.
    pub model: String,
    /// The model file's hash.
    pub model_hash: String,
    /// The request as run.
    pub request: Request,
    /// What the run did and cost.
    pub summary: Summary,
    /// Which engine `--backend auto` took, when it chose.
    pub backend_note: Option<String>,
    /// The chain's settings, when some came from the model's recorded sampler.
    pub chain_note: Option<String>,
}

impl SampleFlags {
    /// The modes these flags ask for from a model with `k` modes.
    pub fn modes(&self, k: usize) -> Result<Modes> {
        if let Some(pm) = &self.per_mode {
            let v: Vec<usize> = parse_list("--per-mode", pm)?;
            return Ok(Modes::Counts(if v.len() == 1 { vec![v[0]; k] } else { v }));
        }
        Ok(match self.mode.as_deref() {
            Some("all") => Modes::Counts(vec![self.n; k]),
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
                c[i] = self.n;
                Modes::Counts(c)
            }
            None => Modes::Mixture {
                n: self.n,
                weights: self.weights.as_deref().map(|w| parse_list("--weights", w)).transpose()?,
                stratified: self.stratified,
            },
        })
    }

    /// The request these flags describe for `model` (the whole index space: no shard), scenes
    /// loaded; not yet checked against the model ([`crate::sampler::validate`] does that).
    pub fn request(&self, model: &ModelFile) -> Result<Request> {
        let mut req = Request::new(self.modes(model.prior.k)?);
        req.method = self.method;
        self.guidance.apply(&mut req)?;
        let chain = self.chain.resolve(model);
        req.sampler = chain.sampler;
        req.steps = chain.steps;
        req.spacing = chain.spacing;
        req.eta_ddim = chain.eta_ddim;
        req.seed = self.seed;
        req.clip_x0 = self.clip_x0;
        req.batch_size = self.batch_size;
        if self.inpaint {
            req.inpaint = Some(model_task(model, "--inpaint")?.inpaint_pairs().ok_or_else(|| {
                Error::invalid("--inpaint: the model's task has no condition to inpaint (only maze has)")
            })?);
        }
        req.scenes = match (&self.context, &self.scenes) {
            (Some(_), Some(_)) => {
                return Err(Error::invalid("give scenes as a --context file or as arrays, not both"))
            }
            (Some(p), None) => Some(load_scenes(p)?),
            (None, scenes) => scenes.clone(),
        };
        Ok(req)
    }

    /// The classifier task of `--method cg` (`None` for every other method).
    pub fn classifier_task(&self, model: &ModelFile) -> Result<Option<Box<dyn Task>>> {
        match self.method {
            Method::Cg => self.guidance.classifier_task(model).map(Some),
            _ => Ok(None),
        }
    }

    /// Load the model, run the whole request on the engine the flags name and keep the result
    /// in memory (the arrays `dmc sample` would write, bit for bit).
    pub fn sample(&self) -> Result<SampleArrays> {
        let (loaded, name) = load_model(self.model.as_deref())?;
        let model = &loaded.model;
        let req = self.request(model)?;
        let spec = ModelSpec::from_model(model)?;
        let planned = crate::sampler::validate(&spec, &req)?;
        let lay = planned.layout();
        let n = usize::try_from(lay.len())
            .map_err(|_| Error::invalid(format!("{} trajectories do not fit in memory", lay.len())))?;
        crate::limits::check_memory(
            "the samples in memory (request fewer trajectories)",
            crate::limits::bytes_of(&[n, spec.dim + 2], 8),
        )?;
        let task = self.classifier_task(model)?;
        let classifier = task.as_deref().map(TaskSurrogate::new);
        let (mut backend, backend_note) = self.engine.open(model)?;
        let (mut samples, mut modes, mut scene) = (vec![0f32; n * spec.dim], vec![0i64; n], vec![0i64; n]);
        let mut sampler = Sampler::new(&spec, backend.as_mut());
        if let Some(c) = &classifier {
            sampler = sampler.with_classifier(c);
        }
        let d = spec.dim;
        let summary = sampler.run_from(
            &planned,
            0,
            &mut |b| {
                let rows = b.modes.len();
                samples[b.start * d..(b.start + rows) * d].copy_from_slice(b.samples);
                modes[b.start..b.start + rows].copy_from_slice(b.modes);
                scene[b.start..b.start + rows].copy_from_slice(b.scene);
                Ok(())
            },
            &mut |_| {},
        )?;
        Ok(SampleArrays {
            samples,
            modes,
            scene,
            dim: d,
            model: name,
            model_hash: loaded.hash,
            request: req,
            summary,
            backend_note,
            chain_note: self.chain.resolve(model).note(),
        })
    }
}
