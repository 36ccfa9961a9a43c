//! `maze` (paper Table III, docs/tasks.md, "maze"): the stand-in for D4RL's Maze2D — one
//! model for the three D4RL mazes, a point-mass ball, expert windows as samples, start and goal
//! as the global condition.
//!
//! Definition (fixed; every number is normative for this task):
//! - **Layouts** ([`layout`]): D4RL's U-maze, medium and large strings; cell (i, j) spans
//!   `[i-0.5, i+0.5] x [j-0.5, j+0.5]`, free-cell centres are integer points, outside the grid
//!   is wall. All three share one coordinate frame.
//! - **Dynamics** ([`sim`]): D4RL's point mass (mass 4.18879, gear 100, `u` in [-1, 1], damping
//!   1, dt 0.01, semi-implicit Euler, velocity clipped to [-5, 5]); the ball (radius 0.1) stops
//!   its normal velocity at wall contact.
//! - **Sample** (D = 6 H, H = `horizon`, default [`DEFAULT_HORIZON`]): per step
//!   `[x, y, vx, vy, ux, uy]` (Diffuser's state + action; `u_t` is applied at state t).
//! - **Generation**: one Philox stream (`PhiloxStream::new(seed, 0x4d415a45)`), row by row (so
//!   `generate(n, s)` is a prefix of `generate(n + m, s)`): a uniform picks the maze (equal
//!   odds), a uniform the burn-in `b` in `[0, episode length)`; the expert
//!   ([`expert::Expert`], D4RL's waypoint controller: BFS cell path, waypoints at cell centres
//!   +-0.1, PD `u = clip(10 (wp - x) - v, -1, 1)`, next waypoint within 0.1 and below speed 1)
//!   starts at rest at a random free point (cell centre +-0.1), with a random goal that is
//!   replaced on arrival (within 0.1) or after the episode length; it runs `b` steps, then H
//!   steps are recorded.
//! - **Mode** = maze (0 `umaze`, 1 `medium`, 2 `large`). **Condition** `cond [N, 4]` = (start
//!   xy, goal xy) where start is the window's first position and **goal is the window's final
//!   position** (Diffuser's maze2d conditioning on the trajectory's end points, so every pair is
//!   reachable within H steps). Extra tensors: `maze [N, 1]` (the maze index, the scene) and
//!   `episode_goal [N, 2]` (the goal the expert was heading for at the window's end).
//! - **Labeller** g(x): the maze in which the planned path (positions of x, joined by segments)
//!   has the least length inside wall cells ([`layout::MazeLayout::wall_length`]). Ties (e.g. a
//!   path free in two mazes) go to the conditioning: first to mazes where the condition's start
//!   and goal are free, then to the conditioning row's maze, then to the lower index. The
//!   expert never enters walls, so the data's labels are `g(x)` with their own rows' context.
//! - **Surrogate** for guidance: `log softmax_m(-BETA sum_t w_m(p_t))` with `w_m` a smooth wall
//!   occupancy (logistic box of temperature [`TAU`], [`layout::MazeLayout::soft_wall`]); it is the
//!   differentiable version of "least length in walls" and ignores the tie-breaks.
//! - **Metrics** (samples' `scenes` name the held-out row whose start and goal conditioned each
//!   plan; the row's maze is the environment): the plan is executed from rest at the start with
//!   Diffuser's tracker ([`expert::Tracker`]) for D4RL's episode length (300 / 600 / 800
//!   steps); reward = steps within 0.5 of the goal, success = the episode ends within 0.5;
//!   wall crossing = the planned path passes through a wall cell of its maze; normalised score
//!   `100 (R - R_min) / (R_max - R_min)` with the scene maze's references ([`Reference`]),
//!   reported per requested mode (normally the scene's maze) and averaged over modes in
//!   `extra` (`success`, `reward`, `score`, `wall_cross`; per mode also `r_min`, `r_max`);
//!   "spurious" = the plan
//!   crosses walls in all three mazes (feasible in none); control accuracy from g; energy
//!   distance to the held-out windows of the requested maze.
//!
//! Reference returns ([`Reference`]): measured in our simulator on [`REF_PAIRS`] start/goal
//! pairs per maze taken the same way as the data's conditions (windows of this task's H from
//! `generate`'s procedure with seed [`REF_SEED`]), all starting at rest; `R_max` is the
//! jitter-free expert, `R_min` the uniform random policy (seeded per pair). D4RL's published
//! references (MuJoCo dynamics, its fixed goal, `maze2d-*-v1`) for comparison:
//! U-maze `R_min = 23.85`, `R_max = 161.86`; medium `13.13`, `277.39`; large `6.7`, `273.99`.
//! Ours at H = 128 (pinned by a test): U-maze `R_min = 25.86`, `R_max = 246.64`; medium
//! `27.06`, `514.78`; large `25.22`, `707.52` — higher maxima than D4RL's because our goals are
//! the windows' ends (at most H expert steps away) rather than D4RL's one far fixed goal.

pub mod expert;
pub mod layout;
pub mod sim;

use std::path::Path;
use std::sync::OnceLock;

use rayon::prelude::*;

use super::metrics::Metrics;
use super::plot::{mode_color, Figure, Mark, Rgb, LIGHT_GREY};
use super::{Samples, Task};
use crate::data::{Dataset, RowContext};
use crate::error::{Error, Result};
use crate::rng::PhiloxStream;
use expert::{expert_episode, expert_window, random_episode, run_episode, Tracker, EPISODE_STEPS};
use layout::{layouts, MazeLayout};

/// Default plan horizon H (docs/tasks.md, "maze"; the paper uses 384).
pub const DEFAULT_HORIZON: usize = 128;
/// Numbers per step: `[x, y, vx, vy, ux, uy]`.
pub const STEP: usize = 6;
/// Mode names.
pub const NAMES: [&str; 3] = ["umaze", "medium", "large"];
/// D4RL's published `(R_min, R_max)` of `maze2d-{umaze,medium,large}-v1` (MuJoCo).
pub const D4RL_REFERENCE: [(f64, f64); 3] = [(23.85, 161.86), (13.13, 277.39), (6.7, 273.99)];
/// Start/goal pairs per maze of the reference returns.
pub const REF_PAIRS: usize = 64;
/// Seed of the reference pairs.
pub const REF_SEED: u64 = 0x5245_4650;
/// Temperature of the smooth wall occupancy of the surrogate.
pub const TAU: f64 = 0.05;
/// Scale of the surrogate's wall penalty per path point.
pub const BETA: f64 = 1.0;
/// Philox tag of the generator.
const TAG_MAZE: u32 = 0x4d41_5a45;

/// `R_min` and `R_max` of one maze.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Reference {
    /// Mean return of the uniform random policy.
    pub r_min: f64,
    /// Mean return of the expert.
    pub r_max: f64,
}

impl Reference {
    /// `100 (r - R_min) / (R_max - R_min)`.
    pub fn score(&self, r: f64) -> f64 {
        100.0 * (r - self.r_min) / (self.r_max - self.r_min)
    }
}

/// The maze task; see the module documentation for its definition.
#[derive(Debug)]
pub struct Maze {
    horizon: usize,
    layouts: [MazeLayout; 3],
    refs: OnceLock<[Reference; 3]>,
}

impl Default for Maze {
    fn default() -> Self {
        Self::new(DEFAULT_HORIZON)
    }
}

/// A conditioning start/goal pair.
pub type Pair = ([f64; 2], [f64; 2]);

impl Maze {
    /// The task with plans of `horizon` steps (at least 2).
    pub fn new(horizon: usize) -> Self {
        Maze { horizon: horizon.max(2), layouts: layouts(), refs: OnceLock::new() }
    }

    /// Plan horizon H.
    pub fn horizon(&self) -> usize {
        self.horizon
    }

    /// MazeLayout of maze m.
    pub fn layout(&self, m: usize) -> &MazeLayout {
        &self.layouts[m]
    }

    /// One row: maze index and window, from the generator stream.
    fn row(&self, rng: &mut PhiloxStream) -> (usize, expert::Window) {
        let m = ((rng.uniform() * 3.0) as usize).min(2);
        let burn = ((rng.uniform() * EPISODE_STEPS[m] as f64) as usize).min(EPISODE_STEPS[m] - 1);
        (m, expert_window(&self.layouts[m], m, self.horizon, burn, rng))
    }

    /// Start (first position) and goal (last position) of a window.
    fn ends(&self, x: &[f32]) -> Pair {
        let l = (self.horizon - 1) * STEP;
        ([x[0] as f64, x[1] as f64], [x[l] as f64, x[l + 1] as f64])
    }

    /// The fixed reference pairs of maze m: [`REF_PAIRS`] windows' ends drawn as in
    /// [`Task::generate`] with the maze fixed, from seed [`REF_SEED`].
    pub fn reference_pairs(&self, m: usize) -> Vec<Pair> {
        let mut rng = PhiloxStream::new(REF_SEED ^ m as u64, TAG_MAZE);
        (0..REF_PAIRS)
            .map(|_| {
                let burn = ((rng.uniform() * EPISODE_STEPS[m] as f64) as usize).min(EPISODE_STEPS[m] - 1);
                self.ends(&expert_window(&self.layouts[m], m, self.horizon, burn, &mut rng).x)
            })
            .collect()
    }

    /// Expert and random returns on the reference pairs of maze m, per pair.
    pub fn reference_returns(&self, m: usize) -> (Vec<f64>, Vec<f64>) {
        let l = &self.layouts[m];
        self.reference_pairs(m)
            .par_iter()
            .enumerate()
            .map(|(k, &(s, g))| {
                (expert_episode(l, m, s, g).reward, random_episode(l, m, s, g, k as u64).reward)
            })
            .unzip()
    }

    /// `R_min`, `R_max` per maze (computed once per task instance, deterministically).
    pub fn references(&self) -> [Reference; 3] {
        *self.refs.get_or_init(|| {
            [0, 1, 2].map(|m| {
                let (e, r) = self.reference_returns(m);
                let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
                Reference { r_min: mean(&r), r_max: mean(&e) }
            })
        })
    }

    /// Planned positions of a sample.
    pub fn positions(&self, x: &[f32]) -> Vec<[f64; 2]> {
        x.chunks_exact(STEP).map(|s| [s[0] as f64, s[1] as f64]).collect()
    }

    /// Planned states `[x, y, vx, vy]` of a sample.
    pub fn states(&self, x: &[f32]) -> Vec<[f64; 4]> {
        x.chunks_exact(STEP).map(|s| [s[0], s[1], s[2], s[3]].map(|v| v as f64)).collect()
    }

    /// Execute plan `x` in maze m from rest at `start`, scored against `goal`.
    pub fn execute(&self, m: usize, x: &[f32], start: [f64; 2], goal: [f64; 2]) -> expert::Episode {
        let plan = self.states(x);
        run_episode(&self.layouts[m], start, goal, EPISODE_STEPS[m], &mut Tracker { plan: &plan })
    }

    /// The scene of a row: its maze and conditioning pair, when the row context has them.
    fn scene(&self, ctx: RowContext<'_>) -> (Option<usize>, Option<Pair>) {
        let m = ctx.extra("maze").map(|v| (v[0].max(0.0) as usize).min(2));
        let pair = ctx
            .cond()
            .filter(|c| c.len() >= 4)
            .map(|c| ([c[0] as f64, c[1] as f64], [c[2] as f64, c[3] as f64]));
        (m, pair)
    }

    /// A plan with straight-line positions from `start` to `goal` over H steps (constant
    /// velocity, zero controls): the model-free baseline planner.
    pub fn straight_line_plan(&self, start: [f64; 2], goal: [f64; 2]) -> Vec<f32> {
        let h = self.horizon;
        let dt_total = (h - 1) as f64 * sim::DT;
        let v = [(goal[0] - start[0]) / dt_total, (goal[1] - start[1]) / dt_total];
        (0..h)
            .flat_map(|t| {
                let f = t as f64 / (h - 1) as f64;
                let p = [start[0] + f * (goal[0] - start[0]), start[1] + f * (goal[1] - start[1])];
                [p[0], p[1], v[0], v[1], 0.0, 0.0].map(|c| c as f32)
            })
            .collect()
    }
}

impl Task for Maze {
    fn name(&self) -> &'static str {
        "maze"
    }

    fn dim(&self) -> usize {
        STEP * self.horizon
    }

    fn modes(&self) -> usize {
        3
    }

    fn label_names(&self) -> Vec<String> {
        NAMES.iter().map(|s| s.to_string()).collect()
    }

    fn scene_modes(&self, held_out: &Dataset, row: usize) -> Vec<u32> {
        vec![held_out.labels[row]]
    }

    fn cond_dim(&self) -> Option<usize> {
        Some(4)
    }

    fn generate(&self, n: usize, seed: u64) -> Result<Dataset> {
        let mut rng = PhiloxStream::new(seed, TAG_MAZE);
        let d = self.dim();
        let (mut x, mut labels) = (Vec::with_capacity(n * d), Vec::with_capacity(n));
        let (mut cond, mut maze, mut goal) = (Vec::with_capacity(4 * n), Vec::with_capacity(n), Vec::new());
        for _ in 0..n {
            let (m, w) = self.row(&mut rng);
            let (s, g) = self.ends(&w.x);
            cond.extend([s[0], s[1], g[0], g[1]].map(|v| v as f32));
            maze.push(m as f32);
            goal.extend(w.episode_goal.map(|v| v as f32));
            labels.push(m as u32);
            x.extend(w.x);
        }
        let mut data = Dataset::new(d, x, labels, 3);
        data.label_names = self.label_names();
        data.cond = Some((4, cond));
        data.extra.insert("maze".into(), (vec![n, 1], maze));
        data.extra.insert("episode_goal".into(), (vec![n, 2], goal));
        data.integer_extra.insert("maze".into());
        Ok(data)
    }

    fn label(&self, x: &[f32], ctx: RowContext<'_>) -> u32 {
        let pts = self.positions(x);
        let len: Vec<f64> = self.layouts.iter().map(|l| l.wall_length(&pts)).collect();
        let best = len.iter().cloned().fold(f64::INFINITY, f64::min);
        let tied: Vec<usize> = (0..3).filter(|&m| len[m] <= best + 1e-12).collect();
        let (row_maze, pair) = self.scene(ctx);
        let fits =
            |m: usize| pair.is_some_and(|(s, g)| !self.layouts[m].in_wall(s) && !self.layouts[m].in_wall(g));
        let pick = tied.iter().copied().filter(|&m| fits(m)).collect::<Vec<_>>();
        let pool = if pick.is_empty() { tied } else { pick };
        let m = row_maze.filter(|m| pool.contains(m)).unwrap_or(pool[0]);
        m as u32
    }

    fn inpaint_pairs(&self) -> Option<Vec<(usize, usize)>> {
        let last = STEP * (self.horizon - 1);
        Some(vec![(0, 0), (1, 1), (last, 2), (last + 1, 3)])
    }

    fn soft_log_posterior(&self, x: &[f64], target: u32, _ctx: RowContext<'_>) -> (f64, Vec<f64>) {
        let mut s = [0.0f64; 3];
        let mut g = vec![vec![0.0f64; x.len()]; 3];
        for (m, l) in self.layouts.iter().enumerate() {
            for (t, st) in x.chunks_exact(STEP).enumerate() {
                let (w, dw) = l.soft_wall([st[0], st[1]], TAU);
                s[m] -= BETA * w;
                g[m][STEP * t] = -BETA * dw[0];
                g[m][STEP * t + 1] = -BETA * dw[1];
            }
        }
        let mx = s.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
        let lse = mx + s.iter().map(|v| (v - mx).exp()).sum::<f64>().ln();
        let tgt = (target as usize).min(2);
        let mut grad = g[tgt].clone();
        for m in 0..3 {
            let p = (s[m] - lse).exp();
            grad.iter_mut().zip(&g[m]).for_each(|(o, gm)| *o -= p * gm);
        }
        (s[tgt] - lse, grad)
    }

    /// The plan positions `[x_0, y_0, x_1, y_1, ...]` (docs/tasks.md, "Fidelity: precision and recall").
    fn fidelity_points(&self, x: &[f32], _ctx: RowContext<'_>) -> Vec<f32> {
        x.chunks_exact(STEP).flat_map(|s| [s[0], s[1]]).collect()
    }

    fn fidelity_dim(&self) -> usize {
        2 * self.horizon
    }

    fn score(&self, samples: &Samples<'_>, held_out: &Dataset) -> Result<Metrics> {
        let d = self.dim();
        samples.check(d, 3, held_out.len())?;
        if held_out.dim != d || held_out.k != 3 {
            return Err(Error::data(format!(
                "held-out data has D = {}, k = {}; maze with H = {} needs D = {d}, k = 3",
                held_out.dim, held_out.k, self.horizon
            )));
        }
        let Some(scenes) = samples.scenes else {
            return Err(Error::invalid(
                "maze evaluation needs each sample's scene (the held-out row whose start and goal conditioned it)",
            ));
        };
        if held_out.cond.as_ref().map(|c| c.0) != Some(4) {
            return Err(Error::data("maze held-out data needs cond [N, 4] (start xy, goal xy)"));
        }
        let refs = self.references();
        struct One {
            label: u32,
            crosses: bool,
            spurious: bool,
            reward: f64,
            success: bool,
            score: f64,
        }
        let per: Vec<One> = (0..samples.len())
            .into_par_iter()
            .map(|i| {
                let x = &samples.x[i * d..(i + 1) * d];
                let ctx = held_out.row_context(scenes[i]);
                let (m, pair) = self.scene(ctx);
                let m = m.unwrap_or(held_out.labels[scenes[i]] as usize).min(2);
                let (start, goal) = pair.expect("cond checked above");
                let pts = self.positions(x);
                let crossing: Vec<bool> = self.layouts.iter().map(|l| l.crosses_wall(&pts)).collect();
                let ep = self.execute(m, x, start, goal);
                One {
                    label: self.label(x, ctx),
                    crosses: crossing[m],
                    spurious: crossing.iter().all(|&c| c),
                    reward: ep.reward,
                    success: ep.success,
                    score: refs[m].score(ep.reward),
                }
            })
            .collect();
        let labels: Vec<u32> = per.iter().map(|o| o.label).collect();
        let spurious: Vec<bool> = per.iter().map(|o| o.spurious).collect();
        let mut m =
            Metrics::classify(self.name(), &self.label_names(), samples.requested, &labels, Some(&spurious))?;
        let keys = ["success", "reward", "score", "wall_cross"];
        for pm in m.per_mode.iter_mut() {
            let mine: Vec<&One> =
                per.iter().zip(samples.requested).filter(|(_, &r)| r == pm.mode).map(|(o, _)| o).collect();
            let r = refs[pm.mode as usize];
            pm.extra.insert("r_min".into(), r.r_min);
            pm.extra.insert("r_max".into(), r.r_max);
            if mine.is_empty() {
                continue;
            }
            let mean = |f: &dyn Fn(&One) -> f64| mine.iter().map(|o| f(o)).sum::<f64>() / mine.len() as f64;
            pm.extra.insert("success".into(), mean(&|o| o.success as u8 as f64));
            pm.extra.insert("reward".into(), mean(&|o| o.reward));
            pm.extra.insert("score".into(), mean(&|o| o.score));
            pm.extra.insert("wall_cross".into(), mean(&|o| o.crosses as u8 as f64));
        }
        for key in keys {
            let v: Vec<f64> = m.per_mode.iter().filter_map(|pm| pm.extra.get(key).copied()).collect();
            if !v.is_empty() {
                m.extra.insert(key.into(), v.iter().sum::<f64>() / v.len() as f64);
            }
        }
        Ok(m)
    }

    fn plot(&self, path: &Path, data: &Dataset, samples: &Samples<'_>) -> Result<()> {
        let d = self.dim();
        samples.check(d, 3, data.len())?;
        plot_mazes(self, path, data, samples)
    }
}

/// Horizontal offset of maze m in the figure (mazes side by side, column j to the right,
/// row i downwards as in the layout strings).
const PLOT_OFFSET: [f64; 3] = [0.0, 6.0, 15.0];
/// Plans drawn per maze.
const PLOT_PLANS: usize = 6;
/// Data windows drawn per maze.
const PLOT_DATA: usize = 40;
const WALL: Rgb = [90, 90, 90];

fn plot_mazes(task: &Maze, path: &Path, data: &Dataset, samples: &Samples<'_>) -> Result<()> {
    let d = task.dim();
    let mut f = Figure::new(1500, 510, (-0.8, 27.3), (-8.8, 0.7));
    f.reserve_legend(300);
    let to_fig = |m: usize, p: [f64; 2]| (p[1] + PLOT_OFFSET[m], -p[0]);
    for (m, l) in task.layouts.iter().enumerate() {
        for i in 0..l.rows as i64 {
            for j in 0..l.cols as i64 {
                if l.is_wall(i, j) {
                    // Fill the cell with horizontal strokes.
                    for s in 0..=24 {
                        let y = i as f64 - 0.5 + s as f64 / 24.0;
                        let a = to_fig(m, [y, j as f64 - 0.5]);
                        let b = to_fig(m, [y, j as f64 + 0.5]);
                        f.polyline(&[a, b], WALL, 2.0);
                    }
                }
            }
        }
    }
    let maze_of = |row: usize| {
        data.row_context(row).extra("maze").map_or(data.labels[row] as usize, |v| v[0] as usize).min(2)
    };
    for m in 0..3usize {
        for r in data.indices_of(m as u32).into_iter().take(PLOT_DATA) {
            let pts: Vec<(f64, f64)> =
                task.positions(data.row(r)).into_iter().map(|p| to_fig(m, p)).collect();
            f.polyline(&pts, LIGHT_GREY, 1.0);
        }
    }
    let mut drawn = [0usize; 3];
    for (i, (x, &req)) in samples.x.chunks_exact(d).zip(samples.requested).enumerate() {
        let scene = samples.scenes.map(|s| s[i]);
        let m = scene.map_or(req as usize, maze_of);
        if drawn[m] >= PLOT_PLANS {
            continue;
        }
        drawn[m] += 1;
        let c = mode_color(req as usize);
        if let Some((s, g)) = scene.and_then(|r| task.scene(data.row_context(r)).1) {
            let ep = task.execute(m, x, s, g);
            let pts: Vec<(f64, f64)> = ep.path.iter().map(|&p| to_fig(m, p)).collect();
            f.polyline(&pts, [0, 0, 0], 1.0);
            let (gx, gy) = to_fig(m, g);
            f.scatter(&[gx as f32, gy as f32], [214, 39, 40], 5.0, 1.0);
        }
        let pts: Vec<(f64, f64)> = task.positions(x).into_iter().map(|p| to_fig(m, p)).collect();
        f.polyline(&pts, c, 2.0);
    }
    let mut legend = vec![
        ("walls".to_string(), WALL, Mark::Line),
        (format!("data ({})", data.len()), LIGHT_GREY, Mark::Line),
    ];
    for (m, name) in NAMES.iter().enumerate() {
        legend.push((format!("plan: {name}"), mode_color(m), Mark::Line));
    }
    if samples.scenes.is_some() {
        legend.push(("executed".to_string(), [0, 0, 0], Mark::Line));
        legend.push(("goal".to_string(), [214, 39, 40], Mark::Dot));
    }
    f.legend(&legend);
    f.title("maze: plans (by requested maze) and executions");
    f.save(path)
}
