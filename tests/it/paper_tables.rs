//! The paper's three tables: each `scripts/paper-table-N.sh` runs end to end at a
//! tiny budget (two training steps, one scene, two sampling steps), so the pipeline cannot rot,
//! and `dmc bench --from` of its lines is the table docs/results/paper-tables.md shows: every model and method of the
//! paper's rows, the controllability set for Table II, one line per (model, maze) for Table III.
//! The numbers at this budget mean nothing; the structure is the point.

use crate::common::cli::ok;
use dmc::eval::HELD_OUT_SEED;
use dmc::task::task_by_name;

use std::path::Path;
use std::process::Command;

/// Run `scripts/NAME MODELS` from the repository root at the tiny budget (`env` overrides a
/// knob; an empty value unsets it, so the script's default holds); its stdout lines.
fn run_script(name: &str, models: &Path, env: &[(&str, &str)]) -> Vec<serde_json::Value> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let mut c = Command::new("bash");
    c.arg(root.join("scripts").join(name)).arg(models).current_dir(root);
    let tiny = [
        ("DMC", env!("CARGO_BIN_EXE_dmc")),
        ("TRAIN_STEPS", "2"),
        ("TRAIN_N", "400"),
        ("TRAIN_ARGS", "--batch-size 4"),
        ("SCENES", "1"),
        ("K", "1"),
        ("STEPS", "2"),
        ("HELD_OUT", "300"),
    ];
    for (k, v) in tiny.iter().filter(|(k, _)| env.iter().all(|(e, _)| e != k)) {
        c.env(k, v);
    }
    for (k, v) in env {
        match v.is_empty() {
            true => c.env_remove(k),
            false => c.env(k, v),
        };
    }
    let o = c.output().unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{name}: {err}");
    String::from_utf8_lossy(&o.stdout)
        .lines()
        .map(|l| serde_json::from_str(l).unwrap_or_else(|e| panic!("{name}: `{l}`: {e}")))
        .collect()
}

/// The table rows of `lines` (`dmc bench --from`), without the header and the data row.
fn table(lines: &[serde_json::Value], dir: &Path) -> (Vec<Vec<String>>, String) {
    let file = dir.join("lines.jsonl");
    let text: Vec<String> = lines.iter().map(|l| l.to_string()).collect();
    std::fs::write(&file, text.join("\n")).unwrap();
    let out = ok(&["bench", "--from", file.to_str().unwrap()], dir);
    let rows = out
        .lines()
        .skip(2)
        .filter(|l| l.starts_with("| ") && !l.starts_with("| data"))
        .map(|l| l.trim_matches('|').split('|').map(|c| c.trim().to_string()).collect())
        .collect();
    (rows, out)
}

/// (method, model) of each row, and the table's header cells.
fn methods_and_models(rows: &[Vec<String>]) -> Vec<(String, String)> {
    rows.iter().map(|r| (r[0].clone(), r[1].clone())).collect()
}

fn expect_drive_rows(rows: &[Vec<String>]) {
    let coupled =
        ["drive-d0.5", "drive-d1", "drive-d2", "drive-d4", "drive-em", "drive-d2-s1", "drive-d4-s1"];
    let mut want: Vec<(String, String)> =
        coupled.iter().map(|m| ("coupled".to_string(), m.to_string())).collect();
    want.push(("unimodal".into(), "drive-uni".into()));
    want.extend((0..5).map(|_| ("cg".to_string(), "drive-uni".to_string())));
    want.push(("conditional".into(), "drive-cond".into()));
    want.extend((0..7).map(|_| ("cfg".to_string(), "drive-cond".to_string())));
    assert_eq!(methods_and_models(rows), want);
    let scales: Vec<&str> = rows.iter().map(|r| r[2].as_str()).collect();
    let mut expect = vec!["-"; 8];
    expect.extend(["1", "10", "100", "300", "1000", "-", "0.5", "0.7", "0.8", "0.9", "1", "1.05", "1.1"]);
    assert_eq!(scales, expect);
}

#[test]
fn table_one_and_two_run_every_prior_and_method_of_the_paper() {
    let dir = tempfile::tempdir().unwrap();
    let models = dir.path().join("drive");
    let one = run_script("paper-table-1.sh", &models, &[]);
    let (rows, out) = table(&one, dir.path());
    expect_drive_rows(&rows);
    for h in ["acc_sp", "acc_st", "collision_rate", "offroad_rate", "min_ade", "min_fde", "ms / traj"] {
        assert!(out.lines().next().unwrap().contains(h), "Table I lacks {h}:\n{out}");
    }
    assert!(out.contains("coupled : cfg : cg = "), "no inference-time ratio:\n{out}");
    // the EM model's prior is the data's per-mode means, not a geometric one
    assert!(metadata(&models.join("drive-em.safetensors")).contains(r#"\"kind\":\"empirical\""#));
    for l in &one {
        assert!(l["options"].get("set").is_none(), "Table I samples the held-out scenes: {l}");
    }

    // Table II reuses the models (nothing is retrained) and samples the controllability set
    let before = std::fs::metadata(models.join("drive-d1.safetensors")).unwrap().modified().unwrap();
    let two = run_script("paper-table-2.sh", &models, &[("K", "")]);
    let after = std::fs::metadata(models.join("drive-d1.safetensors")).unwrap().modified().unwrap();
    assert_eq!(before, after, "Table II retrained a model");
    // the paper's sigma 1 where the paper sets it
    assert!(metadata(&models.join("drive-d2-s1.safetensors")).contains(r#"\"sigma\":1.0,"#));
    let (rows, _) = table(&two, dir.path());
    expect_drive_rows(&rows);
    for l in &two {
        assert_eq!(l["options"]["set"], "controllability", "{l}");
        assert_eq!(l["options"]["per_mode"], 8, "the paper's 8 samples per scene: {l}");
    }

    // Table I under the paper's protocol: each of the first scenes asked for its reference mode
    // only, K samples of it
    let (scenes, k) = (5, 2);
    let one_p = run_script("paper-table-1.sh", &models, &[("SET", "reference"), ("SCENES", "5"), ("K", "2")]);
    let (rows, _) = table(&one_p, dir.path());
    expect_drive_rows(&rows);
    let held_out = task_by_name("drive").unwrap().generate(300, HELD_OUT_SEED).unwrap();
    let mut want = vec![0u64; 9];
    for &l in &held_out.labels[..scenes] {
        want[l as usize] += k;
    }
    for l in &one_p {
        assert_eq!(l["options"]["set"], "reference", "{l}");
        let got: Vec<u64> = l["metrics"]["per_mode"]
            .as_array()
            .unwrap()
            .iter()
            .map(|m| m["count"].as_u64().unwrap())
            .collect();
        assert_eq!(got, want, "each scene's reference mode, {k} samples each: {l}");
    }
}

#[test]
fn table_three_scores_one_coupled_model_against_one_baseline_per_maze() {
    let dir = tempfile::tempdir().unwrap();
    let models = dir.path().join("maze");
    let lines = run_script("paper-table-3.sh", &models, &[("HORIZON_PAPER", "16"), ("UNET", "8,16")]);
    let (rows, out) = table(&lines, dir.path());
    let got: Vec<(&str, &str, &str)> =
        rows.iter().map(|r| (r[0].as_str(), r[1].as_str(), r[2].as_str())).collect();
    let mut want = Vec::new();
    for m in ["umaze", "medium", "large"] {
        want.push(("coupled", "maze-coupled", m));
        want.push(("unimodal", &*Box::leak(format!("maze-{m}").into_boxed_str()), m));
    }
    want.extend(["umaze", "medium", "large"].map(|m| ("coupled", "maze16-coupled", m)));
    want.extend(["umaze", "medium", "large"].map(|m| ("coupled", "maze-unet-coupled", m)));
    assert_eq!(got, want, "{out}");
    // the unet1d line's model is Diffuser's temporal U-Net at the levels asked for
    let unet = metadata(&models.join("maze-unet-coupled.safetensors"));
    assert!(unet.contains(r#"\"kind\":\"unet1d\""#) && unet.contains(r#"[8,16]"#), "{unet}");
    assert!(out.lines().next().unwrap().contains("score"), "{out}");
    for l in &lines {
        let mode = l["options"]["only_mode"].as_u64().unwrap() as usize;
        assert_eq!(
            l["metrics"]["per_mode"][mode]["count"], l["metrics"]["samples"],
            "one maze per line: {l}"
        );
    }
    // a per-maze baseline trained on its maze's rows of the one data set, and says so
    let meta = metadata(&models.join("maze-medium.safetensors"));
    assert!(meta.contains(r#"\"only_mode\":\"medium\""#), "{meta}");
    let counts = |meta: &str| {
        let key = r#"\"mode_counts\":["#;
        let at = meta.find(key).expect("mode_counts") + key.len();
        let end = at + meta[at..].find(']').unwrap();
        meta[at..end].split(',').map(|c| c.trim().parse::<usize>().unwrap()).collect::<Vec<_>>()
    };
    let (all, one) = (counts(&metadata(&models.join("maze-coupled.safetensors"))), counts(&meta));
    assert_eq!(one, [0, all[1], 0], "coupled {all:?}, medium baseline {one:?}");
}

/// The JSON header of a safetensors file, as text (its `__metadata__` holds the model's JSON).
fn metadata(path: &Path) -> String {
    let bytes = std::fs::read(path).unwrap();
    let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    String::from_utf8_lossy(&bytes[8..8 + n]).into_owned()
}

/// `scripts/paper-seeds.sh` (Table III at the tiny budget, two training seeds): one model
/// directory per training seed under the same names, every line tagged with its model's
/// training seed, and `dmc bench --from` of the file one row per configuration over both seeds.
#[test]
fn paper_seeds_trains_every_model_once_per_seed_and_the_table_aggregates_them() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let dir = tempfile::tempdir().unwrap();
    let (models, out) = (dir.path().join("models"), dir.path().join("out"));
    let o = Command::new("bash")
        .arg(root.join("scripts/paper-seeds.sh"))
        .args(["3", models.to_str().unwrap()])
        .current_dir(root)
        .envs([
            ("DMC", env!("CARGO_BIN_EXE_dmc")),
            ("TRAIN_STEPS", "2"),
            ("TRAIN_N", "400"),
            ("TRAIN_ARGS", "--batch-size 4"),
            ("SCENES", "1"),
            ("K", "1"),
            ("STEPS", "2"),
            ("HELD_OUT", "300"),
            ("HORIZON_PAPER", "0"),
            ("SEEDS", "3 4"),
            ("OUT", out.to_str().unwrap()),
        ])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    for r in ["3", "4"] {
        let meta = metadata(&models.join(format!("maze/seed{r}/maze-coupled.safetensors")));
        assert!(meta.contains(&format!(r#"\"seed\":{r}"#)), "seed {r}: {meta}");
    }
    let file = out.join("paper-table-3-seeds.jsonl");
    let text = std::fs::read_to_string(&file).unwrap();
    let seeds: Vec<u64> = text
        .lines()
        .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap()["training_seed"].as_u64().unwrap())
        .collect();
    assert_eq!(seeds, [[3; 6], [4; 6]].concat());
    let table = ok(&["bench", "--from", file.to_str().unwrap()], dir.path());
    let rows: Vec<&str> =
        table.lines().filter(|l| l.starts_with("| ") && !l.starts_with("| data")).skip(1).collect();
    assert_eq!(rows.len(), 6, "{table}");
    assert!(rows.iter().all(|r| r.contains("| 2 × 1 |")), "{table}");
    // a bad knob is a usage error before anything trains
    let o = Command::new("bash")
        .arg(root.join("scripts/paper-seeds.sh"))
        .args(["3", models.to_str().unwrap()])
        .env("SEEDS", "3")
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("at least two training seeds"));
}
