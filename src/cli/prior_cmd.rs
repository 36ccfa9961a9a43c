use clap::Args as ClapArgs;
use dmc::options::tables::PriorCommand;
use dmc::Result;

pub use dmc::options::tables::PriorFlags;

#[derive(ClapArgs, Debug)]
pub struct Args {
    #[command(flatten)]
    prior: PriorCommand,
    /// Print one JSON object.
    #[arg(long)]
    json: bool,
}

pub fn run(a: Args) -> Result<()> {
    if a.json {
        super::out::line(format_args!("{}", a.prior.json()?));
        return Ok(());
    }
    let (prior, spec, emb) = a.prior.build()?;
    let sep = prior.separation(spec.confidence)?;
    super::out::line(format_args!(
        "prior: k = {} modes in D = {}, delta = {}, embedding {:?}",
        prior.modes(),
        prior.dim(),
        spec.delta,
        emb
    ));
    for (l, m) in prior.means.iter().enumerate() {
        let shown: Vec<String> = m.iter().take(6).map(|x| format!("{x:+.4}")).collect();
        let more = if m.len() > 6 { ", ..." } else { "" };
        super::out::line(format_args!(
            "  mode {l}: sigma {:.4}, weight {:.4}, mu = [{}{more}]",
            prior.sigmas[l],
            prior.weights[l],
            shown.join(", ")
        ));
    }
    super::out::line(format_args!(
        "pairwise distance: min {:.4} (simplex: delta sqrt(2k/(k-1)) = {:.4})",
        sep.min_distance,
        spec.delta * (2.0 * spec.modes as f64 / (spec.modes as f64 - 1.0)).sqrt()
    ));
    super::out::line(format_args!(
        "chi2_{{{},{}}}: exact {:.4}, Wilson-Hilferty {:.4}",
        prior.dim(),
        sep.confidence,
        sep.chi2_exact,
        sep.chi2_wilson_hilferty
    ));
    for r in &sep.rules {
        super::out::line(format_args!(
            "rule {:<8} radius {:.4} <= {:.4}: {} (largest sigma {:.4})",
            format!("{:?}", r.rule).to_lowercase(),
            r.radius,
            r.limit,
            if r.holds { "holds" } else { "fails" },
            r.max_sigma
        ));
    }
    if let Some(w) = &sep.worst_pair {
        super::out::line(format_args!(
            "worst pair ({}, {}): distance {:.4}, Bayes error {:.3e}",
            w.i, w.j, w.distance, w.bayes_error
        ));
    }
    Ok(())
}
