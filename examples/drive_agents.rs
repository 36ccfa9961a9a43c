//! Does a drive network read the other agents? `cargo run --release --example drive_agents --
//! MODEL TASK [SCENES] [HELD_OUT_SEED]` evaluates a coupled model of a drive task twice on the
//! same held-out scenes, requests and noise (100 DDPM steps, 6 per feasible mode, the held-out
//! set of `dmc eval` or of `--held-out-seed`): once as `dmc eval` does, once with the agents'
//! context tokens masked out (so the network sees the ego and the lanes only), and scores both
//! against the real scenes, agents included. A network that reads the agents collides more
//! when it cannot see them and moves its paths when they appear; one that ignores them gives
//! the same samples both times. Printed: the collision rate pooled over samples (on requests of
//! the scene's reference mode, whose path the scene was made to leave free, and of the other
//! modes), off-road and the share labelled as asked (pooled), `dmc eval`'s per-mode collision
//! rate and the blind driver's beside it, and how far the paths move (mean and largest
//! end-point distance between the two runs' paths, m).
mod common;

use std::path::Path;

use common::{drive_samples, eval_model, rate};
use dmc::data::{Dataset, RowContext};
use dmc::error::Result;
use dmc::sampler::Method;
use dmc::task::drive::dynamics::rollout;
use dmc::task::drive::{F_TYPE, TOKENS};
use dmc::task::metrics::Metrics;
use dmc::task::{task_by_name, Samples, Task};

/// A drive task whose generated rows have the agents' tokens masked out (their features zeroed,
/// their mask entries false); everything else is the task's own.
struct Masked(Box<dyn Task>);

impl Task for Masked {
    fn name(&self) -> &'static str {
        self.0.name()
    }
    fn dim(&self) -> usize {
        self.0.dim()
    }
    fn modes(&self) -> usize {
        self.0.modes()
    }
    fn label_names(&self) -> Vec<String> {
        self.0.label_names()
    }
    fn context_shape(&self) -> Option<(usize, usize)> {
        self.0.context_shape()
    }
    fn scene_modes(&self, held_out: &Dataset, row: usize) -> Vec<u32> {
        self.0.scene_modes(held_out, row)
    }
    fn generate(&self, n: usize, seed: u64) -> Result<Dataset> {
        let mut d = self.0.generate(n, seed)?;
        let (m, c, ctx) = d.ctx.as_mut().unwrap();
        let (m, c) = (*m, *c);
        let mask = d.ctx_mask.as_mut().unwrap();
        for (tok, on) in ctx.chunks_exact_mut(c).zip(mask.iter_mut()) {
            if tok[F_TYPE + 1] == 1.0 {
                tok.fill(0.0);
                *on = false;
            }
        }
        assert_eq!(m, TOKENS);
        Ok(d)
    }
    fn label(&self, x: &[f32], ctx: RowContext<'_>) -> u32 {
        self.0.label(x, ctx)
    }
    fn soft_log_posterior(&self, x: &[f64], target: u32, ctx: RowContext<'_>) -> (f64, Vec<f64>) {
        self.0.soft_log_posterior(x, target, ctx)
    }
    fn score(&self, samples: &Samples<'_>, scenes: &Dataset) -> Result<Metrics> {
        self.0.score(samples, scenes)
    }
    fn has_energy(&self) -> bool {
        self.0.has_energy()
    }
    fn fidelity_dim(&self) -> usize {
        self.0.fidelity_dim()
    }
    fn fidelity_points(&self, x: &[f32], ctx: RowContext<'_>) -> Vec<f32> {
        self.0.fidelity_points(x, ctx)
    }
    fn plot(&self, path: &Path, data: &Dataset, samples: &Samples<'_>) -> Result<()> {
        self.0.plot(path, data, samples)
    }
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let [model, task] = [&args[0], &args[1]];
    let scenes = args.get(2).map_or(32, |s| s.parse().unwrap());
    let seed = args.get(3).map(|s| s.parse().unwrap());
    let states = task.starts_with("drive-states");
    let seen = eval_model(model, Method::Coupled, 0.0, scenes, seed, task_by_name(task).unwrap().as_ref());
    let blind = Masked(task_by_name(task).unwrap());
    let unseen = eval_model(model, Method::Coupled, 0.0, scenes, seed, &blind);
    let (a, b) = (drive_samples(&seen, states), drive_samples(&unseen, states));
    assert_eq!(a.len(), b.len());
    println!("{model} on {task}, {scenes} scenes, {} samples", a.len());
    println!(
        "{:<22} {:>14} {:>14} {:>14} {:>14} {:>14}",
        "agents", "collision", "ref. mode", "other modes", "off-road", "labelled"
    );
    for (name, s, r) in [("seen (dmc eval)", &a, &seen), ("masked", &b, &unseen)] {
        let all: Vec<_> = s.iter().collect();
        let own: Vec<_> = s.iter().filter(|x| x.requested == x.reference).collect();
        let other: Vec<_> = s.iter().filter(|x| x.requested != x.reference).collect();
        println!(
            "{name:<22} {} {} {} {} {}   (per mode: collision {:.3}, blind driver {:.3})",
            rate(&all, |x| x.outcome.collision),
            rate(&own, |x| x.outcome.collision),
            rate(&other, |x| x.outcome.collision),
            rate(&all, |x| x.outcome.offroad),
            rate(&all, |x| x.outcome.label == x.requested),
            r.metrics.extra["collision_rate"],
            r.metrics.extra["blind_collision_rate"],
        );
    }
    let end = |x: &common::DriveSample| rollout(&x.controls, x.scene.v0).last().unwrap().p;
    let moved: Vec<f64> = a
        .iter()
        .zip(&b)
        .map(|(x, y)| {
            let (p, q) = (end(x), end(y));
            (p[0] - q[0]).hypot(p[1] - q[1])
        })
        .collect();
    let with_agents: Vec<f64> =
        a.iter().zip(&moved).filter(|(x, _)| !x.scene.agents.is_empty()).map(|(_, &m)| m).collect();
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len().max(1) as f64;
    println!(
        "end points move {:.2} m on average ({:.2} m in the {} samples whose scene has agents), at most {:.1} m",
        mean(&moved),
        mean(&with_agents),
        with_agents.len(),
        moved.iter().cloned().fold(0.0, f64::max)
    );
}
