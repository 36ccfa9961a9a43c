use std::path::PathBuf;

use clap::Args as ClapArgs;
use dmc::model::{ModelFile, Normalizer, ScheduleMeta};
use dmc::nn::init_weights;
use dmc::options::arch::{assemble, ArchFlags, DtypeArg};
use dmc::prior::{Embedding, Prior};
use dmc::process::Prediction;
use dmc::schedule::{ScheduleKind, ShiftKind};
use dmc::{Error, Result};
use serde_json::json;

use super::prior_cmd::PriorFlags;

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
    model.save(&a.output, a.dtype.weight_dtype())?;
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
