//! The training loop (docs/method.md, "Training"): sample a batch, noise it with the modal-coupled forward
//! process, regress the network's output onto its target (`x_0`, the noise or the velocity, docs/method.md,
//! "Prediction types"), AdamW, EMA. Every step is a pure function of
//! (seed, step, state), so runs are reproducible and a resumed run ends bit-identical.

use serde::{Deserialize, Serialize};

use super::checkpoint::Checkpoint;
use super::loss::{loss_grad_sharded_with, RowLoss, Shards};
use super::optim::{learning_rate, AdamW, OptimConfig};
use super::step::{OptimState, StepPlan};
use crate::data::{Dataset, RowContext};
use crate::error::{Error, Result};
use crate::model::Normalizer;
use crate::nn::{Denoiser, Grads, TrainExtra};
use crate::prior::Prior;
use crate::process::{noise_to, Prediction, ToX0};
use crate::rng::PhiloxStream;
use crate::schedule::Schedule;
use crate::task::Task;

pub use super::step::{Checkpointing, TrainOutcome};

/// The training objective (docs/method.md, "Training").
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Objective {
    /// Data of mode L noised towards prior component L; the network never sees L.
    Coupled,
    /// Plain DDPM (mu = 0, sigma = 1): the unimodal baseline.
    Unimodal,
    /// Plain DDPM with the label as input, dropped to the null label with probability p (CFG's model).
    Conditional,
}

/// Everything that determines a training run besides data, prior and architecture.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TrainConfig {
    /// Coupled, unimodal or conditional.
    pub objective: Objective,
    /// Optimisation steps.
    pub steps: usize,
    /// Rows per step.
    pub batch: usize,
    /// Learning rate, warm-up and AdamW settings.
    pub optim: OptimConfig,
    /// Label dropout of the conditional objective.
    pub label_dropout: f64,
    /// Seed of the run's random draws.
    pub seed: u64,
    /// What the network learns to output (docs/method.md, "Prediction types"); left out of the stored
    /// configuration when `x0`, so checkpoints written before it existed still resume.
    #[serde(default, skip_serializing_if = "Prediction::is_x0")]
    pub prediction: Prediction,
    /// The y-space spread of an `edm` network ([`Prediction::Edm`]; `dmc train --sigma-data`,
    /// by default measured on the data): present exactly when `prediction` is `edm`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sigma_data: Option<f64>,
    /// Weight W of the task's state loss ([`Task::state_loss`], `dmc train --state-loss`)
    /// added to the denoising loss of every row: W times the loss of the network's `xhat_0`
    /// (its output, or for `eps` / `v` what the output converts to) against the row's clean
    /// sample, both in data units. 0 (the default, left out of the
    /// stored configuration) trains on the denoising loss alone.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub state_loss: f64,
    /// Min-SNR-gamma loss weighting (Hang et al. 2023, `dmc train --min-snr-gamma`): each row's
    /// loss times [`Prediction::min_snr_weight`] of its step. 0 (the default, left out of the
    /// stored configuration) weighs every step alike: the loss of docs/method.md, "Training".
    #[serde(default, skip_serializing_if = "is_zero")]
    pub min_snr_gamma: f64,
    /// Weigh each row's loss as the squared error of its clean prediction `xhat_0` (`dmc train
    /// --x0-weighting`, [`Prediction::x0_weight`]): a `v` network then trains on `x0`'s loss
    /// with `v`'s output. false (the default, left out of the stored configuration) weighs each
    /// type's own error.
    #[serde(default, skip_serializing_if = "is_false")]
    pub x0_weighting: bool,
    /// Draw each batch row's mode uniformly among the data's modes, then a row of that mode
    /// (`dmc train --balance-modes`), instead of a row uniformly: a rare mode is then trained
    /// as often as a frequent one (the coupled network's estimate where prior components
    /// overlap then weighs the modes alike instead of by frequency). For the conditional
    /// objective only the rows that keep their label are drawn so; the rows whose label is
    /// dropped are drawn uniformly, so the null label's branch keeps the data's mixture
    /// ([`RowSampler::draw_training_row`]). Refused for the unimodal objective (its samples
    /// would follow uniform mode frequencies instead of the data's). false (the default, left
    /// out of the stored configuration) draws rows uniformly.
    #[serde(default, skip_serializing_if = "is_false")]
    pub balance_modes: bool,
    /// Input perturbation GAMMA (Ning et al. 2023, `dmc train --input-perturbation`): each row's
    /// network input is noised with `eps + GAMMA xi` (xi a second standard normal draw) while
    /// its target keeps `eps`, so the network learns to denoise states a little noisier than
    /// its step's, as the states of a sampled chain are (exposure bias). For `x0` the target is
    /// the clean sample either way. 0 (the default, left out of the stored configuration)
    /// trains on the process's own states, and draws no xi.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub input_perturbation: f64,
}

fn is_false(v: &bool) -> bool {
    !*v
}

fn is_zero(v: &f64) -> bool {
    *v == 0.0
}

/// How the trainer draws a batch row: uniformly over the rows, or (`balance_modes`) a mode
/// uniformly over the modes present, then a row of that mode uniformly.
pub struct RowSampler {
    rows: usize,
    /// The rows of each mode present, when balanced.
    by_mode: Vec<Vec<usize>>,
}

impl RowSampler {
    /// A sampler over data with these labels.
    pub fn new(labels: &[u32], balance_modes: bool) -> Self {
        let mut by_mode: Vec<Vec<usize>> = Vec::new();
        if balance_modes {
            for (i, &l) in labels.iter().enumerate() {
                let l = l as usize;
                if by_mode.len() <= l {
                    by_mode.resize(l + 1, Vec::new());
                }
                by_mode[l].push(i);
            }
            by_mode.retain(|r| !r.is_empty());
        }
        Self { rows: labels.len(), by_mode }
    }

    /// The next row index (one uniform draw of `g`, two when balanced).
    pub fn draw(&self, g: &mut PhiloxStream) -> usize {
        if self.by_mode.is_empty() {
            g.index(self.rows)
        } else {
            let rows = &self.by_mode[g.index(self.by_mode.len())];
            rows[g.index(rows.len())]
        }
    }

    /// What the trainer draws for one batch row of a run of `cfg` from `g`: the row, its
    /// diffusion step in `1..=t_max` and whether its label is dropped (the conditional
    /// objective's null label, probability `cfg.label_dropout`). Without `balance_modes`, and
    /// for the coupled objective, that is the row ([`RowSampler::draw`]), the step, then one
    /// uniform for the drop, as it always was. A balanced conditional run decides the drop
    /// first: a dropped row is then drawn uniformly over all rows (the unconditional branch
    /// learns the data's mixture), a kept row by mode (every label trains alike).
    pub fn draw_training_row(
        &self,
        g: &mut PhiloxStream,
        t_max: usize,
        cfg: &TrainConfig,
    ) -> (usize, usize, bool) {
        if cfg.objective == Objective::Conditional && !self.by_mode.is_empty() {
            let drop = g.uniform() < cfg.label_dropout;
            let i = if drop { g.index(self.rows) } else { self.draw(g) };
            (i, 1 + g.index(t_max), drop)
        } else {
            let i = self.draw(g);
            let t = 1 + g.index(t_max);
            (i, t, g.uniform() < cfg.label_dropout)
        }
    }
}

/// What a run with a state loss needs besides its configuration: the task whose
/// [`Task::state_loss`] it is, and the normaliser that maps the network's output (normalised)
/// back to data units.
#[derive(Clone, Copy)]
pub struct StateLoss<'a> {
    /// The task whose state loss it is.
    pub task: &'a dyn Task,
    /// The normaliser of the network's output.
    pub normalizer: &'a Normalizer,
}

/// How an `eps` / `v` output of one row becomes `xhat_0` (normalised x-space): the step's
/// affine map and the row's `x_t` and prior component `(mu, sigma)`.
pub struct Conversion<'a> {
    /// The step's affine map.
    pub to_x0: ToX0,
    /// The row's `x_t`.
    pub x_t: Vec<f64>,
    /// The row's prior mean `mu`.
    pub mu: &'a [f64],
    /// The row's prior scale `sigma`.
    pub sigma: f64,
}

impl StateLoss<'_> {
    /// One row's weighted state loss `w * task.state_loss(xhat_0, x_ref)` for the network
    /// output `out` (normalised): `xhat_0` is `out` itself for `x0` (`conv = None`), else what
    /// `conv` maps it to. `x_ref` is the row's clean sample (normalised). Writes the gradient
    /// with respect to `out` into `g`: the task's gradient (data units) times the normaliser's
    /// scale and, through a conversion, its slope `c_f sigma`. A task without a state loss
    /// gives 0.
    pub fn row_loss(
        &self,
        w: f64,
        conv: Option<&Conversion<'_>>,
        out: &[f64],
        x_ref: &[f64],
        ctx: RowContext<'_>,
        g: &mut [f64],
    ) -> f64 {
        let mut x = out.to_vec();
        let slope = conv.map_or(1.0, |c| {
            c.to_x0.apply(&c.x_t, c.mu, c.sigma, &mut x);
            c.to_x0.c_f * c.sigma
        });
        self.normalizer.denormalize_row_f64(&mut x);
        let mut x_ref = x_ref.to_vec();
        self.normalizer.denormalize_row_f64(&mut x_ref);
        let v = self.task.state_loss(&x, &x_ref, ctx, g).unwrap_or(0.0);
        // d(data units)/d(normalised) = the normaliser's scale; d(xhat_0)/d(out) = slope
        for (gj, &c) in g.iter_mut().zip(&self.normalizer.scale) {
            *gj *= w * c as f64 * slope;
        }
        w * v
    }
}

/// Gradient shards per step: fixed, so results never depend on the thread count.
const SHARDS: usize = 8;
/// Mixed into the seed so training draws never coincide with weight-init or prior draws.
const TRAIN_KEY: u64 = 0x7472_6169_6e00_0000;
/// The key of input perturbation's draws (a stream of their own, so that a perturbed run draws
/// the same rows, steps and noise as the run without it).
const PERTURB_KEY: u64 = 0x7065_7274_7572_6200;

/// The state loss a run uses: `None` at weight 0; an error for a negative or non-finite
/// weight, a weight without a task, or a task without a state loss.
fn check_state_loss<'a>(
    cfg: &TrainConfig,
    state: Option<StateLoss<'a>>,
    d: usize,
    data: &Dataset,
) -> Result<Option<StateLoss<'a>>> {
    let w = cfg.state_loss;
    if !(w.is_finite() && w >= 0.0) {
        return Err(Error::invalid(format!("--state-loss must be a finite weight >= 0, got {w}")));
    }
    if w == 0.0 {
        return Ok(None);
    }
    let Some(s) = state else {
        return Err(Error::invalid("--state-loss needs a built-in task (--task) whose samples have a state"));
    };
    if s.normalizer.dim() != d {
        return Err(Error::invalid(format!("the normaliser has D = {}, the model {d}", s.normalizer.dim())));
    }
    let (zero, mut g) = (vec![0.0f64; d], vec![0.0f64; d]);
    if data.is_empty() || s.task.state_loss(&zero, &zero, data.row_context(0), &mut g).is_none() {
        return Err(Error::invalid(format!("--state-loss: task {} has no state loss", s.task.name())));
    }
    Ok(Some(s))
}

/// Check a checkpoint fits this run (docs/reliability.md, "Training values and checkpoints"): its step within
/// `1..=steps`, one loss per step done, the Adam step equal to it, and exactly the network's tensors with
/// their shapes in each of the four groups (weights, EMA, both Adam moments).
fn check_checkpoint(c: &Checkpoint, net: &Denoiser<f32>, cfg: &TrainConfig) -> Result<()> {
    let bad = |m: String| Err(Error::data(format!("--resume: {m}")));
    let step = c.meta.step;
    if step == 0 || step > cfg.steps {
        return bad(format!("the checkpoint is at step {step}, outside 1..={} (--steps)", cfg.steps));
    }
    if c.meta.losses.len() != step {
        return bad(format!("the checkpoint has {} losses for {step} steps", c.meta.losses.len()));
    }
    if let Some(i) = c.meta.losses.iter().position(|l| !l.is_finite()) {
        return bad(format!("the checkpoint's loss at step {} is not finite", i + 1));
    }
    if c.adam.step != step {
        return bad(format!("the checkpoint's optimiser is at step {}, its weights at {step}", c.adam.step));
    }
    let expected = net.arch().expected_tensors();
    let groups: [(&str, Vec<(&String, usize)>); 4] = [
        ("param", c.params.iter().map(|(k, t)| (k, t.data.len())).collect()),
        ("ema", c.ema.iter().map(|(k, t)| (k, t.data.len())).collect()),
        ("adam_m", c.adam.m.iter().map(|(k, v)| (k, v.len())).collect()),
        ("adam_v", c.adam.v.iter().map(|(k, v)| (k, v.len())).collect()),
    ];
    for (group, have) in groups {
        if have.len() != expected.len() {
            return bad(format!("{} `{group}/` tensors, the model has {}", have.len(), expected.len()));
        }
        for (name, len) in have {
            match expected.iter().find(|(n, _)| n == name) {
                None => return bad(format!("unexpected tensor `{group}/{name}`")),
                Some((_, shape)) if shape.iter().product::<usize>() != len => {
                    return bad(format!("tensor `{group}/{name}` has {len} values, expected shape {shape:?}"))
                }
                _ => {}
            }
        }
    }
    for (name, shape) in &expected {
        for (group, w) in [("param", &c.params), ("ema", &c.ema)] {
            if w.get(name).is_some_and(|t| &t.shape != shape) {
                return bad(format!(
                    "tensor `{group}/{name}` has shape {:?}, expected {shape:?}",
                    w[name].shape
                ));
            }
        }
    }
    Ok(())
}

/// The first field (dotted path) where a checkpoint's configuration differs from this run's,
/// with both values; `steps` may differ (a larger `--steps` extends the run).
fn config_difference(ckpt: &serde_json::Value, run: &serde_json::Value) -> Option<String> {
    fn walk(path: &str, a: &serde_json::Value, b: &serde_json::Value) -> Option<String> {
        use serde_json::Value::Object;
        if let (Object(x), Object(y)) = (a, b) {
            let keys: std::collections::BTreeSet<&String> = x.keys().chain(y.keys()).collect();
            return keys.into_iter().find_map(|k| {
                let p = if path.is_empty() { k.clone() } else { format!("{path}.{k}") };
                match (x.get(k), y.get(k)) {
                    _ if p == "steps" => None,
                    (Some(u), Some(v)) => walk(&p, u, v),
                    (u, v) => {
                        let show =
                            |w: Option<&serde_json::Value>| w.map_or("absent".into(), |w| w.to_string());
                        Some(format!("`{p}` is {} in the checkpoint, {} in this run", show(u), show(v)))
                    }
                }
            });
        }
        (a != b).then(|| format!("`{path}` is {a} in the checkpoint, {b} in this run"))
    }
    walk("", ckpt, run)
}

/// Train `net` in place on normalised `data` (x already normalised, labels < k) with `prior`
/// (normalised space), optionally resuming from a checkpoint. `progress(step, loss)` is called
/// after each step.
#[allow(clippy::too_many_arguments)]
pub fn train(
    net: &mut Denoiser<f32>,
    schedule: &Schedule,
    prior: &Prior,
    data: &Dataset,
    cfg: &TrainConfig,
    resume: Option<Checkpoint>,
    checkpoint: Option<Checkpointing>,
    progress: &mut dyn FnMut(usize, f64),
) -> Result<TrainOutcome> {
    train_with(net, schedule, prior, data, cfg, None, resume, checkpoint, progress)
}

/// [`train`] with the task's state loss (`cfg.state_loss > 0` needs `state`).
#[allow(clippy::too_many_arguments)]
pub fn train_with(
    net: &mut Denoiser<f32>,
    schedule: &Schedule,
    prior: &Prior,
    data: &Dataset,
    cfg: &TrainConfig,
    state: Option<StateLoss<'_>>,
    resume: Option<Checkpoint>,
    checkpoint: Option<Checkpointing>,
    progress: &mut dyn FnMut(usize, f64),
) -> Result<TrainOutcome> {
    let d = net.dim();
    let state = check_state_loss(cfg, state, d, data)?;
    let k = prior.modes();
    if cfg.steps == 0 || cfg.batch == 0 {
        return Err(Error::invalid("training needs --steps >= 1 and --batch-size >= 1"));
    }
    cfg.optim.validate()?;
    let (m_c, m) = data.ctx.as_ref().map_or((0, 0), |c| (c.0 * c.1, c.0));
    let cd = data.cond.as_ref().map_or(0, |c| c.0);
    let row = (3 * d).saturating_add(cd).saturating_add(m_c).saturating_add(m);
    crate::limits::check_memory("--batch-size: one batch", crate::limits::bytes_of(&[cfg.batch, row], 4))?;
    crate::limits::check_memory(
        "--steps: the loss and learning-rate lists",
        crate::limits::bytes_of(&[cfg.steps, 2], 8),
    )?;
    for (flag, v) in
        [("--min-snr-gamma", cfg.min_snr_gamma), ("--input-perturbation", cfg.input_perturbation)]
    {
        if !(v >= 0.0 && v.is_finite()) {
            return Err(Error::invalid(format!("{flag} must be finite and >= 0 (0 turns it off), got {v}")));
        }
    }
    if cfg.x0_weighting && cfg.min_snr_gamma > 0.0 {
        return Err(Error::invalid("--x0-weighting and --min-snr-gamma are two loss weightings; choose one"));
    }
    if let Some(msg) = cfg.prediction.sigma_data_problem(cfg.sigma_data, "--sigma-data") {
        return Err(Error::invalid(msg));
    }
    let sd = cfg.sigma_data.unwrap_or(1.0);
    if cfg.x0_weighting && cfg.prediction == Prediction::Eps {
        let top = Prediction::Eps.x0_weight(schedule, schedule.train_steps(), 1.0, sd);
        return Err(Error::invalid(format!(
            "--x0-weighting with --prediction eps weighs a row by sigma^2 / snr_t, {top:.3e} sigma^2 at t = T; use it with v"
        )));
    }
    if cfg.balance_modes && cfg.objective == Objective::Unimodal {
        return Err(Error::invalid(
            "--balance-modes applies to --objective coupled or conditional: a unimodal model would learn \
             uniform mode frequencies instead of the data's",
        ));
    }
    if !(0.0..1.0).contains(&cfg.label_dropout) {
        return Err(Error::invalid(format!("--label-dropout must be in [0, 1), got {}", cfg.label_dropout)));
    }
    match cfg.objective {
        Objective::Unimodal => data.validate_shape(d, k)?,
        _ => data.validate_for(d, k)?,
    }
    match (cfg.objective, net.arch().labels()) {
        (Objective::Conditional, None) => {
            return Err(Error::invalid("the conditional objective needs a model with --labels K"))
        }
        (Objective::Conditional, Some(kk)) if kk != k => {
            return Err(Error::invalid(format!("the model has {kk} labels, the data {k} modes")))
        }
        (Objective::Coupled | Objective::Unimodal, Some(_)) => {
            return Err(Error::invalid("only the conditional objective trains a model with labels"))
        }
        _ => {}
    }
    if net.arch().cond_dim().is_some() != data.cond.is_some() {
        return Err(Error::data(
            "the model's global condition (cond_dim) and the data's `cond` must come together",
        ));
    }
    if net.arch().ctx_dim().is_some() != data.ctx.is_some() {
        return Err(Error::data("the model's context (ctx_dim) and the data's `ctx` must come together"));
    }
    let config_json = serde_json::to_value(cfg).map_err(|e| Error::invalid(e.to_string()))?;
    let (params, ema, adam, losses, lrs, start) = match resume {
        Some(c) => {
            if let Some(field) = config_difference(&c.meta.config, &config_json) {
                return Err(Error::invalid(format!(
                    "--resume: the checkpoint was made with a different training configuration: {field}"
                )));
            }
            check_checkpoint(&c, net, cfg)?;
            net.load_from(&c.params)?;
            let s = c.meta.step;
            // the rates the checkpointed steps ran with (a checkpoint without them: its own length's)
            let lrs = if c.meta.lrs.len() == s {
                c.meta.lrs
            } else {
                let total = c.meta.config["steps"].as_u64().map_or(cfg.steps, |t| t as usize);
                (0..s).map(|i| learning_rate(&cfg.optim, i, total)).collect()
            };
            (c.params, c.ema, c.adam, c.meta.losses, lrs, s)
        }
        None => {
            let p = net.to_weights();
            let adam = AdamW::new(cfg.optim.clone(), &p);
            (p.clone(), p, adam, Vec::new(), Vec::new(), 0)
        }
    };
    let mut opt = OptimState { params, ema, adam, losses, lrs };
    let plan = StepPlan {
        what: "training",
        optim: &cfg.optim,
        steps: cfg.steps,
        checkpoint: checkpoint.as_ref(),
        config: &config_json,
    };
    let b = cfg.batch;
    let t_max = schedule.train_steps();
    let (cd, ctx_shape) = (data.cond.as_ref().map_or(0, |c| c.0), data.ctx.as_ref().map(|c| (c.0, c.1)));
    let mut shards = Shards::new(net, SHARDS);
    let mut grads = Grads::new(net);
    let (mut x0, mut xt, mut eps) = (vec![0f32; b * d], vec![0f32; b * d], vec![0f32; d]);
    let mut eps_in = vec![0f32; if cfg.input_perturbation > 0.0 { d } else { 0 }];
    let mut target = vec![0f32; if cfg.prediction.is_x0() { 0 } else { b * d }];
    let mut ts = vec![0usize; b];
    let weighted = cfg.min_snr_gamma > 0.0 || (cfg.x0_weighting && !cfg.prediction.is_x0());
    let mut weights = vec![0f64; if weighted { b } else { 0 }];
    let mut rows_of = vec![0usize; b];
    let mut labels = vec![0u32; b];
    let mut cond = vec![0f32; b * cd];
    let (mut ctx, mut mask) = match ctx_shape {
        Some((m, c)) => (vec![0f32; b * m * c], vec![false; b * m]),
        None => (Vec::new(), Vec::new()),
    };
    let (zero_mu, zero_mu64) = (vec![0f32; d], vec![0f64; d]);
    let means: Vec<Vec<f32>> = prior.means.iter().map(|m| m.iter().map(|&v| v as f32).collect()).collect();
    let row_sampler = RowSampler::new(&data.labels, cfg.balance_modes);
    for s in start..cfg.steps {
        let mut g = PhiloxStream::new(cfg.seed ^ TRAIN_KEY, s as u32);
        let mut g_in = PhiloxStream::new(cfg.seed ^ PERTURB_KEY, s as u32);
        for r in 0..b {
            let (i, t, drop) = row_sampler.draw_training_row(&mut g, t_max, cfg);
            let l = data.labels[i] as usize;
            for e in eps.iter_mut() {
                *e = g.normal() as f32;
            }
            let row = data.row(i);
            rows_of[r] = i;
            x0[r * d..(r + 1) * d].copy_from_slice(row);
            let (mu, sigma) = match cfg.objective {
                Objective::Coupled => (&means[l][..], prior.sigmas[l] as f32),
                _ => (&zero_mu[..], 1.0f32),
            };
            // under input perturbation the input's noise is eps + gamma xi; the target keeps eps
            let noise = if cfg.input_perturbation > 0.0 {
                let gamma = cfg.input_perturbation as f32;
                for (p, &e) in eps_in.iter_mut().zip(&eps) {
                    *p = e + gamma * g_in.normal() as f32;
                }
                &eps_in
            } else {
                &eps
            };
            noise_to(schedule, t, row, mu, sigma, noise, &mut xt[r * d..(r + 1) * d]);
            if !cfg.prediction.is_x0() {
                cfg.prediction.target(schedule, t, row, &eps, sigma, sd, &mut target[r * d..(r + 1) * d]);
            }
            ts[r] = t;
            if let Some(w) = weights.get_mut(r) {
                *w = if cfg.x0_weighting {
                    cfg.prediction.x0_weight(schedule, t, sigma as f64, sd)
                } else {
                    cfg.prediction.min_snr_weight(schedule, t, cfg.min_snr_gamma, sd)
                };
            }
            labels[r] = if drop { k as u32 } else { l as u32 };
            if let Some((_, cv)) = &data.cond {
                cond[r * cd..(r + 1) * cd].copy_from_slice(&cv[i * cd..(i + 1) * cd]);
            }
            if let (Some((m, c, cv)), Some(mv)) = (&data.ctx, &data.ctx_mask) {
                ctx[r * m * c..(r + 1) * m * c].copy_from_slice(&cv[i * m * c..(i + 1) * m * c]);
                mask[r * m..(r + 1) * m].copy_from_slice(&mv[i * m..(i + 1) * m]);
            }
        }
        let extra = TrainExtra {
            cond: data.cond.as_ref().map(|_| &cond[..]),
            labels: (cfg.objective == Objective::Conditional).then_some(&labels[..]),
            scenes: ctx_shape.map(|(m, _)| crate::nn::RowScenes { ctx: &ctx, mask: &mask, tokens: m }),
        };
        grads.zero();
        let tgt = if cfg.prediction.is_x0() { &x0 } else { &target };
        let row_loss = state.map(|st| {
            let (rows_of, ts, xt, zero_mu64) = (&rows_of, &ts, &xt, &zero_mu64);
            move |r: usize, out: &[f64], g: &mut [f64]| -> f64 {
                let i = rows_of[r];
                let x_ref: Vec<f64> = data.row(i).iter().map(|&v| v as f64).collect();
                let conv = cfg.prediction.to_x0(schedule, ts[r], sd).map(|c| {
                    let l = data.labels[i] as usize;
                    let (mu, sigma) = match cfg.objective {
                        Objective::Coupled => (&prior.means[l][..], prior.sigmas[l]),
                        _ => (&zero_mu64[..], 1.0),
                    };
                    let x_t = xt[r * d..(r + 1) * d].iter().map(|&v| v as f64).collect();
                    Conversion { to_x0: c, x_t, mu, sigma }
                });
                st.row_loss(cfg.state_loss, conv.as_ref(), out, &x_ref, data.row_context(i), g)
            }
        });
        let row_loss = row_loss.as_ref().map(|f| f as &RowLoss);
        let loss = loss_grad_sharded_with(
            net,
            &xt,
            tgt,
            b,
            &ts,
            &extra,
            (!weights.is_empty()).then_some(&weights[..]),
            row_loss,
            &mut shards,
            &mut grads,
        );
        opt.step(&plan, s, loss, &grads, net, progress)?;
    }
    Ok(opt.outcome())
}
