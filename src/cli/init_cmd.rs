use std::path::PathBuf;

use clap::{Args as ClapArgs, ValueEnum};
use dmc::model::{ModelFile, ModelMeta, Normalizer, PriorTensors, ScheduleMeta, WeightDtype, FORMAT_VERSION};
use dmc::nn::{init_weights, ArchConfig, MlpConfig, TransformerConfig};
use dmc::prior::{Embedding, Prior};
use dmc::process::Prediction;
use dmc::schedule::{ScheduleKind, ShiftKind};
use dmc::{Error, Result};
use serde_json::json;

use super::prior_cmd::PriorFlags;

#[derive(Clone, Copy, Debug, ValueEnum)]
pub enum ArchKind {
    Mlp,
    Transformer,
}

#[derive(Clone, Copy, Debug, ValueEnum)]
pub enum DtypeArg {
    F32,
    F16,
}

/// Architecture flags shared by `dmc init` and `dmc train` (docs/formats.md, "Model files").
#[derive(ClapArgs, Debug, Clone)]
pub struct ArchFlags {
    /// Denoiser architecture.
    #[arg(long, value_enum)]
    pub arch: Option<ArchKind>,
    /// Data dimension D (`dmc train`: the data's by default).
    #[arg(long)]
    pub dim: Option<usize>,
    /// mlp: hidden width H.
    #[arg(long)]
    pub hidden: Option<usize>,
    /// mlp: residual blocks B.
    #[arg(long)]
    pub blocks: Option<usize>,
    /// Hidden-layer ratio r of each MLP [default: 2 for mlp, 4 for transformer].
    #[arg(long)]
    pub ratio: Option<usize>,
    /// Width E of the sinusoidal time embedding (even) [default: 64, or the recipe's].
    #[arg(long)]
    pub time_dim: Option<usize>,
    /// Width C of a global condition per row (`cond_proj`: added to the mlp's hidden state, or to
    /// the transformer's time token).
    #[arg(long)]
    pub cond_dim: Option<usize>,
    /// A label embedding for K labels (conditional models, the CFG baseline); K must equal --modes.
    #[arg(long)]
    pub labels: Option<usize>,
    /// transformer: tokens P (D is split into P chunks of D/P numbers).
    #[arg(long)]
    pub tokens: Option<usize>,
    /// transformer: width W.
    #[arg(long)]
    pub width: Option<usize>,
    /// transformer: attention heads h (divides W).
    #[arg(long)]
    pub heads: Option<usize>,
    /// transformer: layers N.
    #[arg(long)]
    pub layers: Option<usize>,
    /// transformer: features C of a context token (enables cross-attention).
    #[arg(long)]
    pub ctx_dim: Option<usize>,
    /// transformer: context encoder layers Ne [default: 0, or the recipe's].
    #[arg(long)]
    pub ctx_layers: Option<usize>,
}

fn need(v: Option<usize>, flag: &str, arch: &str) -> Result<usize> {
    v.ok_or_else(|| Error::invalid(format!("--arch {arch} needs {flag}")))
}

impl ArchFlags {
    /// The architecture these flags describe.
    pub fn config(&self) -> Result<ArchConfig> {
        let kind = self.arch.ok_or_else(|| Error::invalid("--arch mlp|transformer is required"))?;
        let (name, others) = match kind {
            ArchKind::Mlp => ("mlp", self.transformer_flags().to_vec()),
            ArchKind::Transformer => ("transformer", self.mlp_flags().to_vec()),
        };
        if let Some((_, flag)) = others.iter().find(|(v, _)| v.is_some()) {
            return Err(Error::invalid(format!("{flag} is not an option of --arch {name}")));
        }
        let arch = match kind {
            ArchKind::Mlp => ArchConfig::Mlp(MlpConfig {
                dim: need(self.dim, "--dim", "mlp")?,
                hidden: need(self.hidden, "--hidden", "mlp")?,
                blocks: need(self.blocks, "--blocks", "mlp")?,
                ratio: self.ratio.unwrap_or(2),
                time_dim: self.time_dim.unwrap_or(64),
                cond_dim: self.cond_dim,
                labels: self.labels,
            }),
            ArchKind::Transformer => ArchConfig::Transformer(TransformerConfig {
                dim: need(self.dim, "--dim", "transformer")?,
                tokens: need(self.tokens, "--tokens", "transformer")?,
                width: need(self.width, "--width", "transformer")?,
                heads: need(self.heads, "--heads", "transformer")?,
                layers: need(self.layers, "--layers", "transformer")?,
                ratio: self.ratio.unwrap_or(4),
                time_dim: self.time_dim.unwrap_or(64),
                ctx_dim: self.ctx_dim,
                ctx_layers: self.ctx_layers.unwrap_or(0),
                cond_dim: self.cond_dim,
                labels: self.labels,
            }),
        };
        arch.validate()?;
        Ok(arch)
    }

    /// The flags only the mlp has, each with its value.
    fn mlp_flags(&self) -> [(Option<usize>, &'static str); 2] {
        [(self.hidden, "--hidden"), (self.blocks, "--blocks")]
    }

    /// The flags only the transformer has, each with its value.
    fn transformer_flags(&self) -> [(Option<usize>, &'static str); 6] {
        [
            (self.tokens, "--tokens"),
            (self.width, "--width"),
            (self.heads, "--heads"),
            (self.layers, "--layers"),
            (self.ctx_dim, "--ctx-dim"),
            (self.ctx_layers, "--ctx-layers"),
        ]
    }

    /// A recipe's architecture with every flag given here put in its place (`dmc train --task
    /// NAME --width 128`). A flag of the other kind is an error naming it: changing the kind
    /// means describing the whole network with `--arch`.
    pub fn override_recipe(&self, base: ArchConfig, recipe: &str) -> Result<ArchConfig> {
        let wrong = |flag: &str, kind: &str| {
            Error::invalid(format!(
                "{flag} is not an option of the {recipe} recipe's {kind} (give --arch and the \
                 whole architecture to change its kind)"
            ))
        };
        let arch = match base {
            ArchConfig::Mlp(mut c) => {
                for (v, flag) in self.transformer_flags() {
                    if v.is_some() {
                        return Err(wrong(flag, "mlp"));
                    }
                }
                c.dim = self.dim.unwrap_or(c.dim);
                c.hidden = self.hidden.unwrap_or(c.hidden);
                c.blocks = self.blocks.unwrap_or(c.blocks);
                c.ratio = self.ratio.unwrap_or(c.ratio);
                c.time_dim = self.time_dim.unwrap_or(c.time_dim);
                c.cond_dim = self.cond_dim.or(c.cond_dim);
                c.labels = self.labels.or(c.labels);
                ArchConfig::Mlp(c)
            }
            ArchConfig::Transformer(mut c) => {
                for (v, flag) in self.mlp_flags() {
                    if v.is_some() {
                        return Err(wrong(flag, "transformer"));
                    }
                }
                c.dim = self.dim.unwrap_or(c.dim);
                c.tokens = self.tokens.unwrap_or(c.tokens);
                c.width = self.width.unwrap_or(c.width);
                c.heads = self.heads.unwrap_or(c.heads);
                c.layers = self.layers.unwrap_or(c.layers);
                c.ratio = self.ratio.unwrap_or(c.ratio);
                c.time_dim = self.time_dim.unwrap_or(c.time_dim);
                c.ctx_dim = self.ctx_dim.or(c.ctx_dim);
                c.ctx_layers = self.ctx_layers.unwrap_or(c.ctx_layers);
                c.cond_dim = self.cond_dim.or(c.cond_dim);
                c.labels = self.labels.or(c.labels);
                ArchConfig::Transformer(c)
            }
        };
        arch.validate()?;
        Ok(arch)
    }
}

#[derive(ClapArgs, Debug)]
pub struct Args {
    #[command(flatten)]
    arch: ArchFlags,
    #[command(flatten)]
    prior: PriorFlags,
    /// Beta schedule.
    #[arg(long, value_enum, default_value_t = ScheduleKind::Linear)]
    schedule: ScheduleKind,
    /// How the mode shift m_t grows with t: eta (the paper's) or revert (mean-reverting,
    /// monotone); see `dmc train --help`.
    #[arg(long, value_enum, default_value_t = ShiftKind::Eta)]
    shift_schedule: ShiftKind,
    /// Training steps T of the schedule.
    #[arg(long, default_value_t = 1000)]
    train_steps: usize,
    /// Seed of the weights (and of `spread`/`sphere` priors).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Weight dtype in the file.
    #[arg(long, value_enum, default_value_t = DtypeArg::F32)]
    dtype: DtypeArg,
    /// What the network's output means: the clean sample (x0, the paper's), the noise (eps),
    /// the velocity (v) or edm (a skip and output scaling for data of spread --sigma-data);
    /// samplers convert it to x0 (stored as the metadata key `prediction`).
    #[arg(long, value_enum, default_value_t = Prediction::X0)]
    prediction: Prediction,
    /// The y-space spread an edm network is preconditioned for (needs --prediction edm)
    /// [default: 1 / sigma, the spread of unit-variance data].
    #[arg(long, value_name = "S")]
    sigma_data: Option<f64>,
    /// Output model file (.safetensors; tensors and metadata: docs/formats.md).
    #[arg(short, long)]
    output: PathBuf,
    /// Print a JSON summary on stdout.
    #[arg(long)]
    json: bool,
}

/// The `prior` metadata object for a geometric prior.
pub fn prior_meta(flags: &PriorFlags, dim: usize, seed: u64, prior: &Prior) -> serde_json::Value {
    let emb = flags.embedding.unwrap_or(Embedding::default_for(flags.modes, dim));
    json!({
        "kind": if emb == Embedding::Sphere { "sphere" } else { "simplex" },
        "embedding": emb,
        "delta": flags.delta,
        "sigma": prior.sigmas[0],
        "sigma_rule": flags.sigma_rule,
        "confidence": flags.confidence,
        "seed": seed,
    })
}

/// The model file of an architecture, a prior and a schedule, with the given weights.
pub fn assemble(
    arch: ArchConfig,
    prior: &Prior,
    prior_json: serde_json::Value,
    schedule: ScheduleMeta,
    weights: dmc::tensor::Weights,
    normalizer: Normalizer,
) -> ModelFile {
    let k = prior.modes();
    ModelFile {
        meta: ModelMeta {
            format_version: FORMAT_VERSION,
            arch,
            schedule,
            prior: prior_json,
            label_names: Vec::new(),
            task: None,
            training: None,
            normalizer: if normalizer.is_identity() { "identity".into() } else { "standard".into() },
            prediction: Default::default(),
            sigma_data: None,
            sampling: None,
            distilled_steps: None,
        },
        weights,
        prior: PriorTensors {
            means: prior.means.iter().flatten().map(|&v| v as f32).collect(),
            k,
            sigmas: prior.sigmas.iter().map(|&v| v as f32).collect(),
            weights: prior.weights.iter().map(|&v| v as f32).collect(),
        },
        normalizer,
    }
}

pub fn run(a: Args) -> Result<()> {
    let arch = a.arch.config()?;
    let dim = arch.dim();
    if let Some(k) = arch.labels() {
        if k != a.prior.modes {
            return Err(Error::invalid(format!("--labels {k} must equal --modes {}", a.prior.modes)));
        }
    }
    dmc::schedule::Schedule::new(a.schedule, a.train_steps)?;
    let prior = Prior::build(&a.prior.spec(dim, a.seed))?;
    let weights = init_weights(&arch, a.seed);
    let pj = prior_meta(&a.prior, dim, a.seed, &prior);
    let mut model = assemble(
        arch,
        &prior,
        pj,
        ScheduleMeta { kind: a.schedule, train_steps: a.train_steps, shift: a.shift_schedule },
        weights,
        Normalizer::identity(dim),
    );
    model.meta.prediction = a.prediction;
    // the unit-variance default for edm; checked here so that a bad value is a usage error
    let default = a.prediction.uses_sigma_data().then(|| 1.0 / prior.sigmas[0]);
    model.meta.sigma_data = a.sigma_data.or(default);
    if let Some(msg) = a.prediction.sigma_data_problem(model.meta.sigma_data, "--sigma-data") {
        return Err(Error::invalid(msg));
    }
    let dtype = match a.dtype {
        DtypeArg::F32 => WeightDtype::F32,
        DtypeArg::F16 => WeightDtype::F16,
    };
    model.save(&a.output, dtype)?;
    let params: usize = model.weights.values().map(|t| t.len()).sum();
    let loaded = ModelFile::load(&a.output)?;
    if a.json {
        super::out::line(json!({
            "output": a.output, "model_hash": loaded.hash, "parameters": params, "dim": dim,
            "modes": model.prior.k, "arch": model.meta.arch, "prediction": model.meta.prediction,
        }));
    } else {
        eprintln!("wrote {} ({params} parameters, {})", a.output.display(), loaded.hash);
    }
    Ok(())
}
