use clap::Args as ClapArgs;
use dmc::options::train::TrainFlags;
use dmc::Result;

#[derive(ClapArgs, Debug)]
pub struct Args {
    #[command(flatten)]
    train: TrainFlags,
    /// Print a JSON summary.
    #[arg(long)]
    json: bool,
}

pub fn run(a: Args) -> Result<()> {
    let run = a.train.train(None, !a.json)?;
    if a.json {
        super::out::line(run.json());
    } else {
        eprintln!("{}", run.summary());
    }
    Ok(())
}
