use std::path::PathBuf;

use clap::Args as ClapArgs;
use dmc::task::task_with;
use dmc::Result;

#[derive(ClapArgs, Debug)]
pub struct Args {
    /// Built-in task (toy2d, maze, drive).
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
    /// Output: a .safetensors file, or a directory (of .npy files) when the name has no extension.
    #[arg(short, long)]
    output: PathBuf,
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
    eprintln!(
        "wrote {} samples of {} (D = {}) to {}; per mode {counts:?}",
        data.len(),
        a.task,
        data.dim,
        a.output.display()
    );
    Ok(())
}
