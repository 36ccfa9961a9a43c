use clap::Args as ClapArgs;
use dmc::options::tables::ScheduleCommand;
use dmc::Result;

#[derive(ClapArgs, Debug)]
pub struct Args {
    #[command(flatten)]
    schedule: ScheduleCommand,
    /// Print one JSON object with arrays indexed by t = 1..T.
    #[arg(long)]
    json: bool,
}

pub fn run(a: Args) -> Result<()> {
    if a.json {
        super::out::line(format_args!("{}", a.schedule.json()?));
        return Ok(());
    }
    let (s, ts) = a.schedule.build()?;
    let t_max = s.train_steps();
    let a = a.schedule;
    super::out::line(format_args!("schedule {:?}, T = {t_max}", a.schedule));
    super::out::line(format_args!("  beta_1 = {:.6e}, beta_T = {:.6e}", s.beta(1), s.beta(t_max)));
    super::out::line(format_args!(
        "  abar_T = {:.6e} (signal left at t = T: sqrt = {:.4e})",
        s.abar(t_max),
        s.abar(t_max).sqrt()
    ));
    super::out::line(format_args!("  eta_T  = {:.6}", s.eta(t_max)));
    let (t_peak, f_peak) =
        (1..=t_max)
            .map(|t| (t, s.shift_fraction(t)))
            .fold((0, f64::MIN), |a, b| if b.1 > a.1 { b } else { a });
    super::out::line(format_args!(
        "  shift {:?}: m_t / mu peaks at {f_peak:.4} (t = {t_peak}); {:.4} at t = T/10",
        a.shift_schedule,
        s.shift_fraction((t_max / 10).max(1))
    ));
    let shown: Vec<String> = ts.iter().take(8).map(|t| t.to_string()).collect();
    let more = if ts.len() > 8 { format!(", ... ({} in all)", ts.len()) } else { String::new() };
    super::out::line(format_args!(
        "  {} sampling steps ({:?}): {}{more}",
        ts.len(),
        a.spacing,
        shown.join(", ")
    ));
    super::out::line(format_args!(
        "{:>6} {:>12} {:>12} {:>12} {:>12} {:>12} {:>12} {:>12}",
        "t", "beta", "abar", "m_t/mu", "c0", "c1", "cmu", "btilde"
    ));
    let mut rows: Vec<usize> = ts.iter().take(4).chain(ts.iter().rev().take(2)).copied().collect();
    rows.sort_unstable_by(|a, b| b.cmp(a));
    rows.dedup();
    for t in rows {
        super::out::line(format_args!(
            "{t:>6} {:>12.5e} {:>12.5e} {:>12.5e} {:>12.5e} {:>12.5e} {:>12.5e} {:>12.5e}",
            s.beta(t),
            s.abar(t),
            s.shift_fraction(t),
            s.c0(t),
            s.c1(t),
            s.cmu(t),
            s.posterior_variance(t)
        ));
    }
    Ok(())
}
