//! The integration tests, one test binary: each test file is a module here (`golden`,
//! `cli_sample`, the parity suite `parity`, ...), so a change to the library links one binary,
//! not one per file. Run one module with `cargo test --test it golden::`, one test with
//! its path (`cargo test --test it golden::cpu_engine_outputs_are_unchanged -- --exact`).
//!
//! The modules share the process: a test here never sets environment variables, changes the
//! working directory or writes a fixed path; the `dmc` binary runs as a child process with its
//! own environment and directory (`common::cli`), and files go to a per-test temporary folder.
//! A test that needs its own process (it sets an environment variable for the library or may
//! abort the process) is a crate of its own beside this one: `tests/fuzz_parsers.rs`.

mod common;

mod bench;
mod cli_docs;
mod cli_hardening;
mod cli_math;
mod cli_sample;
mod data;
mod device_check;
mod distill;
mod distill_consistency;
mod dpm_solver;
mod golden;
mod gpu_cli;
mod guidance;
mod guidance_cg;
mod guide;
mod inpaint;
mod layout;
mod math;
mod merge;
mod model_file;
mod output;
mod paper_tables;
mod parity;
mod prediction;
mod prior;
mod recipes;
mod recorded_sampler;
mod reduced_precision;
mod resume;
mod sampler;
mod shift_schedule;
mod slurm;
mod task_drive;
mod task_maze;
mod task_metrics;
mod task_toy2d;
mod train;
mod unet1d_cli;
