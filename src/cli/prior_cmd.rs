use clap::Args as ClapArgs;
use dmc::prior::{Embedding, Prior, PriorSpec, SigmaChoice, SigmaRule};
use dmc::Result;
use serde_json::json;

/// Prior flags shared by `dmc prior`, `dmc init` and `dmc train` (SPEC §1.5).
#[derive(ClapArgs, Debug, Clone)]
pub struct PriorFlags {
    /// Number of modes k (>= 2).
    #[arg(long)]
    pub modes: usize,
    /// Radius delta: every mode mean has |mu| = delta.
    #[arg(long, default_value_t = 1.0, allow_negative_numbers = true)]
    pub delta: f64,
    /// Placement of the means [default: pad if k <= D, helmert if k = D+1, else sphere].
    #[arg(long, value_enum)]
    pub embedding: Option<Embedding>,
    /// The components' scale sigma [default: 1].
    #[arg(long, conflicts_with = "sigma_rule", allow_negative_numbers = true)]
    pub sigma: Option<f64>,
    /// Choose sigma as the largest the rule allows at --confidence.
    #[arg(long, value_enum)]
    pub sigma_rule: Option<SigmaRule>,
    /// Confidence level c of the chi-square ball, for the rule and the report.
    #[arg(long, default_value_t = 0.95)]
    pub confidence: f64,
}

impl PriorFlags {
    /// The library spec for data dimension `dim` and a seed (used by `spread` and `sphere`).
    pub fn spec(&self, dim: usize, seed: u64) -> PriorSpec {
        let mut s = PriorSpec::new(self.modes, dim, self.delta);
        s.embedding = self.embedding;
        s.sigma = match self.sigma_rule {
            Some(r) => SigmaChoice::Rule(r),
            None => SigmaChoice::Given(self.sigma.unwrap_or(1.0)),
        };
        s.confidence = self.confidence;
        s.seed = seed;
        s
    }
}

#[derive(ClapArgs, Debug)]
pub struct Args {
    #[command(flatten)]
    prior: PriorFlags,
    /// Data dimension D.
    #[arg(long)]
    dim: usize,
    /// Seed of the `spread` map and the `sphere` repulsion start.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Print one JSON object.
    #[arg(long)]
    json: bool,
}

pub fn run(a: Args) -> Result<()> {
    let spec = a.prior.spec(a.dim, a.seed);
    let prior = Prior::build(&spec)?;
    let emb = spec.embedding.unwrap_or(Embedding::default_for(spec.modes, spec.dim));
    let sep = prior.separation(spec.confidence)?;
    if a.json {
        let v = json!({
            "modes": prior.modes(),
            "dim": prior.dim(),
            "delta": spec.delta,
            "embedding": emb,
            "means": prior.means,
            "sigmas": prior.sigmas,
            "weights": prior.weights,
            "pairwise": sep.pairs,
            "min_distance": sep.min_distance,
            "confidence": sep.confidence,
            "chi2": { "exact": sep.chi2_exact, "wilson_hilferty": sep.chi2_wilson_hilferty },
            "rules": sep.rules,
            "worst_pair": sep.worst_pair,
            "worst_bayes_error": sep.worst_pair.as_ref().map(|p| p.bayes_error),
        });
        super::out::line(format_args!("{v}"));
        return Ok(());
    }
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
