//! `dmc train`'s options as library types: [`TrainFlags`] holds every flag of `dmc train` but
//! `--json`, and [`TrainFlags::train`] runs the training they describe and writes the model, so
//! the command line and the Python package's `dmc.train` train through the same code, from a
//! built-in task's data, a data file or a data set held in memory
//! ([`Dataset::from_arrays`]).

use std::io::IsTerminal;
use std::path::PathBuf;

use clap::{Args, Parser, ValueEnum};
use serde_json::json;

use super::arch::{assemble, ArchFlags, ArchKind, DtypeArg};
use crate::data::Dataset;
use crate::model::{ModelFile, Normalizer, SamplingMeta, ScheduleMeta};
use crate::nn::{init_weights, ArchConfig, Denoiser};
use crate::prior::{Embedding, Prior, PriorSpec, SigmaChoice, SigmaRule};
use crate::process::Prediction;
use crate::schedule::{Schedule, ScheduleKind, ShiftKind};
use crate::task::task_with;
use crate::train::checkpoint::Checkpoint;
use crate::train::optim::OptimConfig;
use crate::train::recipe::recipe;
use crate::train::{train_with, Checkpointing, Objective, StateLoss, TrainConfig};
use crate::{Error, Result};

/// Where the prior's components come from (`--prior`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum PriorKind {
    /// Simplex or sphere means of radius --delta (docs/method.md, "The prior").
    Geometric,
    /// Per-mode means and scales of the normalised training data ("EM").
    Empirical,
}

/// The data normaliser fitted on the training data (`--normalizer`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum NormKind {
    /// Per-dimension mean 0, std 1.
    Standard,
    /// Per-dimension to [-1, 1].
    Minmax,
    /// No normalisation.
    Identity,
}

/// Every flag of `dmc train` but `--json`: `dmc train`'s and `dmc.train`'s.
#[derive(Args, Debug, Clone)]
pub struct TrainFlags {
    /// A built-in task to generate training data from (its recipe gives every default).
    #[arg(long, conflicts_with = "data")]
    pub task: Option<String>,
    /// User data: safetensors (`x [N,D]`, `labels [N]`, optional `ctx`, `ctx_mask`, `cond`) or a
    /// directory of .npy (docs/formats.md); --dim defaults to the data's D.
    #[arg(long)]
    pub data: Option<PathBuf>,
    /// maze: plan horizon H (D = 6 H; the recipe's mlp takes D from it) [default: 128].
    #[arg(long, requires = "task")]
    pub horizon: Option<usize>,
    /// Training data size generated from --task [default: the recipe's].
    #[arg(short = 'n', long)]
    pub n: Option<usize>,
    /// Seed of the generated training data.
    #[arg(long, default_value_t = 0)]
    pub data_seed: u64,
    /// Training objective (docs/method.md, "Training").
    #[arg(long, value_enum, default_value_t = Objective::Coupled)]
    pub objective: Objective,
    /// What the network learns to output: the clean sample (x0), the noise (eps), the
    /// velocity (v), or edm (Karras et al. 2022's skip and output scaling for data of spread
    /// --sigma-data); stored in the model, samplers convert it to x0 [default: the recipe's, else x0].
    #[arg(long, value_enum)]
    pub prediction: Option<Prediction>,
    /// The y-space spread an edm network is preconditioned for (needs --prediction edm)
    /// [default: measured, the root mean square of x_0 / sigma_L over the normalised training data].
    #[arg(long, value_name = "S")]
    pub sigma_data: Option<f64>,
    /// Weight W of the task's state loss added to the denoising loss (needs --task): drive,
    /// W times the mean squared distance (m^2) between the path rolled out from the network's
    /// xhat_0 (for eps / v, what its output converts to) and the data's path; 0 trains
    /// without it [default: the recipe's for an x0 network (drive: 1), else 0].
    #[arg(long, value_name = "W")]
    pub state_loss: Option<f64>,
    /// Min-SNR-gamma loss weighting (Hang et al. 2023): each row's loss is weighted by
    /// min(SNR_t, GAMMA) on the error of its clean prediction (normalised per prediction type),
    /// which damps the noisiest steps' gradients; 5 is the paper's choice; 0 weighs every step
    /// alike (the paper's loss) [default: 0].
    #[arg(long, value_name = "GAMMA")]
    pub min_snr_gamma: Option<f64>,
    /// Weigh each row's loss as the squared error of its clean prediction xhat_0 (v: times
    /// sigma^2 (1 - abar_t)), so that a v network trains on x0's loss with v's output; x0 is
    /// unchanged and eps is refused (its weight sigma^2 / snr_t explodes at the noisiest steps).
    #[arg(long)]
    pub x0_weighting: bool,
    /// Draw each batch row's mode uniformly, then a row of that mode, so that rare modes train
    /// as often as frequent ones (coupled objective; conditional: the label-kept rows only, the
    /// label-dropped ones keep the data's mixture; refused for unimodal); `--balance-modes
    /// false` draws rows uniformly [default: the recipe's for the coupled objective, else off].
    #[arg(long, value_name = "BOOL", num_args = 0..=1, default_missing_value = "true")]
    pub balance_modes: Option<bool>,
    /// Input perturbation (Ning et al. 2023): each row's network input carries the noise
    /// eps + GAMMA xi (xi a second normal draw) while its target keeps eps (x0: the clean
    /// sample), so that the network learns to denoise states somewhat noisier than its step's,
    /// as a sampled chain's are; 0.1 is the paper's choice; 0 trains on the process's own states
    /// [default: 0].
    #[arg(long, value_name = "GAMMA")]
    pub input_perturbation: Option<f64>,
    /// The network's architecture flags.
    #[command(flatten)]
    pub arch: ArchFlags,
    /// Prior kind.
    #[arg(long, value_enum, default_value_t = PriorKind::Geometric)]
    pub prior: PriorKind,
    /// Prior radius delta in normalised space [default: the recipe's, else 3].
    #[arg(long)]
    pub delta: Option<f64>,
    /// Placement of the means [default: pad if k <= D, helmert if k = D+1, else sphere].
    #[arg(long, value_enum)]
    pub embedding: Option<Embedding>,
    /// Prior scale sigma [default: the recipe's, else 1].
    #[arg(long, conflicts_with = "sigma_rule")]
    pub sigma: Option<f64>,
    /// Choose sigma by a chi-square rule at --confidence.
    #[arg(long, value_enum)]
    pub sigma_rule: Option<SigmaRule>,
    /// Confidence of the sigma rule.
    #[arg(long, default_value_t = 0.95)]
    pub confidence: f64,
    /// Beta schedule.
    #[arg(long, value_enum)]
    pub schedule: Option<ScheduleKind>,
    /// How the mode shift m_t grows with t: eta, the paper's (each forward step adds
    /// mu / eta_T; on the linear schedule the shift peaks near 2 mu mid-chain), or revert
    /// (mean-reverting: (1 - sqrt(abar_t)) / (1 - sqrt(abar_T)) mu, monotone) [default: the
    /// recipe's, else eta].
    #[arg(long, value_enum)]
    pub shift_schedule: Option<ShiftKind>,
    /// Diffusion steps T [default: the recipe's, else 1000].
    #[arg(long)]
    pub train_steps: Option<usize>,
    /// Data normaliser fitted on the training data.
    #[arg(long, value_enum, default_value_t = NormKind::Standard)]
    pub normalizer: NormKind,
    /// Optimisation steps [default: the recipe's, else 3000].
    #[arg(long)]
    pub steps: Option<usize>,
    /// Rows per optimisation step [default: the recipe's, else 512].
    #[arg(long)]
    pub batch_size: Option<usize>,
    /// Peak learning rate.
    #[arg(long, allow_negative_numbers = true)]
    pub lr: Option<f64>,
    /// Linear warm-up steps.
    #[arg(long)]
    pub warmup: Option<usize>,
    /// AdamW weight decay (matrices only).
    #[arg(long, allow_negative_numbers = true)]
    pub weight_decay: Option<f64>,
    /// Clip the global gradient norm (0: off).
    #[arg(long, allow_negative_numbers = true)]
    pub clip: Option<f64>,
    /// EMA decay of the stored weights.
    #[arg(long, allow_negative_numbers = true)]
    pub ema: Option<f64>,
    /// Label dropout of the conditional objective.
    #[arg(long, default_value_t = 0.1)]
    pub label_dropout: f64,
    /// Train on the rows of one mode only, by index or name (e.g. `umaze`), with `--objective
    /// unimodal`: a per-mode baseline (maze: one Diffuser-style model per maze, conditioned on
    /// start and goal); the model keeps the data's k modes.
    #[arg(long, value_name = "MODE")]
    pub only_mode: Option<String>,
    /// Seed of the weights and of every training draw.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Write a checkpoint every N steps (to --checkpoint).
    #[arg(long)]
    pub checkpoint_every: Option<usize>,
    /// Checkpoint file [default: the output with its extension replaced: `-o a.safetensors`
    /// checkpoints to `a.ckpt`].
    #[arg(long)]
    pub checkpoint: Option<PathBuf>,
    /// Continue from a checkpoint written with the same configuration; a larger --steps extends
    /// the run (the learning-rate schedule then follows the new length from the checkpoint on).
    #[arg(long)]
    pub resume: Option<PathBuf>,
    /// CPU threads [default: one per core].
    #[arg(long)]
    pub threads: Option<usize>,
    /// Weight dtype of the model file.
    #[arg(long, value_enum, default_value_t = DtypeArg::F32)]
    pub dtype: DtypeArg,
    /// Output model file; the loss curve goes beside it with the extension `.loss.csv`
    /// (`-o a.safetensors` writes `a.loss.csv`).
    #[arg(short, long)]
    pub output: PathBuf,
    /// Record a recommended sampler in the model, `SAMPLER:STEPS[:SPACING]` (e.g.
    /// `dpm++2m:20:trailing`): `dmc sample`, `dmc eval` and `dmc bench` take each part where its
    /// flag is not given (docs/formats.md, "Recorded sampler"); `none` records none [default:
    /// the recipe's for its own coupled model (toy2d: `dpm++2m:50:trailing`), else none].
    #[arg(long, value_name = "SAMPLER:STEPS[:SPACING]")]
    pub record_sampler: Option<String>,
}

/// [`TrainFlags`] as a command line of their own (the Python package's `dmc.train`).
#[derive(Parser, Debug)]
#[command(name = "dmc train", no_binary_name = true, disable_help_flag = true)]
pub struct TrainCommandLine {
    /// The flags.
    #[command(flatten)]
    pub flags: TrainFlags,
}

/// One finished training run: what `dmc train --json` prints.
#[derive(Clone, Debug)]
pub struct TrainRun {
    /// The model file written, and the hash of its bytes.
    pub output: PathBuf,
    /// The sha256 of the model file's bytes.
    pub model_hash: String,
    /// Optimisation steps.
    pub steps: usize,
    /// The mean loss of the last 100 steps (all of them when fewer).
    pub final_loss: f64,
    /// Wall time of the optimisation.
    pub seconds: f64,
    /// The loss curve written beside the model (`step,loss,lr`).
    pub loss_csv: PathBuf,
    /// The loss of every step.
    pub losses: Vec<f64>,
}

impl TrainRun {
    /// The `--json` line.
    pub fn json(&self) -> serde_json::Value {
        json!({"output": self.output, "model_hash": self.model_hash, "steps": self.steps,
            "final_loss": self.final_loss, "seconds": self.seconds, "loss_csv": self.loss_csv})
    }

    /// The line `dmc train` prints on stderr without `--json`.
    pub fn summary(&self) -> String {
        format!(
            "trained {} steps in {:.1} s (final loss {:.4}); wrote {} ({}) and {}",
            self.steps,
            self.seconds,
            self.final_loss,
            self.output.display(),
            self.model_hash,
            self.loss_csv.display()
        )
    }
}

/// The rows of `data` labelled `m` (an index or a label name); the data set keeps its k modes.
fn only_mode(data: &Dataset, m: &str) -> Result<Dataset> {
    let l = data.label_names.iter().position(|n| n == m).or_else(|| m.parse().ok()).filter(|&l| l < data.k);
    let l = l.ok_or_else(|| {
        Error::invalid(format!(
            "--only-mode `{m}`: the data has modes {} (or their indices 0..{})",
            data.label_names.join(", "),
            data.k
        ))
    })?;
    let rows = data.indices_of(l as u32);
    if rows.is_empty() {
        return Err(Error::data(format!("--only-mode {m}: the data has no rows of that mode")));
    }
    Ok(data.subset(&rows))
}

impl TrainFlags {
    /// Train as `dmc train` does and write the model and its loss curve: on the built-in task's
    /// data (`--task`), a data file (`--data`), or `given`, a data set held in memory (the Python
    /// package's arrays; exclusive with both flags). `progress` draws the command line's
    /// progress bar on stderr when stderr is a terminal. The model depends on the data, the
    /// flags and the seed only; the metadata's `training.seconds` is the run's wall time and
    /// `training.data` the data file's path (null for a task or a data set in memory).
    pub fn train(&self, given: Option<Dataset>, progress: bool) -> Result<TrainRun> {
        let a = self;
        let rec = a.task.as_deref().and_then(recipe);
        let mut task = None;
        let (mut data, task_name) = match (&a.task, &a.data, given) {
            (Some(t), None, None) => {
                let tk = task_with(t, a.horizon)?;
                let n = a.n.or(rec.as_ref().map(|r| r.data)).unwrap_or(20_000);
                crate::task::check_data_size(tk.as_ref(), n, "-n")?;
                let data = tk.generate(n, a.data_seed)?;
                task = Some(tk);
                (data, Some(t.clone()))
            }
            (None, Some(p), None) => (Dataset::load(p)?, None),
            (None, None, Some(d)) => (d, None),
            (None, None, None) => return Err(Error::invalid("give --task NAME or --data FILE")),
            (_, _, Some(_)) => {
                return Err(Error::invalid("the data set is given in memory: drop --task and --data"))
            }
            (Some(_), Some(_), None) => {
                return Err(Error::invalid("give --task NAME or --data FILE, not both"))
            }
        };
        data.validate()?;
        if let Some(m) = &a.only_mode {
            if a.objective != Objective::Unimodal {
                return Err(Error::invalid(
                    "--only-mode trains a per-mode baseline and needs --objective unimodal (the coupled \
                     and conditional objectives need every mode)",
                ));
            }
            data = only_mode(&data, m)?;
        }
        let arch: ArchConfig = if a.arch.arch.is_some() {
            // D, the global condition's width and a transformer's context features follow the data
            let mut flags = a.arch.clone();
            flags.dim = flags.dim.or(Some(data.dim));
            flags.cond_dim = flags.cond_dim.or(data.cond.as_ref().map(|c| c.0));
            if matches!(flags.arch, Some(ArchKind::Transformer)) {
                flags.ctx_dim = flags.ctx_dim.or(data.ctx.as_ref().map(|c| c.1));
            }
            // a maze sample is H steps of 6 numbers
            if matches!(flags.arch, Some(ArchKind::Unet1d))
                && a.task.as_deref().is_some_and(|t| t.starts_with("maze"))
            {
                flags.channels = flags.channels.or(Some(crate::task::maze::STEP));
            }
            flags.config()?
        } else {
            let mut arch = rec.as_ref().map(|r| r.arch.clone()).ok_or_else(|| {
                Error::invalid(
                    "--arch mlp|transformer|unet1d is required (only built-in tasks have a default recipe)",
                )
            })?;
            // the maze recipe follows --horizon
            if let ArchConfig::Mlp(c) = &mut arch {
                c.dim = data.dim;
            }
            // architecture flags given without --arch change the recipe's network
            let mut arch = a.arch.override_recipe(arch, a.task.as_deref().unwrap_or("task"))?;
            if a.objective == Objective::Conditional {
                if let ArchConfig::Mlp(c) = &mut arch {
                    c.labels = Some(data.k);
                } else if let ArchConfig::Transformer(c) = &mut arch {
                    c.labels = Some(data.k);
                }
            }
            arch
        };
        let d = arch.dim();
        match a.objective {
            Objective::Unimodal => data.validate_shape(d, data.k)?,
            _ => data.validate_for(d, data.k)?,
        }
        // normalise
        let norm = match a.normalizer {
            NormKind::Standard => Normalizer::fit_standard(&data.x, d)?,
            NormKind::Minmax => Normalizer::fit_minmax(&data.x, d)?,
            NormKind::Identity => Normalizer::identity(d),
        };
        norm.normalize_rows(&mut data.x);
        let k = data.k;
        let counts = data.mode_counts();
        let freq: Vec<f64> = counts.iter().map(|&c| c as f64 / data.len() as f64).collect();
        let delta = a.delta.or(rec.as_ref().map(|r| r.delta)).unwrap_or(3.0);
        let (prior, prior_json) = match a.prior {
            PriorKind::Geometric => {
                let mut spec = PriorSpec::new(k, d, delta);
                spec.embedding = a.embedding;
                spec.sigma = match a.sigma_rule {
                    Some(r) => SigmaChoice::Rule(r),
                    None => SigmaChoice::Given(a.sigma.or(rec.as_ref().map(|r| r.sigma)).unwrap_or(1.0)),
                };
                spec.confidence = a.confidence;
                spec.seed = a.seed;
                spec.weights = Some(freq.clone());
                let p = Prior::build(&spec)?;
                let emb = a.embedding.unwrap_or(Embedding::default_for(k, d));
                let j = json!({"kind": if emb == Embedding::Sphere {"sphere"} else {"simplex"}, "embedding": emb,
                "delta": delta, "sigma": p.sigmas[0], "sigma_rule": a.sigma_rule, "confidence": a.confidence, "seed": a.seed});
                (p, j)
            }
            PriorKind::Empirical => {
                let x64: Vec<f64> = data.x.iter().map(|&v| v as f64).collect();
                let labels: Vec<usize> = data.labels.iter().map(|&l| l as usize).collect();
                (Prior::empirical(&x64, d, &labels, k)?, json!({"kind": "empirical"}))
            }
        };
        let sched_kind = a.schedule.or(rec.as_ref().map(|r| r.schedule)).unwrap_or(ScheduleKind::Linear);
        let t_max = a.train_steps.or(rec.as_ref().map(|r| r.train_steps)).unwrap_or(1000);
        let shift = a.shift_schedule.or(rec.as_ref().map(|r| r.shift)).unwrap_or_default();
        let schedule = Schedule::new(sched_kind, t_max)?.with_shift(shift);
        // checked before training, so a bad record costs nothing; `none` records none, and
        // without the flag the recipe's own model records the recipe's sampler
        let prediction = a.prediction.or(rec.as_ref().map(|r| r.prediction)).unwrap_or_default();
        let record = match a.record_sampler.as_deref() {
            Some("none") => None,
            Some(s) => Some(s),
            None => rec.as_ref().and_then(|r| r.sampler_for(a.objective, prediction, t_max)),
        };
        let record = record
            .map(|s| -> Result<SamplingMeta> {
                let r = SamplingMeta::parse_spec("--record-sampler", s)?;
                r.validate(t_max).map_err(|e| match e {
                    Error::Model(m) => Error::invalid(format!("--record-sampler `{s}`: {m}")),
                    other => other,
                })?;
                Ok(r)
            })
            .transpose()?;
        let base = rec.as_ref().map(|r| r.optim.clone()).unwrap_or_default();
        let optim = OptimConfig {
            lr: a.lr.unwrap_or(base.lr),
            warmup: a.warmup.unwrap_or(base.warmup),
            weight_decay: a.weight_decay.unwrap_or(base.weight_decay),
            clip: a.clip.unwrap_or(base.clip),
            ema: a.ema.unwrap_or(base.ema),
            ..base
        };
        let state_loss = a.state_loss.or(rec.as_ref().map(|r| r.state_loss_for(prediction))).unwrap_or(0.0);
        let sigma_data = match (prediction.uses_sigma_data(), a.sigma_data) {
            (true, None) => Some(y_spread(&data, d, |l| match a.objective {
                Objective::Coupled => prior.sigmas[l],
                _ => 1.0,
            })),
            (_, given) => given,
        };
        let cfg = TrainConfig {
            objective: a.objective,
            steps: a.steps.or(rec.as_ref().map(|r| r.steps)).unwrap_or(3000),
            batch: a.batch_size.or(rec.as_ref().map(|r| r.batch)).unwrap_or(512),
            optim,
            label_dropout: a.label_dropout,
            seed: a.seed,
            prediction,
            sigma_data,
            state_loss,
            min_snr_gamma: a.min_snr_gamma.unwrap_or(0.0),
            x0_weighting: a.x0_weighting,
            balance_modes: a
                .balance_modes
                .or(rec.as_ref().map(|r| r.balance_modes_for(a.objective)))
                .unwrap_or(false),
            input_perturbation: a.input_perturbation.unwrap_or(0.0),
        };
        // the unimodal and conditional objectives train against N(0, I); the stored prior says so
        let (stored_prior, stored_json) = match a.objective {
            Objective::Coupled => (prior.clone(), prior_json),
            _ => {
                let mut p = Prior::standard(k, d);
                p.weights = freq.clone();
                (p, json!({"kind": "standard", "objective": a.objective}))
            }
        };
        let mut net = Denoiser::<f32>::new(&arch, &init_weights(&arch, a.seed))?;
        let resume = a.resume.as_ref().map(|p| Checkpoint::load(p)).transpose()?;
        let ckpt_path = a.checkpoint.clone().unwrap_or_else(|| a.output.with_extension("ckpt"));
        crate::limits::check_threads(a.threads)?;
        cfg.optim.validate()?;
        let pool = match a.threads {
            Some(t) => Some(
                rayon::ThreadPoolBuilder::new()
                    .num_threads(t)
                    .build()
                    .map_err(|e| Error::invalid(e.to_string()))?,
            ),
            None => None,
        };
        let bar = if std::io::stderr().is_terminal() && progress {
            let b = indicatif::ProgressBar::new(cfg.steps as u64);
            b.set_style(
                indicatif::ProgressStyle::with_template(
                    "{bar:40} {pos}/{len} steps, loss {msg} [{elapsed_precise} < {eta_precise}]",
                )
                .unwrap(),
            );
            Some(b)
        } else {
            None
        };
        let t0 = std::time::Instant::now();
        let mut job = || {
            train_with(
                &mut net,
                &schedule,
                &prior,
                &data,
                &cfg,
                task.as_deref().map(|t| StateLoss { task: t, normalizer: &norm }),
                resume.clone(),
                a.checkpoint_every.map(|every| Checkpointing { path: &ckpt_path, every }),
                &mut |s, loss| {
                    if let Some(b) = &bar {
                        b.set_position(s as u64);
                        b.set_message(format!("{loss:.4}"));
                    }
                },
            )
        };
        let out = match &pool {
            Some(p) => p.install(job)?,
            None => job()?,
        };
        if let Some(b) = bar {
            b.finish_and_clear();
        }
        let seconds = t0.elapsed().as_secs_f64();
        let mut model = assemble(
            arch,
            &stored_prior,
            stored_json,
            ScheduleMeta { kind: sched_kind, train_steps: t_max, shift },
            out.ema,
            norm,
        );
        model.meta.task = task_name.clone();
        model.meta.prediction = cfg.prediction;
        model.meta.sigma_data = cfg.sigma_data;
        model.meta.label_names = data.label_names.clone();
        model.meta.sampling = record;
        let tail = out.losses.len().min(100);
        let final_loss = out.losses[out.losses.len() - tail..].iter().sum::<f64>() / tail.max(1) as f64;
        model.meta.training = Some(json!({
            "objective": a.objective, "config": cfg, "data": a.data.as_ref().map(|p| p.display().to_string()),
            "task": task_name, "data_size": data.len(), "data_seed": a.data_seed, "mode_counts": counts,
            "final_loss": final_loss, "seconds": seconds,
        }));
        if let (Some(m), Some(t)) = (&a.only_mode, model.meta.training.as_mut()) {
            t["only_mode"] = json!(m);
        }
        model.save(&a.output, a.dtype.weight_dtype())?;
        let mut csv = String::from("step,loss,lr\n");
        for (i, (l, r)) in out.losses.iter().zip(&out.lrs).enumerate() {
            csv.push_str(&format!("{},{l},{r}\n", i + 1));
        }
        let csv_path = a.output.with_extension("loss.csv");
        crate::output::write_file_atomic(&csv_path, csv.as_bytes())?;
        let hash = ModelFile::load(&a.output)?.hash;
        Ok(TrainRun {
            output: a.output.clone(),
            model_hash: hash,
            steps: cfg.steps,
            final_loss,
            seconds,
            loss_csv: csv_path,
            losses: out.losses,
        })
    }
}

/// The root mean square of `x_0 / sigma` over every coordinate of the (normalised) rows, with
/// `sigma_of(label)` the scale of a row's component: the y-space spread `edm` preconditions for.
fn y_spread(data: &Dataset, d: usize, sigma_of: impl Fn(usize) -> f64) -> f64 {
    let mut sum = 0.0;
    for (i, &l) in data.labels.iter().enumerate() {
        let s = sigma_of(l as usize);
        sum += data.row(i).iter().map(|&v| (v as f64 / s).powi(2)).sum::<f64>();
    }
    (sum / (data.labels.len() * d).max(1) as f64).sqrt()
}
