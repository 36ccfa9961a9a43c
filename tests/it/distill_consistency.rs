//! `dmc distill --method consistency` end to end on toy2d: a tiny teacher's 8-step chain
//! distilled into a 2-step consistency student runs in one round, records the consistency
//! sampler, samples with no flags as the same flags by hand do, and is deterministic across
//! thread counts and across an interrupted and resumed round (bit for bit); requests whose
//! student grid is not on the teacher's are refused in one line, before training.

use std::path::Path;

use crate::common::cli::{dmc, ok};
use dmc::model::{ModelFile, SamplingMeta};
use dmc::process::SamplerKind;
use dmc::schedule::Spacing;

fn teacher(dir: &Path) {
    let a = [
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
        "64",
        "--prediction",
        "eps",
        "--seed",
        "5",
        "-o",
        "t.safetensors",
    ];
    ok(&a, dir);
}

const DISTILL: [&str; 18] = [
    "distill",
    "--teacher",
    "t.safetensors",
    "--method",
    "consistency",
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

fn samples(dir: &Path, f: &str) -> Vec<u8> {
    let b = read(dir, f);
    let st = safetensors::SafeTensors::deserialize(&b).unwrap();
    st.tensor("samples").unwrap().data().to_vec()
}

#[test]
fn a_consistency_student_records_its_sampler_and_is_deterministic() {
    let (a, b) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let (pa, pb) = (a.path(), b.path());
    teacher(pa);
    teacher(pb);
    let err = distill(pa, &["--threads", "1"]);
    assert!(err.contains("consistency-distilling") && err.contains("one round of 6 steps"), "{err}");
    assert!(err.contains("round 1/1: 8 -> 2 steps"), "{err}");
    distill(pb, &["--threads", "2"]);
    for f in ["s.safetensors", "s.steps2.safetensors", "s.loss.csv"] {
        assert_eq!(read(pa, f), read(pb, f), "{f} differs between --threads 1 and 2");
    }
    let t = ModelFile::load(pa.join("t.safetensors")).unwrap().model;
    let s = ModelFile::load(pa.join("s.safetensors")).unwrap().model;
    assert_eq!(s.meta.distilled_steps, Some(2));
    let rec = SamplingMeta {
        sampler: Some(SamplerKind::Consistency),
        steps: Some(2),
        spacing: Some(Spacing::Trailing),
        eta_ddim: None,
    };
    assert_eq!(s.meta.sampling, Some(rec));
    assert_ne!(s.weights, t.weights, "the student did not train");
    let round = &s.meta.training.as_ref().unwrap()["round"]["distill"];
    assert_eq!(round["method"], "consistency", "{round}");

    // a progressive run of the same flags is another student
    let c = tempfile::tempdir().unwrap();
    teacher(c.path());
    let mut pd: Vec<&str> =
        DISTILL.iter().copied().filter(|a| *a != "--method" && *a != "consistency").collect();
    pd.extend(["-o", "s.safetensors"]);
    ok(&pd, c.path());
    assert_ne!(read(c.path(), "s.safetensors"), read(pa, "s.safetensors"));

    // no flags: the recorded chain, said once, the same bits as the flags by hand
    let (code, _, err) = dmc(
        &["sample", "--model", "s.safetensors", "-n", "8", "--backend", "cpu", "-o", "x.safetensors"],
        pa,
    );
    assert_eq!(code, 0, "{err}");
    assert_eq!(
        err.lines().filter(|l| l.starts_with("sampler: consistency, 2 steps, trailing")).count(),
        1,
        "{err}"
    );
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
        "consistency",
        "--steps",
        "2",
        "--spacing",
        "trailing",
    ];
    let (code, _, err) = dmc(&by_hand, pa);
    assert_eq!(code, 0, "{err}");
    assert!(!err.contains("recorded in the model"), "{err}");
    assert_eq!(samples(pa, "x.safetensors"), samples(pa, "y.safetensors"));

    // interrupted after its step-4 checkpoint and resumed: the same bits
    let r = tempfile::tempdir().unwrap();
    let r = r.path();
    teacher(r);
    distill(r, &["--checkpoint-every", "4"]);
    assert_eq!(read(r, "s.safetensors"), read(pa, "s.safetensors"), "checkpointing changed the weights");
    for f in ["s.safetensors", "s.steps2.safetensors"] {
        std::fs::remove_file(r.join(f)).unwrap();
    }
    let err = distill(r, &["--checkpoint-every", "4", "--resume", "--threads", "2"]);
    assert!(err.contains("round 1/1: 8 -> 2 steps: 6 steps (resumed at step 4)"), "{err}");
    assert_eq!(read(r, "s.safetensors"), read(pa, "s.safetensors"), "resumed");
    assert_eq!(read(r, "s.loss.csv"), read(pa, "s.loss.csv"));
}

#[test]
fn a_student_grid_off_the_teachers_is_refused_before_training() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path();
    teacher(p);
    for (from, to, words) in
        [("8", "3", &["--from 8", "multiple of --to 3"][..]), ("8", "8", &["--to 8", "below"][..])]
    {
        let mut a = DISTILL.to_vec();
        a[10] = from;
        a[12] = to;
        a.extend(["-o", "s.safetensors"]);
        let (code, _, err) = dmc(&a, p);
        assert_eq!(code, 2, "{from} -> {to}: {err}");
        assert_eq!(err.lines().count(), 1, "{err}");
        assert!(words.iter().all(|w| err.contains(w)), "{from} -> {to}: {err}");
        assert!(!p.join("s.safetensors").exists());
    }
}
