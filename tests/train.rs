//! Issue #4: training — resume is bit-identical, the toy2d recipe learns controllable modes,
//! bad data gets clear errors.

mod cli_common;
use cli_common::dmc;

use std::path::Path;

use dmc::data::Dataset;
use dmc::model::Normalizer;
use dmc::nn::{init_weights, ArchConfig, Denoiser, MlpConfig};
use dmc::prior::{Prior, PriorSpec, SigmaChoice};
use dmc::schedule::{Schedule, ScheduleKind};
use dmc::task::task_by_name;
use dmc::train::checkpoint::Checkpoint;
use dmc::train::optim::OptimConfig;
use dmc::train::{train, Checkpointing, Objective, TrainConfig};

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
/// honestly: the full recipe's numbers are in the README).
#[test]
fn toy2d_coupled_controls_every_mode_and_beats_unimodal_on_spurious_samples() {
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
    }
    let (sc, su) = (c["spurious_rate"].as_f64().unwrap(), u["spurious_rate"].as_f64().unwrap());
    eprintln!("spurious: coupled {sc}, unimodal {su}");
    assert!(sc < su, "coupled spurious {sc} vs unimodal {su}");
    // unimodal has no control: its accuracy is about the mode frequencies
    assert!(u["accuracy"].as_f64().unwrap() < 0.5);
}

/// The model embedded in the binary is the trained toy2d recipe: every mode is controllable.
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
    }
    let meta = dmc::model::ModelFile::from_bytes(
        &std::fs::read(concat!(env!("CARGO_MANIFEST_DIR"), "/assets/default-toy2d.safetensors")).unwrap(),
    )
    .unwrap()
    .model
    .meta;
    assert_eq!(meta.task.as_deref(), Some("toy2d"));
    assert!(meta.training.is_some());
}
