//! The training objective (docs/method.md, "Training"): the denoising loss of a batch against
//! its targets, per-row weights and an optional per-row loss on the output, the loss value and
//! the gradient seed `dL/d(out)` that the network's taped backward
//! ([`Denoiser::forward_train`], [`Denoiser::backward`]) turns into weight gradients; and the
//! data-parallel step over row shards ([`Shards`]).

use crate::nn::{Denoiser, Grads, RowScenes, Scalar, Tape, TrainExtra};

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

/// A per-row loss on a training batch's output ([`loss_grad_sharded_with`]):
/// `f(row, out_row, grad_row) -> loss`, the gradient written into `grad_row`.
pub type RowLoss<'a> = dyn Fn(usize, &[f64], &mut [f64]) -> f64 + Sync + 'a;

/// The network's output on a batch and the loss's gradient with respect to it; reused across
/// steps (it grows to the largest batch).
#[derive(Clone, Debug, Default)]
struct Seed<F> {
    out: Vec<F>,
    d_out: Vec<F>,
}

/// Per-shard tapes, gradients and loss buffers of a data-parallel training step
/// ([`loss_grad_sharded`]); reuse across steps.
#[derive(Clone, Debug)]
pub struct Shards<F> {
    shards: Vec<(Tape<F>, Grads<F>, Seed<F>)>,
}

impl<F: Scalar> Shards<F> {
    /// `n >= 1` shards for `model` (typically one per core).
    pub fn new(model: &Denoiser<F>, n: usize) -> Self {
        assert!(n >= 1, "at least one shard");
        Self { shards: (0..n).map(|_| (Tape::new(), Grads::new(model), Seed::default())).collect() }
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

/// [`loss_grad`] with the batch split into contiguous row shards run in parallel on rayon's
/// current pool, each with its own tape and gradients, summed into `grads` in shard order (so the
/// result depends on the shard count, never on scheduling). Returns L.
#[allow(clippy::too_many_arguments)]
pub fn loss_grad_sharded<F: Scalar>(
    net: &Denoiser<F>,
    x_t: &[F],
    x0: &[F],
    rows: usize,
    ts: &[usize],
    extra: &TrainExtra<F>,
    shards: &mut Shards<F>,
    grads: &mut Grads<F>,
) -> f64 {
    loss_grad_sharded_with(net, x_t, x0, rows, ts, extra, None, None, shards, grads)
}

/// [`loss_grad_sharded`] with row `r`'s squared error multiplied by `weights[r]` (`None`: every
/// weight 1, the same arithmetic as [`loss_grad_sharded`]) plus a per-row loss on the output:
/// `row_loss(r, out_r, g)` returns row `r`'s extra loss and writes its gradient with respect to
/// `out_r` into `g` (length D, zeroed before each call); both join the squared error in the
/// batch mean.
#[allow(clippy::too_many_arguments)]
pub fn loss_grad_sharded_with<F: Scalar>(
    net: &Denoiser<F>,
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
    let d = net.dim();
    net.check_train(x_t, rows, ts, extra).unwrap_or_else(|e| panic!("train::loss::loss_grad_sharded: {e}"));
    assert_eq!(x0.len(), rows * d, "x0 needs {rows} x {d} numbers");
    if let Some(w) = weights {
        assert_eq!(w.len(), rows, "one loss weight per row");
    }
    let n = shards.len().min(rows.max(1));
    let bounds: Vec<(usize, usize)> = (0..n).map(|i| (i * rows / n, (i + 1) * rows / n)).collect();
    let per_scene = extra.scenes.map_or(0, |s| s.tokens);
    let c = net.arch().ctx_dim().unwrap_or(0);
    let cd = net.arch().cond_dim().unwrap_or(0);
    let losses: Vec<f64> = shards.shards[..n]
        .par_iter_mut()
        .zip(bounds.par_iter())
        .map(|((tape, g, seed), &(lo, hi))| {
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
            loss_grad_part(
                net,
                &x_t[lo * d..hi * d],
                &x0[lo * d..hi * d],
                hi - lo,
                rows,
                &ts[lo..hi],
                &sub,
                weights.map(|w| &w[lo..hi]),
                shifted.as_ref().map(|f| f as &RowLoss),
                tape,
                seed,
                g,
            )
        })
        .collect();
    for (_, g, _) in &shards.shards[..n] {
        grads.add(g);
    }
    losses.iter().sum::<f64>() / rows as f64
}

/// The squared-error sum of `rows` rows of a batch of `batch_rows`, gradients of the batch mean.
#[allow(clippy::too_many_arguments)]
fn loss_grad_part<F: Scalar>(
    net: &Denoiser<F>,
    x_t: &[F],
    x0: &[F],
    rows: usize,
    batch_rows: usize,
    ts: &[usize],
    extra: &TrainExtra<F>,
    weights: Option<&[f64]>,
    row_loss: Option<&RowLoss>,
    tape: &mut Tape<F>,
    seed: &mut Seed<F>,
    grads: &mut Grads<F>,
) -> f64 {
    let n = rows * net.dim();
    assert_eq!(x0.len(), n, "x0 needs {rows} x {} numbers", net.dim());
    let Seed { out, d_out } = seed;
    out.resize(n, F::zero());
    d_out.resize(n, F::zero());
    net.forward_train(x_t, rows, ts, extra, tape, out);
    let mut total = match weights {
        None => squared_error(out, x0, batch_rows, d_out),
        Some(w) => weighted_squared_error(out, x0, w, batch_rows, d_out),
    };
    if let Some(f) = row_loss {
        let d = net.dim();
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
    net.backward(tape, d_out, grads, None);
    total
}

/// One training step's loss and gradient (docs/method.md, "Training"): `L = (1/rows) sum_r ||f(x_t, t_r)
/// - x0_r||^2` on the batch, its weight gradients added into `grads`. Returns L.
#[allow(clippy::too_many_arguments)]
pub fn loss_grad<F: Scalar>(
    net: &Denoiser<F>,
    x_t: &[F],
    x0: &[F],
    rows: usize,
    ts: &[usize],
    extra: &TrainExtra<F>,
    tape: &mut Tape<F>,
    grads: &mut Grads<F>,
) -> f64 {
    assert!(rows > 0, "an empty batch has no mean loss");
    loss_grad_part(net, x_t, x0, rows, rows, ts, extra, None, None, tape, &mut Seed::default(), grads)
        / rows as f64
}
