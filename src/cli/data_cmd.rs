use std::path::PathBuf;

use clap::Args as ClapArgs;
use dmc::task::task_with;
use dmc::Result;

#[derive(ClapArgs, Debug)]
pub struct Args {
    /// Built-in task (toy2d, maze, drive, or drive's other representations drive-xy,
    /// drive-smooth, drive-states; each drive task with the suffix -routes has the ego's
    /// candidate routes among its context tokens, e.g. drive-routes, and with the suffix -yield,
    /// after any -routes, scenes whose ego yields to the traffic, e.g. drive-states-yield).
    #[arg(long)]
    task: String,
    /// Number of samples.
    #[arg(short = 'n', long, default_value_t = 20000)]
    n: usize,
    /// maze: plan horizon H (D = 6 H) [default: 128].
    #[arg(long)]
    horizon: Option<usize>,
    /// Seed of the generator.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Output: a .safetensors file, or a directory (of .npy files) when the name has no extension
    /// (tensors and dtypes: docs/formats.md).
    #[arg(short, long)]
    output: PathBuf,
    /// Print a JSON summary on stdout.
    #[arg(long)]
    json: bool,
}

pub fn run(a: Args) -> Result<()> {
    let task = task_with(&a.task, a.horizon)?;
    if a.n == 0 {
        return Err(dmc::Error::invalid("-n must be at least 1"));
    }
    dmc::task::check_data_size(task.as_ref(), a.n, "-n")?;
    let data = task.generate(a.n, a.seed)?;
    if a.output.extension().is_some() {
        data.save(&a.output)?;
    } else {
        data.save_npy_dir(&a.output)?;
    }
    let counts = data.mode_counts();
    if a.json {
        let tensors: Vec<&str> = ["x", "labels"]
            .into_iter()
            .chain(data.ctx.as_ref().map(|_| "ctx"))
            .chain(data.ctx_mask.as_ref().map(|_| "ctx_mask"))
            .chain(data.cond.as_ref().map(|_| "cond"))
            .chain(data.extra.keys().map(String::as_str))
            .collect();
        super::out::line(serde_json::json!({
            "output": a.output, "task": a.task, "samples": data.len(), "dim": data.dim, "modes": data.k,
            "label_names": data.label_names, "counts_per_mode": counts, "seed": a.seed, "tensors": tensors,
        }));
        return Ok(());
    }
    eprintln!(
        "wrote {} samples of {} (D = {}) to {}; per mode {counts:?}",
        data.len(),
        a.task,
        data.dim,
        a.output.display()
    );
    Ok(())
}
