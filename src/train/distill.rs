//! Progressive distillation (Salimans & Ho 2022) in y-space (docs/method.md, "Progressive
//! distillation"): a round trains a student whose single deterministic DDIM move (eta 0) on an
//! N/2-step grid lands where two of the teacher's moves on the N-step grid land.
//!
//! For a row `(x_0, L)`, a student move `t -> t''` and the teacher's grid point `t'` between
//! them, `y_t = a_t y_0 + s_t eps` with `y_0 = x_0 / sigma_L`; two teacher DDIM moves give
//! `y_{t''}`, and the student's clean-prediction target is the one whose DDIM move from t lands
//! there, `ytilde_0 = (y_{t''} - (s_{t''} / s_t) y_t) / (a_{t''} - (s_{t''} / s_t) a_t)` (at
//! `t'' = 0`: the teacher's last `yhat_0`). The loss is the squared error of the student's
//! `yhat_0` weighted by `max(snr_t, 1)` (truncated SNR), written in the student's prediction
//! type (`v` or `x0`). The optimiser, EMA, gradient shards and checkpoints are `dmc train`'s,
//! and every step is a pure function of (seed, round, step, state): the thread count never
//! changes the weights, and a resumed round ends with the same bits. With
//! [`DistillMethod::Consistency`] one round trains a consistency student instead
//! ([`consistency`]).

pub mod consistency;
mod teacher;

use serde::{Deserialize, Serialize};

use super::checkpoint::Checkpoint;
use super::loss::{loss_grad_sharded_with, Shards};
use super::optim::{AdamW, OptimConfig};
use super::step::{Checkpointing, OptimState, StepPlan, TrainOutcome};
use super::trainer::RowSampler;
use crate::data::Dataset;
use crate::error::{Error, Result};
use crate::model::{ModelFile, SamplingMeta};
use crate::nn::{Denoiser, Grads, TrainExtra};
use crate::process::{noise_to, Prediction, SamplerKind, StepCoeffs};
use crate::rng::PhiloxStream;
use crate::schedule::{Schedule, Spacing};

use self::teacher::BatchRows;
pub use self::teacher::Teacher;

/// Gradient shards per step (as `dmc train`'s: fixed, so the thread count changes nothing).
const SHARDS: usize = 8;
/// Mixed into the seed so distillation draws never coincide with training's.
const DISTILL_KEY: u64 = 0x6469_7374_696c_6c00;

/// How a student learns from its teacher.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum DistillMethod {
    /// Progressive distillation: rounds that halve the steps, each student taking two of its
    /// teacher's DDIM moves in one (Salimans & Ho 2022).
    #[default]
    Progressive,
    /// Consistency distillation: one round on the teacher's `from`-step grid; the student maps
    /// any point of a teacher trajectory to its end and samples in `to` steps with the
    /// consistency sampler (Song et al. 2023).
    Consistency,
}

impl DistillMethod {
    fn is_progressive(&self) -> bool {
        *self == DistillMethod::Progressive
    }
}

/// Everything that determines a distillation run besides the teacher and the data.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DistillConfig {
    /// Progressive or consistency distillation (absent from a progressive run's JSON, which
    /// reads as before).
    #[serde(default, skip_serializing_if = "DistillMethod::is_progressive")]
    pub method: DistillMethod,
    /// The teacher's step count at the first round.
    pub from: usize,
    /// The student's step count after the last round.
    pub to: usize,
    /// The grids' spacing (the student's DDIM grid is `timesteps(N / 2, spacing)`).
    pub spacing: Spacing,
    /// What the student outputs: `v` or `x0`.
    pub prediction: Prediction,
    /// Optimisation steps per round.
    pub steps: usize,
    /// Rows per optimisation step.
    pub batch: usize,
    /// The optimiser of every round.
    pub optim: OptimConfig,
    /// Label dropout of a conditional teacher's rows (the null label, for both networks).
    pub label_dropout: f64,
    /// The seed of every draw (rows, steps, noise).
    pub seed: u64,
}

/// The largest `to * 2^k` not above `from` (at least `2 to`).
fn hint(from: usize, to: usize) -> usize {
    let mut n = 2 * to.max(1);
    while n.saturating_mul(2) <= from {
        n *= 2;
    }
    n
}

impl DistillConfig {
    /// The rounds' teacher step counts: `from, from / 2, ..., 2 to`; an error unless `from` is
    /// `to` times a power of two, `from > to >= 1`. Consistency distillation has one round, on
    /// the `from`-step grid, and needs `to` to divide `from`.
    pub fn rounds(&self) -> Result<Vec<usize>> {
        let (from, to) = (self.from, self.to);
        if to == 0 || from <= to {
            return Err(Error::invalid(format!(
                "--to {to} must be at least 1 and below the teacher's {from} steps (--from)"
            )));
        }
        if self.method == DistillMethod::Consistency {
            if from % to != 0 {
                return Err(Error::invalid(format!(
                    "--from {from} is not a multiple of --to {to}: the student samples on the teacher's grid"
                )));
            }
            return Ok(vec![from]);
        }
        let mut n = from;
        let mut rounds = Vec::new();
        while n > to {
            if n % 2 != 0 {
                break;
            }
            rounds.push(n);
            n /= 2;
        }
        if n != to {
            return Err(Error::invalid(format!(
                "--from {from} is not --to {to} times a power of two: each round halves the steps (e.g. --from {})",
                hint(from, to)
            )));
        }
        Ok(rounds)
    }

    fn check(&self) -> Result<()> {
        if !matches!(self.prediction, Prediction::V | Prediction::X0) {
            return Err(Error::invalid(format!(
                "--prediction {}: the student predicts v or x0",
                self.prediction.name()
            )));
        }
        if self.steps == 0 || self.batch == 0 {
            return Err(Error::invalid("distillation needs --steps >= 1 and --batch-size >= 1"));
        }
        if !(0.0..1.0).contains(&self.label_dropout) {
            return Err(Error::invalid(format!(
                "--label-dropout must be in [0, 1), got {}",
                self.label_dropout
            )));
        }
        self.optim.validate()?;
        self.rounds().map(|_| ())
    }
}

/// The two grids of one round: the teacher's N steps and the student's N / 2, each descending
/// and ending at 0, the student's every other point of the teacher's.
#[derive(Clone, Debug, PartialEq)]
pub struct Grid {
    /// `tau_N > ... > tau_1 > 0`.
    pub teacher: Vec<usize>,
    /// `teacher[0], teacher[2], ..., 0`.
    pub student: Vec<usize>,
}

impl Grid {
    /// The grids of a round from `n` teacher steps (even) under `spacing`: an error when the
    /// student's `timesteps(n / 2)` is not every other point of the teacher's `timesteps(n)`
    /// (`trailing` always nests; `leading` and `linspace` mostly do not), since the student
    /// must be sampled on the grid it was trained on.
    pub fn new(sched: &Schedule, n: usize, spacing: Spacing) -> Result<Self> {
        if n < 2 || n % 2 != 0 {
            return Err(Error::invalid(format!("a round halves an even step count, got {n}")));
        }
        let mut teacher = sched.timesteps(n, spacing)?;
        let mut student = sched.timesteps(n / 2, spacing)?;
        teacher.push(0);
        student.push(0);
        if (0..student.len()).any(|i| teacher[2 * i] != student[i]) {
            let name = crate::options::eval::flag_name(&spacing);
            return Err(Error::invalid(format!(
                "--spacing {name}: the {}-step grid {} is not every other point of the {n}-step grid {}; \
                 use --spacing trailing",
                n / 2,
                shown(&student[..student.len() - 1]),
                shown(&teacher[..teacher.len() - 1])
            )));
        }
        Ok(Self { teacher, student })
    }

    /// The student's moves: `(t, t', t'')` for move j, with `t'` the teacher's point between.
    pub fn moves(&self) -> Vec<(usize, usize, usize)> {
        (0..self.student.len() - 1)
            .map(|j| (self.student[j], self.teacher[2 * j + 1], self.student[j + 1]))
            .collect()
    }
}

/// A grid in an error message: every point up to 8, else the first 6, `...` and the last.
fn shown(g: &[usize]) -> String {
    let parts: Vec<String> = if g.len() <= 8 {
        g.iter().map(|t| t.to_string()).collect()
    } else {
        g[..6].iter().map(|t| t.to_string()).chain(["...".to_string(), g[g.len() - 1].to_string()]).collect()
    };
    format!("[{}]", parts.join(", "))
}

/// One deterministic DDIM move (eta 0) of a row of mode `(mu, sigma)` from `t` to `s` in
/// x-space, from `x_t` and the clean prediction `xhat_0`: the sampler's own coefficients.
pub fn ddim_move(
    sched: &Schedule,
    t: usize,
    s: usize,
    x_t: &[f64],
    xhat0: &[f64],
    mu: &[f64],
    out: &mut [f64],
) {
    let c = StepCoeffs::ddim(sched, t, s, 0.0);
    for i in 0..out.len() {
        out[i] = c.a_x0 * xhat0[i] + c.a_xt * x_t[i] + c.a_mu * mu[i];
    }
}

/// The student's clean-prediction target in y-space for a move `t -> t''`: the `ytilde_0`
/// whose single DDIM move from `y_t` lands on the teacher's `y_{t''}`,
/// `(y_{t''} - (s_{t''} / s_t) y_t) / (a_{t''} - (s_{t''} / s_t) a_t)`; `t'' = 0` gives
/// `y_{t''}` itself (the teacher's last `yhat_0`).
pub fn clean_target(sched: &Schedule, t: usize, t2: usize, y_t: &[f64], y_t2: &[f64], out: &mut [f64]) {
    if t2 == 0 {
        out.copy_from_slice(y_t2);
        return;
    }
    let (a_t, s_t) = (sched.abar(t).sqrt(), (1.0 - sched.abar(t)).sqrt());
    let (a_2, s_2) = (sched.abar(t2).sqrt(), (1.0 - sched.abar(t2)).sqrt());
    let r = s_2 / s_t;
    let den = a_2 - r * a_t;
    for i in 0..out.len() {
        out[i] = (y_t2[i] - r * y_t[i]) / den;
    }
}

/// The student's regression target for the clean target `ytilde_0` (y-space) of a row at
/// `y_t`, in its prediction type: `x0` outputs `sigma ytilde_0` (normalised x-space), `v` the
/// velocity whose conversion gives it, `(a_t y_t - ytilde_0) / s_t`.
pub fn student_target(
    prediction: Prediction,
    sched: &Schedule,
    t: usize,
    sigma: f64,
    y_t: &[f64],
    ytilde0: &[f64],
    out: &mut [f32],
) {
    let (a_t, s_t) = (sched.abar(t).sqrt(), (1.0 - sched.abar(t)).sqrt());
    for j in 0..out.len() {
        out[j] = match prediction {
            Prediction::V => ((a_t * y_t[j] - ytilde0[j]) / s_t) as f32,
            _ => (sigma * ytilde0[j]) as f32,
        };
    }
}

/// The truncated-SNR weight `max(snr_t, 1)` on the squared error of `yhat_0`, written for the
/// student's own squared error: `x0`'s is `sigma^2 |dy_0|^2`, `v`'s `(snr_t + 1) |dy_0|^2`.
pub fn distill_weight(prediction: Prediction, sched: &Schedule, t: usize, sigma: f64) -> f64 {
    let abar = sched.abar(t);
    let snr = abar / (1.0 - abar);
    match prediction {
        Prediction::V => snr.max(1.0) / (snr + 1.0),
        _ => snr.max(1.0) / (sigma * sigma),
    }
}

/// The dotted paths where two JSON values differ (`distill.seed`).
fn differences(path: &str, a: &serde_json::Value, b: &serde_json::Value, out: &mut Vec<String>) {
    match (a, b) {
        (serde_json::Value::Object(x), serde_json::Value::Object(y)) => {
            let keys: std::collections::BTreeSet<&String> = x.keys().chain(y.keys()).collect();
            for k in keys {
                let p = if path.is_empty() { k.clone() } else { format!("{path}.{k}") };
                match (x.get(k), y.get(k)) {
                    (Some(u), Some(v)) => differences(&p, u, v, out),
                    _ => out.push(p),
                }
            }
        }
        _ if a != b => out.push(if path.is_empty() { "its value".into() } else { path.to_string() }),
        _ => {}
    }
}

/// Check a checkpoint fits this round: its configuration, step, loss count, optimiser step and
/// the network's tensors.
fn check_checkpoint(
    c: &Checkpoint,
    net: &Denoiser<f32>,
    config: &serde_json::Value,
    steps: usize,
) -> Result<()> {
    let bad = |m: String| Err(Error::data(format!("--resume: {m}")));
    if &c.meta.config != config {
        let mut keys = Vec::new();
        differences("", &c.meta.config, config, &mut keys);
        return bad(format!(
            "the checkpoint was made for another distillation round or configuration (it differs in {})",
            keys.join(", ")
        ));
    }
    let step = c.meta.step;
    if step == 0 || step >= steps {
        return bad(format!("the checkpoint is at step {step}, outside 1..{steps} (--steps)"));
    }
    if c.meta.losses.len() != step || c.meta.lrs.len() != step || c.adam.step != step {
        return bad(format!("the checkpoint's losses, rates and optimiser disagree on its step {step}"));
    }
    let expected = net.arch().expected_tensors();
    for (group, names) in [
        ("param", c.params.iter().map(|(k, t)| (k.clone(), t.data.len())).collect::<Vec<_>>()),
        ("ema", c.ema.iter().map(|(k, t)| (k.clone(), t.data.len())).collect()),
        ("adam_m", c.adam.m.iter().map(|(k, v)| (k.clone(), v.len())).collect()),
        ("adam_v", c.adam.v.iter().map(|(k, v)| (k.clone(), v.len())).collect()),
    ] {
        if names.len() != expected.len()
            || names.iter().any(|(n, len)| {
                expected.iter().find(|(e, _)| e == n).is_none_or(|(_, s)| s.iter().product::<usize>() != *len)
            })
        {
            return bad(format!("the checkpoint's `{group}/` tensors are not the teacher network's"));
        }
    }
    Ok(())
}

/// One round: distil `teacher` on its N = `n`-step grid into a student of N / 2 steps,
/// initialised from the teacher's weights (or resumed from `resume`). `data` is normalised
/// with the teacher's normaliser; `config` is the JSON a checkpoint of this round must match.
/// Returns the student's EMA and raw weights and each step's loss and rate.
#[allow(clippy::too_many_arguments)]
pub fn distill_round(
    teacher: &Teacher<'_>,
    data: &Dataset,
    n: usize,
    cfg: &DistillConfig,
    config: &serde_json::Value,
    resume: Option<Checkpoint>,
    checkpoint: Option<Checkpointing>,
    progress: &mut dyn FnMut(usize, f64),
) -> Result<TrainOutcome> {
    cfg.check()?;
    let sched = teacher.schedule;
    let consistent = cfg.method == DistillMethod::Consistency;
    // (t, t', t''): the student's move and the teacher's point between; a consistency round's
    // teacher moves once, t -> t' = t''
    let moves: Vec<(usize, usize, usize)> = if consistent {
        consistency::pairs(sched, n, cfg.to, cfg.spacing)?.into_iter().map(|(t, s)| (t, s, s)).collect()
    } else {
        Grid::new(sched, n, cfg.spacing)?.moves()
    };
    let d = teacher.net.dim();
    let k = teacher.means.len();
    let conditional = teacher.net.arch().labels().is_some();
    // a mode without rows is not distilled, which a unimodal teacher's data may well have
    data.validate_shape(d, k)?;
    if data.is_empty() {
        return Err(Error::data("the distillation data has no rows"));
    }
    if teacher.net.arch().cond_dim().is_some() != data.cond.is_some() {
        return Err(Error::data(
            "the teacher's global condition (cond_dim) and the data's `cond` must come together",
        ));
    }
    if teacher.net.arch().ctx_dim().is_some() != data.ctx.is_some() {
        return Err(Error::data("the teacher's context (ctx_dim) and the data's `ctx` must come together"));
    }
    let b = cfg.batch;
    crate::limits::check_memory("--batch-size: one batch", crate::limits::bytes_of(&[b, 8 * d], 8))?;
    let mut student = Denoiser::<f32>::new(teacher.net.arch(), &teacher.net.to_weights())?;
    let (params, ema, adam, losses, lrs, start) = match resume {
        Some(c) => {
            check_checkpoint(&c, &student, config, cfg.steps)?;
            student.load_from(&c.params)?;
            let s = c.meta.step;
            (c.params, c.ema, c.adam, c.meta.losses, c.meta.lrs, s)
        }
        None => {
            let p = student.to_weights();
            let adam = AdamW::new(cfg.optim.clone(), &p);
            (p.clone(), p, adam, Vec::new(), Vec::new(), 0)
        }
    };
    let mut opt = OptimState { params, ema, adam, losses, lrs };
    let plan = StepPlan {
        what: "distillation",
        optim: &cfg.optim,
        steps: cfg.steps,
        checkpoint: checkpoint.as_ref(),
        config,
    };
    let mut shards = Shards::new(&student, SHARDS);
    let mut grads = Grads::new(&student);
    let row_sampler = RowSampler::new(&data.labels, false);
    let (m_tok, c_feat) = data.ctx.as_ref().map_or((0, 0), |c| (c.0, c.1));
    let cd = data.cond.as_ref().map_or(0, |c| c.0);
    let (mut xt, mut x1, mut target) = (vec![0f32; b * d], vec![0f32; b * d], vec![0f32; b * d]);
    let (mut xt64, mut hat, mut x1_64) = (vec![0f64; b * d], vec![0f64; b * d], vec![0f64; b * d]);
    let mut eps = vec![0f32; d];
    let (mut ts, mut t1s, mut t2s, mut modes, mut rows_of) =
        (vec![0usize; b], vec![0usize; b], vec![0usize; b], vec![0usize; b], vec![0usize; b]);
    let mut labels = vec![0u32; b];
    let mut weights = vec![0f64; b];
    let mut cond = vec![0f32; b * cd];
    let (mut ctx, mut mask) = (vec![0f32; b * m_tok * c_feat], vec![false; b * m_tok]);
    let round_key = cfg.seed ^ DISTILL_KEY ^ ((n as u64) << 32);
    let means32: Vec<Vec<f32>> =
        teacher.means.iter().map(|m| m.iter().map(|&v| v as f32).collect()).collect();
    let (mut y, mut y2, mut yt) = (vec![0f64; d], vec![0f64; d], vec![0f64; d]);
    // a consistency round's target network: the teacher's prior and schedule, the student's
    // prediction type, and each step the student's current weights
    let mut held = consistent.then(|| Teacher {
        net: student.clone(),
        prediction: cfg.prediction,
        sigma_data: teacher.sigma_data,
        schedule: teacher.schedule,
        means: teacher.means.clone(),
        sigmas: teacher.sigmas.clone(),
    });
    for s in start..cfg.steps {
        let mut g = PhiloxStream::new(round_key, s as u32);
        for r in 0..b {
            let i = row_sampler.draw(&mut g);
            let (t, t1, t2) = moves[g.index(moves.len())];
            let drop = g.uniform() < cfg.label_dropout;
            for e in eps.iter_mut() {
                *e = g.normal() as f32;
            }
            let l = data.labels[i] as usize;
            rows_of[r] = i;
            (ts[r], t1s[r], t2s[r], modes[r]) = (t, t1, t2, l);
            noise_to(
                sched,
                t,
                data.row(i),
                &means32[l],
                teacher.sigmas[l] as f32,
                &eps,
                &mut xt[r * d..(r + 1) * d],
            );
            labels[r] = if drop { k as u32 } else { l as u32 };
            if let Some((_, cv)) = &data.cond {
                cond[r * cd..(r + 1) * cd].copy_from_slice(&cv[i * cd..(i + 1) * cd]);
            }
            if let (Some((m, c, cv)), Some(mv)) = (&data.ctx, &data.ctx_mask) {
                ctx[r * m * c..(r + 1) * m * c].copy_from_slice(&cv[i * m * c..(i + 1) * m * c]);
                mask[r * m..(r + 1) * m].copy_from_slice(&mv[i * m..(i + 1) * m]);
            }
        }
        let rows = BatchRows { data, rows_of: &rows_of, labels: conditional.then_some(&labels[..]) };
        // the teacher's two DDIM moves t -> t' -> t''
        teacher.x0(&xt, &ts, &modes, &rows, &mut hat)?;
        for r in 0..b {
            let o = r * d..(r + 1) * d;
            for (a, &v) in xt64[o.clone()].iter_mut().zip(&xt[o.clone()]) {
                *a = v as f64;
            }
            ddim_move(
                sched,
                ts[r],
                t1s[r],
                &xt64[o.clone()],
                &hat[o.clone()],
                &teacher.means[modes[r]],
                &mut x1_64[o.clone()],
            );
            for (a, &v) in x1[o.clone()].iter_mut().zip(&x1_64[o.clone()]) {
                *a = v as f32;
            }
        }
        // the network sees the f32 state, as a sampler's chain would hold it
        if consistent {
            // the target: the student's clean prediction at t' (its weights held), or at t' = 0
            // the teacher's move itself
            let held = held.as_mut().expect("a consistency round holds its student");
            held.net = student.clone();
            let at: Vec<usize> = t1s.iter().map(|&t1| t1.max(1)).collect();
            held.x0(&x1, &at, &modes, &rows, &mut hat)?;
            for r in 0..b {
                let o = r * d..(r + 1) * d;
                let (t, l) = (ts[r], modes[r]);
                let (mu, sigma) = (&teacher.means[l], teacher.sigmas[l]);
                let f_t = sched.shift_fraction(t);
                for j in 0..d {
                    let clean = if t1s[r] == 0 { x1_64[r * d + j] } else { hat[r * d + j] };
                    y[j] = (xt64[r * d + j] - f_t * mu[j]) / sigma;
                    yt[j] = clean / sigma;
                }
                student_target(cfg.prediction, sched, t, sigma, &y, &yt, &mut target[o]);
                weights[r] = consistency::weight(cfg.prediction, sched, t, sigma);
            }
        } else {
            teacher.x0(&x1, &t1s, &modes, &rows, &mut hat)?;
        }
        for r in (0..b).filter(|_| !consistent) {
            let o = r * d..(r + 1) * d;
            let (t, t1, t2, l) = (ts[r], t1s[r], t2s[r], modes[r]);
            let (mu, sigma) = (&teacher.means[l], teacher.sigmas[l]);
            let x1r: Vec<f64> = x1[o.clone()].iter().map(|&v| v as f64).collect();
            let mut x2 = vec![0f64; d];
            ddim_move(sched, t1, t2, &x1r, &hat[o.clone()], mu, &mut x2);
            let (f_t, f_2) = (sched.shift_fraction(t), sched.shift_fraction(t2));
            for j in 0..d {
                y[j] = (xt64[r * d + j] - f_t * mu[j]) / sigma;
                y2[j] = (x2[j] - f_2 * mu[j]) / sigma;
            }
            clean_target(sched, t, t2, &y, &y2, &mut yt);
            student_target(cfg.prediction, sched, t, sigma, &y, &yt, &mut target[r * d..(r + 1) * d]);
            weights[r] = distill_weight(cfg.prediction, sched, t, sigma);
        }
        let extra = TrainExtra {
            cond: data.cond.as_ref().map(|_| &cond[..]),
            labels: conditional.then_some(&labels[..]),
            scenes: data.ctx.as_ref().map(|(m, _, _)| crate::nn::RowScenes {
                ctx: &ctx,
                mask: &mask,
                tokens: *m,
            }),
        };
        grads.zero();
        let loss = loss_grad_sharded_with(
            &student,
            &xt,
            &target,
            b,
            &ts,
            &extra,
            Some(&weights),
            None,
            &mut shards,
            &mut grads,
        );
        opt.step(&plan, s, loss, &grads, &mut student, progress)?;
    }
    Ok(opt.outcome())
}

/// The student model of a round: the teacher's file with the student's weights, prediction
/// type, `distilled_steps` and recorded sampler (ddim, eta 0, on the grid it was trained on; a
/// consistency student: the consistency sampler).
pub fn student_model(
    teacher: &ModelFile,
    weights: crate::tensor::Weights,
    steps: usize,
    cfg: &DistillConfig,
    training: serde_json::Value,
) -> ModelFile {
    let mut m = teacher.clone();
    m.weights = weights;
    m.meta.prediction = cfg.prediction;
    m.meta.sigma_data = None;
    m.meta.distilled_steps = Some(steps);
    m.meta.sampling = Some(match cfg.method {
        DistillMethod::Progressive => SamplingMeta {
            sampler: Some(SamplerKind::Ddim),
            steps: Some(steps),
            spacing: Some(cfg.spacing),
            eta_ddim: Some(0.0),
        },
        DistillMethod::Consistency => SamplingMeta {
            sampler: Some(SamplerKind::Consistency),
            steps: Some(steps),
            spacing: Some(cfg.spacing),
            eta_ddim: None,
        },
    });
    m.meta.training = Some(training);
    m
}

#[cfg(test)]
mod tests;
