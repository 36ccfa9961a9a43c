//! The CPU engine as a [`Backend`]: fixed-size blocks of rows through the whole reverse chain,
//! blocks in parallel with rayon (docs/architecture.md, "Engines").
//!
//! A chunk runs in blocks of [`BLOCK_ROWS`] rows (a chunk smaller than that in one block padded
//! to a multiple of 8, the last block padded to the block size). Every kernel computes a row with
//! the same reduction order whatever the number of rows beside it (row-wise layer norm and
//! attention, GEMMs whose blocking depends on K and N only), so a trajectory's bits depend on
//! (seed, n) only, never on the batch size, chunking or thread count (docs/method.md, "Determinism"; tested
//! over batch sizes 1 to 4096 for both architectures).

use rayon::prelude::*;

use super::chain::{self, ChainEngine, NetShape, Through};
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
    /// The sizes and optional inputs the request check ([`chain::check`]) holds a chunk to.
    fn shape(&self) -> NetShape {
        NetShape { dim: self.dim(), labels: self.labels(), cond_dim: None, ctx_dim: None }
    }
    /// The reduced-precision GEMM the network runs (`bf16 portable`), `None` in f32.
    fn kernel(&self) -> Option<String> {
        None
    }
    /// The per-step table of step t.
    fn step(&self, t: usize) -> Self::Step;
    /// Encode one scene's context (`None` when the chunk has none; presence is checked before).
    fn scene(&self, ctx: Option<SceneRef>) -> Result<Option<Self::Scene>>;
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
    /// `d_x = (d xhat_0 / d x)^T g` for the cotangent `g = cotangent(out)` (docs/architecture.md, "Engines":
    /// the CPU engine's vector-Jacobian product with respect to the input).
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
    fn kernel(&self) -> Option<String> {
        self.reduced().map(|g| g.describe())
    }
    fn step(&self, t: usize) -> Self::Step {
        self.step_table(t)
    }
    fn shape(&self) -> NetShape {
        NetShape::of(self.arch())
    }
    fn scene(&self, ctx: Option<SceneRef>) -> Result<Option<Self::Scene>> {
        ctx.filter(|_| self.arch().ctx_dim().is_some())
            .map(|s| self.encode_context(s.features, s.mask, s.tokens))
            .transpose()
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

    fn threads(&self) -> usize {
        self.pool.as_ref().map_or_else(rayon::current_num_threads, |p| p.current_num_threads())
    }

    fn run_inner(&self, job: &Job, chunk: &Chunk, out: &mut [f32]) -> Result<Counters> {
        let shape = self.net.shape();
        chain::check(job, chunk, &shape, out.len())?;
        if job.guidance.is_some() && !self.net.has_vjp() {
            return Err(Error::invalid("classifier guidance needs a network with a vector-Jacobian product"));
        }
        let (d, rows) = (shape.dim, chunk.rows());
        // blocks of at most BLOCK_ROWS rows; a small chunk is padded to a multiple of 8 only
        let block = BLOCK_ROWS.min(rows.div_ceil(8).max(1) * 8);
        let scene = self.net.scene(chunk.context)?;
        let steps: Vec<N::Step> = job.plan.iter().map(|c| self.net.step(c.t)).collect();
        let shared = Shared {
            net: &self.net,
            job,
            chunk,
            steps: &steps,
            scene: scene.as_ref(),
            key: seed_key(job.seed),
            cond_w: chunk.cond.map(|c| c.len() / rows.max(1)).unwrap_or(0),
            null: self.net.labels().unwrap_or(0) as u32,
            block,
            d,
        };
        let guided_scene = job.guidance.and_then(|g| g.scene_of(chunk.first_index));
        out.par_chunks_mut(block * d).enumerate().try_for_each(|(b, out_blk)| {
            let mut blk = CpuBlock::new(&shared, b * block, out_blk.len() / d);
            let modes = blk.modes;
            chain::run(&mut blk, job, modes, guided_scene, d)?;
            out_blk.copy_from_slice(&blk.x[..blk.nr * d]);
            Ok::<(), Error>(())
        })?;
        Ok(chain::counters(job, rows))
    }
}

/// What every block of one chunk shares.
struct Shared<'a, N: CpuNet> {
    net: &'a N,
    job: &'a Job<'a>,
    chunk: &'a Chunk<'a>,
    steps: &'a [N::Step],
    scene: Option<&'a N::Scene>,
    key: [u32; 2],
    cond_w: usize,
    /// The null label K of a conditional network.
    null: u32,
    block: usize,
    d: usize,
}

/// One block of `nr` rows (padded to `block`) of a chunk, starting at chunk row `r0`: the state
/// and scratch buffers the chain's primitives work on.
struct CpuBlock<'a, N: CpuNet> {
    s: &'a Shared<'a, N>,
    r0: usize,
    nr: usize,
    modes: &'a [u32],
    x: Vec<f32>,
    xh: Vec<f32>,
    z: Vec<f32>,
    next: Vec<f32>,
    scratch: N::Scratch,
    cond: Option<Vec<f32>>,
    labels: Option<Vec<u32>>,
    /// Classifier-free guidance: `[x; x]`, its `xhat`s, `[labels; null]` and `[cond; cond]`.
    x2: Vec<f32>,
    xh2: Vec<f32>,
    labels2: Option<Vec<u32>>,
    cond2: Option<Vec<f32>>,
    /// Classifier guidance: `x + delta`, its `xhat_0` and the VJP's `d_x`.
    x_in: Vec<f32>,
    xh_it: Vec<f32>,
    dx: Vec<f32>,
    /// Classifier guidance through a prediction's conversion: `xhat_0` and the classifier's `g`.
    cg_xh0: Vec<f32>,
    cg_g: Vec<f32>,
    /// Multistep solvers: the previous move's `xhat_0` (converted and clamped).
    prev: Vec<f32>,
}

impl<'a, N: CpuNet> CpuBlock<'a, N> {
    fn new(s: &'a Shared<'a, N>, r0: usize, nr: usize) -> Self {
        let (block, d, cw, job, chunk) = (s.block, s.d, s.cond_w, s.job, s.chunk);
        let cond: Option<Vec<f32>> = chunk.cond.map(|c| {
            let mut v = vec![0f32; block * cw];
            v[..nr * cw].copy_from_slice(&c[r0 * cw..(r0 + nr) * cw]);
            v
        });
        let labels: Option<Vec<u32>> = chunk.labels.map(|l| {
            let mut v = vec![l[r0]; block];
            v[..nr].copy_from_slice(&l[r0..r0 + nr]);
            v
        });
        let cfg = job.cfg_scale.is_some();
        let labels2 = labels.as_ref().filter(|_| cfg).map(|l| {
            let mut l2 = l.clone();
            l2.extend(std::iter::repeat_n(s.null, block));
            l2
        });
        let cond2 = cond.as_ref().filter(|_| cfg).map(|c| [c.as_slice(), c.as_slice()].concat());
        let buf = |on: bool, n: usize| if on { vec![0f32; n] } else { Vec::new() };
        let (cg, iters) = (job.guidance.is_some(), job.guidance.map_or(0, |g| g.iters));
        Self {
            s,
            r0,
            nr,
            modes: &chunk.modes[r0..r0 + nr],
            x: vec![0f32; block * d],
            xh: vec![0f32; block * d],
            z: vec![0f32; d],
            next: vec![0f32; d],
            scratch: N::Scratch::default(),
            cond,
            labels,
            x2: buf(cfg, 2 * block * d),
            xh2: buf(cfg, 2 * block * d),
            labels2,
            cond2,
            x_in: buf(iters > 1, block * d),
            xh_it: buf(iters > 1, block * d),
            dx: buf(cg, block * d),
            cg_xh0: Vec::new(),
            cg_g: Vec::new(),
            prev: buf(job.plan.iter().any(|c| c.a_prev != 0.0), block * d),
        }
    }

    /// Global index n of block row r.
    fn index(&self, r: usize) -> u64 {
        self.s.chunk.first_index + (self.r0 + r) as u64
    }
}

impl<N: CpuNet> ChainEngine for CpuBlock<'_, N> {
    fn prior_draw(&mut self) -> Result<()> {
        let (d, prior) = (self.s.d, self.s.job.prior);
        for r in 0..self.nr {
            let l = self.modes[r] as usize;
            fill_normals(self.s.key, STREAM_PRIOR, self.index(r), &mut self.z);
            let (mu, f) = (&prior.means[l * d..(l + 1) * d], self.s.job.start_shift);
            for ((v, &m), &z) in self.x[r * d..(r + 1) * d].iter_mut().zip(mu).zip(&self.z) {
                *v = f * m + prior.sigmas[l] * z;
            }
        }
        Ok(())
    }

    fn pin(&mut self) -> Result<()> {
        if let (Some(ip), Some(c)) = (self.s.job.inpaint, self.s.chunk.cond) {
            let (cw, r0, nr) = (self.s.cond_w, self.r0, self.nr);
            ip.apply(&mut self.x, self.s.d, &c[r0 * cw..(r0 + nr) * cw], cw, nr);
        }
        Ok(())
    }

    fn denoise(&mut self, i: usize) -> Result<()> {
        let s = self.s;
        s.net.denoise(
            &self.x,
            s.block,
            &s.steps[i],
            s.scene,
            self.cond.as_deref(),
            self.labels.as_deref(),
            &mut self.scratch,
            &mut self.xh,
        );
        Ok(())
    }

    fn denoise_pair(&mut self, i: usize) -> Result<()> {
        let s = self.s;
        let half = s.block * s.d;
        self.x2[..half].copy_from_slice(&self.x);
        self.x2[half..].copy_from_slice(&self.x);
        s.net.denoise(
            &self.x2,
            2 * s.block,
            &s.steps[i],
            s.scene,
            self.cond2.as_deref(),
            self.labels2.as_deref(),
            &mut self.scratch,
            &mut self.xh2,
        );
        Ok(())
    }

    fn mix(&mut self, lambda: f32) -> Result<()> {
        let (xc, xu) = self.xh2.split_at(self.s.block * self.s.d);
        for (j, v) in self.xh.iter_mut().enumerate() {
            *v = (1.0 - lambda) * xu[j] + lambda * xc[j];
        }
        Ok(())
    }

    fn denoise_vjp(
        &mut self,
        i: usize,
        shift: Option<&[f32]>,
        cotangent: &mut dyn FnMut(&[f32], &mut [f32]),
    ) -> Result<&[f32]> {
        let s = self.s;
        let CpuBlock { x, x_in, xh, xh_it, dx, scratch, cond, labels, cg_xh0, cg_g, modes, .. } = self;
        let (src, dst) = match shift {
            None => (&*x, xh),
            Some(delta) => {
                // padded rows carry no shift
                for (j, v) in x_in.iter_mut().enumerate() {
                    *v = x[j] + delta.get(j).copied().unwrap_or(0.0);
                }
                (&*x_in, xh_it)
            }
        };
        let through = s.job.to_x0.map(|c| Through { conv: c[i], x: src, modes, prior: s.job.prior, d: s.d });
        let mut via = |f: &[f32], g: &mut [f32]| match &through {
            Some(t) => t.cotangent(f, g, cg_xh0, cg_g, cotangent),
            None => cotangent(f, g),
        };
        s.net.denoise_vjp(
            src,
            s.block,
            &s.steps[i],
            s.scene,
            cond.as_deref(),
            labels.as_deref(),
            scratch,
            dst,
            &mut via,
            dx,
        )?;
        if let Some(t) = &through {
            t.finish(cg_g, dx);
        }
        Ok(&self.dx)
    }

    fn correct(&mut self, i: usize, delta: &[f32]) -> Result<()> {
        let (d, job) = (self.s.d, self.s.job);
        let mut raw = delta[..self.nr * d].to_vec();
        chain::raw_correction(job.to_x0.map(|c| &c[i]), self.modes, job.prior, d, &mut raw);
        for (v, &dv) in self.xh.iter_mut().zip(&raw) {
            *v += dv;
        }
        Ok(())
    }

    fn reverse_move(&mut self, i: usize, delta: Option<&[f32]>) -> Result<()> {
        let (d, job) = (self.s.d, self.s.job);
        let (c, prior) = (&job.plan[i], job.prior);
        if let Some(conv) = job.to_x0 {
            chain::convert_rows(&conv[i], &self.x, self.modes, prior, d, &mut self.xh);
        }
        if let Some(v) = job.clip_x0 {
            self.xh[..self.nr * d].iter_mut().for_each(|e| *e = e.clamp(-v, v));
        }
        for r in 0..self.nr {
            let l = self.modes[r] as usize;
            if c.noise > 0.0 {
                fill_normals(self.s.key, i as u32 + 1, self.index(r), &mut self.z);
            }
            let mu = &prior.means[l * d..(l + 1) * d];
            let row = r * d..(r + 1) * d;
            reverse_step(
                c,
                &self.x[row.clone()],
                &self.xh[row.clone()],
                self.prev.get(row.clone()).unwrap_or(&[]),
                mu,
                prior.sigmas[l],
                &self.z,
                &mut self.next,
            );
            if let Some(delta) = delta {
                for (v, &dv) in self.next.iter_mut().zip(&delta[row.clone()]) {
                    if dv != 0.0 {
                        *v += dv;
                    }
                }
            }
            self.x[row].copy_from_slice(&self.next);
        }
        // a multistep solver's next move reads this move's xhat_0
        if !self.prev.is_empty() {
            self.prev.copy_from_slice(&self.xh);
        }
        Ok(())
    }
}

impl<N: CpuNet + Send> Backend for CpuBackend<N> {
    fn describe(&self) -> String {
        match self.net.kernel() {
            Some(k) => format!("cpu ({} threads, {k})", self.threads()),
            None => format!("cpu ({} threads)", self.threads()),
        }
    }
    fn cpu_kernel(&self) -> Option<String> {
        self.net.kernel()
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
