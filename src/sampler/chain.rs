//! The reverse chain (docs/method.md, "The reverse move" and "Methods and guidance"), written once for every
//! engine.
//!
//! A chain runs a block of trajectories from the prior draw to `x_0`: per move, the network's
//! `xhat_0` (plain, the classifier-free pair and its mix, or classifier guidance's forward and
//! vector-Jacobian product iterations), the reverse move, and the inpainting pins. Engines supply
//! the per-step primitives ([`ChainEngine`]); the CPU engine executes them eagerly on a block of
//! rows, the GPU engine records them into a command stream and goes to the host only where the
//! method needs it (classifier guidance: the classifier runs on the host). The request check
//! ([`check`]) and the work counters ([`counters`]) are also defined here once, so every engine
//! refuses the same inputs with the same error and counts the same work.
//!
//! Adding a method or a sampler touches [`run`] (and, for a new kind of move, the engines'
//! [`ChainEngine::reverse_move`]), nothing else.

use crate::backend::{Chunk, Counters, Job, PriorTable};
use crate::error::{Error, Result};
use crate::process::ToX0;

/// What a request check needs to know of a network (docs/formats.md, "Model files": sizes and optional
/// inputs).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct NetShape {
    /// Data dimension D.
    pub dim: usize,
    /// Labels K of a conditional network (K is the null label).
    pub labels: Option<usize>,
    /// Width of the global condition.
    pub cond_dim: Option<usize>,
    /// Features per context token.
    pub ctx_dim: Option<usize>,
}

impl NetShape {
    /// The shape of an architecture.
    pub fn of(arch: &crate::nn::ArchConfig) -> Self {
        Self { dim: arch.dim(), labels: arch.labels(), cond_dim: arch.cond_dim(), ctx_dim: arch.ctx_dim() }
    }
}

/// Check `job` and `chunk` against a network of shape `net` and an output of `out_len` numbers,
/// before any work (one check, one error kind per failure, for every engine): the prior's table,
/// mode indices, labels, global condition, scene context, guidance and inpainting.
pub fn check(job: &Job, chunk: &Chunk, net: &NetShape, out_len: usize) -> Result<()> {
    let (rows, d) = (chunk.rows(), net.dim);
    if out_len != rows * d {
        return Err(Error::invalid(format!("output holds {out_len} numbers, expected {rows} x {d}")));
    }
    let pr = job.prior;
    if pr.dim != d || pr.means.len() != pr.k * d || pr.sigmas.len() != pr.k {
        return Err(Error::invalid(format!("prior table is [{}, {}], the model has D = {d}", pr.k, pr.dim)));
    }
    if let Some(&bad) = chunk.modes.iter().find(|&&m| m as usize >= pr.k) {
        return Err(Error::invalid(format!("mode {bad} out of range 0..{}", pr.k)));
    }
    check_inputs(chunk, rows, net)?;
    job.check(chunk, d, net.labels)
}

/// The per-row inputs of `chunk` for a network evaluation of `rows` rows (labels, global
/// condition, scene context) against a network of shape `net`, checked once for every engine.
pub fn check_inputs(chunk: &Chunk, rows: usize, net: &NetShape) -> Result<()> {
    crate::nn::denoiser::check_cond_labels(
        net.labels,
        net.cond_dim,
        rows,
        chunk.cond.map(|c| c.len()),
        chunk.labels,
    )?;
    match (net.ctx_dim, chunk.context) {
        (Some(c), Some(s)) => {
            let m = s.tokens;
            if s.features.len() != m * c || s.mask.len() != m {
                return Err(Error::data(format!(
                    "scene context has {} features and {} mask entries, expected {m} x {c} and {m}",
                    s.features.len(),
                    s.mask.len()
                )));
            }
            if let Some(i) =
                (0..m).find(|&i| s.mask[i] && s.features[i * c..(i + 1) * c].iter().any(|v| !v.is_finite()))
            {
                return Err(Error::data(format!("scene context token {i} has a non-finite feature")));
            }
        }
        (Some(_), None) => return Err(Error::invalid("this model needs scene context (--context FILE)")),
        (None, Some(_)) => return Err(Error::invalid("this model takes no scene context")),
        (None, None) => {}
    }
    Ok(())
}

/// The work one chain of `rows` trajectories does (docs/method.md, "Methods and guidance"): a plain move is
/// one forward row per trajectory (two under classifier-free guidance); a guided move is one forward and one
/// backward row per trajectory and iteration.
pub fn counters(job: &Job, rows: usize) -> Counters {
    let passes = if job.cfg_scale.is_some() { 2 } else { 1 };
    let moves = job.plan.len() as u64;
    let (guided, iters) = match job.guidance {
        Some(g) => (job.plan.iter().filter(|c| g.guides(c)).count() as u64, g.iters_per_move() as u64),
        None => (0, 0),
    };
    let rows = rows as u64;
    Counters {
        forward_rows: rows * (passes * (moves - guided) + iters * guided),
        backward_rows: rows * iters * guided,
    }
}

/// Rows `0..modes.len()` of a network output `f [.., D]` at states `x [.., D]` become `xhat_0` in
/// place (docs/method.md, "Prediction types"), each with its own mode's mean and scale.
pub fn convert_rows(conv: &ToX0, x: &[f32], modes: &[u32], prior: &PriorTable, d: usize, f: &mut [f32]) {
    for (r, &m) in modes.iter().enumerate() {
        let (l, row) = (m as usize, r * d..(r + 1) * d);
        conv.apply(&x[row.clone()], &prior.means[l * d..(l + 1) * d], prior.sigmas[l], &mut f[row]);
    }
}

/// The change of a network's raw output that changes its `xhat_0` by `delta` (rows
/// `0..modes.len()`, in place): `delta` itself for an `x0` network, `delta / (c_f sigma_L)` for
/// a noise or velocity network (docs/method.md, "Prediction types"), so both engines correct the same buffer
/// the same way.
pub fn raw_correction(conv: Option<&ToX0>, modes: &[u32], prior: &PriorTable, d: usize, delta: &mut [f32]) {
    if let Some(c) = conv {
        for (r, &m) in modes.iter().enumerate() {
            let w = c.c_f as f32 * prior.sigmas[m as usize];
            delta[r * d..(r + 1) * d].iter_mut().for_each(|v| *v /= w);
        }
    }
}

/// Classifier guidance through a prediction's conversion (docs/method.md, "Prediction types"), on the host,
/// the same for every engine. `xhat_0 = c_x x + c_mu mu + c_f sigma f(x)`, so for a cotangent `g` of `xhat_0`
/// the input's gradient is `c_x g + J_f^T (c_f sigma g)`: [`Through::cotangent`] hands the
/// classifier the converted `xhat_0` and the network `c_f sigma g`; [`Through::finish`] adds
/// `c_x g` to the network's `J_f^T (c_f sigma g)`.
pub struct Through<'a> {
    /// The move's conversion.
    pub conv: ToX0,
    /// The states the network was evaluated at (`x` or `x + delta`).
    pub x: &'a [f32],
    /// Each row's mode.
    pub modes: &'a [u32],
    /// The prior's tables.
    pub prior: &'a PriorTable,
    /// Data dimension D.
    pub d: usize,
}

impl Through<'_> {
    /// `f` (the network's output) to `xhat_0` in `xh0`, the classifier's `g = cotangent(xhat_0)`
    /// kept in `g_keep`, and `g_f = c_f sigma g` (the cotangent of `f`) written to `g`.
    pub fn cotangent(
        &self,
        f: &[f32],
        g: &mut [f32],
        xh0: &mut Vec<f32>,
        g_keep: &mut Vec<f32>,
        cotangent: &mut dyn FnMut(&[f32], &mut [f32]),
    ) {
        xh0.clear();
        xh0.extend_from_slice(f);
        convert_rows(&self.conv, self.x, self.modes, self.prior, self.d, xh0);
        cotangent(xh0, g);
        g_keep.clear();
        g_keep.extend_from_slice(g);
        let d = self.d;
        for (r, &m) in self.modes.iter().enumerate() {
            let w = self.conv.c_f as f32 * self.prior.sigmas[m as usize];
            g[r * d..(r + 1) * d].iter_mut().for_each(|v| *v *= w);
        }
    }

    /// `d_x += c_x g` for the rows of the block.
    pub fn finish(&self, g_keep: &[f32], dx: &mut [f32]) {
        let (cx, n) = (self.conv.c_x as f32, self.modes.len() * self.d);
        for (v, &g) in dx[..n].iter_mut().zip(&g_keep[..n]) {
            *v += cx * g;
        }
    }
}

/// The per-step primitives of one engine on one block of trajectories (its rows, modes, labels,
/// condition and scene fixed when the block was set up). Buffers live in the engine: `x` (the
/// state), `xhat` (the network's clean prediction of the current move).
pub trait ChainEngine {
    /// The chain's first state `x = start_shift mu_L + sigma_L z` ([`Job::start_shift`]), z from
    /// Philox stream 0 (docs/method.md, "Determinism").
    fn prior_draw(&mut self) -> Result<()>;
    /// Pin the inpainted coordinates of `x` to the condition (no-op without inpainting).
    fn pin(&mut self) -> Result<()>;
    /// `xhat = f(x)` at move `i` (one pass).
    fn denoise(&mut self, i: usize) -> Result<()>;
    /// The classifier-free pair at move `i`: `[x; x]` with `[labels; null]` through the network
    /// as one batch of twice the rows (docs/method.md, "Methods and guidance").
    fn denoise_pair(&mut self, i: usize) -> Result<()>;
    /// `xhat = (1 - lambda) xhat_u + lambda xhat_c` from the pair of [`ChainEngine::denoise_pair`].
    fn mix(&mut self, lambda: f32) -> Result<()>;
    /// Classifier guidance at move `i`: the network on a tape at `x + shift` (`None`: at `x`,
    /// whose output becomes the move's `xhat`), the cotangent `g = cotangent(xhat_0)` for the
    /// block's rows `[rows, D]` (`xhat_0` converted by the job's `to_x0[i]` through [`Through`]),
    /// and back: returns `d_x = (d xhat_0 / d x)^T g` `[rows, D]`.
    fn denoise_vjp(
        &mut self,
        i: usize,
        shift: Option<&[f32]>,
        cotangent: &mut dyn FnMut(&[f32], &mut [f32]),
    ) -> Result<&[f32]>;
    /// Classifier guidance by the clean-prediction correction (docs/method.md, "Methods and guidance"):
    /// `xhat_0 += delta` for the block's rows `[rows, D]` at move `i`, before the reverse move. The engine
    /// holds the network's raw output, so for a noise or velocity network it adds
    /// `delta / (c_f sigma_L)`, which the move's conversion turns into exactly `delta`.
    fn correct(&mut self, i: usize, delta: &[f32]) -> Result<()>;
    /// The reverse move `i` from `x` and `xhat`, Philox stream `i + 1`, then `x += delta` where
    /// a guided move passes its shift. `xhat` holds the network's output: it is first converted
    /// to `xhat_0` by the job's `to_x0[i]` (docs/method.md, "Prediction types"; none for an `x0` network),
    /// then clamped by the job's `clip_x0`.
    fn reverse_move(&mut self, i: usize, delta: Option<&[f32]>) -> Result<()>;
}

/// Run the whole chain of one block of trajectories with modes `modes` (one per row, `[rows]`)
/// and data dimension `d` on `engine`; `scene` is the classifier's scene of the block. The
/// result stays in the engine's `x`.
pub fn run<E: ChainEngine + ?Sized>(
    engine: &mut E,
    job: &Job,
    modes: &[u32],
    scene: Option<usize>,
    d: usize,
) -> Result<()> {
    let rows = modes.len();
    engine.prior_draw()?;
    engine.pin()?;
    let mut delta = Vec::new();
    for (i, c) in job.plan.iter().enumerate() {
        match job.guidance.filter(|g| g.guides(c)) {
            Some(g) => {
                // DDPM: delta = sum over iterations of eta Var grad log p(L | f(x_t + delta)),
                // Var the move's own variance (noise sigma_L)^2, added to the move's mean. Other
                // samplers: one iteration, eta sigma_L^2 (s_t^2 / a_t) grad, added to xhat_0 (both:
                // docs/method.md, "Methods and guidance"). Summed in f32 in row order, the same on every
                // engine.
                let weight = |sigma: f64| match g.correct_x0 {
                    Some(w) => g.scale * sigma * sigma * w[i],
                    None => {
                        let sd = c.noise * sigma;
                        g.scale * sd * sd
                    }
                };
                delta.clear();
                delta.resize(rows * d, 0f32);
                for it in 0..g.iters_per_move() {
                    let mut cot = |xh0: &[f32], gr: &mut [f32]| {
                        for (r, &m) in modes.iter().enumerate() {
                            let row = r * d..(r + 1) * d;
                            g.cotangent(&xh0[row.clone()], m, scene, &mut gr[row]);
                        }
                    };
                    let shift = (it > 0).then_some(&delta[..]);
                    let dx = engine.denoise_vjp(i, shift, &mut cot)?;
                    for (r, &m) in modes.iter().enumerate() {
                        let w = weight(job.prior.sigmas[m as usize] as f64) as f32;
                        for j in r * d..(r + 1) * d {
                            delta[j] += w * dx[j];
                        }
                    }
                }
                if g.correct_x0.is_some() {
                    engine.correct(i, &delta)?;
                    engine.reverse_move(i, None)?;
                } else {
                    engine.reverse_move(i, Some(&delta))?;
                }
            }
            None => {
                match job.cfg_scale {
                    None => engine.denoise(i)?,
                    Some(lambda) => {
                        engine.denoise_pair(i)?;
                        engine.mix(lambda)?;
                    }
                }
                engine.reverse_move(i, None)?;
            }
        }
        engine.pin()?;
    }
    Ok(())
}
