//! `dmc merge -o OUT SHARD...`: the shards of one request into one output (`dmc::merge`).

use std::path::PathBuf;
use std::time::Instant;

use clap::Args as ClapArgs;
use dmc::merge::{expand_inputs, Merge};
use dmc::Result;
use serde_json::json;

use super::progress::{LogFlags, Progress};

#[derive(ClapArgs, Debug)]
pub struct Args {
    /// The shards: output files (.safetensors, or .npy with their sidecars), directories (every
    /// output in them) or quoted glob patterns ('shards/*.safetensors'), in any order.
    #[arg(required = true, value_name = "SHARD")]
    inputs: Vec<PathBuf>,
    /// The merged output: .safetensors or .npy (+ sidecars), written under a temporary name and
    /// renamed when complete.
    #[arg(short, long)]
    output: PathBuf,
    /// Print a JSON summary on stdout.
    #[arg(long)]
    json: bool,
    #[command(flatten)]
    log: LogFlags,
}

pub fn run(a: Args) -> Result<()> {
    a.log.check()?;
    let t0 = Instant::now();
    let inputs = expand_inputs(&a.inputs, &a.output)?;
    let merge = Merge::plan(&inputs)?;
    for (p, r) in merge.inputs() {
        a.log.detail(format!("{}: trajectories {}..{} of {}", p.display(), r.start, r.end, r.total));
    }
    let progress = Progress::new(&a.log, a.json, "trajectories", merge.total(), 0);
    let result = merge.write(&a.output, &mut |done| progress.set(done));
    progress.finish();
    result?;
    let seconds = t0.elapsed().as_secs_f64();
    if a.json {
        let meta = merge.metadata();
        let v = json!({
            "output": a.output,
            "shards": inputs.len(),
            "trajectories": merge.total(),
            "model_hash": meta.get("model_hash"),
            "seed": meta.get("seed"),
            "seconds": seconds,
            "peak_rss_bytes": super::sample_cmd::peak_rss_bytes(),
        });
        super::out::line(format_args!("{v}"));
    } else {
        a.log.info(format!(
            "merged {} shards ({} trajectories) into {} in {seconds:.2} s",
            inputs.len(),
            merge.total(),
            a.output.display()
        ));
    }
    Ok(())
}
