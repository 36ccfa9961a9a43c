//! The CPU engine as a [`Backend`]: fixed-size blocks of rows through the whole reverse chain,
//! blocks in parallel with rayon (SPEC §3).
//!
//! A chunk runs in blocks of [`BLOCK_ROWS`] rows (a chunk smaller than that in one block padded
//! to a multiple of 8, the last block padded to the block size). Every kernel computes a row with
//! the same reduction order whatever the number of rows beside it (row-wise layer norm and
//! attention, GEMMs whose blocking depends on K and N only), so a trajectory's bits depend on
//! (seed, n) only, never on the batch size, chunking or thread count (SPEC §1.8; tested over
//! batch sizes 1 to 4096 for both architectures).

use rayon::prelude::*;

use crate::backend::{Backend, Chunk, Counters, Job, SceneRef};
use crate::error::{Error, Result};
use crate::nn::{Denoiser, Extra, SceneContext, StepTable, Tape, Workspace};
use crate::process::reverse_step;
use crate::rng::{fill_normals, seed_key, STREAM_PRIOR};

/// Rows per block pushed through the network (and padding unit).
pub const BLOCK_ROWS: usize = 128;

/// A denoiser the CPU engine can drive: `xhat_0` for a block of normalised rows at one step.
pub trait CpuNet: Sync {
    /// Per-step shared state (the time table).
    type Step: Sync;
    /// Per-scene shared state (the encoded context).
    type Scene: Sync;
    /// Per-thread scratch.
    type Scratch: Send + Default;
    /// Data dimension D.
    fn dim(&self) -> usize;
    /// The number of labels K of a conditional network (K is the null label), if any.
    fn labels(&self) -> Option<usize> {
        None
    }
    /// The per-step table of step t.
    fn step(&self, t: usize) -> Self::Step;
    /// Encode one scene's context (None when the chunk has none).
    fn scene(&self, ctx: Option<SceneRef>) -> Result<Option<Self::Scene>>;
    /// Check the per-row inputs of a chunk before any work.
    fn check(&self, chunk: &Chunk) -> Result<()>;
    /// `out [rows, D] = xhat_0` for `x [rows, D]`.
    #[allow(clippy::too_many_arguments)]
    fn denoise(
        &self,
        x: &[f32],
        rows: usize,
        step: &Self::Step,
        scene: Option<&Self::Scene>,
        cond: Option<&[f32]>,
        labels: Option<&[u32]>,
        scratch: &mut Self::Scratch,
        out: &mut [f32],
    );
    /// Whether [`CpuNet::denoise_vjp`] is available (classifier guidance needs it).
    fn has_vjp(&self) -> bool {
        false
    }
    /// `out = xhat_0(x)` with the same bits as [`CpuNet::denoise`], then
    /// `d_x = (d xhat_0 / d x)^T g` for the cotangent `g = cotangent(out)` (SPEC §3: the CPU
    /// engine's vector-Jacobian product with respect to the input).
    #[allow(clippy::too_many_arguments)]
    fn denoise_vjp(
        &self,
        x: &[f32],
        rows: usize,
        step: &Self::Step,
        scene: Option<&Self::Scene>,
        cond: Option<&[f32]>,
        labels: Option<&[u32]>,
        scratch: &mut Self::Scratch,
        out: &mut [f32],
        cotangent: &mut dyn FnMut(&[f32], &mut [f32]),
        d_x: &mut [f32],
    ) -> Result<()> {
        let _ = (x, rows, step, scene, cond, labels, scratch, out, cotangent, d_x);
        Err(Error::invalid("this network has no vector-Jacobian product (classifier guidance)"))
    }
}

/// Per-thread scratch of a [`Denoiser`] in the CPU engine: the forward workspace and, for
/// classifier guidance, the tape of the recorded forward.
#[derive(Default)]
pub struct DenoiserScratch {
    ws: Workspace<f32>,
    tape: Tape<f32>,
    g: Vec<f32>,
}

impl CpuNet for Denoiser<f32> {
    type Step = StepTable<f32>;
    type Scene = SceneContext<f32>;
    type Scratch = DenoiserScratch;

    fn dim(&self) -> usize {
        Denoiser::dim(self)
    }
    fn labels(&self) -> Option<usize> {
        self.arch().labels()
    }
    fn step(&self, t: usize) -> Self::Step {
        self.step_table(t)
    }
    fn scene(&self, ctx: Option<SceneRef>) -> Result<Option<Self::Scene>> {
        match (ctx, self.arch().ctx_dim()) {
            (Some(s), Some(_)) => Ok(Some(self.encode_context(s.features, s.mask, s.tokens)?)),
            (None, Some(_)) => Err(Error::invalid("this model needs scene context (--context FILE)")),
            (Some(_), None) => Err(Error::invalid("this model takes no scene context")),
            (None, None) => Ok(None),
        }
    }
    fn check(&self, chunk: &Chunk) -> Result<()> {
        let rows = chunk.rows();
        // context presence is checked by `scene`
        match (self.arch().cond_dim(), chunk.cond) {
            (Some(_), None) => {
                return Err(Error::invalid("this model needs a global condition (cond in --context FILE)"))
            }
            (None, Some(_)) => return Err(Error::invalid("this model takes no global condition")),
            _ => {}
        }
        if let (Some(k), Some(l)) = (self.arch().labels(), chunk.labels) {
            if l.len() != rows || l.iter().any(|&v| v as usize > k) {
                return Err(Error::invalid(format!("labels must be {rows} values in 0..={k}")));
            }
        }
        Ok(())
    }
    fn denoise(
        &self,
        x: &[f32],
        rows: usize,
        step: &Self::Step,
        scene: Option<&Self::Scene>,
        cond: Option<&[f32]>,
        labels: Option<&[u32]>,
        scratch: &mut Self::Scratch,
        out: &mut [f32],
    ) {
        let extra = Extra { cond, labels, ctx: scene };
        self.forward(x, rows, step, &extra, &mut scratch.ws, out);
    }
    fn has_vjp(&self) -> bool {
        true
    }
    fn denoise_vjp(
        &self,
        x: &[f32],
        rows: usize,
        step: &Self::Step,
        scene: Option<&Self::Scene>,
        cond: Option<&[f32]>,
        labels: Option<&[u32]>,
        scratch: &mut Self::Scratch,
        out: &mut [f32],
        cotangent: &mut dyn FnMut(&[f32], &mut [f32]),
        d_x: &mut [f32],
    ) -> Result<()> {
        let extra = Extra { cond, labels, ctx: scene };
        let d = Denoiser::dim(self);
        self.forward_tape(x, rows, step, &extra, &mut scratch.tape, out);
        scratch.g.clear();
        scratch.g.resize(rows * d, 0.0);
        cotangent(&out[..rows * d], &mut scratch.g);
        self.vjp_tape(&mut scratch.tape, &scratch.g, d_x);
        Ok(())
    }
}

/// The CPU engine over any [`CpuNet`].
pub struct CpuBackend<N> {
    net: N,
    pool: Option<rayon::ThreadPool>,
}

impl<N: CpuNet> CpuBackend<N> {
    /// An engine on `threads` threads (`None`: rayon's global pool, one thread per core).
    pub fn new(net: N, threads: Option<usize>) -> Result<Self> {
        let pool = match threads {
            Some(0) => return Err(Error::invalid("--threads must be at least 1")),
            Some(t) => Some(
                rayon::ThreadPoolBuilder::new()
                    .num_threads(t)
                    .build()
                    .map_err(|e| Error::invalid(format!("cannot start {t} threads: {e}")))?,
            ),
            None => None,
        };
        Ok(Self { net, pool })
    }

    /// The network.
    pub fn net(&self) -> &N {
        &self.net
    }

    fn net_labels(&self) -> Option<usize> {
        self.net.labels()
    }

    fn threads(&self) -> usize {
        self.pool.as_ref().map_or_else(rayon::current_num_threads, |p| p.current_num_threads())
    }

    fn run_inner(&self, job: &Job, chunk: &Chunk, out: &mut [f32]) -> Result<Counters> {
        let d = self.net.dim();
        let rows = chunk.rows();
        if out.len() != rows * d {
            return Err(Error::invalid(format!("output holds {} numbers, expected {rows} x {d}", out.len())));
        }
        if job.prior.dim != d {
            return Err(Error::invalid(format!("prior has D = {}, the network {d}", job.prior.dim)));
        }
        if let Some(&bad) = chunk.modes.iter().find(|&&m| m as usize >= job.prior.k) {
            return Err(Error::invalid(format!("mode {bad} out of range 0..{}", job.prior.k)));
        }
        self.net.check(chunk)?;
        job.check(chunk, d, self.net.labels())?;
        if job.guidance.is_some() && !self.net.has_vjp() {
            return Err(Error::invalid("classifier guidance needs a network with a vector-Jacobian product"));
        }
        // blocks of at most BLOCK_ROWS rows; a small chunk is padded to a multiple of 8 only
        let block = BLOCK_ROWS.min(rows.div_ceil(8).max(1) * 8);
        let scene = self.net.scene(chunk.context)?;
        let steps: Vec<N::Step> = job.plan.iter().map(|c| self.net.step(c.t)).collect();
        let key = seed_key(job.seed);
        let cond_w = chunk.cond.map(|c| c.len() / rows.max(1)).unwrap_or(0);
        let net = &self.net;
        let prior = job.prior;
        let guided = out
            .par_chunks_mut(block * d)
            .enumerate()
            .map(|(b, out_blk)| {
                let r0 = b * block;
                let nr = out_blk.len() / d;
                let mut x = vec![0f32; block * d];
                let mut xh = vec![0f32; block * d];
                let mut z = vec![0f32; d];
                let mut scratch = N::Scratch::default();
                let cond: Option<Vec<f32>> = chunk.cond.map(|c| {
                    let mut v = vec![0f32; block * cond_w];
                    v[..nr * cond_w].copy_from_slice(&c[r0 * cond_w..(r0 + nr) * cond_w]);
                    v
                });
                let labels: Option<Vec<u32>> = chunk.labels.map(|l| {
                    let mut v = vec![l[r0]; block];
                    v[..nr].copy_from_slice(&l[r0..r0 + nr]);
                    v
                });
                let mode = |r: usize| chunk.modes[r0 + r] as usize;
                let index = |r: usize| chunk.first_index + (r0 + r) as u64;
                // x_T = mu_L + sigma_L z, stream 0
                for r in 0..nr {
                    let l = mode(r);
                    fill_normals(key, STREAM_PRIOR, index(r), &mut z);
                    let mu = &prior.means[l * d..(l + 1) * d];
                    for j in 0..d {
                        x[r * d + j] = mu[j] + prior.sigmas[l] * z[j];
                    }
                }
                let pin = |x: &mut [f32]| {
                    if let (Some(ip), Some(c)) = (job.inpaint, chunk.cond) {
                        ip.apply(x, d, &c[r0 * cond_w..(r0 + nr) * cond_w], cond_w, nr);
                    }
                };
                pin(&mut x);
                let mut next = vec![0f32; d];
                // classifier-free guidance: [x; x] with [labels; null] through the network at once
                let (mut x2, mut xh2, labels2) = match job.cfg_scale {
                    Some(_) => {
                        let l = labels.as_ref().expect("cfg needs labels (checked)");
                        let null = self.net_labels().unwrap_or(0) as u32;
                        let mut l2 = l.clone();
                        l2.extend(std::iter::repeat_n(null, block));
                        (vec![0f32; 2 * block * d], vec![0f32; 2 * block * d], Some(l2))
                    }
                    None => (Vec::new(), Vec::new(), None),
                };
                let cond2: Option<Vec<f32>> = match (job.cfg_scale, &cond) {
                    (Some(_), Some(c)) => Some([c.as_slice(), c.as_slice()].concat()),
                    _ => None,
                };
                let guided_scene = job.guidance.and_then(|g| g.scene_of(chunk.first_index));
                let mut delta: Vec<f32> =
                    if job.guidance.is_some() { vec![0f32; block * d] } else { Vec::new() };
                let (mut x_in, mut dx, mut xh_it) = match job.guidance {
                    Some(g) if g.iters > 1 => {
                        (vec![0f32; block * d], vec![0f32; block * d], vec![0f32; block * d])
                    }
                    Some(_) => (Vec::new(), vec![0f32; block * d], Vec::new()),
                    None => (Vec::new(), Vec::new(), Vec::new()),
                };
                let mut guided_moves = 0u64;
                for (i, c) in job.plan.iter().enumerate() {
                    let guide = job.guidance.filter(|g| g.guides(c));
                    if let Some(g) = guide {
                        // delta = sum over iterations of eta Var grad log p(L | f(x_t + delta))
                        guided_moves += 1;
                        delta.iter_mut().for_each(|v| *v = 0.0);
                        for it in 0..g.iters {
                            let mut cot = |xh0: &[f32], gr: &mut [f32]| {
                                for r in 0..nr {
                                    let row = r * d..(r + 1) * d;
                                    g.cotangent(
                                        &xh0[row.clone()],
                                        chunk.modes[r0 + r],
                                        guided_scene,
                                        &mut gr[row],
                                    );
                                }
                            };
                            let res = if it == 0 {
                                net.denoise_vjp(
                                    &x,
                                    block,
                                    &steps[i],
                                    scene.as_ref(),
                                    cond.as_deref(),
                                    labels.as_deref(),
                                    &mut scratch,
                                    &mut xh,
                                    &mut cot,
                                    &mut dx,
                                )
                            } else {
                                for j in 0..block * d {
                                    x_in[j] = x[j] + delta[j];
                                }
                                net.denoise_vjp(
                                    &x_in,
                                    block,
                                    &steps[i],
                                    scene.as_ref(),
                                    cond.as_deref(),
                                    labels.as_deref(),
                                    &mut scratch,
                                    &mut xh_it,
                                    &mut cot,
                                    &mut dx,
                                )
                            };
                            res.expect("checked: the network has a VJP");
                            for r in 0..nr {
                                let sd = c.noise * prior.sigmas[mode(r)] as f64;
                                let w = (g.scale * sd * sd) as f32;
                                for j in r * d..(r + 1) * d {
                                    delta[j] += w * dx[j];
                                }
                            }
                        }
                    } else {
                        match job.cfg_scale {
                            None => net.denoise(
                                &x,
                                block,
                                &steps[i],
                                scene.as_ref(),
                                cond.as_deref(),
                                labels.as_deref(),
                                &mut scratch,
                                &mut xh,
                            ),
                            Some(lambda) => {
                                let half = block * d;
                                x2[..half].copy_from_slice(&x);
                                x2[half..].copy_from_slice(&x);
                                net.denoise(
                                    &x2,
                                    2 * block,
                                    &steps[i],
                                    scene.as_ref(),
                                    cond2.as_deref(),
                                    labels2.as_deref(),
                                    &mut scratch,
                                    &mut xh2,
                                );
                                let (xc, xu) = xh2.split_at(half);
                                for j in 0..half {
                                    xh[j] = (1.0 - lambda) * xu[j] + lambda * xc[j];
                                }
                            }
                        }
                    }
                    if let Some(v) = job.clip_x0 {
                        xh[..nr * d].iter_mut().for_each(|e| *e = e.clamp(-v, v));
                    }
                    for r in 0..nr {
                        let l = mode(r);
                        if c.noise > 0.0 {
                            fill_normals(key, i as u32 + 1, index(r), &mut z);
                        }
                        let mu = &prior.means[l * d..(l + 1) * d];
                        let row = r * d..(r + 1) * d;
                        reverse_step(
                            c,
                            &x[row.clone()],
                            &xh[row.clone()],
                            mu,
                            prior.sigmas[l],
                            &z,
                            &mut next,
                        );
                        if guide.is_some() {
                            for (v, &dv) in next.iter_mut().zip(&delta[row.clone()]) {
                                if dv != 0.0 {
                                    *v += dv;
                                }
                            }
                        }
                        x[row].copy_from_slice(&next);
                    }
                    pin(&mut x);
                }
                out_blk.copy_from_slice(&x[..nr * d]);
                guided_moves
            })
            .collect::<Vec<u64>>();
        let passes = if job.cfg_scale.is_some() { 2 } else { 1 };
        let moves = job.plan.len() as u64;
        let guided = guided.first().copied().unwrap_or(0);
        let iters = job.guidance.map_or(0, |g| g.iters as u64);
        Ok(Counters {
            forward_rows: rows as u64 * (passes * (moves - guided) + iters * guided),
            backward_rows: rows as u64 * iters * guided,
        })
    }
}

impl<N: CpuNet + Send> Backend for CpuBackend<N> {
    fn describe(&self) -> String {
        format!("cpu ({} threads)", self.threads())
    }
    fn max_rows(&self) -> usize {
        usize::MAX
    }
    fn run(&mut self, job: &Job, chunk: &Chunk, out: &mut [f32]) -> Result<Counters> {
        match &self.pool {
            Some(p) => p.install(|| self.run_inner(job, chunk, out)),
            None => self.run_inner(job, chunk, out),
        }
    }
}
