//! `dmc distill` end to end on toy2d: a tiny teacher distilled 8 -> 2 steps runs, records its
//! steps and sampler, samples with no flags, and is deterministic across thread counts and
//! across a round interrupted and resumed (bit for bit); bad requests are refused in one line.

use std::path::Path;

use crate::common::cli::{dmc, ok};
use dmc::model::{ModelFile, SamplingMeta};
use dmc::process::{Prediction, SamplerKind};
use dmc::schedule::Spacing;

const INIT: [&str; 12] = [
    "init",
    "--arch",
    "mlp",
    "--dim",
    "2",
    "--hidden",
    "16",
    "--blocks",
    "1",
    "--modes",
    "4",
    "--train-steps",
];

/// A tiny teacher in `dir`: an eps network of T = 64 (the conversion of a non-x0 teacher is
/// exercised), `extra` flags added.
fn teacher(dir: &Path, extra: &[&str]) {
    let mut a = INIT.to_vec();
    a.extend(["64", "--prediction", "eps", "--seed", "5", "-o", "t.safetensors"]);
    a.extend(extra);
    ok(&a, dir);
}

const DISTILL: [&str; 16] = [
    "distill",
    "--teacher",
    "t.safetensors",
    "--task",
    "toy2d",
    "-n",
    "300",
    "--from",
    "8",
    "--to",
    "2",
    "--steps",
    "6",
    "--batch-size",
    "24",
    "--lr=1e-3",
];

fn distill(dir: &Path, extra: &[&str]) -> String {
    let mut a = DISTILL.to_vec();
    a.extend(["-o", "s.safetensors"]);
    a.extend(extra);
    let (code, _, err) = dmc(&a, dir);
    assert_eq!(code, 0, "dmc {a:?}: {err}");
    err
}

fn read(dir: &Path, f: &str) -> Vec<u8> {
    std::fs::read(dir.join(f)).unwrap_or_else(|e| panic!("{f}: {e}"))
}

#[test]
fn a_distilled_student_records_its_sampler_and_is_deterministic() {
    let (a, b) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    teacher(a.path(), &[]);
    teacher(b.path(), &[]);
    let err = distill(a.path(), &["--threads", "1"]);
    assert!(err.contains("round 1/2: 8 -> 4 steps") && err.contains("round 2/2: 4 -> 2 steps"), "{err}");
    distill(b.path(), &["--threads", "2"]);
    for f in ["s.safetensors", "s.steps4.safetensors", "s.steps2.safetensors", "s.loss.csv"] {
        assert_eq!(read(a.path(), f), read(b.path(), f), "{f} differs between --threads 1 and 2");
    }
    assert_eq!(read(a.path(), "s.safetensors"), read(a.path(), "s.steps2.safetensors"));

    let t = ModelFile::load(a.path().join("t.safetensors")).unwrap().model;
    let s4 = ModelFile::load(a.path().join("s.steps4.safetensors")).unwrap().model;
    let s = ModelFile::load(a.path().join("s.safetensors")).unwrap().model;
    assert_eq!(s.meta.distilled_steps, Some(2));
    assert_eq!(s4.meta.distilled_steps, Some(4));
    let rec = SamplingMeta {
        sampler: Some(SamplerKind::Ddim),
        steps: Some(2),
        spacing: Some(Spacing::Trailing),
        eta_ddim: Some(0.0),
    };
    assert_eq!(s.meta.sampling, Some(rec));
    assert_eq!((s.meta.prediction, t.meta.prediction), (Prediction::V, Prediction::Eps));
    assert_eq!(
        (s.prior.clone(), s.normalizer.clone(), s.meta.arch.clone()),
        (t.prior.clone(), t.normalizer.clone(), t.meta.arch.clone())
    );
    assert_ne!(s.weights, t.weights, "the student did not train");
    assert_ne!(s.weights, s4.weights);
    let tr = s.meta.training.as_ref().unwrap();
    assert_eq!(
        (tr["distilled"]["from_steps"].as_u64(), tr["distilled"]["to_steps"].as_u64()),
        (Some(4), Some(2))
    );
    let csv = String::from_utf8(read(a.path(), "s.loss.csv")).unwrap();
    assert_eq!(csv.lines().count(), 1 + 2 * 6, "{csv}");

    // sampled with no flags: the recorded chain, said once, the same bits as the flags by hand
    let p = a.path();
    let (code, _, err) =
        dmc(&["sample", "--model", "s.safetensors", "-n", "8", "--backend", "cpu", "-o", "x.safetensors"], p);
    assert_eq!(code, 0, "{err}");
    let line = "sampler: ddim, 2 steps, trailing, eta_ddim 0 (recorded in the model; --sampler/--steps/--spacing/--eta-ddim override)";
    assert_eq!(err.lines().filter(|l| *l == line).count(), 1, "{err}");
    assert!(err.contains("x 2 steps"), "{err}");
    let by_hand = [
        "sample",
        "--model",
        "s.safetensors",
        "-n",
        "8",
        "--backend",
        "cpu",
        "-o",
        "y.safetensors",
        "--sampler",
        "ddim",
        "--steps",
        "2",
        "--spacing",
        "trailing",
        "--eta-ddim",
        "0",
    ];
    let (code, _, err) = dmc(&by_hand, p);
    assert_eq!(code, 0, "{err}");
    assert!(!err.contains("recorded in the model"), "{err}");
    let samples = |f: &str| {
        let b = read(p, f);
        let st = safetensors::SafeTensors::deserialize(&b).unwrap();
        st.tensor("samples").unwrap().data().to_vec()
    };
    assert_eq!(samples("x.safetensors"), samples("y.safetensors"));
    let x: Vec<f32> =
        samples("x.safetensors").chunks_exact(4).map(|c| f32::from_le_bytes(c.try_into().unwrap())).collect();
    assert!(x.iter().all(|v| v.is_finite()), "{x:?}");

    // a round interrupted after its checkpoint and resumed ends with the same bits: first in
    // round 1 (only its step-4 checkpoint left), then in round 2 (round 1's student and round
    // 2's step-4 checkpoint left)
    let c = tempfile::tempdir().unwrap();
    let c = c.path();
    teacher(c, &[]);
    distill(c, &["--checkpoint-every", "4"]);
    assert_eq!(
        read(c, "s.safetensors"),
        read(a.path(), "s.safetensors"),
        "checkpointing changed the weights"
    );
    for f in ["s.safetensors", "s.steps4.safetensors", "s.steps2.safetensors", "s.steps2.ckpt"] {
        std::fs::remove_file(c.join(f)).unwrap();
    }
    let err = distill(c, &["--checkpoint-every", "4", "--resume", "--threads", "2"]);
    assert!(err.contains("round 1/2: 8 -> 4 steps: 6 steps (resumed at step 4)"), "{err}");
    assert_eq!(read(c, "s.safetensors"), read(a.path(), "s.safetensors"), "resumed in round 1");
    assert_eq!(read(c, "s.loss.csv"), read(a.path(), "s.loss.csv"));
    for f in ["s.safetensors", "s.steps2.safetensors"] {
        std::fs::remove_file(c.join(f)).unwrap();
    }
    let err = distill(c, &["--checkpoint-every", "4", "--resume"]);
    assert!(err.contains("round 1/2: 8 -> 4 steps: done before"), "{err}");
    assert!(err.contains("round 2/2: 4 -> 2 steps: 6 steps (resumed at step 4)"), "{err}");
    assert_eq!(read(c, "s.safetensors"), read(a.path(), "s.safetensors"), "resumed in round 2");

    // a run to 4 steps, continued to 2: the first round is reused, the end is the same
    let e = tempfile::tempdir().unwrap();
    let e = e.path();
    teacher(e, &[]);
    let mut to4 = DISTILL.to_vec();
    to4[10] = "4";
    to4.extend(["-o", "s.safetensors"]);
    ok(&to4, e);
    assert_eq!(read(e, "s.safetensors"), read(a.path(), "s.steps4.safetensors"));
    let err = distill(e, &["--resume"]);
    assert!(err.contains("round 1/2: 8 -> 4 steps: done before"), "{err}");
    assert_eq!(read(e, "s.safetensors"), read(a.path(), "s.safetensors"));

    // another configuration does not take this run's files
    let mut other = DISTILL.to_vec();
    other.extend(["-o", "s.safetensors", "--resume", "--seed", "9"]);
    let (code, _, err) = dmc(&other, c);
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("s.steps4.safetensors") && err.contains("another distillation"), "{err}");
    std::fs::remove_file(c.join("s.steps4.safetensors")).unwrap();
    let (code, _, err) = dmc(&other, c);
    assert_eq!(code, 1, "{err}");
    assert!(err.contains("--resume") && err.contains("seed"), "{err}");
}

#[test]
fn conditional_and_unimodal_teachers_distil_too() {
    let d = tempfile::tempdir().unwrap();
    let p = d.path();
    // a conditional teacher (labels; x0 student)
    teacher(p, &["--labels", "4"]);
    let mut a = DISTILL[..11].to_vec();
    a.extend(["--steps", "2", "--batch-size", "8", "--prediction", "x0", "-o", "c.safetensors"]);
    let (code, _, err) = dmc(&a, p);
    assert_eq!(code, 0, "{err}");
    assert!(err.contains("(conditional, eps)"), "{err}");
    let c = ModelFile::load(p.join("c.safetensors")).unwrap().model;
    assert_eq!((c.meta.prediction, c.meta.arch.labels()), (Prediction::X0, Some(4)));
    ok(
        &[
            "sample",
            "--model",
            "c.safetensors",
            "--method",
            "cfg",
            "--guidance-scale",
            "2",
            "-n",
            "4",
            "--backend",
            "cpu",
            "-o",
            "c.npy",
        ],
        p,
    );
    // a unimodal teacher from dmc train
    let t = [
        "train",
        "--task",
        "toy2d",
        "--objective",
        "unimodal",
        "--steps",
        "2",
        "--batch-size",
        "8",
        "-n",
        "64",
    ];
    let mut tr = t.to_vec();
    tr.extend([
        "--train-steps",
        "64",
        "--arch",
        "mlp",
        "--hidden",
        "16",
        "--blocks",
        "1",
        "-o",
        "u.safetensors",
    ]);
    ok(&tr, p);
    let (code, _, err) = dmc(
        &[
            "distill",
            "--teacher",
            "u.safetensors",
            "--from",
            "4",
            "--to",
            "2",
            "--steps",
            "2",
            "--batch-size",
            "8",
            "-o",
            "us.safetensors",
        ],
        p,
    );
    assert_eq!(code, 0, "{err}");
    assert!(err.contains("(unimodal, v)"), "{err}");
    ok(
        &[
            "sample",
            "--model",
            "us.safetensors",
            "--method",
            "unimodal",
            "-n",
            "4",
            "--backend",
            "cpu",
            "-o",
            "u.npy",
        ],
        p,
    );
}

#[test]
fn a_context_teacher_distils_the_same_on_any_thread_count() {
    let d = tempfile::tempdir().unwrap();
    let p = d.path();
    let init = [
        "init",
        "--arch",
        "transformer",
        "--dim",
        "160",
        "--tokens",
        "8",
        "--width",
        "16",
        "--heads",
        "2",
        "--layers",
        "1",
        "--ctx-dim",
        "28",
        "--modes",
        "9",
        "--train-steps",
        "64",
        "-o",
        "tf.safetensors",
    ];
    ok(&init, p);
    let run = |out: &str, threads: &str| {
        ok(
            &[
                "distill",
                "--teacher",
                "tf.safetensors",
                "--task",
                "drive",
                "-n",
                "40",
                "--from",
                "4",
                "--to",
                "2",
                "--steps",
                "3",
                "--batch-size",
                "6",
                "--threads",
                threads,
                "-o",
                out,
            ],
            p,
        );
        read(p, out)
    };
    assert_eq!(run("a.safetensors", "1"), run("b.safetensors", "2"));
    let s = ModelFile::load(p.join("a.safetensors")).unwrap().model;
    assert_eq!((s.meta.distilled_steps, s.meta.arch.ctx_dim()), (Some(2), Some(28)));
}

#[test]
fn bad_requests_are_one_line_usage_errors_and_write_nothing() {
    let d = tempfile::tempdir().unwrap();
    let p = d.path();
    teacher(p, &[]);
    let base = [
        "distill",
        "--teacher",
        "t.safetensors",
        "--task",
        "toy2d",
        "-n",
        "64",
        "--steps",
        "2",
        "-o",
        "s.safetensors",
    ];
    for (extra, what) in [
        (&["--from", "8", "--to", "3"][..], "power of two"),
        (&["--from", "12", "--to", "2"][..], "power of two"),
        (&["--from", "8", "--to", "2", "--spacing", "linspace"][..], "every other point"),
        (&["--from", "128", "--to", "2"][..], "T = 64"),
        (&["--from", "8", "--to", "8"][..], "below"),
        (&["--from", "8", "--to", "2", "--checkpoint-every", "0"][..], "--checkpoint-every"),
    ] {
        let mut a = base.to_vec();
        a.extend(extra);
        let (code, _, err) = dmc(&a, p);
        assert_eq!(code, 2, "{extra:?}: {err}");
        assert!(err.contains(what) && err.trim().lines().count() == 1, "{extra:?}: {err}");
        assert!(!p.join("s.safetensors").exists() && !p.join("s.steps4.safetensors").exists());
    }
    // clap's own refusal of a prediction type a student cannot have
    let mut a = base.to_vec();
    a.extend(["--from", "8", "--to", "2", "--prediction", "eps"]);
    let (code, _, err) = dmc(&a, p);
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("'eps'") && err.contains("v, x0"), "{err}");
    let (code, _, err) =
        dmc(&["distill", "--teacher", "none.safetensors", "--to", "2", "-o", "s.safetensors"], p);
    assert_eq!(code, 1, "{err}");
    assert!(err.contains("none.safetensors"), "{err}");
    // the teacher names no task and none is given
    let (code, _, err) =
        dmc(&["distill", "--teacher", "t.safetensors", "--from", "8", "--to", "2", "-o", "s.safetensors"], p);
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("--task"), "{err}");
}
