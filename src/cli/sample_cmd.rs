use std::path::PathBuf;

use clap::Args as ClapArgs;
use dmc::backend::Backend;
use dmc::guidance::TaskSurrogate;
use dmc::model::ModelFile;
use dmc::options::{load_model, EngineFlags, PrecisionArg, SampleFlags};
use dmc::output::{OutputFormat, SampleWriter};
use dmc::sampler::{ModelSpec, Sampler};
use dmc::{Error, Result};
use serde_json::json;
use sha2::{Digest, Sha256};

use super::progress::{LogFlags, Progress};
use super::sample_out;

#[derive(ClapArgs, Debug)]
pub struct Args {
    #[command(flatten)]
    request: SampleFlags,
    /// Print per-kernel device times (GPU adapters with timestamp queries).
    #[arg(long)]
    profile: bool,
    /// This run's shard `I/N` of the global trajectory index space (concatenated shards equal one
    /// run), or `auto`: from the scheduler (SLURM_ARRAY_TASK_ID with SLURM_ARRAY_TASK_COUNT or
    /// MIN/MAX, JOB_COMPLETION_INDEX with --shard-count, or DMC_SHARD=I/N; docs/cluster.md).
    #[arg(long, value_name = "I/N|auto")]
    shard: Option<String>,
    /// --shard auto: the number of shards (Kubernetes Indexed Jobs; a resubmitted Slurm task);
    /// the variable DMC_SHARD_COUNT says the same.
    #[arg(long, value_name = "N")]
    shard_count: Option<usize>,
    /// Output file: .safetensors (samples, modes, scene, metadata) or .npy (+ sidecars); the
    /// layout is in docs/formats.md.
    #[arg(short, long, default_value = "samples.safetensors")]
    output: PathBuf,
    /// Do not keep resumable state: no journal beside the output, no "already complete" check;
    /// an interrupted run leaves nothing and starts from zero.
    #[arg(long)]
    no_resume: bool,
    /// Print a JSON summary on stdout.
    #[arg(long)]
    json: bool,
    #[command(flatten)]
    log: LogFlags,
}

/// The shard of `--shard` (by hand or `auto`) and where it came from.
fn resolve_shard(a: &Args) -> Result<Option<((usize, usize), String)>> {
    match a.shard.as_deref() {
        Some("auto") => dmc::shard::from_env(&|k| std::env::var(k).ok(), a.shard_count).map(Some),
        _ if a.shard_count.is_some() => Err(Error::invalid("--shard-count goes with --shard auto")),
        Some(s) => Ok(Some((dmc::shard::parse("--shard", s)?, format!("--shard {s}")))),
        None => Ok(None),
    }
}

/// The engine the flags name; says on stderr which one `auto` took (unless `quiet`).
pub fn make_backend(f: &EngineFlags, model: &ModelFile, quiet: bool) -> Result<Box<dyn Backend>> {
    let (backend, note) = f.open(model)?;
    if let Some(note) = note.filter(|_| !quiet) {
        eprintln!("{note}");
    }
    Ok(backend)
}

/// The process's peak resident memory (Linux `VmHWM`).
pub fn peak_rss_bytes() -> Option<u64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = s.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb * 1024)
}

pub fn run(a: Args) -> Result<()> {
    let (loaded, model_name) = load_model(a.request.model.as_deref())?;
    let model = &loaded.model;
    let mut req = a.request.request(model)?;
    a.log.check()?;
    let mut shard = resolve_shard(&a)?;
    req.shard = shard.as_ref().map(|(s, _)| *s);
    let env = |k: &str| std::env::var(k).ok();
    let lone_task = a
        .shard
        .as_deref()
        .filter(|s| *s == "auto")
        .and_then(|_| dmc::shard::lone_slurm_task(&env, a.shard_count));
    // the scene file's hash goes in the metadata, so shards of different scenes never merge
    let context_hash = match &a.request.context {
        Some(p) => Some(format!("sha256:{:x}", Sha256::digest(dmc::limits::read_safetensors(p)?))),
        None => None,
    };
    let spec = ModelSpec::from_model(model)?;
    // check the whole request before creating anything
    let mut planned = dmc::sampler::validate(&spec, &req)?;
    let format = OutputFormat::from_path(&a.output)?;
    let classifier_task = a.request.classifier_task(model)?;
    let classifier = classifier_task.as_deref().map(TaskSurrogate::new);
    let mut backend = make_backend(&a.request.engine, model, a.log.quiet)?;
    backend.set_profiling(a.profile);
    // the reduced-precision CPU kernel is part of the engine: its bits differ from f32's
    let engine = match (backend.describe().starts_with("cpu"), a.request.engine.precision) {
        (true, _) => backend.cpu_kernel().map_or_else(|| "cpu".to_string(), |k| format!("cpu {k}")),
        (false, PrecisionArg::F16) => "gpu f16".into(),
        (false, _) => "gpu f32".into(),
    };
    let describe = |req: &dmc::sampler::Request, lay: &dmc::sampler::RequestLayout| {
        sample_out::metadata(&sample_out::Described {
            model_name: &model_name,
            model_hash: &loaded.hash,
            label_names: &model.meta.label_names,
            req,
            lay,
            engine: &engine,
            context: a.request.context.as_deref().zip(context_hash.as_deref()),
        })
    };
    let mut meta = describe(&req, planned.layout());
    // a lone task of a Slurm array (a resubmitted one) takes the shard of the resumable state
    // its killed run left beside the output, or says that its shard is ambiguous
    if let Some(id) = lone_task {
        let found = (!a.no_resume).then(|| SampleWriter::resumable_shard(&a.output, &meta)).flatten();
        let s = found.ok_or_else(|| dmc::shard::lone_task_error(id))?;
        if req.shard != Some(s) {
            a.log.info(format!(
                "--shard auto: SLURM_ARRAY_TASK_ID={id} is the only task of its array; resuming shard {}/{} \
                 from the resumable state beside {}",
                s.0,
                s.1,
                a.output.display()
            ));
            req.shard = Some(s);
            planned = dmc::sampler::validate(&spec, &req)?;
            meta = describe(&req, planned.layout());
            shard = Some((
                s,
                format!("the resumable state beside {} (SLURM_ARRAY_TASK_ID={id})", a.output.display()),
            ));
        }
    }
    let lay = planned.layout();
    let out = sample_out::Output {
        path: &a.output,
        format,
        rows: lay.len() as usize,
        dim: spec.dim,
        resumable: !a.no_resume,
    };
    if let Some((s, source)) = &shard {
        a.log.detail(format!(
            "shard {}/{} (from {source}): trajectories {}..{} of {}",
            s.0,
            s.1,
            lay.start,
            lay.end,
            lay.total()
        ));
    }
    if out.resumable && out.complete(&meta)? {
        a.log.info(format!(
            "{}: already complete for this request ({} trajectories); nothing to do",
            a.output.display(),
            lay.len()
        ));
        if a.json {
            let v = json!({ "output": a.output, "already_complete": true, "trajectories": lay.len(),
                "shard": req.shard.map(|(i, n)| format!("{i}/{n}")), "model_hash": loaded.hash });
            super::out::line(format_args!("{v}"));
        }
        return Ok(());
    }
    let (mut writer, resumed) = out.open(meta, &a.log)?;
    let progress = Progress::new(&a.log, a.json, "trajectories", lay.len(), resumed.rows as u64);
    let mut sampler = Sampler::new(&spec, backend.as_mut());
    if let Some(c) = &classifier {
        sampler = sampler.with_classifier(c);
    }
    let result = sampler.run_from(
        &planned,
        resumed.rows as u64,
        &mut |b| writer.write_rows(b.start, b.samples, b.modes, b.scene),
        &mut |done| progress.set(done),
    );
    progress.finish();
    let summary = match result {
        Ok(s) => s,
        Err(e) => return Err(sample_out::failed(writer, e, &a.log)),
    };
    let bookkeeping = writer.bookkeeping_seconds();
    writer.finish()?;
    let profile = backend.take_profile();
    if a.profile && !a.json {
        match &profile {
            Some(p) => {
                eprintln!("{:<28} {:>10} {:>12}", "kernel", "calls", "device ms");
                for (k, calls, ms) in p {
                    eprintln!("{k:<28} {calls:>10} {ms:>12.3}");
                }
            }
            None => eprintln!("--profile: {} has no device timers", backend.describe()),
        }
    }
    // said with the summary, so that a refused or failed request prints its one error line
    if let Some(note) = a.request.chain.resolve(model).note() {
        a.log.info(note);
    }
    let per_traj = |x: u64| x as f64 / summary.trajectories.max(1) as f64;
    if a.json {
        let v = json!({
            "output": a.output,
            "model": model_name,
            "model_hash": loaded.hash,
            "trajectories": summary.trajectories,
            "resumed_trajectories": resumed.rows,
            "already_complete": false,
            "counts_per_mode": summary.counts_per_mode,
            "steps": summary.steps,
            "network_evaluations": { "forward_rows": summary.forward_rows, "backward_rows": summary.backward_rows },
            "seconds": summary.seconds,
            "seconds_per_trajectory": summary.seconds / summary.trajectories.max(1) as f64,
            "trajectory_steps_per_second": summary.trajectory_steps_per_second,
            "resume_bookkeeping_seconds": bookkeeping,
            "backend": summary.backend,
            "cpu_kernel": backend.cpu_kernel(),
            "shard": req.shard.map(|(i, n)| format!("{i}/{n}")),
            "peak_rss_bytes": peak_rss_bytes(),
            "profile": profile,
        });
        super::out::line(format_args!("{v}"));
    } else {
        let resumed_note = match resumed.rows {
            0 => String::new(),
            r => format!(" (after {r} kept from an earlier run)"),
        };
        a.log.info(format!(
            "wrote {} trajectories{resumed_note} x {} steps to {} in {:.2} s ({:.3e} trajectory-steps/s; model {} {})",
            summary.trajectories,
            summary.steps,
            a.output.display(),
            summary.seconds,
            summary.trajectory_steps_per_second,
            model_name,
            loaded.hash
        ));
        a.log.info(format!(
            "network evaluations: {} forward rows, {} backward rows ({:.2} + {:.2} per trajectory); {:.3} ms per trajectory",
            summary.forward_rows,
            summary.backward_rows,
            per_traj(summary.forward_rows),
            per_traj(summary.backward_rows),
            1e3 * summary.seconds / summary.trajectories.max(1) as f64
        ));
    }
    if out.resumable {
        a.log.detail(format!(
            "resume bookkeeping: {bookkeeping:.3} s of {:.2} s ({:.2}%)",
            summary.seconds,
            100.0 * bookkeeping / summary.seconds.max(1e-9)
        ));
    }
    Ok(())
}
