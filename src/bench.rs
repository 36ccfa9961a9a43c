//! The paper-style comparison tables of `dmc bench` (docs/architecture.md, "How `dmc eval` and `dmc bench`
//! flow"): one line per sampling method and guidance scale, each scored by the task's metrics (docs/tasks.md)
//! and costed by the run's own network counters, so modal coupling, classifier guidance and classifier-free
//! guidance compare on one engine and one seed stream.

mod plot;
pub mod seeds;

use std::fmt::Write;

use serde::Deserialize;
use serde_json::{json, Value};

use crate::process::SamplerKind;
use crate::sampler::{Method, Summary};
use crate::task::Metrics;

pub use plot::{nfe_plot, tradeoff_plot};

/// One evaluated line of a comparison table.
#[derive(Clone, Debug)]
pub struct BenchLine {
    /// The sampling method of the line.
    pub method: Method,
    /// lambda of `cfg`, eta of `cg`; `None` for the methods without a scale.
    pub scale: Option<f64>,
    /// The sampler and its steps (`None`: every step T); shown as columns when lines differ.
    pub sampler: Option<SamplerKind>,
    /// Sampling steps (`None`: every step T).
    pub steps: Option<usize>,
    /// The task's metrics of the line's samples.
    pub metrics: Metrics,
    /// The run's own costs: network passes and time.
    pub summary: Summary,
    /// The model's name (its file stem); the table shows it when lines of one method differ in it.
    pub model: String,
    /// The one mode sampled (`--only-mode`), by name.
    pub only_mode: Option<String>,
    /// Its training and sampling seeds and its other sampling options ([`seeds::RunId`]):
    /// lines that differ only in the seeds are one configuration, one row of the table.
    pub run: seeds::RunId,
}

impl BenchLine {
    /// Network forward rows per trajectory.
    pub fn forward_per_trajectory(&self) -> f64 {
        self.summary.forward_rows as f64 / self.summary.trajectories.max(1) as f64
    }

    /// Network backward (vector-Jacobian) rows per trajectory.
    pub fn backward_per_trajectory(&self) -> f64 {
        self.summary.backward_rows as f64 / self.summary.trajectories.max(1) as f64
    }

    /// Wall-clock milliseconds per trajectory.
    pub fn ms_per_trajectory(&self) -> f64 {
        1e3 * self.summary.seconds / self.summary.trajectories.max(1) as f64
    }
}

impl BenchLine {
    /// A line from one stored `dmc eval --json` (or `dmc bench --json`) object: its method,
    /// scale (for `cg` and `cfg`), metrics and counters (the backend is not stored).
    pub fn from_eval_json(line: &str) -> serde_json::Result<Self> {
        #[derive(Deserialize)]
        struct Options {
            method: Method,
            guidance_scale: f64,
            steps: Option<usize>,
            #[serde(default)]
            sampler: Option<SamplerKind>,
            #[serde(default)]
            only_mode: Option<usize>,
        }
        #[derive(Deserialize)]
        struct Rows {
            forward_rows: u64,
            backward_rows: u64,
        }
        #[derive(Deserialize)]
        struct Line {
            #[serde(default)]
            model: String,
            #[serde(default)]
            labels: Vec<String>,
            options: Options,
            metrics: Metrics,
            network_evaluations: Rows,
            seconds: f64,
        }
        let raw: Value = serde_json::from_str(line)?;
        let hash = raw.get("model_hash").and_then(Value::as_str).unwrap_or_default().to_string();
        let run = seeds::RunId::new(&raw["options"], raw.get("training_seed").and_then(Value::as_u64), &hash);
        let l: Line = serde_json::from_value(raw)?;
        let guided = matches!(l.options.method, Method::Cg | Method::Cfg);
        let n = l.metrics.samples as u64;
        let summary = Summary {
            trajectories: n,
            counts_per_mode: l.metrics.per_mode.iter().map(|m| m.count as u64).collect(),
            steps: l.options.steps.unwrap_or(0),
            forward_rows: l.network_evaluations.forward_rows,
            backward_rows: l.network_evaluations.backward_rows,
            seconds: l.seconds,
            trajectory_steps_per_second: 0.0,
            backend: String::new(),
        };
        let only_mode =
            l.options.only_mode.map(|m| l.labels.get(m).cloned().unwrap_or_else(|| format!("mode {m}")));
        Ok(Self {
            method: l.options.method,
            scale: guided.then_some(l.options.guidance_scale),
            sampler: l.options.sampler,
            steps: l.options.steps,
            metrics: l.metrics,
            summary,
            model: model_stem(&l.model),
            only_mode,
            run,
        })
    }
}

/// A model's short name: the file stem of its path (`runs/drive-d1.safetensors`: `drive-d1`).
pub fn model_stem(name: &str) -> String {
    std::path::Path::new(name).file_stem().map_or(name.to_string(), |s| s.to_string_lossy().into_owned())
}

/// `coupled : cfg : cg` inference time, each the mean milliseconds per trajectory of its lines,
/// relative to coupled (the paper's ratio, 0.89 : 1.54 : 2.71 s); `None` unless all three exist.
pub fn time_ratio(lines: &[BenchLine]) -> Option<(f64, f64, f64)> {
    let mean = |m: Method| {
        let v: Vec<f64> = lines.iter().filter(|l| l.method == m).map(|l| l.ms_per_trajectory()).collect();
        (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64)
    };
    let (a, b, c) = (mean(Method::Coupled)?, mean(Method::Cfg)?, mean(Method::Cg)?);
    Some((a, b, c))
}

/// The CLI name of a sampler (`ddpm`, `dpm++2m`, ...).
pub fn sampler_name(s: SamplerKind) -> String {
    clap::ValueEnum::to_possible_value(&s).map_or(format!("{s:?}"), |v| v.get_name().to_string())
}

/// The lowercase CLI name of a method (`coupled`, `cg`, ...).
pub fn method_name(m: Method) -> String {
    format!("{m:?}").to_lowercase()
}

/// A number in about four significant digits, without exponent for table-sized values
/// (`NaN` as itself: a broken sample must show).
fn num(v: f64) -> String {
    if v.is_nan() {
        return "NaN".into();
    }
    if !v.is_finite() {
        return "-".into();
    }
    if v.fract() == 0.0 && v.abs() < 1e9 {
        return format!("{v:.0}");
    }
    let digits = num_digits(v);
    format!("{v:.digits$}")
}

/// The decimals [`num`] gives a non-integral value of this size.
fn num_digits(v: f64) -> usize {
    let a = v.abs();
    if a >= 1000.0 {
        0
    } else if a >= 100.0 {
        1
    } else if a >= 10.0 {
        2
    } else {
        3
    }
}

/// Rates (in [0, 1]) print as percentages.
fn is_rate(key: &str) -> bool {
    key.ends_with("_rate") || key == "wall_cross" || key == "success"
}

/// How a metric column prints.
#[derive(Clone, Copy, PartialEq, Eq)]
enum Fmt {
    /// Three decimals (`0.412`).
    Fixed,
    /// A rate in [0, 1] as a percentage (`39.2%`).
    Pct,
    /// About four significant digits ([`num`]).
    Num,
}

impl Fmt {
    /// One value; `None` prints as `-`, NaN as itself.
    fn value(self, v: Option<f64>) -> String {
        match (self, v) {
            (_, None) => "-".into(),
            (_, Some(v)) if v.is_nan() => "NaN".into(),
            (Fmt::Fixed, Some(v)) => format!("{v:.3}"),
            (Fmt::Pct, Some(v)) => format!("{:.1}%", 100.0 * v),
            (Fmt::Num, Some(v)) => num(v),
        }
    }

    /// A half-width, in the value's unit (a rate's in percentage points) and to the decimals
    /// of its mean.
    fn half(self, h: f64, mean: f64) -> String {
        match self {
            Fmt::Fixed => format!("{h:.3}"),
            Fmt::Pct => format!("{:.1}", 100.0 * h),
            Fmt::Num => {
                let digits = num_digits(mean);
                format!("{h:.digits$}")
            }
        }
    }

    /// A mean with its interval (`0.412 ± 0.031`, `39.2% ± 1.3`), or the value alone.
    fn with_interval(self, mean: f64, half: Option<f64>) -> String {
        match half {
            Some(h) if mean.is_finite() => format!("{} ± {}", self.value(Some(mean)), self.half(h, mean)),
            _ => self.value(Some(mean)),
        }
    }
}

/// How a column reads its value from a line's metrics.
type Getter = Box<dyn Fn(&Metrics) -> Option<f64>>;

/// A metric column: its header, its name in `--json` and [`metric_of`], how it prints, and the
/// value of a line's metrics.
struct Column {
    head: String,
    name: String,
    fmt: Fmt,
    get: Getter,
}

/// The metric columns of a table of `all` (the lines' metrics and the data reference's):
/// accuracy, then the spurious rate, energy distance, precision and recall, toy2d's covariance
/// ratios, the pooled precision and recall, and every task metric in key order, each where some
/// line has it.
fn metric_columns(all: &[&Metrics]) -> Vec<Column> {
    let col =
        |head: &str, name: &str, fmt, get: Getter| Column { head: head.into(), name: name.into(), fmt, get };
    let mut cols = vec![col("accuracy", "accuracy", Fmt::Fixed, Box::new(|m| Some(m.accuracy)))];
    if all.iter().any(|m| m.spurious_rate.is_some()) {
        cols.push(col("spurious", "spurious", Fmt::Pct, Box::new(|m| m.spurious_rate)));
    }
    if all.iter().any(|m| m.energy_distance.is_some()) {
        cols.push(col("energy", "energy", Fmt::Num, Box::new(|m| m.energy_distance)));
    }
    if all.iter().any(|m| m.precision.is_some() || m.recall.is_some()) {
        cols.push(col("precision", "precision", Fmt::Fixed, Box::new(|m| m.precision)));
        cols.push(col("recall", "recall", Fmt::Fixed, Box::new(|m| m.recall)));
    }
    if all.iter().any(|m| m.cov_ratio.is_some()) {
        for i in 0..2 {
            let get = move |m: &Metrics| m.cov_ratio.as_ref().and_then(|v| v.get(i).copied());
            cols.push(col(
                &format!("cov ratio {}", i + 1),
                &format!("cov_ratio_{}", i + 1),
                Fmt::Fixed,
                Box::new(get),
            ));
        }
    }
    if all.iter().any(|m| m.recall_all.is_some()) {
        cols.push(col("precision (all)", "precision_all", Fmt::Fixed, Box::new(|m| m.precision_all)));
        cols.push(col("recall (all)", "recall_all", Fmt::Fixed, Box::new(|m| m.recall_all)));
    }
    let mut extra: Vec<&String> = all.iter().flat_map(|m| m.extra.keys()).collect();
    extra.sort();
    extra.dedup();
    for k in extra {
        let key = k.clone();
        let fmt = if is_rate(k) { Fmt::Pct } else { Fmt::Num };
        cols.push(col(k, k, fmt, Box::new(move |m| m.extra.get(&key).copied())));
    }
    cols
}

/// A configuration's cell of column `c`: its one line's value, or the mean ± the interval of
/// [`seeds::seed_stat`] over its lines (`(k/N lines)` after it when only k of them have the
/// metric).
fn group_cell(c: &Column, group: &[&BenchLine]) -> String {
    if let [l] = group {
        return c.fmt.value((c.get)(&l.metrics));
    }
    match seeds::seed_stat(group, |l| (c.get)(&l.metrics)) {
        None => "-".into(),
        Some(st) if st.lines < group.len() => {
            format!("{} ({}/{} lines)", c.fmt.with_interval(st.mean, st.half_width), st.lines, group.len())
        }
        Some(st) => c.fmt.with_interval(st.mean, st.half_width),
    }
}

/// The mean of `f` over a configuration's lines.
fn group_mean(group: &[&BenchLine], f: impl Fn(&BenchLine) -> f64) -> f64 {
    group.iter().map(|l| f(l)).sum::<f64>() / group.len().max(1) as f64
}

/// A GitHub-flavoured Markdown table of `lines`: method, scale, accuracy, the spurious rate and
/// energy distance where the task has them, precision and recall (docs/tasks.md, "Fidelity: precision and
/// recall"), toy2d's two covariance eigenvalue ratios, precision and recall of all samples against all
/// held-out rows (the uncontrolled lines' fidelity), every task-specific metric (`Metrics::extra`, in key
/// order), and the cost columns (forward and backward rows and milliseconds per trajectory). Columns no
/// line has are left out. When a line carries the data reference ([`Metrics::reference`]; the
/// lines of one bench share the held-out data, so the first one's stands for all), a last
/// `data (held-out)` row shows the data's own numbers in the same columns: the target.
///
/// Lines of one configuration ([`seeds::configurations`]: they differ only in their training
/// and sampling seeds) are one row: each metric the mean ± its 95% t interval
/// ([`seeds::seed_stat`]), the costs their means, a `seeds` column (training × sampling seeds)
/// and a note under the table saying what the interval is over. A table whose configurations
/// are one line each is as it always was.
pub fn markdown_table(lines: &[BenchLine]) -> String {
    let groups = seeds::configurations(lines);
    let replicated = groups.iter().any(|g| g.len() > 1);
    let reference = lines.iter().find_map(|l| l.metrics.reference.as_deref());
    let all: Vec<&Metrics> = lines.iter().map(|l| &l.metrics).chain(reference).collect();
    let cols = metric_columns(&all);
    // sampler and steps columns when the lines do not all share them (a `--samplers` sweep)
    let solver = lines.windows(2).any(|w| (w[0].sampler, w[0].steps) != (w[1].sampler, w[1].steps));
    // a model column when two lines of one method come from different models (a prior ablation)
    let by_model = lines.iter().any(|a| lines.iter().any(|b| a.method == b.method && a.model != b.model));
    let by_mode = lines.iter().any(|l| l.only_mode.is_some());
    let mut head = vec!["method".to_string()];
    if by_model {
        head.push("model".into());
    }
    if by_mode {
        head.push("mode".into());
    }
    head.push("scale".into());
    if solver {
        head.extend(["sampler".into(), "steps".into()]);
    }
    if replicated {
        head.push("seeds".into());
    }
    head.extend(cols.iter().map(|c| c.head.clone()));
    head.extend(["forward rows / traj".into(), "backward rows / traj".into(), "ms / traj".into()]);
    let mut s = String::new();
    let _ = writeln!(s, "| {} |", head.join(" | "));
    let _ = writeln!(s, "|{}", "---|".repeat(head.len()));
    for g in &groups {
        let l = g[0];
        let mut cells = vec![method_name(l.method)];
        if by_model {
            cells.push(l.model.clone());
        }
        if by_mode {
            cells.push(l.only_mode.clone().unwrap_or_else(|| "all".into()));
        }
        cells.push(l.scale.map_or("-".into(), |v| format!("{v}")));
        if solver {
            cells.push(l.sampler.map_or("-".into(), sampler_name));
            cells.push(l.steps.map_or("all".into(), |s| s.to_string()));
        }
        if replicated {
            let (r, k) = (seeds::replicates(g).len(), seeds::sampling_seeds(g).len());
            cells.push(format!("{r} × {k}"));
        }
        cells.extend(cols.iter().map(|c| group_cell(c, g)));
        cells.push(num(group_mean(g, BenchLine::forward_per_trajectory)));
        cells.push(num(group_mean(g, BenchLine::backward_per_trajectory)));
        cells.push(format!("{:.2}", group_mean(g, BenchLine::ms_per_trajectory)));
        let _ = writeln!(s, "| {} |", cells.join(" | "));
    }
    if let Some(r) = reference {
        let mut cells = vec!["data (held-out)".to_string(), "-".into()];
        let blanks = by_model as usize + by_mode as usize + 2 * solver as usize + replicated as usize;
        cells.extend(std::iter::repeat_n("-".to_string(), blanks));
        cells.extend(cols.iter().map(|c| c.fmt.value((c.get)(r))));
        cells.extend(["-".into(), "-".into(), "-".into()]);
        let _ = writeln!(s, "| {} |", cells.join(" | "));
    }
    if replicated {
        let _ = writeln!(s, "\n{}", seeds_note(&groups));
    }
    if let Some((a, b, c)) = time_ratio(lines) {
        let _ = writeln!(
            s,
            "\ninference time, mean ms / traj of each method's lines: coupled : cfg : cg = {a:.2} : {b:.2} : {c:.2} \
             = 1 : {:.2} : {:.2} (the paper: 0.89 : 1.54 : 2.71 s = 1 : 1.73 : 3.04)",
            b / a,
            c / a
        );
    }
    s
}

/// The note under a table with replicated configurations: what `±` is over.
fn seeds_note(groups: &[Vec<&BenchLine>]) -> String {
    let counts = |f: fn(&[&BenchLine]) -> usize| {
        let mut v: Vec<usize> = groups.iter().map(|g| f(g)).collect();
        v.sort();
        v.dedup();
        v.iter().map(|n| n.to_string()).collect::<Vec<_>>().join(" or ")
    };
    let r = counts(|g| seeds::replicates(g).len());
    let k = counts(|g| seeds::sampling_seeds(g).len());
    format!(
        "mean ± the 95% Student t interval (t_0.975 with n - 1 degrees of freedom, s / sqrt(n)) over each row's \
         {r} training seed(s) (seeds: training × sampling seeds; {k} sampling seed(s)), each training seed's \
         lines averaged first; a row of one training seed: over its sampling seeds. The lines carry no \
         per-scene values, so the sampling part is a t interval over sampling seeds, not a bootstrap over \
         scenes (`--json`: sampling_half_width)."
    )
}

/// `dmc bench --from FILE --json`: one JSON object per configuration (table row): its
/// identity, its lines' seeds, and per metric `mean`, `half_width` (`null` without an interval),
/// `n` (the values the interval is over), `interval` (`training seeds`, `sampling seeds` or
/// `null`), `sampling_half_width` and `sampling_dof`; the mean costs per trajectory.
pub fn configuration_json(lines: &[BenchLine]) -> Vec<Value> {
    let reference = lines.iter().find_map(|l| l.metrics.reference.as_deref());
    let all: Vec<&Metrics> = lines.iter().map(|l| &l.metrics).chain(reference).collect();
    let cols = metric_columns(&all);
    seeds::configurations(lines)
        .iter()
        .map(|g| {
            let l = g[0];
            let mut metrics = serde_json::Map::new();
            for c in &cols {
                if let Some(st) = seeds::seed_stat(g, |l| (c.get)(&l.metrics)) {
                    let f = |v: f64| if v.is_finite() { json!(v) } else { Value::Null };
                    metrics.insert(
                        c.name.clone(),
                        json!({
                            "mean": f(st.mean),
                            "half_width": st.half_width.map(f),
                            "n": st.n,
                            "interval": st.over.map(seeds::Over::name),
                            "sampling_half_width": st.sampling_half_width.map(f),
                            "sampling_dof": st.sampling_dof,
                        }),
                    );
                }
            }
            json!({
                "configuration": {
                    "method": method_name(l.method),
                    "model": l.model,
                    "scale": l.scale,
                    "sampler": l.sampler.map(sampler_name),
                    "steps": l.steps,
                    "only_mode": l.only_mode,
                },
                "lines": g.len(),
                "training_seeds": seeds::training_seeds(g),
                "sampling_seeds": seeds::sampling_seeds(g),
                "metrics": metrics,
                "cost": {
                    "forward_rows_per_trajectory": group_mean(g, BenchLine::forward_per_trajectory),
                    "backward_rows_per_trajectory": group_mean(g, BenchLine::backward_per_trajectory),
                    "ms_per_trajectory": group_mean(g, BenchLine::ms_per_trajectory),
                },
            })
        })
        .collect()
}

/// How a matched metric prints: as its table column does.
fn metric_fmt(name: &str) -> Fmt {
    match name {
        "spurious" => Fmt::Pct,
        "energy" => Fmt::Num,
        "accuracy" | "precision" | "recall" | "precision_all" | "recall_all" | "cov_ratio_1"
        | "cov_ratio_2" => Fmt::Fixed,
        k if is_rate(k) => Fmt::Pct,
        _ => Fmt::Num,
    }
}

/// The matched-control table ([`seeds::matched_control`]): one row per (coupled model,
/// baseline, metric) with the coupled accuracy matched, the bracketing scales, the baseline's
/// interpolated value, the coupled value and coupled - baseline (± its t interval over the paired
/// training seeds; none with one seed), or why the row could not be matched.
pub fn matched_table(rows: &[seeds::Matched]) -> String {
    let mut s = String::from(
        "matched control: each baseline sweep's metric linearly interpolated in its scale at the coupled \
         model's accuracy, per training seed both have (± the 95% t interval of coupled - baseline over them)\n\n",
    );
    let _ = writeln!(
        s,
        "| coupled | baseline | metric | matched accuracy | between scales | baseline | coupled | coupled - baseline | seeds |"
    );
    let _ = writeln!(s, "|{}", "---|".repeat(9));
    for (i, m) in rows.iter().enumerate() {
        let same_failure = |a: &seeds::Matched, b: &seeds::Matched| {
            (&a.coupled, a.baseline, &a.baseline_model) == (&b.coupled, b.baseline, &b.baseline_model)
                && matches!((&a.outcome, &b.outcome), (Err(x), Err(y)) if x == y)
        };
        // a failure of the match itself (the accuracy, not the metric) is one row for all metrics
        if i > 0 && same_failure(&rows[i - 1], m) {
            continue;
        }
        let all = rows.get(i + 1).is_some_and(|n| same_failure(m, n));
        let metric = if all { "(all)".to_string() } else { m.metric.clone() };
        let base = format!("{} {}", method_name(m.baseline), m.baseline_model);
        let fmt = metric_fmt(&m.metric);
        let cells = match &m.outcome {
            Ok(v) => {
                let brackets = v
                    .brackets
                    .iter()
                    .map(|(a, b)| if a == b { format!("{a}") } else { format!("{a}..{b}") })
                    .collect::<Vec<_>>()
                    .join(", ");
                vec![
                    format!("{:.3}", v.accuracy),
                    brackets,
                    fmt.value(Some(v.baseline)),
                    fmt.value(Some(v.coupled)),
                    fmt.with_interval(v.difference.mean, v.difference.half_width),
                    v.seeds.len().to_string(),
                ]
            }
            Err(e) => {
                vec!["-".into(), "-".into(), "-".into(), "-".into(), format!("not matched: {e}"), "-".into()]
            }
        };
        let _ = writeln!(s, "| {} | {base} | {metric} | {} |", m.coupled, cells.join(" | "));
    }
    s
}

/// The `--json` object of a matched-control row: `{"matched_control": {...}}` with the
/// difference's `mean`, `half_width` (`null` with one seed) and `n`, or its `error`.
pub fn matched_json(m: &seeds::Matched) -> Value {
    let body = match &m.outcome {
        Ok(v) => json!({
            "accuracy": v.accuracy,
            "brackets": v.brackets,
            "baseline_value": v.baseline,
            "coupled_value": v.coupled,
            "difference": { "mean": v.difference.mean, "half_width": v.difference.half_width, "n": v.difference.n },
            "training_seeds": v.seeds,
        }),
        Err(e) => json!({ "error": e }),
    };
    let mut o = json!({
        "coupled": m.coupled,
        "baseline": method_name(m.baseline),
        "baseline_model": m.baseline_model,
        "metric": m.metric,
    });
    if let (Some(o), Value::Object(b)) = (o.as_object_mut(), body) {
        o.extend(b);
    }
    json!({ "matched_control": o })
}

/// The value of metric `name` of a line: `accuracy`, `precision`, `recall`, `energy`,
/// `spurious`, `precision_all`, `recall_all`, `cov_ratio_1`, `cov_ratio_2` or a task-specific
/// key (`offroad_rate`, `min_ade`, ...).
pub fn metric_of(m: &Metrics, name: &str) -> Option<f64> {
    match name {
        "accuracy" => Some(m.accuracy),
        "precision" => m.precision,
        "recall" => m.recall,
        "energy" => m.energy_distance,
        "spurious" => m.spurious_rate,
        "precision_all" => m.precision_all,
        "recall_all" => m.recall_all,
        "cov_ratio_1" | "cov_ratio_2" => {
            let i = if name.ends_with('1') { 0 } else { 1 };
            m.cov_ratio.as_ref().and_then(|v| v.get(i).copied())
        }
        k => m.extra.get(k).copied(),
    }
}
