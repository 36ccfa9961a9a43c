//! Subcommands. Each parses into a library request and prints the result; errors become one
//! line on stderr with exit code 2 (usage) or 1 (runtime).

mod bench_cmd;
mod data_cmd;
mod distill_cmd;
mod eval_cmd;
mod init_cmd;
mod merge_cmd;
mod out;
mod prior_cmd;
mod progress;
mod record_cmd;
mod sample_cmd;
mod sample_out;
mod schedule_cmd;
mod train_cmd;

use std::path::PathBuf;

use clap::{CommandFactory, Parser, Subcommand};
use dmc::Result;

/// Where `--help` sends a reader for what the flags mean.
const DOCS: &str = "The method (the coupled process, samplers, guidance, prediction types, determinism) is \
explained in docs/method.md and every file dmc reads or writes in docs/formats.md, in the dmc \
repository; README.md has worked examples.";

/// Controllable trajectory generation with diffusion modal coupling.
#[derive(Parser, Debug)]
#[command(name = "dmc", version, about, long_about = None, propagate_version = true, after_help = DOCS)]
pub struct Cli {
    #[command(subcommand)]
    command: Command,
}

// One value per process, parsed once: the size difference between variants does not matter.
#[allow(clippy::large_enum_variant)]
#[derive(Subcommand, Debug)]
enum Command {
    /// Generate trajectories for chosen modes (docs/method.md, "Sampling"; outputs: docs/formats.md).
    #[command(after_help = DOCS)]
    Sample(sample_cmd::Args),
    /// Print a noise schedule's tables and a sampling subsequence (docs/method.md, "The schedule").
    Schedule(schedule_cmd::Args),
    /// Build a mixture prior and print its geometry and separation report (docs/method.md, "The prior").
    Prior(prior_cmd::Args),
    /// Train a denoiser with the modal-coupled (or a baseline) objective (docs/method.md, "Training").
    #[command(after_help = DOCS)]
    Train(train_cmd::Args),
    /// List the CPU engine's GEMM kernels (which run on this CPU, which `--precision bf16 | f16`
    /// takes) and the GPU adapters wgpu sees, with features and limits.
    Devices(DevicesArgs),
    /// Export a built-in task's data set (x, labels, ctx, ...) for other tools.
    Data(data_cmd::Args),
    /// Progressive distillation: halve a model's deterministic DDIM steps round by round down to
    /// --to, into a student that records its sampler (docs/method.md, "Progressive distillation").
    Distill(distill_cmd::Args),
    /// Sample every mode of a model and score it with a task's metrics (and a plot).
    Eval(eval_cmd::Args),
    /// Compare coupling with classifier and classifier-free guidance on a task: one table.
    Bench(bench_cmd::Args),
    /// Write a model with seeded random weights of a given architecture (benchmarks, interop).
    Init(init_cmd::Args),
    /// Assemble the shards of one `dmc sample` request into one output, in global index order.
    Merge(merge_cmd::Args),
    /// Record the sampler a model recommends (`SAMPLER:STEPS[:SPACING]`) in its metadata, or
    /// clear it; the tensors are kept byte for byte (docs/formats.md, "Recorded sampler").
    RecordSampler(record_cmd::Args),
    /// Print a shell completion script (e.g. `dmc completions bash > /etc/bash_completion.d/dmc`).
    Completions(CompletionsArgs),
    /// Print the manual page (roff), or write one page per command to --dir.
    Man(ManArgs),
}

#[derive(clap::Args, Debug)]
struct CompletionsArgs {
    /// The shell to complete for.
    #[arg(value_enum)]
    shell: clap_complete::Shell,
}

#[derive(clap::Args, Debug)]
struct ManArgs {
    /// Write `dmc.1` and `dmc-COMMAND.1` for every command into this directory instead.
    #[arg(long)]
    dir: Option<PathBuf>,
}

fn completions(a: CompletionsArgs) -> Result<()> {
    let mut out = Vec::new();
    clap_complete::generate(a.shell, &mut Cli::command(), "dmc", &mut out);
    out::bytes(&out);
    Ok(())
}

/// The roff page of `cmd` and its file name (`dmc.1`, `dmc-sample.1`).
fn man_page(cmd: clap::Command) -> Result<(String, Vec<u8>)> {
    let man = clap_mangen::Man::new(cmd);
    let mut page = Vec::new();
    man.render(&mut page).map_err(|e| dmc::Error::invalid(format!("man: {e}")))?;
    Ok((man.get_filename(), page))
}

fn man(a: ManArgs) -> Result<()> {
    // built, so every command knows its display name (`dmc-sample`)
    let mut cmd = Cli::command().disable_help_subcommand(true);
    cmd.build();
    let Some(dir) = a.dir else {
        out::bytes(&man_page(cmd)?.1);
        return Ok(());
    };
    std::fs::create_dir_all(&dir).map_err(|e| dmc::Error::io(&dir, e))?;
    let pages: Vec<clap::Command> = cmd.get_subcommands().cloned().chain([cmd.clone()]).collect();
    for page in pages {
        let (name, bytes) = man_page(page)?;
        dmc::output::write_file_atomic(&dir.join(name), &bytes)?;
    }
    eprintln!("wrote dmc.1 and {} command pages to {}", cmd.get_subcommands().count(), dir.display());
    Ok(())
}

#[derive(clap::Args, Debug)]
struct DevicesArgs {
    /// Print JSON.
    #[arg(long)]
    json: bool,
    /// Measure every adapter's GEMM and attention tile shapes again (a few seconds each), store
    /// them in the cache (`$XDG_CACHE_HOME/dmc/gpu-tiles.json`, else `~/.cache/dmc/`) and print
    /// the choice. Without it the cached choice is shown (or the default where none is cached).
    #[arg(long)]
    tune: bool,
}

/// Run one parsed command line.
pub fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Sample(a) => sample_cmd::run(a),
        Command::Schedule(a) => schedule_cmd::run(a),
        Command::Prior(a) => prior_cmd::run(a),
        Command::Init(a) => init_cmd::run(a),
        Command::Data(a) => data_cmd::run(a),
        Command::Devices(a) => {
            // the CPU engine's kernels first (text only: the JSON stays the adapters' list)
            if !a.json {
                dmc::nn::reduced::report().iter().for_each(|l| println!("{l}"));
            }
            dmc::gpu::print_devices(a.json, a.tune)
        }
        Command::Train(a) => train_cmd::run(a),
        Command::Distill(a) => distill_cmd::run(a),
        Command::Eval(a) => eval_cmd::run(a),
        Command::Bench(a) => bench_cmd::run(a),
        Command::Completions(a) => completions(a),
        Command::Man(a) => man(a),
        Command::Merge(a) => merge_cmd::run(a),
        Command::RecordSampler(a) => record_cmd::run(a),
    }
}
