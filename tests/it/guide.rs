//! docs/guide.md walked on a data set this test writes (not a built-in task): every `$ dmc ...`
//! command of the guide runs in order, at smaller sizes, on the guide's file names, and what the
//! guide says of the results holds (the model records the data's D and modes, the evaluation
//! compares against the file's rows, the merged shards equal the unsharded job byte for byte).

use std::path::Path;

use crate::common::cli::dmc;
use dmc::data::Dataset;

/// Three modes of planar trajectories of 20 points, `[x_1, y_1, ..., x_20, y_20]` (D = 40):
/// turning left, going straight and turning right, each with its own speed and noise.
fn trajectories(n: usize, seed: u64) -> Dataset {
    let mut r = seed.wrapping_mul(0x9e37_79b9_7f4a_7c15) | 1;
    let mut unit = || {
        r ^= r << 13;
        r ^= r >> 7;
        r ^= r << 17;
        (r >> 11) as f64 / (1u64 << 53) as f64
    };
    let (mut x, mut labels) = (Vec::with_capacity(n * 40), Vec::with_capacity(n));
    for i in 0..n {
        // unequal mode frequencies: 50%, 30%, 20%
        let l = match i % 10 {
            0..=4 => 1u32,
            5..=7 => 0,
            _ => 2,
        };
        let turn = [0.08, 0.0, -0.08][l as usize] * (1.0 + 0.3 * (unit() - 0.5));
        let speed = 1.0 + 0.2 * (unit() - 0.5);
        let (mut px, mut py, mut heading) = (0.0f64, 0.0f64, 0.0f64);
        for _ in 0..20 {
            heading += turn;
            px += speed * heading.cos();
            py += speed * heading.sin();
            x.push((px + 0.05 * (unit() - 0.5)) as f32);
            x.push((py + 0.05 * (unit() - 0.5)) as f32);
        }
        labels.push(l);
    }
    let mut d = Dataset::new(40, x, labels, 3);
    d.label_names = vec!["left".into(), "straight".into(), "right".into()];
    d
}

/// The `$ dmc ...` command lines of the guide's console blocks, in order.
fn guide_commands() -> Vec<String> {
    let text = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/docs/guide.md")).unwrap();
    let mut out = Vec::new();
    let mut console = false;
    for line in text.lines() {
        if line.starts_with("```") {
            console = line == "```console";
            continue;
        }
        if let Some(cmd) = line.strip_prefix("$ dmc ").filter(|_| console) {
            out.push(cmd.to_string());
        }
    }
    out
}

/// The guide's sizes, made small: (what the guide says, what the test runs).
fn small(cmd: &str) -> Vec<String> {
    let sub = cmd.split_whitespace().next().unwrap_or("");
    let mut words: Vec<String> = cmd.split_whitespace().map(String::from).collect();
    for i in 1..words.len() {
        let smaller = match (sub, words[i - 1].as_str(), words[i].as_str()) {
            ("train", "--steps", _) => Some("150"),
            ("train", "--hidden", _) => Some("32"),
            ("train", "--batch-size", _) => Some("64"),
            ("eval" | "sample", "--steps", _) => Some("8"),
            ("eval", "--per-mode", _) => Some("40"),
            ("sample", "-n", _) => Some("90"),
            _ => None,
        };
        if let Some(v) = smaller {
            words[i] = v.to_string();
        }
    }
    words
}

#[test]
fn the_guide_runs_on_data_of_ones_own() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path();
    trajectories(900, 1).save(p.join("train.safetensors")).unwrap();
    trajectories(300, 2).save(p.join("test.safetensors")).unwrap();
    std::fs::create_dir_all(p.join("shards")).unwrap();
    let commands = guide_commands();
    let subs: Vec<&str> = commands.iter().map(|c| c.split_whitespace().next().unwrap()).collect();
    for want in ["prior", "train", "eval", "sample", "merge"] {
        assert!(subs.contains(&want), "the guide has no `dmc {want}`");
    }
    for cmd in &commands {
        let args = small(cmd);
        let args: Vec<&str> = args.iter().map(String::as_str).collect();
        let (code, out, err) = dmc(&args, p);
        assert_eq!(code, 0, "docs/guide.md: `dmc {cmd}` failed:\n{err}");
        match args[0] {
            "prior" => assert!(out.contains("Bayes error"), "{out}"),
            "train" => {
                let m = dmc::model::ModelFile::load(p.join("model.safetensors")).unwrap().model;
                assert_eq!((m.meta.arch.dim(), m.prior.k), (40, 3), "the model takes the data's D and modes");
                assert_eq!(m.meta.label_names, ["left", "straight", "right"]);
            }
            "eval" => {
                // every mode sampled, the data row scored, a sample's label its nearest row's
                assert!(out.contains("data:") && out.contains("\ndata "), "{out}");
                for name in ["left", "straight", "right"] {
                    assert!(out.contains(name), "{out}");
                }
            }
            _ => {}
        }
    }
    assert!(commands.len() >= 7, "{} commands in the guide", commands.len());
    let bytes = |f: &str| std::fs::read(p.join(f)).unwrap_or_else(|e| panic!("{f}: {e}"));
    assert!(
        bytes("merged.safetensors") == bytes("samples.safetensors"),
        "the merged shards differ from one run"
    );
}

#[test]
fn evaluating_on_ones_own_data_scores_against_its_rows() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path();
    trajectories(600, 3).save(p.join("train.safetensors")).unwrap();
    trajectories(200, 4).save(p.join("test.safetensors")).unwrap();
    let ok = |args: &[&str]| {
        let (code, out, err) = dmc(args, p);
        assert_eq!(code, 0, "dmc {args:?}: {err}");
        out
    };
    ok(&[
        "train",
        "--data",
        "train.safetensors",
        "--arch",
        "mlp",
        "--hidden",
        "32",
        "--blocks",
        "2",
        "--steps",
        "100",
        "-o",
        "m.safetensors",
    ]);
    let json = ok(&[
        "eval",
        "--model",
        "m.safetensors",
        "--data",
        "test.safetensors",
        "--per-mode",
        "30",
        "--steps",
        "5",
        "--json",
    ]);
    let v: serde_json::Value = serde_json::from_str(json.trim()).unwrap();
    let m = &v["metrics"];
    assert_eq!(m["task"], "data");
    assert_eq!(m["samples"], 90);
    // the data row: the file's odd rows, labelled by their nearest even row: the modes are apart
    let reference = &m["reference"];
    assert!(reference["accuracy"].as_f64().unwrap() > 0.95, "{reference}");
    // refused: classifier guidance (no classifier), a file that does not fit the model, --task with --data
    let (code, _, err) =
        dmc(&["eval", "--model", "m.safetensors", "--data", "test.safetensors", "--method", "cg"], p);
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("--method cg") && err.trim().lines().count() == 1, "{err}");
    Dataset::new(2, vec![0.0; 20], vec![0, 1, 0, 1, 0, 1, 0, 1, 0, 1], 2)
        .save(p.join("other.safetensors"))
        .unwrap();
    let (code, _, err) = dmc(&["eval", "--model", "m.safetensors", "--data", "other.safetensors"], p);
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("does not fit"), "{err}");
    let (code, _, err) = dmc(&["eval", "--task", "toy2d", "--data", "test.safetensors"], p);
    assert_eq!(code, 2, "{err}");
    assert!(Path::new(&p.join("test.safetensors")).exists());
}
