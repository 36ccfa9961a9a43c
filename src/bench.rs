//! The paper-style comparison tables of `dmc bench` (SPEC §5, issue #7): one line per sampling
//! method and guidance scale, each scored by the task's metrics (SPEC §4) and costed by the run's
//! own network counters, so modal coupling, classifier guidance and classifier-free guidance
//! compare on one engine and one seed stream.

use std::fmt::Write;

use serde::Deserialize;

use crate::sampler::{Method, Summary};
use crate::task::Metrics;

/// One evaluated line of a comparison table.
#[derive(Clone, Debug)]
pub struct BenchLine {
    pub method: Method,
    /// lambda of `cfg`, eta of `cg`; `None` for the methods without a scale.
    pub scale: Option<f64>,
    pub metrics: Metrics,
    pub summary: Summary,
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
        }
        #[derive(Deserialize)]
        struct Rows {
            forward_rows: u64,
            backward_rows: u64,
        }
        #[derive(Deserialize)]
        struct Line {
            options: Options,
            metrics: Metrics,
            network_evaluations: Rows,
            seconds: f64,
        }
        let l: Line = serde_json::from_str(line)?;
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
        Ok(Self {
            method: l.options.method,
            scale: guided.then_some(l.options.guidance_scale),
            metrics: l.metrics,
            summary,
        })
    }
}

/// The lowercase CLI name of a method (`coupled`, `cg`, ...).
pub fn method_name(m: Method) -> String {
    format!("{m:?}").to_lowercase()
}

/// A number in about four significant digits, without exponent for table-sized values.
fn num(v: f64) -> String {
    if !v.is_finite() {
        return "-".into();
    }
    let a = v.abs();
    if v.fract() == 0.0 && a < 1e9 {
        return format!("{v:.0}");
    }
    let digits = if a >= 1000.0 {
        0
    } else if a >= 100.0 {
        1
    } else if a >= 10.0 {
        2
    } else {
        3
    };
    format!("{v:.digits$}")
}

/// Rates (in [0, 1]) print as percentages.
fn is_rate(key: &str) -> bool {
    key.ends_with("_rate") || key == "wall_cross" || key == "success"
}

/// A GitHub-flavoured Markdown table of `lines`: method, scale, accuracy, the spurious rate and
/// energy distance where the task has them, every task-specific metric (`Metrics::extra`, in key
/// order), and the cost columns (forward and backward rows and milliseconds per trajectory).
/// Columns no line has are left out.
pub fn markdown_table(lines: &[BenchLine]) -> String {
    let spurious = lines.iter().any(|l| l.metrics.spurious_rate.is_some());
    let energy = lines.iter().any(|l| l.metrics.energy_distance.is_some());
    let mut extra: Vec<&String> = lines.iter().flat_map(|l| l.metrics.extra.keys()).collect();
    extra.sort();
    extra.dedup();
    let mut head = vec!["method".to_string(), "scale".into(), "accuracy".into()];
    if spurious {
        head.push("spurious".into());
    }
    if energy {
        head.push("energy".into());
    }
    head.extend(extra.iter().map(|k| k.to_string()));
    head.extend(["forward rows / traj".into(), "backward rows / traj".into(), "ms / traj".into()]);
    let mut s = String::new();
    let _ = writeln!(s, "| {} |", head.join(" | "));
    let _ = writeln!(s, "|{}", "---|".repeat(head.len()));
    for l in lines {
        let m = &l.metrics;
        let pct = |v: Option<f64>| v.map_or("-".to_string(), |v| format!("{:.1}%", 100.0 * v));
        let scale = l.scale.map_or("-".into(), |v| format!("{v}"));
        let mut cells = vec![method_name(l.method), scale, format!("{:.3}", m.accuracy)];
        if spurious {
            cells.push(pct(m.spurious_rate));
        }
        if energy {
            cells.push(m.energy_distance.map_or("-".into(), num));
        }
        for k in &extra {
            let v = m.extra.get(*k).copied();
            cells.push(if is_rate(k) { pct(v) } else { v.map_or("-".into(), num) });
        }
        cells.push(num(l.forward_per_trajectory()));
        cells.push(num(l.backward_per_trajectory()));
        cells.push(format!("{:.2}", l.ms_per_trajectory()));
        let _ = writeln!(s, "| {} |", cells.join(" | "));
    }
    s
}
