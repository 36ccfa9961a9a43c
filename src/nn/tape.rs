//! Backward passes of the CPU reference engine (docs/architecture.md, "Engines"): training (a forward with
//! one step and one scene per row, recorded on a [`Tape`], then weight gradients into [`Grads`]) and the
//! vector-Jacobian product with respect to `x_t` for classifier guidance (docs/method.md, "Methods and
//! guidance", `cg`: weights, step and scene frozen).

use crate::error::{Error, Result};

use super::denoiser::{Denoiser, Extra, Net, StepTable, Workspace};
use super::grad::Grads;
use super::mlp::MlpTape;
use super::record::TimeIn;
use super::scalar::Scalar;
use super::transformer::{CtxIn, TfTape};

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

/// A per-row loss on a training batch's output ([`Denoiser::loss_grad_sharded_with`]):
/// `f(row, out_row, grad_row) -> loss`, the gradient written into `grad_row`.
pub type RowLoss<'a> = dyn Fn(usize, &[f64], &mut [f64]) -> f64 + Sync + 'a;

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
    recorded: Recorded,
    /// Rows of the last record, and whether an mlp made it.
    rows: usize,
    by_mlp: bool,
    out: Vec<F>,
    d_out: Vec<F>,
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

/// The objective of docs/method.md, "Training" on a batch: `L = (1/rows) sum_r ||out_r - x0_r||^2` (squared
/// error summed over the D numbers of a row, averaged over rows). Writes `d_out = dL/d(out)` and
/// returns L (accumulated in f64).
pub fn denoising_loss<F: Scalar>(out: &[F], x0: &[F], rows: usize, d_out: &mut [F]) -> f64 {
    assert!(rows > 0 && out.len() % rows == 0);
    squared_error(out, x0, rows, d_out) / rows as f64
}

/// `sum ||out - x0||^2` with `d_out = 2 (out - x0) / batch_rows` (a shard of a batch of
/// `batch_rows` rows).
fn squared_error<F: Scalar>(out: &[F], x0: &[F], batch_rows: usize, d_out: &mut [F]) -> f64 {
    assert!(out.len() == x0.len() && out.len() == d_out.len());
    let scale = F::from_f64(2.0 / batch_rows as f64);
    let mut total = 0.0f64;
    for ((d, &o), &t) in d_out.iter_mut().zip(out).zip(x0) {
        let r = o - t;
        total += r.to_f64() * r.to_f64();
        *d = scale * r;
    }
    total
}

/// [`squared_error`] with row `r`'s terms (loss and gradient) multiplied by `weights[r]`.
fn weighted_squared_error<F: Scalar>(
    out: &[F],
    x0: &[F],
    weights: &[f64],
    batch_rows: usize,
    d_out: &mut [F],
) -> f64 {
    assert!(out.len() == x0.len() && out.len() == d_out.len());
    let d = out.len() / weights.len().max(1);
    assert_eq!(d * weights.len(), out.len(), "one weight per row");
    let mut total = 0.0f64;
    for (r, &w) in weights.iter().enumerate() {
        let scale = F::from_f64(2.0 * w / batch_rows as f64);
        let mut row = 0.0f64;
        for j in r * d..(r + 1) * d {
            let e = out[j] - x0[j];
            row += e.to_f64() * e.to_f64();
            d_out[j] = scale * e;
        }
        total += w * row;
    }
    total
}

/// Per-shard tapes and gradients of a data-parallel training step
/// ([`Denoiser::loss_grad_sharded`]); reuse across steps.
#[derive(Clone, Debug)]
pub struct Shards<F> {
    shards: Vec<(Tape<F>, Grads<F>)>,
}

impl<F: Scalar> Shards<F> {
    /// `n >= 1` shards for `model` (typically one per core).
    pub fn new(model: &Denoiser<F>, n: usize) -> Self {
        assert!(n >= 1, "at least one shard");
        Self { shards: (0..n).map(|_| (Tape::new(), Grads::new(model))).collect() }
    }

    /// The number of shards.
    pub fn len(&self) -> usize {
        self.shards.len()
    }

    /// Never true (kept for the `len` convention).
    pub fn is_empty(&self) -> bool {
        self.shards.is_empty()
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
                    &mut tape.tf,
                    out,
                )
            }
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
            (Net::Transformer(t), Net::Transformer(g)) => t.backward(&mut tape.tf, d_out, Some(g), d_x),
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
                    &mut tape.tf,
                    out,
                )
            }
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
            Net::Transformer(t) => t.backward(&mut tape.tf, d_out, None, Some(d_x)),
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

    /// [`Denoiser::loss_grad`] with the batch split into contiguous row shards run in parallel
    /// on rayon's current pool, each with its own tape and gradients, summed into `grads` in shard
    /// order (so the result depends on the shard count, never on scheduling). Returns L.
    #[allow(clippy::too_many_arguments)]
    pub fn loss_grad_sharded(
        &self,
        x_t: &[F],
        x0: &[F],
        rows: usize,
        ts: &[usize],
        extra: &TrainExtra<F>,
        shards: &mut Shards<F>,
        grads: &mut Grads<F>,
    ) -> f64 {
        self.loss_grad_sharded_with(x_t, x0, rows, ts, extra, None, None, shards, grads)
    }

    /// [`Self::loss_grad_sharded`] with row `r`'s squared error multiplied by `weights[r]`
    /// (`None`: every weight 1, the same arithmetic as [`Self::loss_grad_sharded`]) plus a
    /// per-row loss on the output: `row_loss(r, out_r, g)` returns row `r`'s extra loss and
    /// writes its gradient with respect to `out_r` into `g` (length D, zeroed before each
    /// call); both join the squared error in the batch mean.
    #[allow(clippy::too_many_arguments)]
    pub fn loss_grad_sharded_with(
        &self,
        x_t: &[F],
        x0: &[F],
        rows: usize,
        ts: &[usize],
        extra: &TrainExtra<F>,
        weights: Option<&[f64]>,
        row_loss: Option<&RowLoss>,
        shards: &mut Shards<F>,
        grads: &mut Grads<F>,
    ) -> f64 {
        use rayon::prelude::*;
        assert!(rows > 0, "an empty batch has no mean loss");
        let d = self.dim();
        self.check_train(x_t, rows, ts, extra).unwrap_or_else(|e| panic!("Denoiser::loss_grad_sharded: {e}"));
        assert_eq!(x0.len(), rows * d, "x0 needs {rows} x {d} numbers");
        if let Some(w) = weights {
            assert_eq!(w.len(), rows, "one loss weight per row");
        }
        let n = shards.len().min(rows.max(1));
        let bounds: Vec<(usize, usize)> = (0..n).map(|i| (i * rows / n, (i + 1) * rows / n)).collect();
        let per_scene = extra.scenes.map_or(0, |s| s.tokens);
        let c = self.arch.ctx_dim().unwrap_or(0);
        let cd = self.arch.cond_dim().unwrap_or(0);
        let losses: Vec<f64> = shards.shards[..n]
            .par_iter_mut()
            .zip(bounds.par_iter())
            .map(|((tape, g), &(lo, hi))| {
                g.zero();
                let sub = TrainExtra {
                    cond: extra.cond.map(|v| &v[lo * cd..hi * cd]),
                    labels: extra.labels.map(|v| &v[lo..hi]),
                    scenes: extra.scenes.map(|s| RowScenes {
                        ctx: &s.ctx[lo * per_scene * c..hi * per_scene * c],
                        mask: &s.mask[lo * per_scene..hi * per_scene],
                        tokens: s.tokens,
                    }),
                };
                let shifted = row_loss.map(|f| move |r: usize, o: &[f64], gr: &mut [f64]| f(lo + r, o, gr));
                self.loss_grad_part(
                    &x_t[lo * d..hi * d],
                    &x0[lo * d..hi * d],
                    hi - lo,
                    rows,
                    &ts[lo..hi],
                    &sub,
                    weights.map(|w| &w[lo..hi]),
                    shifted.as_ref().map(|f| f as &RowLoss),
                    tape,
                    g,
                )
            })
            .collect();
        for (_, g) in &shards.shards[..n] {
            grads.add(g);
        }
        losses.iter().sum::<f64>() / rows as f64
    }

    /// The squared-error sum of `rows` rows of a batch of `batch_rows`, gradients of the batch mean.
    #[allow(clippy::too_many_arguments)]
    fn loss_grad_part(
        &self,
        x_t: &[F],
        x0: &[F],
        rows: usize,
        batch_rows: usize,
        ts: &[usize],
        extra: &TrainExtra<F>,
        weights: Option<&[f64]>,
        row_loss: Option<&RowLoss>,
        tape: &mut Tape<F>,
        grads: &mut Grads<F>,
    ) -> f64 {
        let n = rows * self.dim();
        assert_eq!(x0.len(), n, "x0 needs {rows} x {} numbers", self.dim());
        let mut out = std::mem::take(&mut tape.out);
        let mut d_out = std::mem::take(&mut tape.d_out);
        out.resize(n, F::zero());
        d_out.resize(n, F::zero());
        self.forward_train(x_t, rows, ts, extra, tape, &mut out);
        let mut total = match weights {
            None => squared_error(&out, x0, batch_rows, &mut d_out),
            Some(w) => weighted_squared_error(&out, x0, w, batch_rows, &mut d_out),
        };
        if let Some(f) = row_loss {
            let d = self.dim();
            let (mut o, mut g) = (vec![0.0f64; d], vec![0.0f64; d]);
            for r in 0..rows {
                o.iter_mut().zip(&out[r * d..(r + 1) * d]).for_each(|(a, &b)| *a = <F as Scalar>::to_f64(b));
                g.iter_mut().for_each(|v| *v = 0.0);
                total += f(r, &o, &mut g);
                for (dv, gv) in d_out[r * d..(r + 1) * d].iter_mut().zip(&g) {
                    *dv = *dv + F::from_f64(gv / batch_rows as f64);
                }
            }
        }
        self.backward(tape, &d_out, grads, None);
        tape.out = out;
        tape.d_out = d_out;
        total
    }

    /// One training step's loss and gradient (docs/method.md, "Training"): `L = (1/rows) sum_r ||f(x_t, t_r)
    /// - x0_r||^2` on the batch, its weight gradients added into `grads`. Returns L.
    #[allow(clippy::too_many_arguments)]
    pub fn loss_grad(
        &self,
        x_t: &[F],
        x0: &[F],
        rows: usize,
        ts: &[usize],
        extra: &TrainExtra<F>,
        tape: &mut Tape<F>,
        grads: &mut Grads<F>,
    ) -> f64 {
        assert!(rows > 0, "an empty batch has no mean loss");
        self.loss_grad_part(x_t, x0, rows, rows, ts, extra, None, None, tape, grads) / rows as f64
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
                net.loss_grad(&x, &x0, rows, &ts, &ex, &mut tape, &mut grads);
            });
            let threads = rayon::current_num_threads();
            let mut shards = Shards::new(&net, threads);
            let par = best_of(reps, || {
                net.loss_grad_sharded(&x, &x0, rows, &ts, &ex, &mut shards, &mut grads);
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
