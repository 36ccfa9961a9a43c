use clap::Args as ClapArgs;
use dmc::schedule::{Schedule, ScheduleKind, Spacing};
use dmc::Result;
use serde_json::json;

#[derive(ClapArgs, Debug)]
pub struct Args {
    /// Number of training steps T (>= 1).
    #[arg(long, default_value_t = 1000)]
    train_steps: usize,
    /// Beta schedule.
    #[arg(long, value_enum, default_value_t = ScheduleKind::Linear)]
    schedule: ScheduleKind,
    /// Sampling steps S (1..=T); all T when absent.
    #[arg(long)]
    steps: Option<usize>,
    /// Placement of the S sampling steps in 1..=T.
    #[arg(long, value_enum, default_value_t = Spacing::Trailing)]
    spacing: Spacing,
    /// Print one JSON object with arrays indexed by t = 1..T.
    #[arg(long)]
    json: bool,
}

pub fn run(a: Args) -> Result<()> {
    let s = Schedule::new(a.schedule, a.train_steps)?;
    let t_max = s.train_steps();
    let ts = s.timesteps(a.steps.unwrap_or(t_max), a.spacing)?;
    let col = |f: &dyn Fn(usize) -> f64| (1..=t_max).map(f).collect::<Vec<f64>>();
    if a.json {
        let v = json!({
            "schedule": a.schedule,
            "train_steps": t_max,
            "spacing": a.spacing,
            "betas": col(&|t| s.beta(t)),
            "alphas_cumprod": col(&|t| s.abar(t)),
            "eta": col(&|t| s.eta(t)),
            "c0": col(&|t| s.c0(t)),
            "c1": col(&|t| s.c1(t)),
            "cmu": col(&|t| s.cmu(t)),
            "posterior_variance": col(&|t| s.posterior_variance(t)),
            "timesteps": ts,
        });
        super::out::line(format_args!("{v}"));
        return Ok(());
    }
    super::out::line(format_args!("schedule {:?}, T = {t_max}", a.schedule));
    super::out::line(format_args!("  beta_1 = {:.6e}, beta_T = {:.6e}", s.beta(1), s.beta(t_max)));
    super::out::line(format_args!(
        "  abar_T = {:.6e} (signal left at t = T: sqrt = {:.4e})",
        s.abar(t_max),
        s.abar(t_max).sqrt()
    ));
    super::out::line(format_args!("  eta_T  = {:.6}", s.eta(t_max)));
    let shown: Vec<String> = ts.iter().take(8).map(|t| t.to_string()).collect();
    let more = if ts.len() > 8 { format!(", ... ({} in all)", ts.len()) } else { String::new() };
    super::out::line(format_args!(
        "  {} sampling steps ({:?}): {}{more}",
        ts.len(),
        a.spacing,
        shown.join(", ")
    ));
    super::out::line(format_args!(
        "{:>6} {:>12} {:>12} {:>12} {:>12} {:>12} {:>12}",
        "t", "beta", "abar", "c0", "c1", "cmu", "btilde"
    ));
    let mut rows: Vec<usize> = ts.iter().take(4).chain(ts.iter().rev().take(2)).copied().collect();
    rows.sort_unstable_by(|a, b| b.cmp(a));
    rows.dedup();
    for t in rows {
        super::out::line(format_args!(
            "{t:>6} {:>12.5e} {:>12.5e} {:>12.5e} {:>12.5e} {:>12.5e} {:>12.5e}",
            s.beta(t),
            s.abar(t),
            s.c0(t),
            s.c1(t),
            s.cmu(t),
            s.posterior_variance(t)
        ));
    }
    Ok(())
}
