//! The expert that generates maze data (D4RL `generate_maze2d_datasets.py`,
//! `waypoint_controller.py`), Diffuser's plan-tracking executor, the uniform random policy, and
//! the reference returns `R_min`, `R_max` of the normalised score.

use super::layout::MazeLayout;
use super::sim::{PointMass, VMAX};
use crate::rng::PhiloxStream;

/// Proportional gain of the expert's PD law `u = clip(KP (wp - x) - v, -1, 1)`.
pub const KP: f64 = 10.0;
/// A waypoint (and the goal) is reached within this distance (D4RL `solve_thresh`).
pub const SOLVE: f64 = 0.1;
/// ... and below this speed (D4RL's `vel_thresh` 0.1 is a displacement per step, which the
/// velocity limit never exceeds; we ask for a genuinely slow ball instead so corners are taken
/// without grinding along walls).
pub const SLOW: f64 = 1.0;
/// Uniform jitter (per axis, +-) of waypoints at cell centres, of start and goal positions
/// (D4RL resets and sets targets with +-0.1 noise).
pub const JITTER: f64 = 0.1;
/// Reward radius and success radius around the goal (D4RL maze2d sparse reward).
pub const GOAL_RADIUS: f64 = 0.5;
/// Episode lengths of D4RL's `maze2d-{umaze,medium,large}-v1`.
pub const EPISODE_STEPS: [usize; 3] = [300, 600, 800];

/// D4RL's waypoint controller: BFS waypoints (cell centres, jittered) to the goal, PD control.
#[derive(Clone, Debug)]
pub struct Expert {
    /// The current goal position.
    pub goal: [f64; 2],
    waypoints: Vec<[f64; 2]>,
    next: usize,
}

/// Uniform in `[-a, a]`.
fn sym(rng: &mut PhiloxStream, a: f64) -> f64 {
    (2.0 * rng.uniform() - 1.0) * a
}

/// A uniformly chosen free cell centre plus uniform +-[`JITTER`] per axis.
pub fn random_free_point(maze: &MazeLayout, rng: &mut PhiloxStream) -> [f64; 2] {
    let cells = maze.free_cells();
    let k = ((rng.uniform() * cells.len() as f64) as usize).min(cells.len() - 1);
    let (i, j) = cells[k];
    [i as f64 + sym(rng, JITTER), j as f64 + sym(rng, JITTER)]
}

impl Expert {
    /// Waypoints from `pos` to `goal`: the centres of the BFS path's cells after the current
    /// one, each jittered by `rng` when given, then the goal itself.
    pub fn new(maze: &MazeLayout, pos: [f64; 2], goal: [f64; 2], rng: Option<&mut PhiloxStream>) -> Self {
        let path =
            maze.shortest_path(MazeLayout::cell_of(pos), MazeLayout::cell_of(goal)).unwrap_or_default();
        let mut waypoints: Vec<[f64; 2]> = Vec::with_capacity(path.len());
        let mut rng = rng;
        for &(i, j) in path.iter().skip(1).take(path.len().saturating_sub(2)) {
            let (dx, dy) = match rng.as_deref_mut() {
                Some(r) => (sym(r, JITTER), sym(r, JITTER)),
                None => (0.0, 0.0),
            };
            waypoints.push([i as f64 + dx, j as f64 + dy]);
        }
        waypoints.push(goal);
        Expert { goal, waypoints, next: 0 }
    }

    /// True once the ball is within [`SOLVE`] of the goal (D4RL's `done`).
    pub fn solved(&self, ball: &PointMass) -> bool {
        dist(ball.pos, self.goal) < SOLVE
    }

    /// The control for `ball`; advances to the next waypoint when the current one is reached
    /// (within [`SOLVE`] and slower than [`SLOW`]).
    pub fn control(&mut self, ball: &PointMass) -> [f64; 2] {
        let wp = if self.solved(ball) { self.goal } else { self.waypoints[self.next] };
        let u = [
            (KP * (wp[0] - ball.pos[0]) - ball.vel[0]).clamp(-1.0, 1.0),
            (KP * (wp[1] - ball.pos[1]) - ball.vel[1]).clamp(-1.0, 1.0),
        ];
        let speed = (ball.vel[0].powi(2) + ball.vel[1].powi(2)).sqrt();
        if self.next + 1 < self.waypoints.len() && dist(ball.pos, wp) < SOLVE && speed < SLOW {
            self.next += 1;
        }
        u
    }
}

/// Euclidean distance.
pub fn dist(a: [f64; 2], b: [f64; 2]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt()
}

/// One recorded expert window of a D4RL-style continuous data stream.
#[derive(Clone, Debug)]
pub struct Window {
    /// `[x, y, vx, vy, ux, uy]` per step, `6 H` values.
    pub x: Vec<f32>,
    /// The goal the expert was heading for at the window's last step.
    pub episode_goal: [f64; 2],
}

/// Simulate the expert in `maze` from a random free point at rest for `burn_in` steps, then
/// record `h` steps. On reaching the goal, or after the maze's episode length, a new random
/// goal is set (D4RL's data stream).
pub fn expert_window(
    maze: &MazeLayout,
    m: usize,
    h: usize,
    burn_in: usize,
    rng: &mut PhiloxStream,
) -> Window {
    let mut ball = PointMass::at(random_free_point(maze, rng));
    let new_goal = |ball: &PointMass, rng: &mut PhiloxStream| {
        let g = random_free_point(maze, rng);
        Expert::new(maze, ball.pos, g, Some(rng))
    };
    let mut expert = new_goal(&ball, rng);
    let mut t_goal = 0;
    let mut x = Vec::with_capacity(6 * h);
    for t in 0..burn_in + h {
        if expert.solved(&ball) || t_goal >= EPISODE_STEPS[m] {
            expert = new_goal(&ball, rng);
            t_goal = 0;
        }
        let u = expert.control(&ball);
        if t >= burn_in {
            x.extend([ball.pos[0], ball.pos[1], ball.vel[0], ball.vel[1], u[0], u[1]].map(|v| v as f32));
        }
        ball.step(maze, u);
        t_goal += 1;
    }
    Window { x, episode_goal: expert.goal }
}

/// A policy's control for the ball at step t.
pub trait Policy {
    /// The control at step `t`.
    fn control(&mut self, t: usize, ball: &PointMass) -> [f64; 2];
}

impl Policy for Expert {
    fn control(&mut self, _t: usize, ball: &PointMass) -> [f64; 2] {
        Expert::control(self, ball)
    }
}

/// The uniform random policy of D4RL's reference minimum: `u ~ U[-1, 1]^2` each step.
pub struct RandomPolicy(pub PhiloxStream);

impl Policy for RandomPolicy {
    fn control(&mut self, _t: usize, _ball: &PointMass) -> [f64; 2] {
        [sym(&mut self.0, 1.0), sym(&mut self.0, 1.0)]
    }
}

/// Diffuser's plan executor (`scripts/plan_maze2d.py`): at step t track the plan's state
/// t+1 with `u = (wp.xy - xy) + (wp.v - v)`; past the plan's end, hold its last position at
/// zero velocity. The plan is `[x, y, vx, vy]` per step; non-finite values count as zero.
pub struct Tracker<'a> {
    /// The planned states, `[H][4]`.
    pub plan: &'a [[f64; 4]],
}

impl Policy for Tracker<'_> {
    fn control(&mut self, t: usize, ball: &PointMass) -> [f64; 2] {
        let fin = |v: f64| if v.is_finite() { v } else { 0.0 };
        let (p, v) = match self.plan.get(t + 1) {
            Some(s) => ([fin(s[0]), fin(s[1])], [fin(s[2]), fin(s[3])]),
            None => match self.plan.last() {
                Some(s) => ([fin(s[0]), fin(s[1])], [0.0, 0.0]),
                None => (ball.pos, [0.0, 0.0]),
            },
        };
        let v = v.map(|c| c.clamp(-VMAX, VMAX));
        [(p[0] - ball.pos[0]) + (v[0] - ball.vel[0]), (p[1] - ball.pos[1]) + (v[1] - ball.vel[1])]
    }
}

/// The outcome of one episode.
#[derive(Clone, Debug, PartialEq)]
pub struct Episode {
    /// Steps (after each control step) within [`GOAL_RADIUS`] of the goal.
    pub reward: f64,
    /// The episode ended within [`GOAL_RADIUS`] of the goal.
    pub success: bool,
    /// Positions visited, the start included (`steps + 1`).
    pub path: Vec<[f64; 2]>,
}

/// Run `policy` in `maze` from rest at `start` for `steps` steps and score it against `goal`.
pub fn run_episode(
    maze: &MazeLayout,
    start: [f64; 2],
    goal: [f64; 2],
    steps: usize,
    policy: &mut dyn Policy,
) -> Episode {
    let mut ball = PointMass::at(start);
    let mut path = Vec::with_capacity(steps + 1);
    path.push(ball.pos);
    let mut reward = 0.0;
    for t in 0..steps {
        let u = policy.control(t, &ball);
        ball.step(maze, u);
        path.push(ball.pos);
        if dist(ball.pos, goal) <= GOAL_RADIUS {
            reward += 1.0;
        }
    }
    Episode { reward, success: dist(ball.pos, goal) <= GOAL_RADIUS, path }
}

/// The expert (no jitter) from rest at `start` to `goal` for the maze's episode length.
pub fn expert_episode(maze: &MazeLayout, m: usize, start: [f64; 2], goal: [f64; 2]) -> Episode {
    let mut e = Expert::new(maze, start, goal, None);
    run_episode(maze, start, goal, EPISODE_STEPS[m], &mut e)
}

/// The uniform random policy seeded by `seed` from rest at `start` for the maze's episode length.
pub fn random_episode(maze: &MazeLayout, m: usize, start: [f64; 2], goal: [f64; 2], seed: u64) -> Episode {
    let mut p = RandomPolicy(PhiloxStream::new(seed, TAG_RANDOM_POLICY));
    run_episode(maze, start, goal, EPISODE_STEPS[m], &mut p)
}

/// Philox tag of the random policy.
const TAG_RANDOM_POLICY: u32 = 0x4d5a_5250;
