//! `dmc distill`: progressive distillation of a model's deterministic DDIM chain, halving its
//! steps each round down to `--to` (docs/method.md, "Progressive distillation"), or consistency
//! distillation of that chain into a student that samples in `--to` steps ("Consistency
//! distillation").

use std::io::IsTerminal;
use std::path::{Path, PathBuf};

use clap::Args as ClapArgs;
use dmc::data::Dataset;
use dmc::model::{ModelFile, WeightDtype};
use dmc::process::Prediction;
use dmc::schedule::Spacing;
use dmc::task::task_with;
use dmc::train::checkpoint::Checkpoint;
use dmc::train::distill::{distill_round, student_model, DistillConfig, DistillMethod, Teacher};
use dmc::train::optim::OptimConfig;
use dmc::train::Checkpointing;
use dmc::{Error, Result};
use serde_json::json;

use dmc::options::arch::DtypeArg;

/// The prediction types a student may have.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum StudentPrediction {
    /// The velocity `a_t eps - s_t y_0` (Salimans & Ho's choice).
    V,
    /// The clean sample.
    X0,
}

#[derive(ClapArgs, Debug)]
pub struct Args {
    /// The teacher model (any prediction type; coupled, unimodal or conditional).
    #[arg(long)]
    teacher: PathBuf,
    /// How the student learns: progressive rounds that halve the steps, or consistency
    /// distillation in one round on the `--from`-step grid (for 1 or 2 steps).
    #[arg(long, value_enum, default_value_t = DistillMethod::Progressive)]
    method: DistillMethod,
    /// The student's step count after the last round (each progressive round halves the
    /// steps; a consistency student samples in this many steps).
    #[arg(long, value_name = "N")]
    to: usize,
    /// The teacher's step count, `--to` times a power of two (consistency: a multiple of
    /// `--to`) [default: the teacher's distilled_steps, else its T].
    #[arg(long, value_name = "N")]
    from: Option<usize>,
    /// The grids' spacing; each round's N/2-step grid must be every other point of its N-step
    /// grid, which trailing always is [default: a distilled teacher's recorded spacing, else trailing].
    #[arg(long, value_enum)]
    spacing: Option<Spacing>,
    /// What the student outputs.
    #[arg(long, value_enum, default_value_t = StudentPrediction::V)]
    prediction: StudentPrediction,
    /// A built-in task to draw the rows (x_0, L) from [default: the teacher's task].
    #[arg(long, conflicts_with = "data")]
    task: Option<String>,
    /// User data (docs/formats.md, "Data files"), normalised with the teacher's normaliser.
    #[arg(long)]
    data: Option<PathBuf>,
    /// maze: plan horizon H [default: the teacher's D / 6].
    #[arg(long, requires = "task")]
    horizon: Option<usize>,
    /// Rows generated from the task [default: the teacher's training data size, else 20000].
    #[arg(short = 'n', long)]
    n: Option<usize>,
    /// Seed of the generated rows [default: the teacher's training data seed, else 0].
    #[arg(long)]
    data_seed: Option<u64>,
    /// Optimisation steps per round.
    #[arg(long, default_value_t = 2000)]
    steps: usize,
    /// Rows per optimisation step.
    #[arg(long, default_value_t = 256)]
    batch_size: usize,
    /// Peak learning rate (cosine decay to 5% over each round).
    #[arg(long, default_value_t = 2e-4, allow_negative_numbers = true)]
    lr: f64,
    /// Linear warm-up steps of each round.
    #[arg(long, default_value_t = 0)]
    warmup: usize,
    /// AdamW weight decay (matrices only).
    #[arg(long, default_value_t = 0.0, allow_negative_numbers = true)]
    weight_decay: f64,
    /// Clip the global gradient norm (0: off).
    #[arg(long, default_value_t = 1.0, allow_negative_numbers = true)]
    clip: f64,
    /// EMA decay of the stored student weights (each round's student is the next teacher).
    #[arg(long, default_value_t = 0.99, allow_negative_numbers = true)]
    ema: f64,
    /// A conditional teacher: the probability that a row's label is the null label (for the
    /// teacher and the student alike), so that both of classifier-free guidance's passes are
    /// distilled.
    #[arg(long, default_value_t = 0.1)]
    label_dropout: f64,
    /// Seed of every draw.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Write the round's checkpoint every N steps (`OUT.stepsM.ckpt` for the round to M steps).
    #[arg(long)]
    checkpoint_every: Option<usize>,
    /// Continue: take the rounds whose students (`OUT.stepsM.safetensors`) this configuration
    /// already wrote, and resume the first unfinished round from its checkpoint if it has one.
    #[arg(long)]
    resume: bool,
    /// CPU threads [default: one per core]; the weights never depend on them.
    #[arg(long)]
    threads: Option<usize>,
    /// Weight dtype of the student files.
    #[arg(long, value_enum, default_value_t = DtypeArg::F32)]
    dtype: DtypeArg,
    /// The final student; each round's goes beside it as `OUT.stepsM.safetensors`, the loss
    /// curve as `OUT.loss.csv`.
    #[arg(short, long)]
    output: PathBuf,
    /// Print a JSON summary.
    #[arg(long)]
    json: bool,
}

/// `out` with `.stepsM.EXT` for its extension (`a.safetensors` -> `a.steps4.ckpt`).
fn beside(out: &Path, m: usize, ext: &str) -> PathBuf {
    out.with_extension(format!("steps{m}.{ext}"))
}

/// The rows to distil on, normalised with the teacher's normaliser.
fn rows(a: &Args, teacher: &ModelFile) -> Result<Dataset> {
    let training = teacher.meta.training.clone().unwrap_or_default();
    let mut data = match (&a.task, &a.data) {
        (_, Some(p)) => Dataset::load(p)?,
        (task, None) => {
            let name = task.clone().or_else(|| teacher.meta.task.clone()).ok_or_else(|| {
                Error::invalid("the teacher names no built-in task: give --task NAME or --data FILE")
            })?;
            let d = teacher.meta.arch.dim();
            let horizon = a.horizon.or((name == "maze" && d % 6 == 0).then_some(d / 6));
            let tk = task_with(&name, horizon)?;
            let n =
                a.n.or(training["data_size"].as_u64().map(|v| v as usize))
                    .or(dmc::train::recipe::recipe(&name).map(|r| r.data))
                    .unwrap_or(20_000);
            dmc::task::check_data_size(tk.as_ref(), n, "-n")?;
            tk.generate(n, a.data_seed.or(training["data_seed"].as_u64()).unwrap_or(0))?
        }
    };
    data.validate()?;
    teacher.normalizer.normalize_rows(&mut data.x);
    Ok(data)
}

pub fn run(a: Args) -> Result<()> {
    let loaded = ModelFile::load(&a.teacher)?;
    let first = loaded.model.clone();
    let t_max = first.meta.schedule.train_steps;
    let from = a.from.or(first.meta.distilled_steps).unwrap_or(t_max);
    if from > t_max {
        return Err(Error::invalid(format!("--from {from} is more than the teacher's T = {t_max} steps")));
    }
    let spacing = a
        .spacing
        .or(first.meta.distilled_steps.and(first.meta.sampling.as_ref().and_then(|s| s.spacing)))
        .unwrap_or(Spacing::Trailing);
    let consistency = a.method == DistillMethod::Consistency;
    let cfg = DistillConfig {
        method: a.method,
        from,
        to: a.to,
        spacing,
        prediction: match a.prediction {
            StudentPrediction::V => Prediction::V,
            StudentPrediction::X0 => Prediction::X0,
        },
        steps: a.steps,
        batch: a.batch_size,
        optim: OptimConfig {
            lr: a.lr,
            warmup: a.warmup,
            weight_decay: a.weight_decay,
            clip: a.clip,
            ema: a.ema,
            ..OptimConfig::default()
        },
        label_dropout: a.label_dropout,
        seed: a.seed,
    };
    let rounds = cfg.rounds()?;
    if !matches!(cfg.prediction, Prediction::V | Prediction::X0) {
        return Err(Error::invalid(format!(
            "--prediction {}: the student predicts v or x0",
            cfg.prediction.name()
        )));
    }
    cfg.optim.validate()?;
    if a.checkpoint_every == Some(0) {
        return Err(Error::invalid("--checkpoint-every must be at least 1"));
    }
    let schedule = first.meta.schedule.build()?;
    // every round's grid is checked before the first step
    for &n in &rounds {
        match consistency {
            true => dmc::train::distill::consistency::pairs(&schedule, n, a.to, spacing).map(|_| ())?,
            false => dmc::train::distill::Grid::new(&schedule, n, spacing).map(|_| ())?,
        }
    }
    dmc::limits::check_threads(a.threads)?;
    let data = rows(&a, &first)?;
    let pool = match a.threads {
        Some(t) => Some(
            rayon::ThreadPoolBuilder::new()
                .num_threads(t)
                .build()
                .map_err(|e| Error::invalid(e.to_string()))?,
        ),
        None => None,
    };
    let dtype = match a.dtype {
        DtypeArg::F32 => WeightDtype::F32,
        DtypeArg::F16 => WeightDtype::F16,
    };
    let objective = if first.meta.arch.labels().is_some() {
        "conditional"
    } else if first.prior.means.iter().all(|&m| m == 0.0) && first.prior.sigmas.iter().all(|&s| s == 1.0) {
        "unimodal"
    } else {
        "coupled"
    };
    let quiet = a.json;
    if !quiet && consistency {
        eprintln!(
            "consistency-distilling {} ({objective}, {}) on its {from}-step DDIM chain ({} spacing) into a student of {} \
             step(s): one round of {} steps, student {}",
            a.teacher.display(),
            first.meta.prediction.name(),
            dmc::options::eval::flag_name(&spacing),
            a.to,
            cfg.steps,
            cfg.prediction.name()
        );
    } else if !quiet {
        eprintln!(
            "distilling {} ({objective}, {}) from {from} to {} DDIM steps ({} spacing): {} round(s) of {} steps, student {}",
            a.teacher.display(),
            first.meta.prediction.name(),
            a.to,
            dmc::options::eval::flag_name(&spacing),
            rounds.len(),
            cfg.steps,
            cfg.prediction.name()
        );
    }
    let (mut teacher, mut teacher_hash, mut teacher_name) =
        (first.clone(), loaded.hash.clone(), a.teacher.display().to_string());
    let mut csv = String::from("round,step,loss,lr\n");
    let mut written: Vec<serde_json::Value> = Vec::new();
    let t_all = std::time::Instant::now();
    for (ri, &n) in rounds.iter().enumerate() {
        let m = if consistency { a.to } else { n / 2 };
        let (model_path, ckpt_path) = (beside(&a.output, m, "safetensors"), beside(&a.output, m, "ckpt"));
        // what determines this round's student: not --from or --to, so that a run to fewer
        // steps resumes from a shorter run's rounds (a consistency student records --to)
        let mut round_cfg = serde_json::to_value(&cfg).map_err(|e| Error::invalid(e.to_string()))?;
        if let Some(o) = round_cfg.as_object_mut().filter(|_| !consistency) {
            o.remove("from");
            o.remove("to");
        }
        let config = json!({"distill": round_cfg, "round_from": n, "teacher_hash": teacher_hash});
        // a round this configuration already finished
        if a.resume && model_path.exists() {
            let done = ModelFile::load(&model_path)?;
            if done.model.meta.training.as_ref().map(|t| &t["round"]) != Some(&config) {
                return Err(Error::invalid(format!(
                    "--resume: {} was written by another distillation (teacher or configuration); remove it or \
                     run without --resume",
                    model_path.display()
                )));
            }
            if !quiet {
                eprintln!(
                    "round {}/{}: {n} -> {m} steps: done before, {}",
                    ri + 1,
                    rounds.len(),
                    model_path.display()
                );
            }
            let losses = done.model.meta.training.as_ref().and_then(|t| t["losses"].as_array().cloned());
            for (i, l) in losses.unwrap_or_default().iter().enumerate() {
                csv.push_str(&format!("{},{},{},\n", ri + 1, i + 1, l));
            }
            (teacher, teacher_hash, teacher_name) = (done.model, done.hash, model_path.display().to_string());
            continue;
        }
        let resume = if a.resume && ckpt_path.exists() { Some(Checkpoint::load(&ckpt_path)?) } else { None };
        let resumed_at = resume.as_ref().map(|c| c.meta.step);
        let bar = if std::io::stderr().is_terminal() && !quiet {
            let b = indicatif::ProgressBar::new(cfg.steps as u64);
            b.set_style(
                indicatif::ProgressStyle::with_template(&format!(
                    "round {}/{} {n}->{m} {{bar:32}} {{pos}}/{{len}} steps, loss {{msg}} [{{elapsed_precise}} < {{eta_precise}}]",
                    ri + 1,
                    rounds.len()
                ))
                .map_err(|e| Error::invalid(e.to_string()))?,
            );
            Some(b)
        } else {
            None
        };
        let t0 = std::time::Instant::now();
        let t_ref = Teacher::of(&teacher, &schedule)?;
        let job = || {
            distill_round(
                &t_ref,
                &data,
                n,
                &cfg,
                &config,
                resume.clone(),
                a.checkpoint_every.map(|every| Checkpointing { path: &ckpt_path, every }),
                &mut |s, loss| {
                    if let Some(b) = &bar {
                        b.set_position(s as u64);
                        b.set_message(format!("{loss:.3e}"));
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
        let tail = out.losses.len().min(100);
        let final_loss = out.losses[out.losses.len() - tail..].iter().sum::<f64>() / tail.max(1) as f64;
        let training = json!({
            "objective": objective,
            "distilled": {"teacher": teacher_name, "teacher_hash": teacher_hash, "from_steps": n, "to_steps": m},
            "round": config,
            "first_teacher": {"model": a.teacher.display().to_string(), "hash": loaded.hash, "training": first.meta.training},
            "data": a.data.as_ref().map(|p| p.display().to_string()),
            "task": if a.data.is_some() { None } else { a.task.clone().or(first.meta.task.clone()) },
            "data_size": data.len(),
            "final_loss": final_loss,
            "losses": out.losses,
        });
        let student = student_model(&teacher, out.ema, m, &cfg, training);
        student.save(&model_path, dtype)?;
        // the next teacher is the file as written (an f16 file's rounded weights), as a resumed
        // run reads it
        let saved = ModelFile::load(&model_path)?;
        let hash = saved.hash.clone();
        for (i, (l, r)) in out.losses.iter().zip(&out.lrs).enumerate() {
            csv.push_str(&format!("{},{},{l},{r}\n", ri + 1, i + 1));
        }
        if !quiet {
            eprintln!(
                "round {}/{}: {n} -> {m} steps: {} steps{} in {seconds:.1} s (final loss {final_loss:.3e}); wrote {} ({hash})",
                ri + 1,
                rounds.len(),
                cfg.steps,
                resumed_at.map_or(String::new(), |s| format!(" (resumed at step {s})")),
                model_path.display()
            );
        }
        written.push(
            json!({"from": n, "to": m, "output": model_path, "model_hash": hash, "final_loss": final_loss}),
        );
        (teacher, teacher_hash, teacher_name) = (saved.model, hash, model_path.display().to_string());
    }
    teacher.save(&a.output, dtype)?;
    let hash = ModelFile::load(&a.output)?.hash;
    let csv_path = a.output.with_extension("loss.csv");
    dmc::output::write_file_atomic(&csv_path, csv.as_bytes())?;
    let seconds = t_all.elapsed().as_secs_f64();
    if a.json {
        super::out::line(json!({"output": a.output, "model_hash": hash, "from": from, "to": a.to,
            "rounds": written, "seconds": seconds, "loss_csv": csv_path}));
    } else {
        eprintln!(
            "distilled {from} -> {} steps in {seconds:.1} s; wrote {} ({hash}) and {}; it records sampler {}, {} step(s), {} \
             (`dmc sample --model {}` takes them)",
            a.to,
            a.output.display(),
            csv_path.display(),
            if consistency { "consistency" } else { "ddim" },
            a.to,
            dmc::options::eval::flag_name(&spacing),
            a.output.display()
        );
    }
    Ok(())
}
