//! `reverse.wgsl`: the prior draw and the fused reverse step (docs/architecture.md, "Engines").

use super::super::buffer::GBuf;
use super::super::recorder::{grid, Recorder};
use super::super::shaders::Kernel;
use super::{read, write, Interface};

/// The storage bindings of `reverse.wgsl` (both entry points).
pub(crate) const INTERFACE: Interface = Interface {
    storage: &[write("x"), read("xhat"), read("modes"), read("prior"), read("coeffs"), write("prev")],
    params: ReverseParams::LAYOUT,
};

params! {
"ReverseParams"
/// `reverse.wgsl` ReverseParams (prior draw and reverse step).
pub struct ReverseParams {
    /// Number of rows.
    pub rows: u32,
    /// Data dimension D.
    pub dim: u32,
    /// Philox blocks per row, `ceil(D / 4)`.
    pub quads: u32,
    /// Philox stream of the noise (0: the prior draw; i + 1: move i).
    pub stream: u32,
    /// Philox key, the seed as `[lo, hi]`.
    pub key: [u32; 2],
    /// Global index of row 0, as `[lo, hi]`.
    pub n0: [u32; 2],
    /// Index of the move (its row of the coefficient table).
    pub step: u32,
    /// Nonzero: clamp `xhat_0` to `[-clip, clip]`.
    pub use_clip: u32,
    /// The clamp bound.
    pub clip: f32,
    /// Number of modes k (the sigmas follow the `[k, D]` means in the prior table).
    pub k: u32,
    /// Workgroups in x of the dispatch grid (`grid.wgsl`).
    pub grid_x: u32,
    /// 1: `xhat` holds a network output that becomes `xhat_0` by the move's conversion
    /// coefficients (docs/method.md, "Prediction types"); 0: it is `xhat_0` already (an `x0` network).
    pub convert: u32,
    /// 1: the moves may read the previous move's `xhat_0` from `prev` (and write this move's
    /// there): multistep solvers (docs/method.md, "Sampling").
    pub multistep: u32,
    /// The prior draw's fraction of the mode mean, [`crate::backend::Job::start_shift`] (the
    /// reverse step ignores it).
    pub start_shift: f32,
}
}

/// Numbers per move in the coefficient table: `(a_x0, a_xt, a_mu, noise, c_x, c_mu, c_f,
/// a_prev)`, the reverse move (`process::StepCoeffs`) and the conversion to `xhat_0`
/// (`process::ToX0`; zeros without one).
pub const COEFFS_PER_MOVE: usize = 8;

/// The coefficient table `[moves, COEFFS_PER_MOVE]` of a plan and its conversions.
pub fn coeff_table(plan: &[crate::process::StepCoeffs], to_x0: Option<&[crate::process::ToX0]>) -> Vec<f32> {
    plan.iter()
        .enumerate()
        .flat_map(|(i, c)| {
            let v = to_x0.map_or([0.0; 3], |t| [t[i].c_x as f32, t[i].c_mu as f32, t[i].c_f as f32]);
            [c.a_x0 as f32, c.a_xt as f32, c.a_mu as f32, c.noise as f32, v[0], v[1], v[2], c.a_prev as f32]
        })
        .collect()
}

impl ReverseParams {
    /// `rows` trajectories of `dim` numbers from global index `n0`, seed `seed`, `k` components.
    pub fn new(rows: usize, dim: usize, seed: u64, n0: u64, k: usize) -> Self {
        Self {
            rows: rows as u32,
            dim: dim as u32,
            quads: dim.div_ceil(4) as u32,
            key: crate::rng::seed_key(seed),
            n0: [n0 as u32, (n0 >> 32) as u32],
            k: k as u32,
            start_shift: 1.0,
            ..Default::default()
        }
    }
}

impl Recorder {
    /// `x = p.start_shift mu_L + sigma_L z` (stream `p.stream`, normally 0).
    pub fn prior_draw(&mut self, x: &GBuf, modes: &GBuf, prior: &GBuf, mut p: ReverseParams) {
        let n = (p.rows * p.quads) as usize;
        if n == 0 {
            return;
        }
        let g = grid(n.div_ceil(64));
        p.grid_x = g[0];
        self.push(Kernel::Reverse, "prior_draw", (0, 0, 0), &[x, prior, modes, prior, prior, x], &p, g);
    }

    /// One fused reverse move in place on `x`, coefficients row `p.step` of
    /// `coeffs [steps, COEFFS_PER_MOVE]` ([`coeff_table`]); with `p.multistep`, `prev` holds the
    /// previous move's `xhat_0` on entry and this move's on exit (any buffer otherwise).
    #[allow(clippy::too_many_arguments)]
    pub fn reverse_step(
        &mut self,
        x: &GBuf,
        xhat: &GBuf,
        modes: &GBuf,
        prior: &GBuf,
        coeffs: &GBuf,
        prev: &GBuf,
        mut p: ReverseParams,
    ) {
        let n = (p.rows * p.quads) as usize;
        if n == 0 {
            return;
        }
        let g = grid(n.div_ceil(64));
        p.grid_x = g[0];
        self.push(Kernel::Reverse, "reverse_step", (0, 0, 0), &[x, xhat, modes, prior, coeffs, prev], &p, g);
    }
}
