//! The D4RL point-mass simulator (docs/tasks.md, "maze"; D4RL `point_maze` / `maze_model.py`):
//! a ball of mass 4.18879 kg (sphere r = 0.1, density 1000), actuator gear 100 with the
//! control clipped to [-1, 1], viscous damping 1, time step 0.01 s, semi-implicit Euler
//! `v += dt (100 u - v) / m`, velocity clipped to [-5, 5] per axis, then `x += dt v`.
//!
//! Walls: the ball's footprint is the axis-aligned square of half-width [`RADIUS`] around its
//! centre (it contains the disc, so the disc never enters a wall cell either). Each axis moves
//! in turn; a move that would make the footprint overlap a wall cell stops at contact and zeroes
//! that axis' velocity (the normal velocity; the tangential one slides on). MuJoCo's soft
//! contacts and the disc's rounding of corners are not modelled.

use super::layout::MazeLayout;

/// Ball mass (kg).
pub const MASS: f64 = 4.18879;
/// Actuator gear.
pub const GEAR: f64 = 100.0;
/// Viscous damping.
pub const DAMPING: f64 = 1.0;
/// Time step (s).
pub const DT: f64 = 0.01;
/// Per-axis velocity limit.
pub const VMAX: f64 = 5.0;
/// Ball radius.
pub const RADIUS: f64 = 0.1;
/// Slack kept between a resting ball and a wall, so contact is not an overlap.
const CONTACT_EPS: f64 = 1e-9;

/// The ball's state.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PointMass {
    /// Position `(x, y)`.
    pub pos: [f64; 2],
    /// Velocity `(vx, vy)`.
    pub vel: [f64; 2],
}

impl PointMass {
    /// A ball at rest at `pos`.
    pub fn at(pos: [f64; 2]) -> Self {
        Self { pos, vel: [0.0; 2] }
    }

    /// One step under control `u` (clipped to [-1, 1]) inside `maze`.
    pub fn step(&mut self, maze: &MazeLayout, u: [f64; 2]) {
        for (v, &ua) in self.vel.iter_mut().zip(&u) {
            let ua = if ua.is_nan() { 0.0 } else { ua.clamp(-1.0, 1.0) };
            *v = (*v + DT * (GEAR * ua - DAMPING * *v) / MASS).clamp(-VMAX, VMAX);
        }
        for a in 0..2 {
            let target = self.pos[a] + DT * self.vel[a];
            let stop = contact(maze, self.pos, a, target);
            if stop != target {
                self.vel[a] = 0.0;
            }
            self.pos[a] = stop;
        }
    }
}

/// How far the footprint at `pos` can move along axis `a` towards coordinate `target`: the
/// target itself, or the contact position before the first wall cell in the way.
fn contact(maze: &MazeLayout, pos: [f64; 2], a: usize, target: f64) -> f64 {
    let o = 1 - a;
    // Cells the footprint spans on the other axis (touching is not overlapping).
    let lo = (pos[o] - RADIUS + 0.5 + CONTACT_EPS).floor() as i64;
    let hi = (pos[o] + RADIUS + 0.5 - CONTACT_EPS).floor() as i64;
    let blocked = |k: i64| (lo..=hi).any(|m| if a == 0 { maze.is_wall(k, m) } else { maze.is_wall(m, k) });
    let x = pos[a];
    if target > x {
        // Cells whose lower face the leading edge reaches: k - 0.5 < target + r.
        let first = (x + RADIUS + 0.5 - CONTACT_EPS).floor() as i64 + 1;
        let last = (target + RADIUS + 0.5 - CONTACT_EPS).floor() as i64;
        for k in first..=last {
            if blocked(k) {
                return (k as f64 - 0.5 - RADIUS).max(x);
            }
        }
    } else if target < x {
        let first = (x - RADIUS + 0.5 + CONTACT_EPS).floor() as i64 - 1;
        let last = (target - RADIUS + 0.5 + CONTACT_EPS).floor() as i64;
        for k in (last..=first).rev() {
            if blocked(k) {
                return (k as f64 + 0.5 + RADIUS).min(x);
            }
        }
    }
    target
}
