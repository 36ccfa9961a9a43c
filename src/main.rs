//! The `dmc` command line: parses arguments and calls the library; each command's `--help`
//! is its manual, and docs/architecture.md, "How `dmc sample` flows" follows one through.

mod cli;

use clap::Parser;

fn main() {
    let args = cli::Cli::parse();
    // Ctrl-C, Slurm's SIGTERM and SIGHUP remove partial outputs and exit 130 / 143 / 129.
    dmc::signals::install();
    if let Err(e) = cli::run(args) {
        eprintln!("error: {e}");
        std::process::exit(e.exit_code());
    }
}
