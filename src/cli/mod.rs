//! Subcommands. Each parses into a library request and prints the result; errors become one
//! line on stderr with exit code 2 (usage) or 1 (runtime).

mod bench_cmd;
mod data_cmd;
mod eval_cmd;
mod init_cmd;
mod merge_cmd;
mod out;
mod prior_cmd;
mod progress;
mod sample_cmd;
mod sample_out;
mod schedule_cmd;
mod train_cmd;

use clap::{Parser, Subcommand};
use dmc::Result;

/// Controllable trajectory generation with diffusion modal coupling.
#[derive(Parser, Debug)]
#[command(name = "dmc", version, about, long_about = None, propagate_version = true)]
pub struct Cli {
    #[command(subcommand)]
    command: Command,
}

// One value per process, parsed once: the size difference between variants does not matter.
#[allow(clippy::large_enum_variant)]
#[derive(Subcommand, Debug)]
enum Command {
    /// Generate trajectories for chosen modes (SPEC §1.7, §5).
    Sample(sample_cmd::Args),
    /// Print a noise schedule's tables and a sampling subsequence (SPEC §1.1, §1.3).
    Schedule(schedule_cmd::Args),
    /// Build a mixture prior and print its geometry and separation report (SPEC §1.5).
    Prior(prior_cmd::Args),
    /// Train a denoiser with the modal-coupled (or a baseline) objective (SPEC §1.4).
    Train(train_cmd::Args),
    /// List the GPU adapters wgpu sees, with features and limits.
    Devices(DevicesArgs),
    /// Export a built-in task's data set (x, labels, ctx, ...) for other tools.
    Data(data_cmd::Args),
    /// Sample every mode of a model and score it with a task's metrics (and a plot).
    Eval(eval_cmd::Args),
    /// Compare coupling with classifier and classifier-free guidance on a task: one table (SPEC §5).
    Bench(bench_cmd::Args),
    /// Write a model with seeded random weights of a given architecture (benchmarks, interop).
    Init(init_cmd::Args),
    /// Assemble the shards of one `dmc sample` request into one output, in global index order.
    Merge(merge_cmd::Args),
}

#[derive(clap::Args, Debug)]
struct DevicesArgs {
    /// Print JSON.
    #[arg(long)]
    json: bool,
}

/// Run one parsed command line.
pub fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Sample(a) => sample_cmd::run(a),
        Command::Schedule(a) => schedule_cmd::run(a),
        Command::Prior(a) => prior_cmd::run(a),
        Command::Init(a) => init_cmd::run(a),
        Command::Data(a) => data_cmd::run(a),
        Command::Devices(a) => dmc::gpu::print_devices(a.json),
        Command::Train(a) => train_cmd::run(a),
        Command::Eval(a) => eval_cmd::run(a),
        Command::Bench(a) => bench_cmd::run(a),
        Command::Merge(a) => merge_cmd::run(a),
    }
}
