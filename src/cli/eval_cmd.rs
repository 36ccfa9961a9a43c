use std::path::PathBuf;

use clap::Args as ClapArgs;
use dmc::options::eval::{flag_name, EvalCommand};
use dmc::task::Samples;
use dmc::Result;

#[derive(ClapArgs, Debug)]
pub struct Args {
    #[command(flatten)]
    eval: EvalCommand,
    /// Draw held-out data and samples coloured by mode to this PNG.
    #[arg(long)]
    plot: Option<PathBuf>,
    /// Print the metrics as JSON.
    #[arg(long)]
    json: bool,
}

pub fn run(a: Args) -> Result<()> {
    let run = a.eval.run()?;
    if let Some(note) = &run.backend_note {
        eprintln!("{note}");
    }
    if let Some(note) = &run.chain_note {
        eprintln!("{note}");
    }
    let r = &run.report;
    if let Some(p) = &a.plot {
        run.task.plot(
            p,
            &r.held_out,
            &Samples { x: &r.samples, requested: &r.requested, scenes: r.scene_rows.as_deref() },
        )?;
    }
    if a.json {
        super::out::line(run.json());
    } else {
        let o = &run.options;
        super::out::line(format_args!(
            "model {} ({}), {} {}, {} per mode",
            run.name,
            run.loaded.hash,
            flag_name(&o.method),
            flag_name(&o.sampler),
            o.per_mode
        ));
        super::out::line(&r.metrics);
        let n = r.summary.trajectories.max(1) as f64;
        super::out::line(format_args!(
            "cost: {:.1} forward + {:.1} backward network rows and {:.3} ms per trajectory ({})",
            r.summary.forward_rows as f64 / n,
            r.summary.backward_rows as f64 / n,
            1e3 * r.summary.seconds / n,
            r.summary.backend
        ));
        if let Some(p) = &a.plot {
            eprintln!("plot written to {}", p.display());
        }
    }
    Ok(())
}
