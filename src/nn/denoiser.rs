//! The CPU reference engine's denoiser `xhat_0 = f(x_t, t, extra)` (docs/formats.md, "Model files";
//! docs/architecture.md, "Engines"): one type over every architecture, a per-step time table, per-scene
//! context and reusable scratch.

use crate::error::{Error, Result};
use crate::tensor::Weights;

use super::call::{Extra, SceneContext, StepTable, Workspace};
use super::config::ArchConfig;
use super::cpu_ops::Cpu;
use super::layers::Linear;
use super::mlp::Mlp;
use super::record::TimeIn;
use super::reduced::ReducedGemm;
use super::scalar::Scalar;
use super::transformer::Transformer;
use super::transformer_cpu::CtxIn;
use super::unet1d::Unet1d;

#[derive(Clone, Debug)]
pub(crate) enum Net<F> {
    Mlp(Mlp<Cpu<F>>),
    Transformer(Transformer<Cpu<F>>),
    Unet1d(Unet1d<Cpu<F>>),
}

/// The denoiser network (docs/formats.md, "Model files") with weights converted to `F`.
#[derive(Clone, Debug)]
pub struct Denoiser<F> {
    pub(crate) arch: ArchConfig,
    pub(crate) net: Net<F>,
    /// The reduced-precision GEMM every GEMM layer runs, if any ([`Denoiser::with_reduced`]).
    pub(crate) reduced: Option<ReducedGemm>,
}

impl<F: Scalar> Denoiser<F> {
    /// Validate `arch` and take every tensor it needs from `w` (f32, converted to `F`); a missing
    /// or misshapen tensor is an [`Error::Model`] naming it. Extra tensors are ignored, except by
    /// the unet1d, whose file is exactly its table (an extra tensor is an error naming it).
    pub fn new(arch: &ArchConfig, w: &Weights) -> Result<Self> {
        arch.validate()?;
        let net = match arch {
            ArchConfig::Mlp(c) => Net::Mlp(Mlp::load(c, w)?),
            ArchConfig::Transformer(c) => Net::Transformer(Transformer::load(c, w)?),
            ArchConfig::Unet1d(c) => Net::Unet1d(Unet1d::load(c, w)?),
        };
        Ok(Self { arch: arch.clone(), net, reduced: None })
    }

    /// The same network with reduced-precision GEMMs (`--precision bf16 | f16`, docs/method.md,
    /// "Reduced precision"): every GEMM weight but the time path's rounded once to `g`'s type,
    /// each GEMM's input rounded to it, products summed in `F` by `g`'s kernel; everything else
    /// unchanged. With `F = f64` this is the oracle of the f32 kernels (the same rounded operands,
    /// exact products, f64 sums). The VJP ([`Denoiser::vjp_tape`]) runs in `F` on the rounded
    /// weights, its cotangents unrounded. The unet1d's convolutions have no reduced kernels: its
    /// network is unchanged (the command line refuses `--precision` for it).
    pub fn with_reduced(mut self, g: ReducedGemm) -> Self {
        let mut round = |l: &mut Linear<F>| l.reduce(g);
        match &mut self.net {
            Net::Mlp(m) => m.gemm_layers_mut(&mut round),
            Net::Transformer(t) => t.gemm_layers_mut(&mut round),
            Net::Unet1d(_) => {}
        }
        self.reduced = Some(g);
        self
    }

    /// The reduced-precision GEMM the network runs, `None` for plain `F`.
    pub fn reduced(&self) -> Option<ReducedGemm> {
        self.reduced
    }

    /// The architecture.
    pub fn arch(&self) -> &ArchConfig {
        &self.arch
    }

    /// The data dimension D (the width of a row of `x` and of the output).
    pub fn dim(&self) -> usize {
        self.arch.dim()
    }

    /// The time path of step `t` (integer step value as in training, `1..=T`).
    pub fn step_table(&self, t: usize) -> StepTable<F> {
        match &self.net {
            Net::Mlp(m) => m.step_table(t),
            Net::Transformer(m) => m.step_table(t),
            Net::Unet1d(m) => m.step_table(t),
        }
    }

    /// Encode one scene `ctx [m, C]` with its key padding `mask [m]` (true = a real token) once:
    /// the context encoder, then each layer's cross-attention keys and values of the real tokens.
    /// `m = 0` (or every token masked) is allowed: cross-attention then contributes `o.bias`.
    pub fn encode_context(&self, ctx: &[F], mask: &[bool], m: usize) -> Result<SceneContext<F>> {
        match &self.net {
            Net::Transformer(t) if t.cfg.ctx_dim.is_some() => t.encode_context(ctx, mask, m),
            _ => Err(Error::invalid("this model takes no scene context")),
        }
    }

    /// Check that `extra` fits this model for a call of `rows` rows: what [`Denoiser::forward`]
    /// would otherwise panic on (missing or unexpected inputs, wrong lengths, labels above K).
    pub fn check(&self, rows: usize, extra: &Extra<F>) -> Result<()> {
        self.check_cond_labels(rows, extra.cond, extra.labels)?;
        match (&self.net, extra.ctx) {
            (Net::Transformer(t), Some(s)) if t.cfg.ctx_dim.is_some() && !t.owns(s) => {
                return Err(Error::data("scene context was encoded for a different architecture"))
            }
            (Net::Transformer(t), Some(_)) if t.cfg.ctx_dim.is_some() => {}
            (Net::Transformer(t), None) if t.cfg.ctx_dim.is_some() => {
                return Err(Error::data("this model needs a scene context"))
            }
            (_, Some(_)) => return Err(Error::data("this model takes no scene context")),
            _ => {}
        }
        Ok(())
    }

    /// The global condition and label checks of [`Denoiser::check`].
    pub(crate) fn check_cond_labels(
        &self,
        rows: usize,
        cond: Option<&[F]>,
        labels: Option<&[u32]>,
    ) -> Result<()> {
        check_cond_labels(self.arch.labels(), self.arch.cond_dim(), rows, cond.map(|c| c.len()), labels)
    }

    /// `out [rows, D] = xhat_0` for normalised `x [rows, D]` at the step of `table`. Single-threaded;
    /// each output row depends only on its own row of `x`, `cond` and `labels` (and the shared
    /// table and scene), bit for bit. Panics where [`Denoiser::check`] would fail.
    pub fn forward(
        &self,
        x: &[F],
        rows: usize,
        table: &StepTable<F>,
        extra: &Extra<F>,
        ws: &mut Workspace<F>,
        out: &mut [F],
    ) {
        if let Err(e) = self.check(rows, extra) {
            panic!("Denoiser::forward: {e}");
        }
        let d = self.dim();
        assert!(x.len() >= rows * d && out.len() >= rows * d, "x and out need {rows} x {d} numbers");
        match &self.net {
            Net::Mlp(m) => m.run(x, rows, TimeIn::Table(table), extra.cond, extra.labels, ws, None, out),
            Net::Transformer(m) => {
                let ctx = extra.ctx.map_or(CtxIn::None, CtxIn::Scene);
                m.run(x, rows, TimeIn::Table(table), extra.labels, extra.cond, ctx, ws, None, out)
            }
            Net::Unet1d(m) => m.run(x, rows, TimeIn::Table(table), extra.cond, extra.labels, ws, None, out),
        }
    }

    /// Convenience for tests: build the table of step `t` and a fresh workspace, and return
    /// `xhat_0 [rows, D]`.
    pub fn forward_batch(&self, x: &[F], rows: usize, t: usize, extra: &Extra<F>) -> Vec<F> {
        let table = self.step_table(t);
        let mut ws = Workspace::new();
        let mut out = vec![F::zero(); rows * self.dim()];
        self.forward(x, rows, &table, extra, &mut ws, &mut out);
        out
    }

    /// Multiply-adds x 2 of one row's forward pass (GEMM and attention work, the time table
    /// excluded), with `ctx_tokens` real context tokens; for GFLOP/s reports.
    pub fn flops_per_row(&self, ctx_tokens: usize) -> f64 {
        match &self.arch {
            ArchConfig::Mlp(c) => {
                let (d, h, rh) = (c.dim as f64, c.hidden as f64, (c.ratio * c.hidden) as f64);
                let cond = c.cond_dim.unwrap_or(0) as f64;
                2.0 * (d * h + cond * h + c.blocks as f64 * 2.0 * h * rh + h * d)
            }
            ArchConfig::Transformer(c) => {
                let (p, w, l) = ((c.dim / c.tokens) as f64, c.width as f64, (c.tokens + 1) as f64);
                let (rw, m) = ((c.ratio * c.width) as f64, ctx_tokens as f64);
                let mut per_layer = 4.0 * l * w * w + 2.0 * l * l * w + 2.0 * l * w * rw;
                if c.ctx_dim.is_some() {
                    per_layer += 2.0 * l * w * w + 2.0 * l * m * w;
                }
                2.0 * (c.tokens as f64 * p * w * 2.0 + c.layers as f64 * per_layer)
            }
            ArchConfig::Unet1d(c) => super::unet1d::flops_per_row(c),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::reference::{mlp_arch, randn, random_weights, rel_err, tf_arch};
    use crate::testing::tol::F32_ENGINE;

    fn f32s(v: &[f64]) -> Vec<f32> {
        v.iter().map(|&x| x as f32).collect()
    }
    fn f64s(v: &[f32]) -> Vec<f64> {
        v.iter().map(|&x| x as f64).collect()
    }

    #[test]
    fn f32_matches_f64_mlp() {
        let arch = mlp_arch();
        let w = random_weights(&arch, 1);
        let (a, b) = (Denoiser::<f32>::new(&arch, &w).unwrap(), Denoiser::<f64>::new(&arch, &w).unwrap());
        for rows in [1, 37] {
            let x = randn(3, 1, rows * 2);
            let cond = randn(3, 2, rows * 3);
            let labels: Vec<u32> = (0..rows as u32).map(|r| (r * 7) % 5).collect();
            let (x32, c32) = (f32s(&x), f32s(&cond));
            for t in [1, 500, 1000] {
                let lo = a.forward_batch(
                    &x32,
                    rows,
                    t,
                    &Extra { cond: Some(&c32), labels: Some(&labels), ctx: None },
                );
                let hi = b.forward_batch(
                    &x,
                    rows,
                    t,
                    &Extra { cond: Some(&cond), labels: Some(&labels), ctx: None },
                );
                let e = rel_err(&f64s(&lo), &hi);
                assert!(e <= F32_ENGINE, "rows {rows} t {t}: rel err {e}");
            }
        }
    }

    #[test]
    fn f32_matches_f64_transformer() {
        let arch = tf_arch();
        let w = random_weights(&arch, 2);
        let (a, b) = (Denoiser::<f32>::new(&arch, &w).unwrap(), Denoiser::<f64>::new(&arch, &w).unwrap());
        let m = 7;
        let ctx = randn(4, 3, m * 5);
        let mask = [true, true, false, true, false, false, true];
        let s32 = a.encode_context(&f32s(&ctx), &mask, m).unwrap();
        let s64 = b.encode_context(&ctx, &mask, m).unwrap();
        for rows in [1, 37] {
            let x = randn(4, 1, rows * 12);
            let labels: Vec<u32> = (0..rows as u32).map(|r| (r * 5) % 4).collect();
            for t in [1, 999] {
                let lo = a.forward_batch(
                    &f32s(&x),
                    rows,
                    t,
                    &Extra { cond: None, labels: Some(&labels), ctx: Some(&s32) },
                );
                let hi = b.forward_batch(
                    &x,
                    rows,
                    t,
                    &Extra { cond: None, labels: Some(&labels), ctx: Some(&s64) },
                );
                let e = rel_err(&f64s(&lo), &hi);
                assert!(e <= F32_ENGINE, "rows {rows} t {t}: rel err {e}");
            }
        }
    }

    #[test]
    fn masked_context_tokens_have_no_influence() {
        let arch = tf_arch();
        let w = random_weights(&arch, 3);
        let net = Denoiser::<f32>::new(&arch, &w).unwrap();
        let (m, rows) = (6, 9);
        let mask = [false, true, true, false, true, false];
        let ctx = f32s(&randn(5, 1, m * 5));
        let mut wild = ctx.clone();
        for i in (0..m).filter(|&i| !mask[i]) {
            for (f, v) in wild[i * 5..(i + 1) * 5].iter_mut().enumerate() {
                *v = [1e30, -3e38, f32::NAN, f32::INFINITY, 7.0][f];
            }
        }
        let x = f32s(&randn(5, 2, rows * 12));
        let run = |c: &[f32], mk: &[bool]| {
            let s = net.encode_context(c, mk, m).unwrap();
            net.forward_batch(&x, rows, 250, &Extra { cond: None, labels: None, ctx: Some(&s) })
        };
        let base = run(&ctx, &mask);
        assert!(base.iter().all(|v| v.is_finite()));
        assert_eq!(run(&wild, &mask), base, "masked tokens changed the output");
        assert_ne!(run(&ctx, &[true; 6]), base, "unmasking should matter");

        // every token masked: cross-attention is o.bias, so the features cannot matter at all
        let none = [false; 6];
        let a = run(&ctx, &none);
        assert_eq!(run(&wild, &none), a);
        let empty = net.encode_context(&[], &[], 0).unwrap();
        assert_eq!(
            net.forward_batch(&x, rows, 250, &Extra { cond: None, labels: None, ctx: Some(&empty) }),
            a
        );
    }

    #[test]
    fn rows_are_independent_bitwise() {
        for (arch, seed) in [(mlp_arch(), 4u64), (tf_arch(), 5)] {
            let w = random_weights(&arch, seed);
            let net = Denoiser::<f32>::new(&arch, &w).unwrap();
            let d = arch.dim();
            let rows = 64;
            let scene = arch.ctx_dim().map(|c| {
                net.encode_context(&f32s(&randn(6, 9, 4 * c)), &[true, false, true, true], 4).unwrap()
            });
            let cond_dim = arch.cond_dim().unwrap_or(0);
            let k = arch.labels().unwrap() as u32;
            let x = f32s(&randn(seed, 1, rows * d));
            let cond = f32s(&randn(seed, 2, rows * cond_dim));
            let labels: Vec<u32> = (0..rows as u32).map(|r| r % (k + 1)).collect();
            let (mut x2, mut cond2, mut labels2) = (x.clone(), cond.clone(), labels.clone());
            let changed = |r: usize| r % 3 != 1;
            for r in (0..rows).filter(|&r| changed(r)) {
                x2[r * d..(r + 1) * d].iter_mut().for_each(|v| *v = *v * -3.0 + 1.0);
                cond2[r * cond_dim..(r + 1) * cond_dim].iter_mut().for_each(|v| *v += 2.0);
                labels2[r] = (labels2[r] + 1) % (k + 1);
            }
            let table = net.step_table(123);
            let mut ws = Workspace::new();
            let mut o1 = vec![0.0f32; rows * d];
            let mut o2 = vec![0.0f32; rows * d];
            let e1 = Extra {
                cond: arch.cond_dim().map(|_| &cond[..]),
                labels: Some(&labels),
                ctx: scene.as_ref(),
            };
            let e2 = Extra {
                cond: arch.cond_dim().map(|_| &cond2[..]),
                labels: Some(&labels2),
                ctx: scene.as_ref(),
            };
            net.forward(&x, rows, &table, &e1, &mut ws, &mut o1);
            net.forward(&x2, rows, &table, &e2, &mut ws, &mut o2);
            for r in 0..rows {
                let (a, b) = (&o1[r * d..(r + 1) * d], &o2[r * d..(r + 1) * d]);
                if changed(r) {
                    assert_ne!(a, b, "row {r} should change");
                } else {
                    assert_eq!(a, b, "row {r} changed with other rows");
                }
            }
            // and a reused workspace gives the same bits as a fresh one
            assert_eq!(net.forward_batch(&x, rows, 123, &e1), o1);
        }
    }

    #[test]
    fn rows_do_not_depend_on_batch_size_bitwise() {
        for (arch, seed) in [(mlp_arch(), 7u64), (tf_arch(), 8)] {
            let net = Denoiser::<f32>::new(&arch, &random_weights(&arch, seed)).unwrap();
            let d = arch.dim();
            let cd = arch.cond_dim().unwrap_or(0);
            let scene = arch
                .ctx_dim()
                .map(|c| net.encode_context(&f32s(&randn(1, 9, 5 * c)), &[true; 5], 5).unwrap());
            let rows = 300; // > one GEMM row panel, so rows move between panels and edge tiles
            let x = f32s(&randn(seed, 1, rows * d));
            let cond = f32s(&randn(seed, 2, rows * cd));
            let labels: Vec<u32> = (0..rows as u32).map(|r| r % 3).collect();
            let ex = |lo: usize, hi: usize| Extra {
                cond: arch.cond_dim().map(|_| &cond[lo * cd..hi * cd]),
                labels: Some(&labels[lo..hi]),
                ctx: scene.as_ref(),
            };
            let all = net.forward_batch(&x, rows, 42, &ex(0, rows));
            for (lo, hi) in [(0, 1), (5, 6), (7, 44), (131, 300)] {
                let part = net.forward_batch(&x[lo * d..hi * d], hi - lo, 42, &ex(lo, hi));
                assert_eq!(part, all[lo * d..hi * d], "rows {lo}..{hi}");
            }
        }
    }

    #[test]
    fn bad_weights_and_inputs_are_reported() {
        let arch = mlp_arch();
        let mut w = random_weights(&arch, 6);
        w.remove("blocks.1.l2.bias");
        let e = Denoiser::<f32>::new(&arch, &w).unwrap_err();
        assert!(matches!(e, Error::Model(_)) && e.to_string().contains("blocks.1.l2.bias"), "{e}");
        let mut w = random_weights(&arch, 6);
        w.get_mut("label_emb.weight").unwrap().shape = vec![24, 5];
        let e = Denoiser::<f32>::new(&arch, &w).unwrap_err().to_string();
        assert!(e.contains("label_emb.weight") && e.contains("[5, 24]"), "{e}");

        let net = Denoiser::<f32>::new(&arch, &random_weights(&arch, 6)).unwrap();
        let cond = [0.0f32; 6];
        assert!(net.check(2, &Extra { cond: Some(&cond), labels: Some(&[0, 4]), ctx: None }).is_ok());
        assert!(net.check(2, &Extra { cond: Some(&cond), labels: Some(&[0, 5]), ctx: None }).is_err());
        assert!(net.check(2, &Extra { cond: None, labels: None, ctx: None }).is_err());
        assert!(net.check(3, &Extra { cond: Some(&cond), labels: None, ctx: None }).is_err());
        assert!(net.encode_context(&[], &[], 0).is_err());
    }
}

#[cfg(test)]
mod perf {
    use super::*;
    use crate::nn::config::MlpConfig;
    use crate::nn::init::init_weights;
    use std::time::Instant;

    fn best_of<Fn_: FnMut()>(reps: usize, mut f: Fn_) -> f64 {
        (0..reps)
            .map(|_| {
                let t = Instant::now();
                f();
                t.elapsed().as_secs_f64()
            })
            .fold(f64::INFINITY, f64::min)
    }

    /// `cargo test --release --lib nn::denoiser::perf -- --ignored --nocapture`
    #[test]
    #[ignore]
    fn mlp_forward_vs_sgemm_peak() {
        let n = 1024;
        let a = vec![0.5f32; n * n];
        let mut c = vec![0.0f32; n * n];
        let peak = 2.0 * (n * n * n) as f64
            / best_of(5, || f32::gemm(n, n, n, 1.0, &a, n, 1, &a, 1, n, 0.0, &mut c, n, 1));
        let arch = ArchConfig::Mlp(MlpConfig {
            dim: 160,
            hidden: 512,
            blocks: 4,
            ratio: 2,
            time_dim: 64,
            cond_dim: None,
            labels: None,
        });
        let net = Denoiser::<f32>::new(&arch, &init_weights(&arch, 1)).unwrap();
        let table = net.step_table(500);
        for rows in [64, 128, 256, 512] {
            let x = vec![0.3f32; rows * 160];
            let mut out = vec![0.0f32; rows * 160];
            let mut ws = Workspace::new();
            let ex = Extra::default();
            let dt = best_of(20, || net.forward(&x, rows, &table, &ex, &mut ws, &mut out));
            let fl = net.flops_per_row(0) * rows as f64 / dt;
            eprintln!(
                "mlp rows {rows}: {:.1} GFLOP/s = {:.0}% of sgemm peak {:.1}",
                fl / 1e9,
                100.0 * fl / peak,
                peak / 1e9
            );
        }
        let arch = ArchConfig::Transformer(crate::nn::config::TransformerConfig {
            dim: 160,
            tokens: 20,
            width: 128,
            heads: 4,
            layers: 4,
            ratio: 4,
            time_dim: 64,
            ctx_dim: Some(8),
            ctx_layers: 2,
            cond_dim: None,
            labels: None,
        });
        let net = Denoiser::<f32>::new(&arch, &init_weights(&arch, 1)).unwrap();
        let table = net.step_table(500);
        let m = 32;
        let scene = net.encode_context(&vec![0.1f32; m * 8], &vec![true; m], m).unwrap();
        for rows in [64, 256] {
            let x = vec![0.3f32; rows * 160];
            let mut out = vec![0.0f32; rows * 160];
            let mut ws = Workspace::new();
            let ex = Extra { ctx: Some(&scene), ..Extra::default() };
            let dt = best_of(5, || net.forward(&x, rows, &table, &ex, &mut ws, &mut out));
            let fl = net.flops_per_row(m) * rows as f64 / dt;
            eprintln!(
                "transformer rows {rows}: {:.1} GFLOP/s = {:.0}% of sgemm peak",
                fl / 1e9,
                100.0 * fl / peak
            );
        }
    }
}

/// The global condition (`cond_len` numbers) and the labels of a network evaluation of `rows`
/// rows, against a network with `k` labels (K is the null label) and a condition of `cond_dim`:
/// the one check every engine and [`Denoiser::check`] use.
pub fn check_cond_labels(
    k: Option<usize>,
    cond_dim: Option<usize>,
    rows: usize,
    cond_len: Option<usize>,
    labels: Option<&[u32]>,
) -> Result<()> {
    match (cond_dim, cond_len) {
        (Some(c), Some(n)) if n != rows * c => {
            return Err(Error::data(format!("cond has {n} numbers, expected {rows} x {c}")))
        }
        (Some(_), None) => return Err(Error::data("this model needs a global condition (cond)")),
        (None, Some(_)) => return Err(Error::data("this model takes no global condition")),
        _ => {}
    }
    match (k, labels) {
        (Some(k), Some(l)) => {
            if l.len() != rows {
                return Err(Error::data(format!("{} labels for {rows} rows", l.len())));
            }
            if let Some(&bad) = l.iter().find(|&&v| v as usize > k) {
                return Err(Error::data(format!("label {bad} out of range 0..={k} ({k} = null label)")));
            }
        }
        (None, Some(_)) => return Err(Error::data("this model takes no labels")),
        _ => {}
    }
    Ok(())
}
