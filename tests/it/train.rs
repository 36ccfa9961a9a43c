//! Training — resume is bit-identical, the toy2d recipe learns controllable modes,
//! bad data gets clear errors.

use crate::common::cli::dmc;

use std::path::Path;

use dmc::data::Dataset;
use dmc::model::Normalizer;
use dmc::nn::{init_weights, ArchConfig, Denoiser, MlpConfig};
use dmc::prior::{Prior, PriorSpec, SigmaChoice};
use dmc::process::Prediction;
use dmc::schedule::{Schedule, ScheduleKind};
use dmc::task::task_by_name;
use dmc::train::checkpoint::Checkpoint;
use dmc::train::optim::OptimConfig;
use dmc::train::{train, train_with, Checkpointing, Objective, RowSampler, StateLoss, TrainConfig};

fn setup() -> (ArchConfig, Schedule, Prior, Dataset) {
    let arch = ArchConfig::Mlp(MlpConfig {
        dim: 2,
        hidden: 16,
        blocks: 2,
        ratio: 2,
        time_dim: 8,
        cond_dim: None,
        labels: None,
    });
    let mut data = task_by_name("toy2d").unwrap().generate(2000, 3).unwrap();
    let norm = Normalizer::fit_standard(&data.x, 2).unwrap();
    norm.normalize_rows(&mut data.x);
    let mut ps = PriorSpec::new(4, 2, 3.0);
    ps.sigma = SigmaChoice::Given(0.5);
    (arch, Schedule::new(ScheduleKind::Linear, 100).unwrap(), Prior::build(&ps).unwrap(), data)
}

#[test]
fn resume_from_a_checkpoint_is_bit_identical() {
    let (arch, sched, prior, data) = setup();
    let cfg = TrainConfig {
        objective: Objective::Coupled,
        steps: 30,
        batch: 64,
        optim: OptimConfig { warmup: 5, ..Default::default() },
        label_dropout: 0.1,
        seed: 11,
        prediction: Default::default(),
        sigma_data: None,
        state_loss: 0.0,
        min_snr_gamma: 0.0,
        x0_weighting: false,
        balance_modes: false,
        input_perturbation: 0.0,
    };
    let dir = tempfile::tempdir().unwrap();
    let ck = dir.path().join("run.ckpt");
    let fresh = || Denoiser::<f32>::new(&arch, &init_weights(&arch, 5)).unwrap();
    let mut a = fresh();
    let full = train(
        &mut a,
        &sched,
        &prior,
        &data,
        &cfg,
        None,
        Some(Checkpointing { path: &ck, every: 20 }),
        &mut |_, _| {},
    )
    .unwrap();
    let c = Checkpoint::load(&ck).unwrap();
    assert_eq!(c.meta.step, 20);
    let mut b = fresh();
    let resumed = train(&mut b, &sched, &prior, &data, &cfg, Some(c), None, &mut |_, _| {}).unwrap();
    assert!(resumed.params == full.params, "raw weights differ after resume");
    assert!(resumed.ema == full.ema, "EMA weights differ after resume");
    assert_eq!(resumed.losses, full.losses);
    assert!(full.losses.iter().all(|l| l.is_finite()));
    // the same run on a 1-thread pool gives the same bits (fixed gradient shards)
    let mut one = fresh();
    let pool = rayon::ThreadPoolBuilder::new().num_threads(1).build().unwrap();
    let single =
        pool.install(|| train(&mut one, &sched, &prior, &data, &cfg, None, None, &mut |_, _| {})).unwrap();
    assert!(single.ema == full.ema, "thread count changed the weights");
    // a different configuration refuses the checkpoint
    let mut cfg2 = cfg.clone();
    cfg2.batch = 32;
    let err = train(
        &mut fresh(),
        &sched,
        &prior,
        &data,
        &cfg2,
        Some(Checkpoint::load(&ck).unwrap()),
        None,
        &mut |_, _| {},
    )
    .err()
    .unwrap();
    assert!(err.to_string().contains("different training configuration"), "{err}");
    assert!(err.to_string().contains("`batch` is 64 in the checkpoint, 32 in this run"), "{err}");
}

/// Each prediction type trains against its own target (docs/method.md, "Prediction types"). The first step's
/// loss is the mean squared error of the initial network against that target, so with the same
/// draws the three first losses differ; every type learns (its loss falls), resumes bit for bit,
/// and a checkpoint of one type refuses to resume another.
#[test]
fn each_prediction_type_trains_against_its_target_and_resumes() {
    use dmc::process::Prediction;
    let (arch, sched, prior, data) = setup();
    let dir = tempfile::tempdir().unwrap();
    let fresh = || Denoiser::<f32>::new(&arch, &init_weights(&arch, 5)).unwrap();
    let mut first = Vec::new();
    for pred in [Prediction::X0, Prediction::Eps, Prediction::V, Prediction::Edm] {
        let cfg = TrainConfig {
            objective: Objective::Coupled,
            steps: 60,
            batch: 64,
            optim: OptimConfig { warmup: 5, lr: 3e-3, ..Default::default() },
            label_dropout: 0.1,
            seed: 11,
            prediction: pred,
            sigma_data: pred.uses_sigma_data().then_some(SD),
            state_loss: 0.0,
            min_snr_gamma: 0.0,
            x0_weighting: false,
            balance_modes: false,
            input_perturbation: 0.0,
        };
        let ck = dir.path().join(format!("{pred:?}.ckpt"));
        let full = train(
            &mut fresh(),
            &sched,
            &prior,
            &data,
            &cfg,
            None,
            Some(Checkpointing { path: &ck, every: 40 }),
            &mut |_, _| {},
        )
        .unwrap();
        let (head, tail) = (full.losses[..10].iter().sum::<f64>(), full.losses[50..].iter().sum::<f64>());
        assert!(tail < head, "{pred:?}: loss must fall ({head} -> {tail})");
        first.push(full.losses[0]);
        let c = Checkpoint::load(&ck).unwrap();
        let resumed =
            train(&mut fresh(), &sched, &prior, &data, &cfg, Some(c), None, &mut |_, _| {}).unwrap();
        assert!(resumed.ema == full.ema, "{pred:?}: resumed weights differ");
        let other = TrainConfig {
            prediction: if pred == Prediction::V { Prediction::Eps } else { Prediction::V },
            sigma_data: None,
            ..cfg
        };
        let err = train(
            &mut fresh(),
            &sched,
            &prior,
            &data,
            &other,
            Some(Checkpoint::load(&ck).unwrap()),
            None,
            &mut |_, _| {},
        )
        .err()
        .unwrap();
        assert!(err.to_string().contains("different training configuration"), "{err}");
    }
    assert!(first[0] != first[1] && first[1] != first[2] && first[0] != first[2], "targets: {first:?}");
}

#[test]
fn cli_resume_matches_an_uninterrupted_run() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path();
    let common = [
        "train",
        "--task",
        "toy2d",
        "-n",
        "2000",
        "--arch",
        "mlp",
        "--dim",
        "2",
        "--hidden",
        "16",
        "--blocks",
        "1",
        "--steps",
        "24",
        "--batch-size",
        "32",
        "--train-steps",
        "50",
        "--seed",
        "4",
    ];
    let mut a: Vec<&str> = common.to_vec();
    a.extend(["--checkpoint-every", "10", "-o", "full.safetensors"]);
    let (code, _, err) = dmc(&a, p);
    assert_eq!(code, 0, "{err}");
    assert!(p.join("full.ckpt").exists() && p.join("full.loss.csv").exists());
    let csv = std::fs::read_to_string(p.join("full.loss.csv")).unwrap();
    assert_eq!(csv.lines().count(), 25);
    let mut b: Vec<&str> = common.to_vec();
    b.extend(["--resume", "full.ckpt", "-o", "resumed.safetensors"]);
    let (code, _, err) = dmc(&b, p);
    assert_eq!(code, 0, "{err}");
    let wa = dmc::model::ModelFile::load(p.join("full.safetensors")).unwrap().model.weights;
    let wb = dmc::model::ModelFile::load(p.join("resumed.safetensors")).unwrap().model.weights;
    assert!(wa == wb, "resumed model differs");
    assert_eq!(std::fs::read_to_string(p.join("resumed.loss.csv")).unwrap(), csv);
}

/// A larger --steps extends a run from its checkpoint. With the checkpoint inside the
/// warm-up (whose rates do not depend on the run's length) the extended run is bit for bit the
/// run planned at the longer length from the start; a refused resume names the field.
#[test]
fn cli_resume_with_more_steps_extends_the_run() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path();
    let common = "train --task toy2d -n 1000 --arch mlp --hidden 8 --blocks 1 --batch-size 16 \
                  --train-steps 50 --warmup 20 --seed 2";
    let common: Vec<&str> = common.split_whitespace().collect();
    let run = |extra: &[&str]| {
        let mut a: Vec<&str> = common.to_vec();
        a.extend(extra);
        dmc(&a, p)
    };
    let (code, _, err) = run(&["--steps", "24", "--checkpoint-every", "10", "-o", "short.safetensors"]);
    assert_eq!(code, 0, "{err}");
    assert_eq!(Checkpoint::load(&p.join("short.ckpt")).unwrap().meta.step, 20);
    let (code, _, err) = run(&["--steps", "40", "-o", "long.safetensors"]);
    assert_eq!(code, 0, "{err}");
    let (code, _, err) = run(&["--steps", "40", "--resume", "short.ckpt", "-o", "extended.safetensors"]);
    assert_eq!(code, 0, "{err}");
    let w = |f: &str| dmc::model::ModelFile::load(p.join(f)).unwrap().model.weights;
    assert!(w("long.safetensors") == w("extended.safetensors"), "the extended run differs");
    let csv = |f: &str| std::fs::read_to_string(p.join(f)).unwrap();
    assert_eq!(csv("extended.loss.csv"), csv("long.loss.csv"));
    assert_eq!(csv("long.loss.csv").lines().count(), 41);
    // fewer steps than the checkpoint has done, or another field, is refused by name
    let (code, _, err) = run(&["--steps", "12", "--resume", "short.ckpt", "-o", "x.safetensors"]);
    assert_eq!(code, 1, "{err}");
    assert!(err.contains("at step 20, outside 1..=12"), "{err}");
    let (code, _, err) =
        run(&["--steps", "40", "--lr", "0.01", "--resume", "short.ckpt", "-o", "x.safetensors"]);
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("`optim.lr` is"), "{err}");
    assert!(!p.join("x.safetensors").exists());
}

fn write_data(p: &Path, name: &str, x: Vec<f32>, labels: Vec<u32>, k: usize) {
    let mut d = Dataset::new(2, x, labels, k);
    d.label_names = (0..k).map(|i| format!("m{i}")).collect();
    std::fs::write(p.join(name), d.to_safetensors().unwrap()).unwrap();
}

#[test]
fn bad_training_data_is_named() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path();
    let good_x: Vec<f32> = (0..40).map(|i| (i as f32 * 0.37).sin()).collect();
    let good_l: Vec<u32> = (0..20).map(|i| (i % 2) as u32).collect();
    let mut nan = good_x.clone();
    nan[7] = f32::NAN;
    write_data(p, "nan.safetensors", nan, good_l.clone(), 2);
    let mut big = good_l.clone();
    big[3] = 5;
    // a label out of range needs a k written smaller than the labels: write raw
    std::fs::write(p.join("range.safetensors"), {
        let mut d = Dataset::new(2, good_x.clone(), big, 2);
        d.label_names = vec!["a".into(), "b".into()];
        d.to_safetensors().unwrap_or_default()
    })
    .unwrap();
    let mut empty_l = good_l.clone();
    for l in empty_l.iter_mut() {
        *l = 0;
    }
    empty_l[0] = 2;
    write_data(p, "empty.safetensors", good_x.clone(), empty_l, 3);
    write_data(p, "good.safetensors", good_x.clone(), good_l.clone(), 2);
    // mismatched lengths: x [20, 2], labels [19]
    let xb: Vec<u8> = good_x.iter().flat_map(|v| v.to_le_bytes()).collect();
    let lb: Vec<u8> = good_l[..19].iter().flat_map(|&v| (v as i64).to_le_bytes()).collect();
    let views = vec![
        ("x", safetensors::tensor::TensorView::new(safetensors::Dtype::F32, vec![20, 2], &xb).unwrap()),
        ("labels", safetensors::tensor::TensorView::new(safetensors::Dtype::I64, vec![19], &lb).unwrap()),
    ];
    std::fs::write(p.join("short.safetensors"), safetensors::serialize(views, None).unwrap()).unwrap();
    let arch = ["--arch", "mlp", "--hidden", "8", "--blocks", "1", "--steps", "2", "-o", "m.safetensors"];
    for (file, dim, needle) in [
        ("nan.safetensors", "2", "nan at row 3"),
        ("range.safetensors", "2", "label"),
        ("empty.safetensors", "2", "mode 1"),
        ("short.safetensors", "2", "19"),
        ("good.safetensors", "3", "expected d = 3"),
    ] {
        let mut a = vec!["train", "--data", file, "--dim", dim];
        a.extend_from_slice(&arch);
        let (code, _, err) = dmc(&a, p);
        assert_eq!(code, 1, "{file}: {err}");
        assert!(err.to_lowercase().contains(needle), "{file}: {err}");
        assert!(!err.contains("panicked"));
        assert!(!p.join("m.safetensors").exists());
    }
}

fn eval_json(p: &Path, model: &str, method: &str) -> serde_json::Value {
    let (code, out, err) = dmc(
        &[
            "eval",
            "--model",
            model,
            "--task",
            "toy2d",
            "--method",
            method,
            "--per-mode",
            "500",
            "--steps",
            "250",
            "--backend",
            "cpu",
            "--json",
        ],
        p,
    );
    assert_eq!(code, 0, "{err}");
    serde_json::from_str::<serde_json::Value>(&out).unwrap()["metrics"].clone()
}

/// The toy2d recipe at a CI budget (about a quarter of the documented one; thresholds loosened
/// honestly: the full recipe's numbers are in docs/results/toy2d.md).
#[test]
fn toy2d_coupled_controls_every_mode_and_reproduces_it_as_unimodal_does_the_mixture() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path();
    for (obj, out) in [("coupled", "c.safetensors"), ("unimodal", "u.safetensors")] {
        let (code, _, err) = dmc(
            &[
                "train",
                "--task",
                "toy2d",
                "--objective",
                obj,
                "--steps",
                "1500",
                "--batch-size",
                "256",
                "-o",
                out,
            ],
            p,
        );
        assert_eq!(code, 0, "{err}");
    }
    let c = eval_json(p, "c.safetensors", "coupled");
    let u = eval_json(p, "u.safetensors", "unimodal");
    for m in c["per_mode"].as_array().unwrap() {
        let acc = m["accuracy"].as_f64().unwrap();
        assert!(acc >= 0.97, "mode {}: accuracy {acc}", m["name"]);
        assert!(m["energy_distance"].as_f64().unwrap().is_finite());
        // the v recipe at half its budget still covers every mode (the x0 one reached 0.03-0.54
        // at full budget)
        let recall = m["recall"].as_f64().unwrap();
        assert!(recall >= 0.85, "mode {}: recall {recall}", m["name"]);
    }
    let recall_all = u["recall_all"].as_f64().unwrap();
    assert!(recall_all >= 0.85, "unimodal pooled recall {recall_all}");
    // both put only a few percent outside the data's truncated support (docs/results/toy2d.md, at full budget:
    // about 1% for both, coupling with its mean-reverting shift)
    let (sc, su) = (c["spurious_rate"].as_f64().unwrap(), u["spurious_rate"].as_f64().unwrap());
    eprintln!("spurious: coupled {sc}, unimodal {su}");
    assert!(sc < 0.05 && su < 0.05, "coupled spurious {sc}, unimodal {su}");
    // unimodal has no control: its accuracy is about the mode frequencies
    assert!(u["accuracy"].as_f64().unwrap() < 0.5);
}

/// The model embedded in the binary is the trained toy2d recipe: every mode is controllable and
/// reproduces its mode's shape (the `x0` model it replaced had recall 0.03 to 0.54).
#[test]
fn embedded_default_model_is_trained() {
    let dir = tempfile::tempdir().unwrap();
    let (code, out, err) = dmc(
        &["eval", "--task", "toy2d", "--per-mode", "200", "--steps", "100", "--backend", "cpu", "--json"],
        dir.path(),
    );
    assert_eq!(code, 0, "{err}");
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    for m in v["metrics"]["per_mode"].as_array().unwrap() {
        assert!(m["accuracy"].as_f64().unwrap() >= 0.98, "{m}");
        // 200 samples a mode: the data's own ceiling here is about 0.99 / 0.99
        assert!(m["precision"].as_f64().unwrap() >= 0.9, "{m}");
        assert!(m["recall"].as_f64().unwrap() >= 0.9, "{m}");
        let cov = m["cov_ratio"].as_array().unwrap();
        assert!(cov.iter().all(|c| (0.6..1.6).contains(&c.as_f64().unwrap())), "{m}");
    }
    let meta = dmc::model::ModelFile::from_bytes(
        &std::fs::read(concat!(env!("CARGO_MANIFEST_DIR"), "/assets/default-toy2d.safetensors")).unwrap(),
    )
    .unwrap()
    .model
    .meta;
    assert_eq!(meta.task.as_deref(), Some("toy2d"));
    assert!(meta.training.is_some());
    assert_eq!(meta.prediction, dmc::train::recipe::recipe("toy2d").unwrap().prediction);
}

/// With no sampler flags the embedded model samples with the sampler it records (DPM-Solver++ 2M
/// over 50 trailing steps), and that output keeps the toy2d recipe's fidelity goals on every
/// mode: control, precision and recall, and both covariance ratios within [0.8, 1.25]. (Seed 0's
/// output is fixed bit for bit; docs/results/few-step.md compares the sampler with the full
/// chain over seven seeds.)
#[test]
fn embedded_models_recorded_sampler_keeps_the_fidelity_goals() {
    let dir = tempfile::tempdir().unwrap();
    let (code, out, err) = dmc(&["eval", "--task", "toy2d", "--backend", "cpu", "--json"], dir.path());
    assert_eq!(code, 0, "{err}");
    assert!(err.contains("sampler: dpm++2m, 50 steps, trailing (recorded in the model"), "{err}");
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!((&v["options"]["sampler"], &v["options"]["steps"]), (&"dpm++2m".into(), &50.into()));
    for m in v["metrics"]["per_mode"].as_array().unwrap() {
        assert_eq!(m["count"], 1000, "{m}");
        assert!(m["accuracy"].as_f64().unwrap() >= 0.99, "{m}");
        assert!(m["precision"].as_f64().unwrap() >= 0.95, "{m}");
        assert!(m["recall"].as_f64().unwrap() >= 0.95, "{m}");
        let cov = m["cov_ratio"].as_array().unwrap();
        assert!(cov.iter().all(|c| (0.8..=1.25).contains(&c.as_f64().unwrap())), "{m}");
    }
}

/// The conditional objective's label dropout: the null label's embedding row (row K) only
/// learns from rows whose label was dropped, so it moves with dropout and stays put without.
#[test]
fn conditional_objective_drops_labels_to_the_null_label() {
    let (arch, sched, _, data) = setup();
    let ArchConfig::Mlp(mut c) = arch else { unreachable!() };
    c.labels = Some(4);
    let arch = ArchConfig::Mlp(c);
    let prior = Prior::standard(4, 2);
    let init = init_weights(&arch, 5);
    let h = 16;
    let rows = |w: &dmc::tensor::Weights| {
        w["label_emb.weight"].data.chunks(h).map(|r| r.to_vec()).collect::<Vec<_>>()
    };
    let before = rows(&init);
    assert_eq!(before.len(), 5, "K + 1 rows");
    let run = |p: f64| {
        let cfg = TrainConfig {
            objective: Objective::Conditional,
            steps: 3,
            batch: 64,
            optim: OptimConfig { warmup: 1, ..Default::default() },
            label_dropout: p,
            seed: 11,
            prediction: Default::default(),
            sigma_data: None,
            state_loss: 0.0,
            min_snr_gamma: 0.0,
            x0_weighting: false,
            balance_modes: false,
            input_perturbation: 0.0,
        };
        let mut net = Denoiser::<f32>::new(&arch, &init).unwrap();
        rows(&train(&mut net, &sched, &prior, &data, &cfg, None, None, &mut |_, _| {}).unwrap().params)
    };
    let kept = run(0.0);
    assert_eq!(kept[4], before[4], "without dropout the null label must never be used");
    assert!((0..4).all(|l| kept[l] != before[l]), "every real label trains");
    let dropped = run(0.5);
    assert_ne!(dropped[4], before[4], "with dropout 0.5 some label must be dropped to the null label");
    assert!((0..4).all(|l| dropped[l] != before[l]));
}

/// docs/recipes.md: the normaliser is fitted on the training data, and the prior (`--prior geometric`
/// or `--prior empirical`) is built in normalised space with the label frequencies as weights.
#[test]
fn normaliser_and_prior_are_fitted_on_the_training_data_with_label_frequencies() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path();
    // three modes in 60 / 30 / 10 proportion around distinct centres
    let centres = [[4.0f64, -1.0], [-2.0, 3.0], [0.5, 8.0]];
    let (mut x, mut labels) = (Vec::new(), Vec::new());
    for i in 0..200usize {
        let l = if i % 10 < 6 {
            0
        } else if i % 10 < 9 {
            1
        } else {
            2
        };
        let (a, b) = ((i as f64 * 0.37).sin(), (i as f64 * 0.91).cos());
        x.extend([(centres[l][0] + 0.3 * a) as f32, (centres[l][1] + 0.7 * b) as f32]);
        labels.push(l as u32);
    }
    write_data(p, "u.safetensors", x.clone(), labels.clone(), 3);
    // the standard normaliser of these rows, in f64
    let n = labels.len() as f64;
    let mean: Vec<f64> =
        (0..2).map(|j| x.iter().skip(j).step_by(2).map(|&v| v as f64).sum::<f64>() / n).collect();
    let sd: Vec<f64> = (0..2)
        .map(|j| (x.iter().skip(j).step_by(2).map(|&v| (v as f64 - mean[j]).powi(2)).sum::<f64>() / n).sqrt())
        .collect();
    for prior in ["geometric", "empirical"] {
        let out = format!("{prior}.safetensors");
        let a = [
            "train",
            "--data",
            "u.safetensors",
            "--dim",
            "2",
            "--arch",
            "mlp",
            "--hidden",
            "8",
            "--blocks",
            "1",
            "--steps",
            "2",
            "--batch-size",
            "16",
            "--prior",
            prior,
            "-o",
            &out,
        ];
        let (code, _, err) = dmc(&a, p);
        assert_eq!(code, 0, "{prior}: {err}");
        let m = dmc::model::ModelFile::load(p.join(&out)).unwrap().model;
        for j in 0..2 {
            assert!(
                (m.normalizer.shift[j] as f64 - mean[j]).abs() < 1e-5,
                "{prior}: shift {:?}",
                m.normalizer.shift
            );
            assert!(
                (m.normalizer.scale[j] as f64 - sd[j]).abs() < 1e-5,
                "{prior}: scale {:?}",
                m.normalizer.scale
            );
        }
        let w = &m.prior.weights;
        assert!(
            w.iter().zip([0.6, 0.3, 0.1]).all(|(a, b)| (*a as f64 - b).abs() < 1e-6),
            "{prior}: weights {w:?}"
        );
        if prior == "empirical" {
            // per-mode means and scales of the normalised training rows
            for l in 0..3 {
                let mine: Vec<[f64; 2]> = x
                    .chunks(2)
                    .zip(&labels)
                    .filter(|(_, &ll)| ll == l as u32)
                    .map(|(r, _)| [(r[0] as f64 - mean[0]) / sd[0], (r[1] as f64 - mean[1]) / sd[1]])
                    .collect();
                let k = mine.len() as f64;
                let mu: Vec<f64> = (0..2).map(|j| mine.iter().map(|r| r[j]).sum::<f64>() / k).collect();
                let var =
                    (0..2).map(|j| mine.iter().map(|r| (r[j] - mu[j]).powi(2)).sum::<f64>() / k).sum::<f64>()
                        / 2.0;
                for (j, want) in mu.iter().enumerate() {
                    let got = m.prior.means[l * 2 + j] as f64;
                    assert!((got - want).abs() < 1e-4, "mode {l} mean {got} vs {want}");
                }
                let got = m.prior.sigmas[l] as f64;
                assert!((got - var.sqrt()).abs() < 1e-4, "mode {l} sigma {got} vs {}", var.sqrt());
            }
            assert_eq!(m.meta.prior["kind"], "empirical", "{}", m.meta.prior);
        }
    }
}

/// `--state-loss W`: the drive path loss joins every row's loss with weight W, for
/// every prediction type, so the first step's loss (before any update) is affine in W with a
/// positive slope; and a run with it stays deterministic.
#[test]
fn the_state_loss_joins_the_loss_with_its_weight() {
    use dmc::nn::TransformerConfig;
    let task = task_by_name("drive").unwrap();
    let mut data = task.generate(300, 7).unwrap();
    let norm = Normalizer::fit_standard(&data.x, 160).unwrap();
    norm.normalize_rows(&mut data.x);
    let arch = ArchConfig::Transformer(TransformerConfig {
        dim: 160,
        tokens: 20,
        width: 16,
        heads: 2,
        layers: 1,
        ratio: 2,
        time_dim: 16,
        ctx_dim: Some(28),
        ctx_layers: 1,
        cond_dim: None,
        labels: None,
    });
    let sched = Schedule::new(ScheduleKind::Linear, 100).unwrap();
    let mut ps = PriorSpec::new(9, 160, 2.0);
    ps.sigma = SigmaChoice::Given(0.5);
    let prior = Prior::build(&ps).unwrap();
    for prediction in [Prediction::X0, Prediction::Eps, Prediction::V, Prediction::Edm] {
        let run = |w: f64| {
            let cfg = TrainConfig {
                objective: Objective::Coupled,
                steps: 2,
                batch: 8,
                optim: OptimConfig::default(),
                label_dropout: 0.0,
                seed: 3,
                prediction,
                sigma_data: prediction.uses_sigma_data().then_some(SD),
                state_loss: w,
                min_snr_gamma: 0.0,
                x0_weighting: false,
                balance_modes: false,
                input_perturbation: 0.0,
            };
            let mut net = Denoiser::<f32>::new(&arch, &init_weights(&arch, 1)).unwrap();
            let st = StateLoss { task: task.as_ref(), normalizer: &norm };
            train_with(&mut net, &sched, &prior, &data, &cfg, Some(st), None, None, &mut |_, _| {}).unwrap()
        };
        let (l0, l1, l2) = (run(0.0).losses[0], run(1.0).losses[0], run(2.0).losses[0]);
        assert!(
            l1 > l0 + 1.0,
            "{prediction:?}: the path loss of an untrained network is metres: {l0} -> {l1}"
        );
        let (a, b) = (l1 - l0, l2 - l0);
        assert!((b - 2.0 * a).abs() <= 1e-6 * b.abs(), "{prediction:?}: W = 1 adds {a}, W = 2 adds {b}");
        let (r1, r2) = (run(1.0), run(1.0));
        assert_eq!(r1.losses, r2.losses);
        assert_eq!(r1.ema, r2.ema);
        assert_ne!(
            run(0.0).params,
            r1.params,
            "{prediction:?}: the state loss's gradient changes the update"
        );
    }
}

/// The y-space spread the `edm` cases of these tests are preconditioned for.
const SD: f64 = 1.7;

/// `--state-loss` on an `eps` / `v` / `edm` network: the loss is the task's state
/// loss of the `xhat_0` the output converts to, written here from the closed forms (`eps`:
/// `(x_t - m mu - s sigma f) / a`; `v`: `a (x_t - m mu) - s sigma f`; `edm`: `c_skip (x_t - m
/// mu) + c_out sigma f`), zero at the exact
/// training target, and its gradient with respect to the output matches central differences.
#[test]
fn the_state_loss_reads_eps_and_v_outputs_through_their_conversion() {
    use dmc::process::noise_to;
    use dmc::rng::PhiloxStream;
    use dmc::train::Conversion;
    for name in ["drive", "drive-states"] {
        let task = task_by_name(name).unwrap();
        let mut data = task.generate(12, 5).unwrap();
        let d = data.dim;
        let norm = Normalizer::fit_standard(&data.x, d).unwrap();
        norm.normalize_rows(&mut data.x);
        let st = StateLoss { task: task.as_ref(), normalizer: &norm };
        let sched = Schedule::new(ScheduleKind::Linear, 100).unwrap();
        let mut g = PhiloxStream::new(11, 0);
        let (w, sigma) = (1.5, 0.7);
        for (case, &(pred, t)) in [
            (Prediction::Eps, 4),
            (Prediction::Eps, 60),
            (Prediction::V, 4),
            (Prediction::V, 97),
            (Prediction::Edm, 50),
        ]
        .iter()
        .enumerate()
        {
            let i = case * 2;
            let x0: Vec<f64> = data.row(i).iter().map(|&v| v as f64).collect();
            let mu: Vec<f64> = (0..d).map(|_| g.normal()).collect();
            let eps: Vec<f64> = (0..d).map(|_| g.normal()).collect();
            let mut x_t = vec![0.0; d];
            noise_to(&sched, t, &x0, &mu, sigma, &eps, &mut x_t);
            let conv =
                Conversion { to_x0: pred.to_x0(&sched, t, SD).unwrap(), x_t: x_t.clone(), mu: &mu, sigma };
            let ctx = data.row_context(i);
            let loss = |f: &[f64], grad: &mut [f64]| st.row_loss(w, Some(&conv), f, &x0, ctx, grad);
            // at the exact target the output converts back to the row itself
            let mut target = vec![0.0; d];
            pred.target(&sched, t, &x0, &eps, sigma, SD, &mut target);
            let mut grad = vec![0.0; d];
            let at_target = loss(&target, &mut grad);
            assert!(at_target.abs() < 1e-9, "{name} {pred:?} t {t}: {at_target}");
            // elsewhere it is the task's loss of the closed-form xhat_0
            let f: Vec<f64> = target.iter().map(|&v| v + 0.3 * g.normal()).collect();
            let (a, s, m) = (sched.abar(t).sqrt(), (1.0 - sched.abar(t)).sqrt(), sched.shift_fraction(t));
            let mut xhat: Vec<f64> = (0..d)
                .map(|j| match pred {
                    Prediction::Eps => (x_t[j] - m * mu[j] - s * sigma * f[j]) / a,
                    Prediction::V => a * (x_t[j] - m * mu[j]) - s * sigma * f[j],
                    // c_skip = SD^2 a / (s^2 + a^2 SD^2), c_out = s SD / sqrt(s^2 + a^2 SD^2)
                    _ => {
                        let q = s * s + a * a * SD * SD;
                        SD * SD * a / q * (x_t[j] - m * mu[j]) + s * SD / q.sqrt() * sigma * f[j]
                    }
                })
                .collect();
            norm.denormalize_row_f64(&mut xhat);
            let mut x_ref = x0.clone();
            norm.denormalize_row_f64(&mut x_ref);
            let want = w * task.state_loss(&xhat, &x_ref, ctx, &mut vec![0.0; d]).unwrap();
            grad.iter_mut().for_each(|v| *v = 0.0);
            let got = loss(&f, &mut grad);
            assert!(want > 1e-3, "{name} {pred:?} t {t}: the perturbed output must move the path");
            assert!((got - want).abs() <= 1e-9 * want, "{name} {pred:?} t {t}: {got} vs {want}");
            let h = 1e-5;
            for j in [0, 1, d / 2, d - 1] {
                let (mut up, mut dn) = (f.clone(), f.clone());
                up[j] += h;
                dn[j] -= h;
                let fd = (loss(&up, &mut vec![0.0; d]) - loss(&dn, &mut vec![0.0; d])) / (2.0 * h);
                let tol = 1e-5 * (1.0 + fd.abs());
                assert!((grad[j] - fd).abs() <= tol, "{name} {pred:?} t {t} coord {j}: {} vs {fd}", grad[j]);
            }
        }
    }
}

/// The loss-weighting tests' run: `steps` steps of 32 rows, coupled, seed 4.
fn weighted_config(
    steps: usize,
    prediction: Prediction,
    min_snr_gamma: f64,
    x0_weighting: bool,
) -> TrainConfig {
    TrainConfig {
        objective: Objective::Coupled,
        steps,
        batch: 32,
        optim: OptimConfig { warmup: 2, ..Default::default() },
        label_dropout: 0.0,
        seed: 4,
        prediction,
        sigma_data: prediction.uses_sigma_data().then_some(SD),
        state_loss: 0.0,
        min_snr_gamma,
        x0_weighting,
        balance_modes: false,
        input_perturbation: 0.0,
    }
}

/// The error of resuming under `other` a run of `first` (the test setup, init seed 2)
/// checkpointed at step 3.
fn resume_refusal(first: &TrainConfig, other: &TrainConfig) -> String {
    let (arch, sched, prior, data) = setup();
    let dir = tempfile::tempdir().unwrap();
    let ck = dir.path().join("m.ckpt");
    let fresh = || Denoiser::<f32>::new(&arch, &init_weights(&arch, 2)).unwrap();
    let cp = Checkpointing { path: &ck, every: 3 };
    train(&mut fresh(), &sched, &prior, &data, first, None, Some(cp), &mut |_, _| {}).unwrap();
    let resumed = Some(Checkpoint::load(&ck).unwrap());
    let outcome = train(&mut fresh(), &sched, &prior, &data, other, resumed, None, &mut |_, _| {});
    outcome.err().expect("another configuration must not resume").to_string()
}

/// `--x0-weighting`: an x0 run is unchanged bit for bit, a v run trains on other weights (and
/// stays reproducible), and eps or a second weighting alongside it are refused by name.
#[test]
fn x0_weighting_changes_v_and_leaves_x0_alone() {
    let (arch, sched, prior, data) = setup();
    let cfg = |pred: Prediction, x0w: bool, gamma: f64| weighted_config(4, pred, gamma, x0w);
    let run = |c: &TrainConfig| {
        let mut net = Denoiser::<f32>::new(&arch, &init_weights(&arch, 2)).unwrap();
        train(&mut net, &sched, &prior, &data, c, None, None, &mut |_, _| {})
    };
    let x0 = run(&cfg(Prediction::X0, false, 0.0)).unwrap();
    let x0w = run(&cfg(Prediction::X0, true, 0.0)).unwrap();
    assert_eq!(x0.losses, x0w.losses);
    assert_eq!(x0.params, x0w.params, "x0 with --x0-weighting must be x0 bit for bit");
    let (v, vw) =
        (run(&cfg(Prediction::V, false, 0.0)).unwrap(), run(&cfg(Prediction::V, true, 0.0)).unwrap());
    // every v weight is sigma^2 (1 - abar_t) < 1 here (sigma <= 1)
    assert!(vw.losses[0] < v.losses[0], "{} vs {}", vw.losses[0], v.losses[0]);
    assert_ne!(v.params, vw.params);
    assert_eq!(vw.ema, run(&cfg(Prediction::V, true, 0.0)).unwrap().ema, "not reproducible");
    for (c, words) in [
        (cfg(Prediction::Eps, true, 0.0), &["--x0-weighting", "eps"][..]),
        (cfg(Prediction::V, true, 5.0), &["--x0-weighting", "--min-snr-gamma"][..]),
    ] {
        let e = run(&c).err().expect("refused").to_string();
        assert!(words.iter().all(|w| e.contains(w)), "{e}");
    }
}

/// `--min-snr-gamma` (Hang et al. 2023): each row's loss is weighted by its step's
/// Min-SNR weight. For `eps` a gamma above every step's SNR makes every weight 1, which must be
/// the unweighted run bit for bit; a real gamma lowers the loss (weights <= 1) and changes the
/// update; and the run stays reproducible and refuses to resume under another gamma.
#[test]
fn min_snr_weighting_weighs_each_row_by_its_step() {
    let (arch, sched, prior, data) = setup();
    let cfg = |pred: Prediction, gamma: f64| weighted_config(6, pred, gamma, false);
    let run = |c: &TrainConfig| {
        let mut net = Denoiser::<f32>::new(&arch, &init_weights(&arch, 2)).unwrap();
        train(&mut net, &sched, &prior, &data, c, None, None, &mut |_, _| {}).unwrap()
    };
    let top = (1..=sched.train_steps()).map(|t| sched.abar(t) / (1.0 - sched.abar(t))).fold(0.0, f64::max);
    let (plain, all_one) = (run(&cfg(Prediction::Eps, 0.0)), run(&cfg(Prediction::Eps, 2.0 * top)));
    assert_eq!(plain.params, all_one.params, "eps with every weight 1 must be the unweighted run");
    for pred in [Prediction::X0, Prediction::Eps, Prediction::V] {
        let (a, b) = (run(&cfg(pred, 0.0)), run(&cfg(pred, 5.0)));
        assert!(
            b.losses[0] < a.losses[0],
            "{pred:?}: weights <= 1 lower the loss: {} vs {}",
            b.losses[0],
            a.losses[0]
        );
        assert_ne!(a.params, b.params, "{pred:?}: the weighting changes the update");
        assert_eq!(b.ema, run(&cfg(pred, 5.0)).ema, "{pred:?}: not reproducible");
    }
    // the gamma is part of the stored configuration: another one does not resume
    let err = resume_refusal(&cfg(Prediction::X0, 5.0), &cfg(Prediction::X0, 2.0));
    assert!(err.contains("min_snr_gamma"), "{err}");
}

/// `--balance-modes`: the row sampler draws each mode alike and every row of a mode alike; off,
/// it is the plain uniform draw `floor(u n)` (so runs without it are unchanged); a balanced run
/// trains on other rows, stays reproducible, stores the flag (and leaves it out when off), and
/// is refused for the unimodal and conditional objectives, with an error naming the flag.
#[test]
fn balanced_mode_sampling_draws_every_mode_alike() {
    use dmc::rng::PhiloxStream;
    // 950 rows of mode 0, 50 of mode 2, none of mode 1
    let labels: Vec<u32> = (0..1000).map(|i| if i % 20 == 7 { 2 } else { 0 }).collect();
    let draws = 40_000;
    for balanced in [false, true] {
        let s = RowSampler::new(&labels, balanced);
        let (mut g, mut h) = (PhiloxStream::new(3, 9), PhiloxStream::new(3, 9));
        let mut per_row = vec![0usize; labels.len()];
        for _ in 0..draws {
            let i = s.draw(&mut g);
            per_row[i] += 1;
            if !balanced {
                assert_eq!(i, ((h.uniform() * 1000.0) as usize).min(999), "the plain draw changed");
            }
        }
        let rare: usize = (0..1000).filter(|i| labels[*i] == 2).map(|i| per_row[i]).sum();
        let (want, sd) = if balanced { (0.5, 0.0025) } else { (0.05, 0.0011) };
        let f = rare as f64 / draws as f64;
        assert!((f - want).abs() < 5.0 * sd, "balanced {balanced}: rare mode drawn {f}, want {want}");
        if balanced {
            // each of the 50 rare rows: 400 draws expected, sd 20
            let lo = (0..1000).filter(|i| labels[*i] == 2).map(|i| per_row[i]).min().unwrap();
            assert!(lo > 300, "a rare row drawn {lo} times");
        }
    }
    let (arch, sched, prior, data) = setup();
    let mut cfg = weighted_config(4, Prediction::X0, 0.0, false);
    let run = |c: &TrainConfig| {
        let mut net = Denoiser::<f32>::new(&arch, &init_weights(&arch, 2)).unwrap();
        train(&mut net, &sched, &prior, &data, c, None, None, &mut |_, _| {})
    };
    let plain = run(&cfg).unwrap();
    cfg.balance_modes = true;
    let bal = run(&cfg).unwrap();
    assert_ne!(plain.params, bal.params);
    assert_eq!(bal.params, run(&cfg).unwrap().params, "not reproducible");
    let stored = |c: &TrainConfig| serde_json::to_value(c).unwrap().get("balance_modes").cloned();
    assert_eq!(stored(&cfg), Some(serde_json::json!(true)));
    assert_eq!(stored(&TrainConfig { balance_modes: false, ..cfg.clone() }), None);
    let e = run(&TrainConfig { objective: Objective::Unimodal, ..cfg.clone() }).err().expect("refused");
    let e = e.to_string();
    assert!(e.contains("--balance-modes") && e.contains("coupled"), "{e}");
    // the coupled (and unbalanced) training draw is the row, the step, then the drop's uniform,
    // exactly as before balancing existed for the conditional objective
    for (objective, balanced) in
        [(Objective::Coupled, true), (Objective::Coupled, false), (Objective::Conditional, false)]
    {
        let s = RowSampler::new(&labels, balanced);
        let c = TrainConfig { objective, label_dropout: 0.3, balance_modes: balanced, ..cfg.clone() };
        let (mut g, mut h) = (PhiloxStream::new(5, 1), PhiloxStream::new(5, 1));
        for _ in 0..500 {
            let want_i = s.draw(&mut h);
            let want_t = 1 + h.index(100);
            let want_drop = h.uniform() < 0.3;
            assert_eq!(s.draw_training_row(&mut g, 100, &c), (want_i, want_t, want_drop), "{objective:?}");
        }
    }
}

/// `--balance-modes` with the conditional objective: the rows that keep their label are drawn
/// mode-balanced (every label trains alike), the rows whose label is dropped are drawn from the
/// data as it is (the unconditional branch keeps the data's mixture), the drop rate is the
/// label dropout; the run is reproducible, trains other weights than the unbalanced one and
/// stores the flag.
#[test]
fn balanced_conditional_training_keeps_the_data_mixture_for_the_null_label() {
    use dmc::rng::PhiloxStream;
    // a skewed data set: modes 0, 1, 3 in 70 / 25 / 5 %, mode 2 absent
    let labels: Vec<u32> =
        (0..1000).map(|i| [0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 1, 1, 1, 1, 1, 3][i % 20]).collect();
    let data_freq = [0.70, 0.25, 0.0, 0.05];
    let (arch, sched, _, data) = setup();
    let p = 0.2;
    let mut cfg = weighted_config(4, Prediction::X0, 0.0, false);
    (cfg.objective, cfg.label_dropout, cfg.balance_modes) = (Objective::Conditional, p, true);
    let s = RowSampler::new(&labels, true);
    let draws = 60_000usize;
    let (mut kept, mut dropped) = ([0usize; 4], [0usize; 4]);
    for step in 0..(draws / 100) as u32 {
        let mut g = PhiloxStream::new(17, step);
        for _ in 0..100 {
            let (i, t, drop) = s.draw_training_row(&mut g, 100, &cfg);
            assert!((1..=100).contains(&t));
            let l = labels[i] as usize;
            if drop {
                dropped[l] += 1;
            } else {
                kept[l] += 1;
            }
        }
    }
    let n_drop: usize = dropped.iter().sum();
    let n_kept = draws - n_drop;
    // binomial standard errors; 5 of them as the tolerance
    let within = |count: usize, n: usize, want: f64, what: &str| {
        let f = count as f64 / n as f64;
        let se = (want * (1.0 - want) / n as f64).sqrt();
        assert!((f - want).abs() <= 5.0 * se + 1e-12, "{what}: {f} against {want} (se {se})");
    };
    within(n_drop, draws, p, "the drop rate");
    for l in 0..4 {
        // label-kept rows: uniform over the three modes present
        within(kept[l], n_kept, if l == 2 { 0.0 } else { 1.0 / 3.0 }, &format!("kept rows of mode {l}"));
        // label-dropped rows: the data's frequencies
        within(dropped[l], n_drop, data_freq[l], &format!("dropped rows of mode {l}"));
    }
    // a training run: reproducible, other weights than unbalanced, the flag stored
    let ArchConfig::Mlp(mut c) = arch else { unreachable!() };
    c.labels = Some(4);
    let arch = ArchConfig::Mlp(c);
    let prior = Prior::standard(4, 2);
    let run = |c: &TrainConfig| {
        let mut net = Denoiser::<f32>::new(&arch, &init_weights(&arch, 2)).unwrap();
        train(&mut net, &sched, &prior, &data, c, None, None, &mut |_, _| {}).unwrap().params
    };
    let bal = run(&cfg);
    assert_eq!(bal, run(&cfg), "not reproducible");
    assert_ne!(bal, run(&TrainConfig { balance_modes: false, ..cfg.clone() }));
    assert_eq!(serde_json::to_value(&cfg).unwrap()["balance_modes"], serde_json::json!(true));
}

/// `--input-perturbation` (Ning et al. 2023): the network's input carries `eps + gamma xi`, its
/// target keeps `eps` (x0: the clean sample). A network whose output is zero has the loss of
/// its target alone, so its first loss must be the unperturbed run's bit for bit for every
/// prediction type (the target, and the rows, steps and noise drawn, are unchanged); a network
/// that reads its input must see other inputs (another loss, another update). The run stays
/// reproducible, stores gamma (and leaves it out at 0), refuses to resume under another one and
/// refuses a negative or non-finite gamma by its flag.
#[test]
fn input_perturbation_noises_the_input_and_keeps_the_target() {
    let (arch, sched, prior, data) = setup();
    let run = |c: &TrainConfig, weights: &dmc::tensor::Weights| {
        let mut net = Denoiser::<f32>::new(&arch, weights).unwrap();
        train(&mut net, &sched, &prior, &data, c, None, None, &mut |_, _| {})
    };
    let live = init_weights(&arch, 2);
    let mut silent = live.clone();
    for (name, t) in silent.iter_mut() {
        if name.starts_with("out_proj.") {
            t.data.iter_mut().for_each(|v| *v = 0.0);
        }
    }
    for pred in [Prediction::X0, Prediction::Eps, Prediction::V, Prediction::Edm] {
        let plain = weighted_config(3, pred, 0.0, false);
        let perturbed = TrainConfig { input_perturbation: 0.5, ..plain.clone() };
        let (a, b) = (run(&plain, &silent).unwrap(), run(&perturbed, &silent).unwrap());
        assert_eq!(a.losses[0], b.losses[0], "{pred:?}: the target must not carry the perturbation");
        let (a, b) = (run(&plain, &live).unwrap(), run(&perturbed, &live).unwrap());
        assert_ne!(a.losses[0], b.losses[0], "{pred:?}: the input must carry the perturbation");
        assert_ne!(a.params, b.params, "{pred:?}");
        assert_eq!(b.ema, run(&perturbed, &live).unwrap().ema, "{pred:?}: not reproducible");
    }
    let cfg = TrainConfig { input_perturbation: 0.1, ..weighted_config(6, Prediction::X0, 0.0, false) };
    let stored = |c: &TrainConfig| serde_json::to_value(c).unwrap().get("input_perturbation").cloned();
    assert_eq!(stored(&cfg), Some(serde_json::json!(0.1)));
    assert_eq!(stored(&TrainConfig { input_perturbation: 0.0, ..cfg.clone() }), None);
    let err = resume_refusal(&cfg, &TrainConfig { input_perturbation: 0.2, ..cfg.clone() });
    assert!(err.contains("input_perturbation"), "{err}");
    for bad in [-0.1, f64::NAN, f64::INFINITY] {
        let e = run(&TrainConfig { input_perturbation: bad, ..cfg.clone() }, &live).err().expect("refused");
        assert!(e.to_string().contains("--input-perturbation"), "{bad}: {e}");
    }
}
