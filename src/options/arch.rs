//! The architecture flags `dmc init` and `dmc train` share ([`ArchFlags`]), the weight dtype
//! of a model file ([`DtypeArg`]) and the model file of an architecture, a prior and a schedule
//! ([`assemble`]).

use clap::{Args, ValueEnum};

use crate::error::{Error, Result};
use crate::model::{
    ModelFile, ModelMeta, Normalizer, PriorTensors, ScheduleMeta, WeightDtype, FORMAT_VERSION,
};
use crate::nn::{ArchConfig, MlpConfig, TransformerConfig, Unet1dConfig};
use crate::prior::Prior;

/// The denoiser architectures (`--arch`; docs/formats.md, "Model files").
#[derive(Clone, Copy, Debug, ValueEnum)]
#[allow(missing_docs)] // the variants' names are their documentation; a doc comment would become --help text
pub enum ArchKind {
    Mlp,
    Transformer,
    Unet1d,
}

/// The unet1d's level widths when `--block-channels` is not given (Diffuser's Maze2D network).
pub const UNET_BLOCK_CHANNELS: [usize; 3] = [32, 128, 256];

/// The weight dtype of a written model file (`--dtype`).
#[derive(Clone, Copy, Debug, ValueEnum)]
#[allow(missing_docs)] // as above
pub enum DtypeArg {
    F32,
    F16,
}

impl DtypeArg {
    /// The dtype the weights are stored in.
    pub fn weight_dtype(self) -> WeightDtype {
        match self {
            DtypeArg::F32 => WeightDtype::F32,
            DtypeArg::F16 => WeightDtype::F16,
        }
    }
}

/// Architecture flags shared by `dmc init` and `dmc train` (docs/formats.md, "Model files").
#[derive(Args, Debug, Clone)]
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
    /// unet1d: numbers per step C (the horizon is D / C) [default: 6 with --task maze].
    #[arg(long)]
    pub channels: Option<usize>,
    /// unet1d: the level widths c_0,c_1,... (diffusers' block_out_channels; each a multiple of
    /// 8; the horizon must be a multiple of 2^(levels-1)) [default: 32,128,256].
    #[arg(long, value_delimiter = ',')]
    pub block_channels: Option<Vec<usize>>,
    /// unet1d: residual blocks per block beyond the first, L_b [default: 1].
    #[arg(long)]
    pub layers_per_block: Option<usize>,
    /// unet1d: GroupNorm groups of the output block (divides c_0) [default: 8].
    #[arg(long)]
    pub norm_groups: Option<usize>,
}

fn need(v: Option<usize>, flag: &str, arch: &str) -> Result<usize> {
    v.ok_or_else(|| Error::invalid(format!("--arch {arch} needs {flag}")))
}

impl ArchFlags {
    /// The architecture these flags describe.
    pub fn config(&self) -> Result<ArchConfig> {
        let kind = self.arch.ok_or_else(|| Error::invalid("--arch mlp|transformer|unet1d is required"))?;
        let (name, others) = match kind {
            ArchKind::Mlp => ("mlp", [&self.transformer_flags()[..], &self.unet_flags()].concat()),
            ArchKind::Transformer => ("transformer", [&self.mlp_flags()[..], &self.unet_flags()].concat()),
            ArchKind::Unet1d => (
                "unet1d",
                [
                    &self.mlp_flags()[..],
                    &self.transformer_flags(),
                    &[(self.ratio, "--ratio"), (self.time_dim, "--time-dim")],
                ]
                .concat(),
            ),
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
            ArchKind::Unet1d => {
                let dim = need(self.dim, "--dim", "unet1d")?;
                let channels = need(self.channels, "--channels", "unet1d")?;
                if channels == 0 || dim % channels != 0 {
                    return Err(Error::invalid(format!(
                        "--channels {channels} must divide the dimension D = {dim} (the horizon is D / C)"
                    )));
                }
                ArchConfig::Unet1d(Unet1dConfig {
                    dim,
                    horizon: dim / channels,
                    channels,
                    block_out_channels: self.block_channels.clone().unwrap_or(UNET_BLOCK_CHANNELS.to_vec()),
                    layers_per_block: self.layers_per_block.unwrap_or(1),
                    norm_num_groups: self.norm_groups.unwrap_or(8),
                    cond_dim: self.cond_dim,
                    labels: self.labels,
                })
            }
        };
        arch.validate()?;
        Ok(arch)
    }

    /// The flags only the unet1d has, each with a value when given.
    fn unet_flags(&self) -> [(Option<usize>, &'static str); 4] {
        [
            (self.channels, "--channels"),
            (self.block_channels.as_ref().map(|v| v.len()), "--block-channels"),
            (self.layers_per_block, "--layers-per-block"),
            (self.norm_groups, "--norm-groups"),
        ]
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
                for (v, flag) in self.transformer_flags().into_iter().chain(self.unet_flags()) {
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
                for (v, flag) in self.mlp_flags().into_iter().chain(self.unet_flags()) {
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
            ArchConfig::Unet1d(mut c) => {
                let others = self.mlp_flags().into_iter().chain(self.transformer_flags());
                for (v, flag) in others.chain([(self.ratio, "--ratio"), (self.time_dim, "--time-dim")]) {
                    if v.is_some() {
                        return Err(wrong(flag, "unet1d"));
                    }
                }
                c.channels = self.channels.unwrap_or(c.channels);
                c.dim = self.dim.unwrap_or(c.dim);
                if c.channels == 0 || c.dim % c.channels != 0 {
                    return Err(Error::invalid(format!(
                        "--channels {} must divide the dimension D = {}",
                        c.channels, c.dim
                    )));
                }
                c.horizon = c.dim / c.channels;
                c.block_out_channels = self.block_channels.clone().unwrap_or(c.block_out_channels);
                c.layers_per_block = self.layers_per_block.unwrap_or(c.layers_per_block);
                c.norm_num_groups = self.norm_groups.unwrap_or(c.norm_num_groups);
                c.cond_dim = self.cond_dim.or(c.cond_dim);
                c.labels = self.labels.or(c.labels);
                ArchConfig::Unet1d(c)
            }
        };
        arch.validate()?;
        Ok(arch)
    }
}

/// The model file of an architecture, a prior and a schedule, with the given weights.
pub fn assemble(
    arch: ArchConfig,
    prior: &Prior,
    prior_json: serde_json::Value,
    schedule: ScheduleMeta,
    weights: crate::tensor::Weights,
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
