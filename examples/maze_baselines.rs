//! Model-free reference points for `dmc eval --task maze`: the expert's own windows and a
//! straight line from start to goal, planned for the same held-out scenes `dmc eval` samples
//! (the first `--scenes` rows of the held-out data) and scored by the same executor.
//!
//! `cargo run --release --example maze_baselines [-- SCENES]` (default 32).

use dmc::eval::HELD_OUT_SEED;
use dmc::task::maze::{Maze, DEFAULT_HORIZON};
use dmc::task::{Samples, Task};

fn main() -> dmc::Result<()> {
    let scenes: usize = std::env::args().nth(1).map_or(Ok(32), |s| s.parse()).expect("SCENES: a count");
    let t = Maze::new(DEFAULT_HORIZON);
    let held = t.generate(4000, HELD_OUT_SEED)?;
    let n = scenes.min(held.len());
    let d = t.dim();
    let cond = &held.cond.as_ref().expect("maze data has a condition").1;
    let rows: Vec<usize> = (0..n).collect();
    let labels = &held.labels[..n];
    let straight: Vec<f32> = rows
        .iter()
        .flat_map(|&i| {
            let c = &cond[4 * i..4 * i + 4];
            t.straight_line_plan([c[0] as f64, c[1] as f64], [c[2] as f64, c[3] as f64])
        })
        .collect();
    for (name, x) in [("expert windows", &held.x[..n * d]), ("straight line", &straight[..])] {
        let m = t.evaluate(&Samples { x, requested: labels, scenes: Some(&rows) }, &held)?;
        println!("{name} on the first {n} held-out scenes:\n{m}\n");
    }
    Ok(())
}
