//! `dmc bench`: the paper-style comparison table (docs/architecture.md, "How `dmc eval` and `dmc bench`
//! flow") — modal coupling against classifier guidance on a unimodal model and classifier-free guidance on a
//! conditional model, every line one `dmc eval` on the same task, held-out data, seed and engine.

use std::path::{Path, PathBuf};

use clap::Args as ClapArgs;
use dmc::backend::Backend;
use dmc::bench::seeds::RunId;
use dmc::bench::{markdown_table, method_name, BenchLine};
use dmc::eval::{check_options, evaluate, EvalOptions};
use dmc::model::LoadedModel;
use dmc::process::SamplerKind;
use dmc::sampler::Method;
use dmc::task::Task;
use dmc::{Error, Result};

use dmc::options::eval::{report_json, task_for, training_seed, EvalFlags};
use dmc::options::{load_model, parse_list, parse_window, EngineFlags};

use super::sample_cmd::make_backend;

#[derive(ClapArgs, Debug)]
pub struct Args {
    /// Built-in task whose labeller and metrics score every line.
    #[arg(long, required_unless_present = "from")]
    task: Option<String>,
    /// maze: plan horizon H [default: the models' D / 6].
    #[arg(long)]
    horizon: Option<usize>,
    /// Modal-coupled models: one `coupled` line each (several for a prior ablation; the table
    /// names each line's model when they differ) [default: the embedded model with --task toy2d].
    #[arg(long, num_args = 1.., value_name = "MODEL")]
    coupled: Vec<PathBuf>,
    /// Unimodal model (`dmc train --objective unimodal`): the `unimodal` line and one `cg` line
    /// per --cg-scales.
    #[arg(long)]
    unimodal: Option<PathBuf>,
    /// Conditional model (`dmc train --objective conditional`): the `conditional` line and one
    /// `cfg` line per --cfg-scales.
    #[arg(long)]
    conditional: Option<PathBuf>,
    /// Classifier guidance scales eta, comma-separated.
    #[arg(long, default_value = "0.1,1,10", allow_hyphen_values = true)]
    cg_scales: String,
    /// Classifier-free guidance scales lambda, comma-separated.
    #[arg(long, default_value = "0,1,2,4", allow_hyphen_values = true)]
    cfg_scales: String,
    /// cg lines: guide only the moves from diffusion steps t in A..=B [default: all].
    #[arg(long, value_name = "A:B")]
    guidance_window: Option<String>,
    /// cg lines: gradient iterations per guided move.
    #[arg(long, default_value_t = 1)]
    guidance_iters: usize,
    /// Sweep samplers: every plain line (coupled, unimodal, conditional) runs once per sampler
    /// of this comma-separated list (ddpm, ddim, dpm++2m, dpm++2m-sde) and per --sampler-steps;
    /// the guided lines keep --sampler and --steps.
    #[arg(long, value_name = "LIST")]
    samplers: Option<String>,
    /// The steps S of a --samplers sweep, comma-separated [default: --steps].
    #[arg(long, value_name = "LIST", requires = "samplers")]
    sampler_steps: Option<String>,
    #[command(flatten)]
    sampling: EvalFlags,
    #[command(flatten)]
    engine: EngineFlags,
    /// Print one `dmc eval --json` line per table line instead of the table (with
    /// --matched-control, one `{"matched_control": ...}` line per matched row after them). With
    /// --from: one summary line per configuration instead (each metric's mean, half_width and n
    /// over the seeds), then the matched rows.
    #[arg(long)]
    json: bool,
    /// Run nothing: print the table of the `dmc eval --json` / `dmc bench --json` lines stored
    /// in this file; lines that differ only in the training seed (their model's) and the
    /// sampling seed are one row, mean ± the 95% t interval (every flag but --json, --plot* and
    /// --matched-* is ignored).
    #[arg(long, value_name = "FILE.jsonl")]
    from: Option<PathBuf>,
    /// Also print the matched control: each guidance sweep's (cg, cfg) metrics linearly
    /// interpolated in its scale at each coupled model's accuracy, and coupled - baseline with
    /// its interval over the training seeds.
    #[arg(long)]
    matched_control: bool,
    /// The metrics the matched control compares, comma-separated [default: every metric of the
    /// coupled lines but accuracy and the acc_* rates].
    #[arg(long, value_name = "LIST", requires = "matched_control")]
    matched_metrics: Option<String>,
    /// With --from: also draw --plot-metric of every line against its network evaluations per
    /// trajectory (log scale), one curve per method and sampler, to this PNG.
    #[arg(long, value_name = "OUT.png", requires = "from")]
    plot: Option<PathBuf>,
    /// The metric --plot draws: accuracy, precision, recall, energy, spurious or a task metric
    /// (offroad_rate, min_ade, ...).
    #[arg(long, default_value = "recall", requires = "plot")]
    plot_metric: String,
    /// With --plot: draw --plot-metric against this metric instead of network evaluations
    /// (a trade-off figure: one colour per method, each point labelled by its scale or model,
    /// the data's own point in grey), e.g. `--plot-x accuracy --plot-metric offroad_rate`.
    #[arg(long, value_name = "METRIC", requires = "plot")]
    plot_x: Option<String>,
}

/// One planned line: which model (an index into the loaded ones), method and scale.
struct Plan {
    model: usize,
    options: EvalOptions,
    scale: Option<f64>,
}

/// The metrics `--matched-metrics` names (`None`: the default set), each checked against the
/// metrics some line has.
fn matched_metrics(a: &Args, lines: &[BenchLine]) -> Result<Vec<String>> {
    let Some(list) = &a.matched_metrics else { return Ok(dmc::bench::seeds::default_matched_metrics(lines)) };
    let names: Vec<String> =
        list.split(',').map(|s| s.trim().to_string()).filter(|s| !s.is_empty()).collect();
    if names.is_empty() {
        return Err(Error::invalid("--matched-metrics: give at least one metric"));
    }
    for n in &names {
        if !lines.iter().any(|l| dmc::bench::metric_of(&l.metrics, n).is_some()) {
            return Err(Error::invalid(format!("--matched-metrics: no line has the metric `{n}`")));
        }
    }
    Ok(names)
}

/// The matched-control rows of `lines` when asked for (`--matched-control`).
fn matched_rows(a: &Args, lines: &[BenchLine]) -> Result<Option<Vec<dmc::bench::seeds::Matched>>> {
    if !a.matched_control {
        return Ok(None);
    }
    let metrics = matched_metrics(a, lines)?;
    let rows = dmc::bench::seeds::matched_control(lines, &metrics);
    if rows.is_empty() {
        return Err(Error::invalid(
            "--matched-control needs coupled lines and a cg or cfg sweep with the same sampler, steps and mode",
        ));
    }
    Ok(Some(rows))
}

/// The table of stored evaluation lines (`--from`); lines that are matched-control rows
/// (`{"matched_control": ...}`, what `--json --matched-control` adds) are skipped.
fn table_from(a: &Args, path: &Path, plot: Option<(&Path, &str, Option<&str>)>) -> Result<()> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::data(format!("{}: {e}", path.display())))?;
    let lines = text
        .lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty() && !l.trim_start().starts_with("{\"matched_control\""))
        .map(|(i, l)| {
            BenchLine::from_eval_json(l)
                .map_err(|e| Error::data(format!("{} line {}: {e}", path.display(), i + 1)))
        })
        .collect::<Result<Vec<_>>>()?;
    if lines.is_empty() {
        return Err(Error::data(format!("{}: no evaluation lines", path.display())));
    }
    let matched = matched_rows(a, &lines)?;
    if a.json {
        for v in dmc::bench::configuration_json(&lines) {
            super::out::line(v);
        }
        for m in matched.iter().flatten() {
            super::out::line(dmc::bench::matched_json(m));
        }
    } else {
        super::out::line(markdown_table(&lines).trim_end());
        if let Some(m) = &matched {
            super::out::line(format_args!("\n{}", dmc::bench::matched_table(m).trim_end()));
        }
    }
    if let Some((out, metric, x)) = plot {
        match x {
            Some(x) => dmc::bench::tradeoff_plot(&lines, x, metric, out)?,
            None => dmc::bench::nfe_plot(&lines, metric, out)?,
        }
        eprintln!("plot written to {}", out.display());
    }
    Ok(())
}

pub fn run(a: Args) -> Result<()> {
    if let Some(p) = &a.from {
        let plot = a.plot.as_deref().map(|o| (o, a.plot_metric.as_str(), a.plot_x.as_deref()));
        return table_from(&a, p, plot);
    }
    let task = a.task.as_deref().ok_or_else(|| Error::invalid("dmc bench needs --task (or --from FILE)"))?;
    let window = a.guidance_window.as_deref().map(parse_window).transpose()?;
    let cg: Vec<f64> = parse_list("--cg-scales", &a.cg_scales)?;
    let cfg: Vec<f64> = parse_list("--cfg-scales", &a.cfg_scales)?;
    let sweep = match &a.samplers {
        None => None,
        Some(list) => {
            let samplers = list
                .split(',')
                .map(|s| {
                    <SamplerKind as clap::ValueEnum>::from_str(s.trim(), false).map_err(|_| {
                        Error::invalid(format!(
                            "--samplers: unknown sampler `{}` (ddpm, ddim, dpm++2m, dpm++2m-sde)",
                            s.trim()
                        ))
                    })
                })
                .collect::<Result<Vec<_>>>()?;
            let steps: Vec<Option<usize>> = match &a.sampler_steps {
                None => vec![a.sampling.chain.steps],
                Some(s) => parse_list::<usize>("--sampler-steps", s)?.into_iter().map(Some).collect(),
            };
            Some((samplers, steps))
        }
    };
    let coupled: Vec<Option<&PathBuf>> = match &a.coupled[..] {
        [] if task == "toy2d" => vec![None], // the embedded model
        paths => paths.iter().map(Some).collect(),
    };
    if coupled.is_empty() && a.unimodal.is_none() && a.conditional.is_none() {
        return Err(Error::invalid(
            "dmc bench needs models to compare: give --coupled, --unimodal and/or --conditional",
        ));
    }
    // (model, its name, the task sized for it)
    let mut models: Vec<(LoadedModel, String, Box<dyn Task>)> = Vec::new();
    let mut plans = Vec::new();
    let o = |model: &dmc::model::ModelFile, task: &dyn Task, m: Method, scale: f64, guided: bool| {
        let (w, i) = if guided { (window, a.guidance_iters) } else { (None, 1) };
        a.sampling.options(model, task, m, scale, w, i)
    };
    // (the model file, None: the embedded one; its plain method; its guided method and scales)
    let no_scales: &[f64] = &[];
    let mut groups: Vec<_> =
        coupled.into_iter().map(|p| (p, Method::Coupled, (Method::Coupled, no_scales))).collect();
    if let Some(p) = &a.unimodal {
        groups.push((Some(p), Method::Unimodal, (Method::Cg, &cg[..])));
    }
    if let Some(p) = &a.conditional {
        groups.push((Some(p), Method::Conditional, (Method::Cfg, &cfg[..])));
    }
    // every line samples alike: the models' recorded samplers (where no flag is given) must agree
    let mut chains: Vec<(String, dmc::model::ResolvedChain)> = Vec::new();
    for (path, plain, (method, scales)) in groups {
        let (loaded, name) = load_model(path.map(PathBuf::as_path))?;
        let task = task_for(task, a.horizon, &loaded.model)?;
        let chain = a.sampling.chain.resolve(&loaded.model);
        if let Some((first, c)) = chains.first() {
            if !c.samples_like(&chain) {
                return Err(Error::invalid(format!(
                    "the models sample differently where no flag is given ({first}: {}; {name}: {}): a \
                     comparison samples every line alike, so give --sampler, --steps and --spacing",
                    described(c),
                    described(&chain)
                )));
            }
        }
        chains.push((name.clone(), chain));
        let o = |m: Method, scale: f64, guided: bool| o(&loaded.model, task.as_ref(), m, scale, guided);
        let model = models.len();
        match &sweep {
            None => plans.push(Plan { model, options: o(plain, 1.0, false)?, scale: None }),
            Some((samplers, steps)) => {
                for &sampler in samplers {
                    for &st in steps {
                        let mut options = o(plain, 1.0, false)?;
                        (options.sampler, options.steps) = (sampler, st);
                        plans.push(Plan { model, options, scale: None });
                    }
                }
            }
        }
        for &s in scales {
            plans.push(Plan { model, options: o(method, s, method == Method::Cg)?, scale: Some(s) });
        }
        models.push((loaded, name, task));
    }
    let has = |m: &[Method]| plans.iter().any(|p| m.contains(&p.options.method));
    if a.matched_control && !(has(&[Method::Coupled]) && has(&[Method::Cg, Method::Cfg])) {
        return Err(Error::invalid(
            "--matched-control needs coupled lines and a cg or cfg sweep (--coupled with --unimodal or --conditional)",
        ));
    }
    // every line is checked before the first one runs, so a bad one costs nothing
    for p in &plans {
        let (loaded, name, task) = &models[p.model];
        check_options(&loaded.model, task.as_ref(), &p.options)
            .map_err(|e| Error::invalid(format!("{} line ({name}): {e}", method_name(p.options.method))))?;
    }
    // said once every line has passed its checks, so that a refused bench prints one line
    for (name, chain) in &chains {
        if let Some(note) = chain.note() {
            eprintln!("{name}: {note}");
        }
    }
    let mut lines = Vec::new();
    let mut diverged: Vec<String> = Vec::new();
    let mut engine: Option<(usize, Box<dyn Backend>)> = None;
    for (i, p) in plans.iter().enumerate() {
        let (loaded, name, task) = &models[p.model];
        if engine.as_ref().is_none_or(|(m, _)| *m != p.model) {
            engine = Some((p.model, make_backend(&a.engine, &loaded.model, false)?));
        }
        let backend = &mut engine.as_mut().expect("opened above").1;
        let scale = match (p.scale, &sweep) {
            (Some(s), _) => format!(" {s}"),
            (None, Some(_)) => format!(
                " {} {}",
                dmc::bench::sampler_name(p.options.sampler),
                p.options.steps.map_or("all".into(), |s| s.to_string())
            ),
            (None, None) => String::new(),
        };
        eprintln!("bench {}/{}: {}{scale} ({name})", i + 1, plans.len(), method_name(p.options.method));
        // a line that diverges (a guidance scale too large for the model) is reported and left
        // out; the sweep goes on
        let r = match evaluate(&loaded.model, task.as_ref(), backend.as_mut(), &p.options) {
            Ok(r) => r,
            Err(Error::Diverged(e)) => {
                let what = format!("{}{scale}", method_name(p.options.method));
                eprintln!("bench {}/{}: {what} diverged, left out of the table: {e}", i + 1, plans.len());
                diverged.push(what);
                continue;
            }
            Err(e) => return Err(e),
        };
        if a.json {
            super::out::line(report_json(name, loaded, &task.label_names(), &p.options, &r));
        }
        let options = serde_json::to_value(&p.options).map_err(|e| Error::invalid(e.to_string()))?;
        lines.push(BenchLine {
            method: p.options.method,
            scale: p.scale,
            sampler: Some(p.options.sampler),
            steps: p.options.steps,
            metrics: r.metrics,
            summary: r.summary,
            model: dmc::bench::model_stem(name),
            only_mode: p.options.only_mode.map(|m| task.label_names()[m as usize].clone()),
            run: RunId::new(&options, training_seed(&loaded.model), &loaded.hash),
        });
    }
    let matched = matched_rows(&a, &lines)?;
    if !a.json {
        let backend = lines.last().map_or(String::new(), |l| l.summary.backend.clone());
        super::out::line(format_args!(
            "{}: {} per mode, seed {}, {} ({})",
            task,
            a.sampling.per_mode,
            a.sampling.seed,
            // the lines' own steps: a flag's, or each model's recorded ones
            match lines
                .iter()
                .map(|l| l.steps)
                .collect::<std::collections::BTreeSet<_>>()
                .into_iter()
                .collect::<Vec<_>>()[..]
            {
                [one] => one.map_or("all steps".to_string(), |s| format!("{s} steps")),
                _ => "steps per line".to_string(),
            },
            backend
        ));
        super::out::line(markdown_table(&lines).trim_end());
        if let Some(m) = &matched {
            super::out::line(format_args!("\n{}", dmc::bench::matched_table(m).trim_end()));
        }
        if !diverged.is_empty() {
            super::out::line(format_args!(
                "diverged (non-finite samples, left out): {}",
                diverged.join(", ")
            ));
        }
    }
    if a.json {
        for m in matched.iter().flatten() {
            super::out::line(dmc::bench::matched_json(m));
        }
    }
    if lines.is_empty() {
        return Err(Error::data("every line of the comparison diverged"));
    }
    Ok(())
}

/// `dpm++2m, 50 steps, trailing (sampler, steps, spacing recorded)`: the chain and which of its
/// fields the model's record gave.
fn described(c: &dmc::model::ResolvedChain) -> String {
    match c.from_model.is_empty() {
        true => c.describe(),
        false => format!("{} ({} recorded)", c.describe(), c.recorded_fields()),
    }
}
