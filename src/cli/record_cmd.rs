//! `dmc record-sampler`: set (or clear) the sampler a model file recommends, in place or into a
//! copy, without touching its tensors.

use std::path::PathBuf;

use clap::Args as ClapArgs;
use dmc::model::{with_sampling, SamplingMeta};
use dmc::{Error, Result};

#[derive(ClapArgs, Debug)]
pub struct Args {
    /// The model file.
    model: PathBuf,
    /// The sampler to record, `SAMPLER:STEPS[:SPACING]` (e.g. `dpm++2m:20:trailing`).
    #[arg(value_name = "SAMPLER:STEPS[:SPACING]", required_unless_present = "clear")]
    sampler: Option<String>,
    /// Remove the recorded sampler instead.
    #[arg(long, conflicts_with = "sampler")]
    clear: bool,
    /// Write the result here instead of replacing the model file.
    #[arg(short, long)]
    output: Option<PathBuf>,
}

pub fn run(a: Args) -> Result<()> {
    let bytes = dmc::limits::read_safetensors(&a.model)?;
    let record = match &a.sampler {
        Some(s) => Some(SamplingMeta::parse_spec("SAMPLER:STEPS[:SPACING]", s)?),
        None => None,
    };
    let t_max = dmc::model::ModelFile::from_bytes(&bytes)
        .map_err(|e| match e {
            Error::Model(m) => Error::Model(format!("{}: {m}", a.model.display())),
            other => other,
        })?
        .model
        .meta
        .schedule
        .train_steps;
    if let Some(r) = &record {
        r.validate(t_max).map_err(|e| match e {
            Error::Model(m) => Error::invalid(format!("`{}`: {m}", a.sampler.as_deref().unwrap_or_default())),
            other => other,
        })?;
    }
    let out = with_sampling(&bytes, record.as_ref())?;
    let path = a.output.as_ref().unwrap_or(&a.model);
    dmc::output::write_file_atomic(path, &out)?;
    let hash = dmc::model::file_hash(&out);
    match &record {
        Some(r) => eprintln!(
            "recorded {} in {} ({hash})",
            serde_json::to_string(r).unwrap_or_default(),
            path.display()
        ),
        None => eprintln!("cleared the recorded sampler of {} ({hash})", path.display()),
    }
    Ok(())
}
