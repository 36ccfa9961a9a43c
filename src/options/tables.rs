//! `dmc prior` and `dmc schedule` as library types: their flags and the JSON objects their
//! `--json` prints (what the Python package's `dmc.prior` and `dmc.schedule` return), and
//! `dmc.load`'s description of a model file.

use clap::{Args, Parser};
use serde_json::{json, Value};

use crate::error::Result;
use crate::model::LoadedModel;
use crate::prior::{Embedding, Prior, PriorSpec, SigmaChoice, SigmaRule};
use crate::schedule::{Schedule, ScheduleKind, ShiftKind, Spacing};

/// Prior flags shared by `dmc prior`, `dmc init` and `dmc train`.
#[derive(Args, Debug, Clone)]
pub struct PriorFlags {
    /// Number of modes k (>= 2).
    #[arg(long)]
    pub modes: usize,
    /// Radius delta: every mode mean has |mu| = delta.
    #[arg(long, default_value_t = 1.0, allow_negative_numbers = true)]
    pub delta: f64,
    /// Placement of the means [default: pad if k <= D, helmert if k = D+1, else sphere].
    #[arg(long, value_enum)]
    pub embedding: Option<Embedding>,
    /// The components' scale sigma [default: 1].
    #[arg(long, conflicts_with = "sigma_rule", allow_negative_numbers = true)]
    pub sigma: Option<f64>,
    /// Choose sigma as the largest the rule allows at --confidence.
    #[arg(long, value_enum)]
    pub sigma_rule: Option<SigmaRule>,
    /// Confidence level c of the chi-square ball, for the rule and the report.
    #[arg(long, default_value_t = 0.95)]
    pub confidence: f64,
}

impl PriorFlags {
    /// The library spec for data dimension `dim` and a seed (used by `spread` and `sphere`).
    pub fn spec(&self, dim: usize, seed: u64) -> PriorSpec {
        let mut s = PriorSpec::new(self.modes, dim, self.delta);
        s.embedding = self.embedding;
        s.sigma = match self.sigma_rule {
            Some(r) => SigmaChoice::Rule(r),
            None => SigmaChoice::Given(self.sigma.unwrap_or(1.0)),
        };
        s.confidence = self.confidence;
        s.seed = seed;
        s
    }
}

/// `dmc prior`'s flags: a prior in a data dimension.
#[derive(Args, Debug, Clone)]
pub struct PriorCommand {
    /// The prior.
    #[command(flatten)]
    pub prior: PriorFlags,
    /// Data dimension D.
    #[arg(long)]
    pub dim: usize,
    /// Seed of the `spread` map and the `sphere` repulsion start.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
}

/// [`PriorCommand`] as a command line of its own (the Python package's `dmc.prior`).
#[derive(Parser, Debug)]
#[command(name = "dmc prior", no_binary_name = true, disable_help_flag = true)]
pub struct PriorCommandLine {
    /// The flags.
    #[command(flatten)]
    pub flags: PriorCommand,
}

impl PriorCommand {
    /// The prior, the spec it was built from and the embedding it used.
    pub fn build(&self) -> Result<(Prior, PriorSpec, Embedding)> {
        let spec = self.prior.spec(self.dim, self.seed);
        let prior = Prior::build(&spec)?;
        let emb = spec.embedding.unwrap_or(Embedding::default_for(spec.modes, spec.dim));
        Ok((prior, spec, emb))
    }

    /// The prior and its separation report as one JSON object (`dmc prior --json`).
    pub fn json(&self) -> Result<Value> {
        let (prior, spec, emb) = self.build()?;
        let sep = prior.separation(spec.confidence)?;
        Ok(json!({
            "modes": prior.modes(),
            "dim": prior.dim(),
            "delta": spec.delta,
            "embedding": emb,
            "means": prior.means,
            "sigmas": prior.sigmas,
            "weights": prior.weights,
            "pairwise": sep.pairs,
            "min_distance": sep.min_distance,
            "confidence": sep.confidence,
            "chi2": { "exact": sep.chi2_exact, "wilson_hilferty": sep.chi2_wilson_hilferty },
            "rules": sep.rules,
            "worst_pair": sep.worst_pair,
            "worst_bayes_error": sep.worst_pair.as_ref().map(|p| p.bayes_error),
        }))
    }
}

/// `dmc schedule`'s flags.
#[derive(Args, Debug, Clone)]
pub struct ScheduleCommand {
    /// Number of training steps T (>= 1).
    #[arg(long, default_value_t = 1000)]
    pub train_steps: usize,
    /// Beta schedule.
    #[arg(long, value_enum, default_value_t = ScheduleKind::Linear)]
    pub schedule: ScheduleKind,
    /// Sampling steps S (1..=T); all T when absent.
    #[arg(long)]
    pub steps: Option<usize>,
    /// Placement of the S sampling steps in 1..=T.
    #[arg(long, value_enum, default_value_t = Spacing::Trailing)]
    pub spacing: Spacing,
    /// How the mode shift m_t = f_t mu grows: eta (the paper's, f_t = eta_t / eta_T) or revert
    /// (mean-reverting, f_t = (1 - sqrt(abar_t)) / (1 - sqrt(abar_T))).
    #[arg(long, value_enum, default_value_t = ShiftKind::Eta)]
    pub shift_schedule: ShiftKind,
}

/// [`ScheduleCommand`] as a command line of its own (the Python package's `dmc.schedule`).
#[derive(Parser, Debug)]
#[command(name = "dmc schedule", no_binary_name = true, disable_help_flag = true)]
pub struct ScheduleCommandLine {
    /// The flags.
    #[command(flatten)]
    pub flags: ScheduleCommand,
}

impl ScheduleCommand {
    /// The schedule and its sampling timesteps (1-based).
    pub fn build(&self) -> Result<(Schedule, Vec<usize>)> {
        let s = Schedule::new(self.schedule, self.train_steps)?.with_shift(self.shift_schedule);
        let ts = s.timesteps(self.steps.unwrap_or(s.train_steps()), self.spacing)?;
        Ok((s, ts))
    }

    /// The tables indexed by t = 1..T and the timesteps, as one JSON object (`dmc schedule --json`).
    pub fn json(&self) -> Result<Value> {
        let (s, ts) = self.build()?;
        let col = |f: &dyn Fn(usize) -> f64| (1..=s.train_steps()).map(f).collect::<Vec<f64>>();
        Ok(json!({
            "schedule": self.schedule,
            "train_steps": s.train_steps(),
            "spacing": self.spacing,
            "betas": col(&|t| s.beta(t)),
            "alphas_cumprod": col(&|t| s.abar(t)),
            "eta": col(&|t| s.eta(t)),
            "shift": self.shift_schedule,
            "shift_fraction": col(&|t| s.shift_fraction(t)),
            "c0": col(&|t| s.c0(t)),
            "c1": col(&|t| s.c1(t)),
            "cmu": col(&|t| s.cmu(t)),
            "posterior_variance": col(&|t| s.posterior_variance(t)),
            "timesteps": ts,
        }))
    }
}

/// A model file described as JSON (the Python package's `dmc.load`): its metadata, the prior's
/// and the normaliser's tensors, its hash and its name.
pub fn model_json(loaded: &LoadedModel, name: &str) -> Value {
    let m = &loaded.model;
    let d = m.meta.arch.dim();
    let means: Vec<&[f32]> = m.prior.means.chunks(d.max(1)).collect();
    json!({
        "name": name,
        "hash": loaded.hash,
        "dim": d,
        "modes": m.prior.k,
        "config": m.meta.arch,
        "schedule": m.meta.schedule,
        "prediction": m.meta.prediction,
        "task": m.meta.task,
        "label_names": m.meta.label_names,
        "prior": { "means": means, "sigmas": m.prior.sigmas, "weights": m.prior.weights, "spec": m.meta.prior },
        "normalizer": { "kind": m.meta.normalizer, "shift": m.normalizer.shift, "scale": m.normalizer.scale },
        "metadata": m.meta,
    })
}
