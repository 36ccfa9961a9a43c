//! Backward passes of the CPU reference engine (docs/architecture.md, "Engines"): training (a forward with
//! one step and one scene per row, recorded on a [`Tape`], then weight gradients into [`Grads`]) and the
//! vector-Jacobian product with respect to `x_t` for classifier guidance (docs/method.md, "Methods and
//! guidance", `cg`: weights, step and scene frozen).

use crate::error::{Error, Result};

use super::call::{Extra, StepTable, Workspace};
use super::denoiser::{Denoiser, Net};
use super::grad::Grads;
use super::mlp::MlpTape;
use super::record::TimeIn;
use super::scalar::Scalar;
use super::transformer_cpu::{CtxIn, TfTape};
use super::unet1d::UnetTape;

/// One scene per row for a training batch (`ctx [N,M,C]`, `ctx_mask [N,M]` of
/// docs/formats.md, "Data files (`dmc data`, `dmc train --data`)").
#[derive(Clone, Copy, Debug)]
pub struct RowScenes<'a, F> {
    /// Context features `[rows, tokens, C]`; masked tokens' values are ignored (may be anything).
    pub ctx: &'a [F],
    /// Key padding mask `[rows, tokens]`, true = a real token. A row may have no real token.
    pub mask: &'a [bool],
    /// Context tokens per row, M.
    pub tokens: usize,
}

/// Per-row inputs of a training batch besides `x_t` and the steps.
#[derive(Clone, Copy, Debug)]
pub struct TrainExtra<'a, F> {
    /// Global condition `[rows, C]` (models with `cond_dim`).
    pub cond: Option<&'a [F]>,
    /// Label per row, `0..=K` (K = the null label, e.g. after label dropout); `None` on a
    /// conditional model means the null label for every row.
    pub labels: Option<&'a [u32]>,
    /// One scene per row (transformer with `ctx_dim`).
    pub scenes: Option<RowScenes<'a, F>>,
}

impl<F> Default for TrainExtra<'_, F> {
    fn default() -> Self {
        Self { cond: None, labels: None, scenes: None }
    }
}

#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
enum Recorded {
    #[default]
    Nothing,
    /// By [`Denoiser::forward_train`]: per-row steps and scenes, weight gradients available.
    Train,
    /// By [`Denoiser::forward_tape`]: shared step table and scene, input gradients only.
    Frozen,
}

/// What a recorded forward keeps for its backward, and the backward's scratch. Reuse one tape
/// across calls: it grows to the largest call and then allocates nothing (matrixmultiply's
/// packing aside). Each forward overwrites the previous record.
#[derive(Clone, Debug, Default)]
pub struct Tape<F> {
    /// The forward walk's working buffers (what it keeps is copied into `mlp` or `tf`).
    ws: Workspace<F>,
    mlp: MlpTape<F>,
    tf: TfTape<F>,
    unet: UnetTape<F>,
    recorded: Recorded,
    /// Rows of the last record, and whether an mlp made it.
    rows: usize,
    by_mlp: bool,
}

impl<F: Scalar> Tape<F> {
    /// An empty tape.
    pub fn new() -> Self {
        Self::default()
    }

    /// Rows of the last recorded forward (0 before any).
    pub fn rows(&self) -> usize {
        self.rows
    }

    fn mark(&mut self, recorded: Recorded, rows: usize, by_mlp: bool) {
        (self.recorded, self.rows, self.by_mlp) = (recorded, rows, by_mlp);
    }
}

impl<F: Scalar> Denoiser<F> {
    /// Check a training batch against this model: `ts` one step per row, `x` `rows x D`, and the
    /// condition, labels and scenes as in [`Denoiser::check`], with one scene per row whose real
    /// tokens must be finite.
    pub fn check_train(&self, x: &[F], rows: usize, ts: &[usize], extra: &TrainExtra<F>) -> Result<()> {
        let d = self.dim();
        if x.len() != rows * d {
            return Err(Error::data(format!("x has {} numbers, expected {rows} x {d}", x.len())));
        }
        if ts.len() != rows {
            return Err(Error::data(format!("{} steps for {rows} rows", ts.len())));
        }
        self.check_cond_labels(rows, extra.cond, extra.labels)?;
        match (self.arch.ctx_dim(), &extra.scenes) {
            (Some(c), Some(s)) => {
                let m = s.tokens;
                if s.ctx.len() != rows * m * c || s.mask.len() != rows * m {
                    return Err(Error::data(format!(
                        "scenes have {} features and {} mask entries, expected {rows} x {m} x {c} and {rows} x {m}",
                        s.ctx.len(),
                        s.mask.len()
                    )));
                }
                let bad = (0..rows * m)
                    .find(|&i| s.mask[i] && s.ctx[i * c..(i + 1) * c].iter().any(|v| !v.is_finite()));
                if let Some(i) = bad {
                    return Err(Error::data(format!(
                        "scene of row {} has a non-finite feature in token {}",
                        i / m,
                        i % m
                    )));
                }
            }
            (Some(_), None) => return Err(Error::data("this model needs one scene per row")),
            (None, Some(_)) => return Err(Error::data("this model takes no scene context")),
            (None, None) => {}
        }
        Ok(())
    }

    /// The training forward: `out [rows, D] = f(x_t, ts[r], extra)` with each row's own step, its
    /// own scene encoded inside the pass, recorded on `tape` for [`Denoiser::backward`].
    /// Panics where [`Denoiser::check_train`] would fail.
    pub fn forward_train(
        &self,
        x: &[F],
        rows: usize,
        ts: &[usize],
        extra: &TrainExtra<F>,
        tape: &mut Tape<F>,
        out: &mut [F],
    ) {
        if let Err(e) = self.check_train(x, rows, ts, extra) {
            panic!("Denoiser::forward_train: {e}");
        }
        let out = &mut out[..rows * self.dim()];
        tape.recorded = Recorded::Nothing; // until the record is complete
        match &self.net {
            Net::Mlp(m) => m.run(
                x,
                rows,
                TimeIn::Rows(ts),
                extra.cond,
                extra.labels,
                &mut tape.ws,
                Some(&mut tape.mlp),
                out,
            ),
            Net::Transformer(t) => {
                let ctx = match extra.scenes {
                    Some(s) => CtxIn::Rows { ctx: s.ctx, mask: s.mask, tokens: s.tokens },
                    None => CtxIn::None,
                };
                t.run(
                    x,
                    rows,
                    TimeIn::Rows(ts),
                    extra.labels,
                    extra.cond,
                    ctx,
                    &mut tape.ws,
                    Some(&mut tape.tf),
                    out,
                )
            }
            Net::Unet1d(u) => u.run(
                x,
                rows,
                TimeIn::Rows(ts),
                extra.cond,
                extra.labels,
                &mut tape.ws,
                Some(&mut tape.unet),
                out,
            ),
        }
        tape.mark(Recorded::Train, rows, matches!(self.net, Net::Mlp(_)));
    }

    /// Backward of the last [`Denoiser::forward_train`] on `tape` for `d_out = dL/d(out) [rows, D]`:
    /// adds every weight gradient into `grads` (zero it between steps) and writes `d_x = dL/dx`
    /// when asked.
    pub fn backward(&self, tape: &mut Tape<F>, d_out: &[F], grads: &mut Grads<F>, d_x: Option<&mut [F]>) {
        assert_eq!(tape.recorded, Recorded::Train, "Denoiser::backward needs a tape from forward_train");
        assert_eq!(tape.by_mlp, matches!(self.net, Net::Mlp(_)), "tape recorded by another architecture");
        let rows = tape.rows();
        let d = self.dim();
        assert!(d_out.len() >= rows * d, "d_out needs {rows} x {d} numbers");
        match (&self.net, grads.net_mut()) {
            (Net::Mlp(m), Net::Mlp(g)) => m.run_backward(&tape.mlp, &mut tape.ws, d_out, Some(g), d_x),
            (Net::Transformer(t), Net::Transformer(g)) => {
                t.run_backward(&tape.tf, &mut tape.ws, d_out, Some(g), d_x)
            }
            (Net::Unet1d(u), Net::Unet1d(g)) => u.run_backward(&tape.unet, &mut tape.ws, d_out, Some(g), d_x),
            _ => panic!("Denoiser::backward: gradients of a different architecture"),
        }
    }

    /// [`Denoiser::forward`] recorded on `tape` (same bits in `out`) for [`Denoiser::vjp_tape`]:
    /// the step table and the scene are constants of the pass.
    pub fn forward_tape(
        &self,
        x: &[F],
        rows: usize,
        table: &StepTable<F>,
        extra: &Extra<F>,
        tape: &mut Tape<F>,
        out: &mut [F],
    ) {
        if let Err(e) = self.check(rows, extra) {
            panic!("Denoiser::forward_tape: {e}");
        }
        let d = self.dim();
        assert!(x.len() >= rows * d && out.len() >= rows * d, "x and out need {rows} x {d} numbers");
        let out = &mut out[..rows * d];
        tape.recorded = Recorded::Nothing;
        match &self.net {
            Net::Mlp(m) => m.run(
                x,
                rows,
                TimeIn::Table(table),
                extra.cond,
                extra.labels,
                &mut tape.ws,
                Some(&mut tape.mlp),
                out,
            ),
            Net::Transformer(t) => {
                let ctx = extra.ctx.map_or(CtxIn::None, CtxIn::Scene);
                t.run(
                    x,
                    rows,
                    TimeIn::Table(table),
                    extra.labels,
                    extra.cond,
                    ctx,
                    &mut tape.ws,
                    Some(&mut tape.tf),
                    out,
                )
            }
            Net::Unet1d(u) => u.run(
                x,
                rows,
                TimeIn::Table(table),
                extra.cond,
                extra.labels,
                &mut tape.ws,
                Some(&mut tape.unet),
                out,
            ),
        }
        tape.mark(Recorded::Frozen, rows, matches!(self.net, Net::Mlp(_)));
    }

    /// The vector-Jacobian product of the last recorded forward (either kind) with respect to its
    /// input: `d_x [rows, D] = (d out / d x)^T d_out`, nothing else frozen changes.
    pub fn vjp_tape(&self, tape: &mut Tape<F>, d_out: &[F], d_x: &mut [F]) {
        assert_ne!(tape.recorded, Recorded::Nothing, "Denoiser::vjp_tape needs a recorded forward");
        assert_eq!(tape.by_mlp, matches!(self.net, Net::Mlp(_)), "tape recorded by another architecture");
        let (rows, d) = (tape.rows(), self.dim());
        assert!(d_out.len() >= rows * d && d_x.len() >= rows * d, "d_out and d_x need {rows} x {d} numbers");
        match &self.net {
            Net::Mlp(m) => m.run_backward(&tape.mlp, &mut tape.ws, d_out, None, Some(d_x)),
            Net::Transformer(t) => t.run_backward(&tape.tf, &mut tape.ws, d_out, None, Some(d_x)),
            Net::Unet1d(u) => u.run_backward(&tape.unet, &mut tape.ws, d_out, None, Some(d_x)),
        }
    }

    /// Convenience: `(d xhat_0 / d x)^T d_out` at `x [rows, D]` for the step of `table` (docs/method.md,
    /// "Methods and guidance", `cg`). For repeated calls, reuse a tape with [`Denoiser::forward_tape`] and
    /// [`Denoiser::vjp_tape`], which also yields `xhat_0` from the same pass.
    pub fn vjp(&self, x: &[F], rows: usize, table: &StepTable<F>, extra: &Extra<F>, d_out: &[F]) -> Vec<F> {
        let mut tape = Tape::new();
        let d = self.dim();
        let mut out = vec![F::zero(); rows * d];
        self.forward_tape(x, rows, table, extra, &mut tape, &mut out);
        let mut d_x = vec![F::zero(); rows * d];
        self.vjp_tape(&mut tape, d_out, &mut d_x);
        d_x
    }
}

#[cfg(test)]
mod perf {
    use super::*;
    use crate::nn::config::{ArchConfig, MlpConfig, TransformerConfig};
    use crate::nn::init::init_weights;
    use std::time::Instant;

    fn best_of(reps: usize, mut f: impl FnMut()) -> f64 {
        (0..reps)
            .map(|_| {
                let t = Instant::now();
                f();
                t.elapsed().as_secs_f64()
            })
            .fold(f64::INFINITY, f64::min)
    }

    /// `cargo test --lib nn::tape::perf -- --ignored --nocapture` (one thread).
    #[test]
    #[ignore]
    fn training_step_rows_per_second() {
        let toy = ArchConfig::Mlp(MlpConfig {
            dim: 2,
            hidden: 128,
            blocks: 3,
            ratio: 2,
            time_dim: 64,
            cond_dim: None,
            labels: Some(4),
        });
        let tf = ArchConfig::Transformer(TransformerConfig {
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
            labels: Some(9),
        });
        for (name, arch, rows) in [("toy2d mlp H=128 B=3", &toy, 256usize), ("drive transformer", &tf, 64)] {
            let net = Denoiser::<f32>::new(arch, &init_weights(arch, 1)).unwrap();
            let d = net.dim();
            let x: Vec<f32> = (0..rows * d).map(|i| ((i * 37 % 101) as f32 / 50.0) - 1.0).collect();
            let x0: Vec<f32> = x.iter().map(|v| v * 0.5).collect();
            let ts: Vec<usize> = (0..rows).map(|r| 1 + (r * 389) % 1000).collect();
            let labels: Vec<u32> = (0..rows as u32).map(|r| r % 5).collect();
            let m = 32;
            let ctx = vec![0.1f32; rows * m * 8];
            let mask: Vec<bool> = (0..rows * m).map(|i| i % 7 != 3).collect();
            let ex = TrainExtra {
                cond: None,
                labels: Some(&labels),
                scenes: arch.ctx_dim().map(|_| RowScenes { ctx: &ctx, mask: &mask, tokens: m }),
            };
            let mut tape = Tape::new();
            let mut grads = Grads::new(&net);
            let mut out = vec![0.0f32; rows * d];
            let reps = if d == 2 { 50 } else { 5 };
            let fwd = best_of(reps, || net.forward_train(&x, rows, &ts, &ex, &mut tape, &mut out));
            let step = best_of(reps, || {
                crate::train::loss::loss_grad(&net, &x, &x0, rows, &ts, &ex, &mut tape, &mut grads);
            });
            let threads = rayon::current_num_threads();
            let mut shards = crate::train::loss::Shards::new(&net, threads);
            let par = best_of(reps, || {
                crate::train::loss::loss_grad_sharded(&net, &x, &x0, rows, &ts, &ex, &mut shards, &mut grads);
            });
            let scene = arch.ctx_dim().map(|_| net.encode_context(&ctx[..m * 8], &mask[..m], m).unwrap());
            let fex = Extra { cond: None, labels: Some(&labels), ctx: scene.as_ref() };
            let table = net.step_table(500);
            let mut ws = crate::nn::Workspace::new();
            let inf = best_of(reps, || net.forward(&x, rows, &table, &fex, &mut ws, &mut out));
            let vjp = best_of(reps, || {
                net.forward_tape(&x, rows, &table, &fex, &mut tape, &mut out);
                let d_out = out.clone();
                let mut dx = vec![0.0f32; rows * d];
                net.vjp_tape(&mut tape, &d_out, &mut dx);
            });
            eprintln!(
                "{name}, batch {rows}: train step (fwd+bwd) {:.0} rows/s ({:.2} ms), {threads} shards {:.0} rows/s; \
                 recorded train fwd {:.2} ms; inference fwd {:.2} ms; guidance fwd+vjp {:.2} ms",
                rows as f64 / step,
                step * 1e3,
                rows as f64 / par,
                fwd * 1e3,
                inf * 1e3,
                vjp * 1e3
            );
        }
    }
}
