//! The three D4RL maze layouts (docs/tasks.md, "maze"; D4RL `maze_model.py`) and grid geometry:
//! cells, wall tests, breadth-first shortest paths, and how much of a path lies in walls.
//!
//! Cell (i, j) (row i, column j) spans `[i-0.5, i+0.5] x [j-0.5, j+0.5]`, so free-cell
//! centres are the integer points `(i, j)`; position `x` runs along rows, `y` along
//! columns. D4RL's own MuJoCo wall offset (walls drawn shifted by one cell) is dropped.
//! Everything outside the grid counts as wall.

use std::collections::VecDeque;

/// D4RL's U-maze (`#` wall, `O` free, `G` D4RL's fixed goal; rows separated by `\`).
pub const UMAZE: &str = "#####\\#GOO#\\###O#\\#OOO#\\#####";
/// D4RL's medium maze.
pub const MEDIUM: &str = "########\\#OO##OO#\\#OO#OOO#\\##OOO###\\#OO#OOO#\\#O#OO#O#\\#OOO#OG#\\########";
/// D4RL's large maze.
pub const LARGE: &str = "############\\#OOOO#OOOOO#\\#O##O#O#O#O#\\#OOOOOO#OOO#\\#O####O###O#\\#OO#O#OOOOO#\\##O#O#O#O###\\#OO#OOO#OGO#\\############";

/// A maze grid.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct MazeLayout {
    /// Rows (extent along x).
    pub rows: usize,
    /// Columns (extent along y).
    pub cols: usize,
    /// `wall[i * cols + j]`.
    wall: Vec<bool>,
    /// D4RL's fixed goal cell `G`.
    pub d4rl_goal: (usize, usize),
}

impl MazeLayout {
    /// Parse a D4RL maze string; panics on a malformed built-in string.
    pub fn parse(s: &str) -> MazeLayout {
        let lines: Vec<&str> = s.split('\\').collect();
        let (rows, cols) = (lines.len(), lines[0].len());
        let mut wall = Vec::with_capacity(rows * cols);
        let mut d4rl_goal = (0, 0);
        for (i, l) in lines.iter().enumerate() {
            assert_eq!(l.len(), cols, "maze row {i} has {} cells, expected {cols}", l.len());
            for (j, c) in l.chars().enumerate() {
                if c == 'G' {
                    d4rl_goal = (i, j);
                }
                wall.push(c == '#');
            }
        }
        MazeLayout { rows, cols, wall, d4rl_goal }
    }

    /// True for a wall cell; cells outside the grid are walls.
    pub fn is_wall(&self, i: i64, j: i64) -> bool {
        if i < 0 || j < 0 || i as usize >= self.rows || j as usize >= self.cols {
            return true;
        }
        self.wall[i as usize * self.cols + j as usize]
    }

    /// The cell containing point `p` (cell i covers `[i-0.5, i+0.5)`).
    pub fn cell_of(p: [f64; 2]) -> (i64, i64) {
        // Far-off points (a diverged plan) saturate well inside i64, so neighbours never overflow.
        let c = |v: f64| (v.clamp(-FAR, FAR) + 0.5).floor() as i64;
        (c(p[0]), c(p[1]))
    }

    /// True when point `p` lies in a wall cell (or outside the grid).
    pub fn in_wall(&self, p: [f64; 2]) -> bool {
        let (i, j) = Self::cell_of(p);
        self.is_wall(i, j)
    }

    /// Free cells in row-major order.
    pub fn free_cells(&self) -> Vec<(usize, usize)> {
        (0..self.rows)
            .flat_map(|i| (0..self.cols).map(move |j| (i, j)))
            .filter(|&(i, j)| !self.wall[i * self.cols + j])
            .collect()
    }

    /// Breadth-first shortest grid path (4-connected) from cell `from` to cell `to`,
    /// both ends included; neighbours are tried in the order +x, -x, +y, -y, so the path is
    /// deterministic. `None` when either end is a wall or they are not connected.
    pub fn shortest_path(&self, from: (i64, i64), to: (i64, i64)) -> Option<Vec<(i64, i64)>> {
        if self.is_wall(from.0, from.1) || self.is_wall(to.0, to.1) {
            return None;
        }
        // Search from the goal so each cell's parent is its next step towards the goal.
        let idx = |c: (i64, i64)| c.0 as usize * self.cols + c.1 as usize;
        let mut next = vec![usize::MAX; self.rows * self.cols];
        next[idx(to)] = idx(to);
        let mut queue = VecDeque::from([to]);
        while let Some(c) = queue.pop_front() {
            if c == from {
                break;
            }
            for d in [(1, 0), (-1, 0), (0, 1), (0, -1)] {
                let n = (c.0 + d.0, c.1 + d.1);
                if !self.is_wall(n.0, n.1) && next[idx(n)] == usize::MAX {
                    next[idx(n)] = idx(c);
                    queue.push_back(n);
                }
            }
        }
        if next[idx(from)] == usize::MAX {
            return None;
        }
        let mut path = vec![from];
        let mut c = idx(from);
        while c != idx(to) {
            c = next[c];
            path.push(((c / self.cols) as i64, (c % self.cols) as i64));
        }
        Some(path)
    }

    /// Length of the polyline `pts` that lies inside wall cells (or outside the grid),
    /// measured by sampling every segment at spacing <= [`PATH_PROBE`].
    pub fn wall_length(&self, pts: &[[f64; 2]]) -> f64 {
        let mut total = 0.0;
        if let [p] = pts {
            return if self.in_wall(*p) { PATH_PROBE } else { 0.0 };
        }
        for w in pts.windows(2) {
            let (a, b) = (w[0], w[1]);
            let len = ((b[0] - a[0]).powi(2) + (b[1] - a[1]).powi(2)).sqrt();
            if !len.is_finite() {
                return f64::INFINITY;
            }
            if len > FAR {
                // Far outside every grid: all of it is wall, no need to probe.
                total += len;
                continue;
            }
            let n = ((len / PATH_PROBE).ceil() as usize).max(1);
            for s in 0..n {
                let f = (s as f64 + 0.5) / n as f64;
                if self.in_wall([a[0] + f * (b[0] - a[0]), a[1] + f * (b[1] - a[1])]) {
                    total += len / n as f64;
                }
            }
        }
        total
    }

    /// True when the polyline `pts` passes through a wall cell: a vertex or any probe point
    /// of a segment lies in one.
    pub fn crosses_wall(&self, pts: &[[f64; 2]]) -> bool {
        pts.iter().any(|&p| self.in_wall(p)) || self.wall_length(pts) > 0.0
    }

    /// A smooth wall occupancy of point p in [0, ~1]: the sum over the 5 x 5 cells around p
    /// of `s((0.5 - |dx|)/tau) s((0.5 - |dy|)/tau)` for wall cells (logistic s), and its
    /// gradient. The differentiable stand-in of [`MazeLayout::in_wall`] used by the guidance
    /// surrogate.
    pub fn soft_wall(&self, p: [f64; 2], tau: f64) -> (f64, [f64; 2]) {
        let sig = |z: f64| 1.0 / (1.0 + (-z).exp());
        let (ci, cj) = Self::cell_of(p);
        let (mut v, mut g) = (0.0, [0.0; 2]);
        for i in ci - 2..=ci + 2 {
            for j in cj - 2..=cj + 2 {
                if !self.is_wall(i, j) {
                    continue;
                }
                let (dx, dy) = (p[0] - i as f64, p[1] - j as f64);
                let (sx, sy) = (sig((0.5 - dx.abs()) / tau), sig((0.5 - dy.abs()) / tau));
                v += sx * sy;
                // d s(z)/dz = s (1 - s); dz/dx = -sign(dx) / tau.
                g[0] += -dx.signum() / tau * sx * (1.0 - sx) * sy;
                g[1] += -dy.signum() / tau * sy * (1.0 - sy) * sx;
            }
        }
        (v, g)
    }
}

/// Probe spacing of [`MazeLayout::wall_length`] (well under the ball radius).
pub const PATH_PROBE: f64 = 0.02;
/// Coordinates beyond +-FAR are treated as FAR (far outside every maze).
const FAR: f64 = 1.0e4;

/// The three layouts in mode order: U-maze, medium, large.
pub fn layouts() -> [MazeLayout; 3] {
    [MazeLayout::parse(UMAZE), MazeLayout::parse(MEDIUM), MazeLayout::parse(LARGE)]
}
