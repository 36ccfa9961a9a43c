//! The engines a parity body runs on, the macro that runs one body on each, and the networks,
//! inputs and jobs the bodies share.
//!
//! The reference is the engine one step more exact: a GPU engine (f32 or f16) is held to the CPU
//! engine, the CPU engine's network to the same network in f64. Whole chains run in f32 on the
//! CPU engine only, so on the CPU a chain body checks the properties every engine must have
//! (exact passes, pins, counters, guidance that moves) and its parity half has no reference.

use std::sync::Arc;

use dmc::backend::{Backend, Chunk, Counters, Job, PriorTable, SceneRef};
use dmc::gpu::{GpuBackend, GpuContext, Precision};
use dmc::guidance::{Classifier, Guidance};
use dmc::nn::{ArchConfig, Denoiser, MlpConfig, TransformerConfig};
use dmc::process::{reverse_plan, SamplerKind, StepCoeffs};
use dmc::sampler::cpu::CpuBackend;
use dmc::schedule::{Schedule, ScheduleKind, ShiftKind, Spacing};
use dmc::tensor::Weights;
use dmc::testing::tol;

pub use crate::common::gpu::{fresh_seed, random_weights, rel_err, Rand};
pub use dmc::testing::ops::f64s;

/// One test body on several engines, as candle's `test_device!`: `engines!(body: cpu, gpu_f32)`
/// makes a module `body` with one `#[test]` per engine that calls `body(&engine)`. A GPU engine
/// that is not there skips with the reason printed; under CI or `DMC_REQUIRE_GPU=1` that is a
/// failure (`common::gpu::gpu_or_skip`, `common::gpu::has_f16`).
macro_rules! engines {
    ($body:ident: $($engine:ident),+) => {
        mod $body {
            $(
                #[test]
                fn $engine() {
                    if let Some(e) = crate::parity::engine::Engine::$engine() {
                        super::$body(&e);
                    }
                }
            )+
        }
    };
}

/// An engine under test.
#[derive(Clone)]
pub enum Engine {
    /// The CPU engine (`sampler::CpuBackend` over `nn::Denoiser<f32>`, two threads).
    Cpu,
    /// The GPU engine at a precision.
    Gpu(Arc<GpuContext>, Precision),
}

impl Engine {
    pub fn cpu() -> Option<Self> {
        Some(Self::Cpu)
    }

    pub fn gpu_f32() -> Option<Self> {
        crate::common::gpu::gpu_or_skip().map(|c| Self::Gpu(c, Precision::F32))
    }

    /// The GPU engine in f16, when the device runs f16 kernels.
    pub fn gpu_f16() -> Option<Self> {
        let c = crate::common::gpu::gpu_or_skip()?;
        crate::common::gpu::has_f16(&c).then_some(Self::Gpu(c, Precision::F16))
    }

    /// The device of a GPU engine (op tests run on GPU engines only).
    pub fn ctx(&self) -> &Arc<GpuContext> {
        match self {
            Self::Gpu(c, _) => c,
            Self::Cpu => panic!("an op test on the CPU engine: its ops are the reference"),
        }
    }

    pub fn is_gpu(&self) -> bool {
        matches!(self, Self::Gpu(..))
    }

    pub fn is_f16(&self) -> bool {
        matches!(self, Self::Gpu(_, Precision::F16))
    }

    /// The chain engine under test.
    pub fn backend(&self, arch: &ArchConfig, w: &Weights) -> Box<dyn Backend> {
        match self {
            Self::Cpu => Box::new(cpu_backend(arch, w)),
            Self::Gpu(c, p) => Box::new(GpuBackend::new(c.clone(), arch, w, *p).unwrap()),
        }
    }

    /// The same engine cutting chunks into pieces of at most `rows` itself; `None` on the CPU
    /// engine, whose blocks are fixed (its results do not depend on the batch size:
    /// `tests/it/sampler.rs`).
    pub fn chunked(&self, arch: &ArchConfig, w: &Weights, rows: usize) -> Option<Box<dyn Backend>> {
        match self {
            Self::Cpu => None,
            Self::Gpu(c, p) => {
                let mut g = GpuBackend::new(c.clone(), arch, w, *p).unwrap();
                g.set_max_rows(rows);
                assert_eq!(g.max_rows(), rows);
                Some(Box::new(g))
            }
        }
    }

    /// The engine's reference for whole chains (the CPU engine) and the tolerance it is held to
    /// (`f32` for the GPU in f32; f16 chains to `GPU_F16_CHAIN` at least); `None` on the CPU.
    pub fn chain_reference(
        &self,
        arch: &ArchConfig,
        w: &Weights,
        f32: f64,
    ) -> Option<(Box<dyn Backend>, f64)> {
        match self {
            Self::Cpu => None,
            Self::Gpu(_, p) => {
                let t = if *p == Precision::F16 { tol::GPU_F16_CHAIN.max(f32) } else { f32 };
                Some((Box::new(cpu_backend(arch, w)), t))
            }
        }
    }
}

pub fn cpu_backend(arch: &ArchConfig, w: &Weights) -> CpuBackend<Denoiser<f32>> {
    CpuBackend::new(Denoiser::<f32>::new(arch, w).unwrap(), Some(2)).unwrap()
}

/// `(out, counters)` of one run (outputs start as NaN, so an unwritten value fails).
pub fn run_on(b: &mut dyn Backend, job: &Job, ch: &Chunk, d: usize) -> (Vec<f32>, Counters) {
    let mut out = vec![f32::NAN; ch.rows() * d];
    let c = b.run(job, ch, &mut out).unwrap();
    (out, c)
}

/// Run `job` on the engine under test and, with a reference, on the reference too: the same
/// counters and samples within `tol`. Returns the engine's `(samples, counters)`.
pub fn run_and_compare(
    eng: &mut dyn Backend,
    reference: Option<&mut (Box<dyn Backend>, f64)>,
    job: &Job,
    ch: &Chunk,
    d: usize,
    what: &str,
) -> (Vec<f32>, Counters) {
    let (got, gc) = run_on(eng, job, ch, d);
    if let Some((r, tol)) = reference {
        let (want, cc) = run_on(r.as_mut(), job, ch, d);
        assert_eq!(cc, gc, "{what}: counters");
        let e = rel_err(&got, &f64s(&want));
        eprintln!("{what}: rel err {e:.2e}");
        assert!(e <= *tol, "{what}: rel err {e} against the CPU engine (tolerance {tol:.0e})");
    }
    (got, gc)
}

/// How far the CPU engine's run of `job` moves when every weight is scaled by
/// `1 + tol::PERTURB * n` (`n` standard normal; the larger of two such draws): the job's own
/// conditioning, the distance two correct f32 engines may be apart on it. Fails when the job is
/// too ill-conditioned to compare engines on (`tol::ILL_CONDITIONED`).
pub fn conditioning(arch: &ArchConfig, w: &Weights, job: &Job, ch: &Chunk, d: usize, what: &str) -> f64 {
    let mut r = Rand::new(0xc0d1);
    let (a, _) = run_on(&mut cpu_backend(arch, w), job, ch, d);
    let a = f64s(&a);
    let mut c = 0.0f64;
    for _ in 0..2 {
        let mut moved = w.clone();
        for t in moved.values_mut() {
            for x in t.data.iter_mut() {
                *x *= 1.0 + (tol::PERTURB as f32) * r.normal();
            }
        }
        let (b, _) = run_on(&mut cpu_backend(arch, &moved), job, ch, d);
        c = c.max(rel_err(&b, &a));
    }
    eprintln!("{what}: conditioning {c:.2e}");
    assert!(
        c <= tol::ILL_CONDITIONED,
        "{what}: a {:.0e} perturbation of the weights moves the chain {c}",
        tol::PERTURB
    );
    c
}

/// The reference for a guided chain (classifier guidance amplifies rounding): the CPU engine,
/// held to `tol::GPU_F32_CONDITIONED` times the job's [`conditioning`] and never less than
/// `tol::GPU_F32`; `None` on the CPU engine.
pub fn conditioned_reference(
    e: &Engine,
    arch: &ArchConfig,
    w: &Weights,
    job: &Job,
    ch: &Chunk,
    d: usize,
    what: &str,
) -> Option<(Box<dyn Backend>, f64)> {
    if !e.is_gpu() {
        return None;
    }
    let c = conditioning(arch, w, job, ch, d, what);
    e.chain_reference(arch, w, (tol::GPU_F32_CONDITIONED * c).max(tol::GPU_F32))
}

// ---- networks ----

pub fn mlp_arch() -> ArchConfig {
    ArchConfig::Mlp(MlpConfig {
        dim: 6,
        hidden: 48,
        blocks: 2,
        ratio: 2,
        time_dim: 16,
        cond_dim: Some(3),
        labels: Some(4),
    })
}

pub fn tf_arch(ctx: bool) -> ArchConfig {
    ArchConfig::Transformer(TransformerConfig {
        dim: 12,
        tokens: 4,
        width: 32,
        heads: 4,
        layers: 2,
        ratio: 2,
        time_dim: 16,
        ctx_dim: ctx.then_some(5),
        ctx_layers: if ctx { 2 } else { 0 },
        cond_dim: None,
        labels: Some(3),
    })
}

/// [`tf_arch`] without context and with a global condition of 3 numbers on the time token
/// (`cond_proj`, the maze transformer's start and goal), labels kept.
pub fn tf_cond_arch() -> ArchConfig {
    let ArchConfig::Transformer(mut c) = tf_arch(false) else { unreachable!() };
    c.cond_dim = Some(3);
    ArchConfig::Transformer(c)
}

pub fn toy_arch() -> ArchConfig {
    ArchConfig::Mlp(MlpConfig {
        dim: 2,
        hidden: 16,
        blocks: 2,
        ratio: 2,
        time_dim: 8,
        cond_dim: None,
        labels: None,
    })
}

pub fn drive_arch() -> ArchConfig {
    ArchConfig::Transformer(TransformerConfig {
        dim: 160,
        tokens: 20,
        width: 12,
        heads: 3,
        layers: 2,
        ratio: 2,
        time_dim: 8,
        ctx_dim: Some(28),
        ctx_layers: 1,
        cond_dim: None,
        labels: None,
    })
}

/// A small mlp for the VJP cases.
pub fn mlp(dim: usize, cond_dim: Option<usize>, labels: Option<usize>) -> ArchConfig {
    ArchConfig::Mlp(MlpConfig { dim, hidden: 24, blocks: 2, ratio: 2, time_dim: 8, cond_dim, labels })
}

/// A small transformer of `tokens` tokens of `p` numbers for the VJP cases.
pub fn tf(
    tokens: usize,
    p: usize,
    heads: usize,
    ctx_dim: Option<usize>,
    labels: Option<usize>,
) -> ArchConfig {
    ArchConfig::Transformer(TransformerConfig {
        dim: tokens * p,
        tokens,
        width: 8 * heads.max(2),
        heads,
        layers: 2,
        ratio: 2,
        time_dim: 8,
        ctx_dim,
        ctx_layers: if ctx_dim.is_some() { 1 } else { 0 },
        cond_dim: None,
        labels,
    })
}

// ---- inputs and jobs ----

/// The per-row inputs of a chunk and its scene.
pub struct Inputs {
    pub modes: Vec<u32>,
    pub labels: Vec<u32>,
    pub cond: Vec<f32>,
    pub ctx: Vec<f32>,
    pub mask: Vec<bool>,
}

/// Random inputs for `rows` rows of `arch` with `k` modes and a scene of `m` tokens whose every
/// third token is masked (and carries NaN, which must not matter); labels include the null one.
pub fn inputs(r: &mut Rand, arch: &ArchConfig, rows: usize, m: usize, k: usize) -> Inputs {
    let c = arch.ctx_dim().unwrap_or(0);
    let mask: Vec<bool> = (0..m).map(|j| j % 3 != 2).collect();
    let mut ctx = r.normals(m * c, 1.0);
    for j in (0..m).filter(|&j| !mask[j]) {
        ctx[j * c..(j + 1) * c].iter_mut().for_each(|v| *v = f32::NAN);
    }
    Inputs {
        modes: (0..rows).map(|_| r.below(k as u32)).collect(),
        labels: (0..rows).map(|_| r.below(arch.labels().unwrap_or(0) as u32 + 1)).collect(),
        cond: r.normals(rows * arch.cond_dim().unwrap_or(0), 1.0),
        ctx,
        mask,
    }
}

/// [`inputs`] with real labels only (the null label is classifier-free guidance's other pass).
pub fn real_label_inputs(r: &mut Rand, arch: &ArchConfig, rows: usize, m: usize, k: usize) -> Inputs {
    let mut inp = inputs(r, arch, rows, m, k);
    if let Some(kl) = arch.labels() {
        inp.labels.iter_mut().for_each(|l| *l %= kl as u32);
    }
    inp
}

pub fn chunk<'a>(arch: &ArchConfig, inp: &'a Inputs, first: u64) -> Chunk<'a> {
    let c = arch.ctx_dim().unwrap_or(0);
    Chunk {
        first_index: first,
        modes: &inp.modes,
        labels: arch.labels().map(|_| &inp.labels[..]),
        cond: arch.cond_dim().map(|_| &inp.cond[..]),
        context: arch.ctx_dim().map(|_| SceneRef {
            tokens: inp.mask.len(),
            features: &inp.ctx[..inp.mask.len() * c],
            mask: &inp.mask,
        }),
    }
}

pub fn sched() -> Schedule {
    Schedule::new(ScheduleKind::Linear, 1000).unwrap()
}

pub fn plan(kind: SamplerKind, steps: usize, eta: f64) -> Vec<StepCoeffs> {
    plan_with(kind, steps, eta, ShiftKind::Eta)
}

/// [`plan`] on the schedule whose mode shift grows as `shift` says.
pub fn plan_with(kind: SamplerKind, steps: usize, eta: f64, shift: ShiftKind) -> Vec<StepCoeffs> {
    let s = sched().with_shift(shift);
    let ts = s.timesteps(steps, Spacing::Trailing).unwrap();
    reverse_plan(&s, kind, &ts, eta).unwrap()
}

/// `k` components with random means and scales 0.5, 1, 1.5, ...
pub fn prior(r: &mut Rand, k: usize, d: usize) -> PriorTable {
    PriorTable {
        k,
        dim: d,
        means: r.normals(k * d, 2.0),
        sigmas: (0..k).map(|i| 0.5 + i as f32 * 0.5).collect(),
    }
}

/// A job with no options: the plain (coupled) chain.
pub fn plain_job<'a>(pl: &'a [StepCoeffs], pr: &'a PriorTable, seed: u64) -> Job<'a> {
    Job {
        plan: pl,
        prior: pr,
        start_shift: 1.0,
        seed,
        clip_x0: None,
        cfg_scale: None,
        guidance: None,
        inpaint: None,
        to_x0: None,
    }
}

/// Classifier guidance by [`Pull`] at `scale` over the moves in `window`, `iters` iterations of
/// DDPM's mean shift, one scene.
pub fn pull<'a>(
    norm: &'a dmc::model::Normalizer,
    scale: f64,
    window: (usize, usize),
    iters: usize,
) -> Guidance<'a> {
    Guidance {
        scale,
        window,
        iters,
        classifier: &Pull,
        normalizer: norm,
        per_scene: 1 << 40,
        has_scenes: false,
        correct_x0: None,
    }
}

/// A scene-dependent test classifier: `log p(L | x) = -|x - c|^2 / 2` with
/// `c_j = L + 0.1 j + 0.5 scene`.
pub struct Pull;

impl Classifier for Pull {
    fn log_prob_grad(&self, x: &[f64], target: u32, scene: Option<usize>) -> (f64, Vec<f64>) {
        let s = scene.map_or(0.0, |s| 0.5 * s as f64);
        let g: Vec<f64> =
            x.iter().enumerate().map(|(j, &v)| target as f64 + 0.1 * j as f64 + s - v).collect();
        (-0.5 * g.iter().map(|v| v * v).sum::<f64>(), g)
    }
}
