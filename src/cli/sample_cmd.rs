use std::collections::BTreeMap;
use std::io::IsTerminal;
use std::path::PathBuf;

use clap::Args as ClapArgs;
use dmc::backend::Backend;
use dmc::guidance::TaskSurrogate;
use dmc::model::ModelFile;
use dmc::options::{load_model, EngineFlags, SampleFlags};
use dmc::output::{OutputFormat, SampleWriter};
use dmc::sampler::{ModelSpec, Sampler};
use dmc::{Error, Result};
use serde_json::json;

#[derive(ClapArgs, Debug)]
pub struct Args {
    #[command(flatten)]
    request: SampleFlags,
    /// Print per-kernel device times (GPU adapters with timestamp queries).
    #[arg(long)]
    profile: bool,
    /// This run's shard `I/N` of the global trajectory index space (concatenated shards equal one run).
    #[arg(long)]
    shard: Option<String>,
    /// Output file: .safetensors (samples, modes, scene, metadata) or .npy (+ sidecars); the
    /// layout is in docs/formats.md.
    #[arg(short, long, default_value = "samples.safetensors")]
    output: PathBuf,
    /// Print a JSON summary on stdout.
    #[arg(long)]
    json: bool,
}

fn parse_shard(s: &str) -> Result<(usize, usize)> {
    let bad = || Error::invalid(format!("--shard `{s}`: expected I/N with 0 <= I < N"));
    let (i, n) = s.split_once('/').ok_or_else(bad)?;
    let (i, n) = (i.trim().parse().map_err(|_| bad())?, n.trim().parse().map_err(|_| bad())?);
    if n == 0 || i >= n {
        return Err(bad());
    }
    Ok((i, n))
}

/// The engine the flags name; says on stderr which one `auto` took.
pub fn make_backend(f: &EngineFlags, model: &ModelFile) -> Result<Box<dyn Backend>> {
    let (backend, note) = f.open(model)?;
    if let Some(note) = note {
        eprintln!("{note}");
    }
    Ok(backend)
}

fn peak_rss_bytes() -> Option<u64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = s.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb * 1024)
}

pub fn run(a: Args) -> Result<()> {
    let (loaded, model_name) = load_model(a.request.model.as_deref())?;
    let model = &loaded.model;
    let mut req = a.request.request(model)?;
    req.shard = a.shard.as_deref().map(parse_shard).transpose()?;
    let spec = ModelSpec::from_model(model)?;
    // check the whole request before creating anything
    let lay = dmc::sampler::validate(&spec, &req)?;
    let format = OutputFormat::from_path(&a.output)?;
    let classifier_task = a.request.classifier_task(model)?;
    let classifier = classifier_task.as_deref().map(TaskSurrogate::new);
    let mut backend = make_backend(&a.request.engine, model)?;
    backend.set_profiling(a.profile);

    let mut meta = BTreeMap::new();
    meta.insert("dmc_version".to_string(), env!("CARGO_PKG_VERSION").to_string());
    meta.insert("model_hash".to_string(), loaded.hash.clone());
    meta.insert("model".to_string(), model_name.clone());
    meta.insert("seed".to_string(), a.request.seed.to_string());
    meta.insert("request".to_string(), serde_json::to_string(&req).unwrap_or_default());
    if let Some(c) = &a.request.context {
        meta.insert("context".to_string(), c.display().to_string());
    }
    let mut writer = SampleWriter::create(&a.output, format, lay.len() as usize, spec.dim, meta)?;
    let bar = if std::io::stderr().is_terminal() && !a.json {
        let b = indicatif::ProgressBar::new(lay.len());
        b.set_style(
            indicatif::ProgressStyle::with_template(
                "{bar:40} {pos}/{len} trajectories [{elapsed_precise} < {eta_precise}]",
            )
            .unwrap(),
        );
        Some(b)
    } else {
        None
    };
    let mut sampler = Sampler::new(&spec, backend.as_mut());
    if let Some(c) = &classifier {
        sampler = sampler.with_classifier(c);
    }
    let summary =
        sampler.run(&req, &mut |b| writer.write_rows(b.start, b.samples, b.modes, b.scene), &mut |done| {
            if let Some(b) = &bar {
                b.set_position(done)
            }
        })?;
    writer.finish()?;
    if let Some(b) = bar {
        b.finish_and_clear();
    }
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
    if a.json {
        let v = json!({
            "output": a.output,
            "model": model_name,
            "model_hash": loaded.hash,
            "trajectories": summary.trajectories,
            "counts_per_mode": summary.counts_per_mode,
            "steps": summary.steps,
            "network_evaluations": { "forward_rows": summary.forward_rows, "backward_rows": summary.backward_rows },
            "seconds": summary.seconds,
            "seconds_per_trajectory": summary.seconds / summary.trajectories.max(1) as f64,
            "trajectory_steps_per_second": summary.trajectory_steps_per_second,
            "backend": summary.backend,
            "shard": a.shard,
            "peak_rss_bytes": peak_rss_bytes(),
            "profile": profile,
        });
        super::out::line(format_args!("{v}"));
    } else {
        eprintln!(
            "wrote {} trajectories x {} steps to {} in {:.2} s ({:.3e} trajectory-steps/s; model {} {})",
            summary.trajectories,
            summary.steps,
            a.output.display(),
            summary.seconds,
            summary.trajectory_steps_per_second,
            model_name,
            loaded.hash
        );
        eprintln!(
            "network evaluations: {} forward rows, {} backward rows ({:.2} + {:.2} per trajectory); {:.3} ms per trajectory",
            summary.forward_rows,
            summary.backward_rows,
            summary.forward_rows as f64 / summary.trajectories.max(1) as f64,
            summary.backward_rows as f64 / summary.trajectories.max(1) as f64,
            1e3 * summary.seconds / summary.trajectories.max(1) as f64
        );
    }
    Ok(())
}
