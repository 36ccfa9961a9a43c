//! Bad outside input (docs/reliability.md): every hardening example as the exact command or file, each ending
//! in one clear line with exit 2 (usage) or 1 (data), or in the correct result; never a panic, an
//! abort, a hang or a half-written output.

use crate::common::cli::{dmc_env, ok};

use std::borrow::Cow;
use std::collections::{BTreeMap, HashMap};
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use safetensors::tensor::{Dtype, View};
use safetensors::SafeTensors;

const DEFAULT_MODEL: &[u8] = include_bytes!("../../assets/default-toy2d.safetensors");

struct Raw {
    dtype: Dtype,
    shape: Vec<usize>,
    data: Vec<u8>,
}

impl View for Raw {
    fn dtype(&self) -> Dtype {
        self.dtype
    }
    fn shape(&self) -> &[usize] {
        &self.shape
    }
    fn data(&self) -> Cow<'_, [u8]> {
        Cow::Borrowed(&self.data)
    }
    fn data_len(&self) -> usize {
        self.data.len()
    }
}

type Parts = (BTreeMap<String, Raw>, HashMap<String, String>);

fn explode(bytes: &[u8]) -> Parts {
    let st = SafeTensors::deserialize(bytes).unwrap();
    let t = st
        .iter()
        .map(|(n, v)| {
            (n.to_string(), Raw { dtype: v.dtype(), shape: v.shape().to_vec(), data: v.data().to_vec() })
        })
        .collect();
    let (_, meta) = SafeTensors::read_metadata(bytes).unwrap();
    (t, meta.metadata().clone().unwrap_or_default())
}

fn assemble(p: Parts) -> Vec<u8> {
    safetensors::serialize(p.0, Some(p.1)).unwrap()
}

fn f32_raw(shape: Vec<usize>, v: &[f32]) -> Raw {
    Raw { dtype: Dtype::F32, shape, data: v.iter().flat_map(|x| x.to_le_bytes()).collect() }
}

/// The embedded model with its `dmc` metadata edited by `f`, written to `dir/name`.
fn model_with_meta(dir: &Path, name: &str, f: impl FnOnce(&mut serde_json::Value)) {
    let (t, mut meta) = explode(DEFAULT_MODEL);
    let mut v: serde_json::Value = serde_json::from_str(&meta["dmc"]).unwrap();
    f(&mut v);
    meta.insert("dmc".into(), v.to_string());
    std::fs::write(dir.join(name), assemble((t, meta))).unwrap();
}

/// Assert `dmc args` fails with `code` and one stderr line containing every word.
fn fails(args: &[&str], dir: &Path, code: i32, words: &[&str]) -> String {
    fails_env(args, dir, &[], code, words)
}

fn fails_env(args: &[&str], dir: &Path, env: &[(&str, &str)], code: i32, words: &[&str]) -> String {
    let t0 = Instant::now();
    let (c, _, err) = dmc_env(args, dir, env);
    assert!(t0.elapsed() < Duration::from_secs(60), "dmc {args:?} took {:?}", t0.elapsed());
    assert_eq!(c, code, "dmc {args:?}: {err}");
    let lines: Vec<&str> = err.lines().filter(|l| !l.starts_with("backend:")).collect();
    assert_eq!(lines.len(), 1, "dmc {args:?}: expected one line, got {err:?}");
    assert!(lines[0].starts_with("error: "), "{err}");
    assert!(!err.contains("panicked") && !err.contains("memory allocation"), "{err}");
    for w in words {
        assert!(err.contains(w), "dmc {args:?}: {err:?} should mention {w:?}");
    }
    err
}

/// Nothing at all in `dir` besides the names in `keep`.
fn only(dir: &Path, keep: &[&str]) {
    let mut names: Vec<String> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    names.retain(|n| !keep.contains(&n.as_str()));
    assert!(names.is_empty(), "left behind: {names:?}");
}

// ---------- 1. unchecked arithmetic on huge values ----------

#[test]
fn schedule_train_steps_u64_max_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    fails(
        &["schedule", "--train-steps", "18446744073709551615"],
        dir.path(),
        2,
        &["18446744073709551615", "1000000"],
    );
}

#[test]
fn train_steps_of_capacity_overflow_are_refused_everywhere() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path();
    let t = "2305843009213693952";
    fails(&["schedule", "--train-steps", t], p, 2, &[t]);
    let init = ["init", "--arch", "mlp", "--dim", "2", "--hidden", "8", "--blocks", "1", "--modes", "2"];
    fails(&[&init[..], &["--train-steps", t, "-o", "m.safetensors"]].concat(), p, 2, &[t]);
    fails(
        &["train", "--task", "toy2d", "--steps", "2", "--train-steps", t, "-o", "m.safetensors"],
        p,
        2,
        &[t],
    );
    model_with_meta(p, "big_t.safetensors", |v| {
        v["schedule"]["train_steps"] = t.parse::<u64>().unwrap().into()
    });
    fails(&["sample", "--model", "big_t.safetensors", "--backend", "cpu"], p, 1, &["train_steps", t]);
    only(p, &["big_t.safetensors"]);
}

#[test]
fn scene_sets_of_a_task_without_scenes_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    for (set, word) in [("reference", "no scenes"), ("controllability", "no controllability set")] {
        let args = ["eval", "--task", "toy2d", "--set", set, "--per-mode", "4", "--backend", "cpu"];
        fails(&args, dir.path(), 2, &[&format!("--set {set}"), "toy2d", word]);
    }
}

#[test]
fn eval_held_out_u64_max_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    fails(
        &["eval", "--task", "toy2d", "--held-out", "18446744073709551615", "--backend", "cpu"],
        dir.path(),
        2,
        &["--held-out", "bytes"],
    );
}

#[test]
fn per_mode_counts_that_overflow_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path();
    fails(
        &["sample", "--per-mode", "18446744073709551615,2,0,0", "--backend", "cpu"],
        p,
        2,
        &["per-mode", "sum"],
    );
    fails(&["sample", "--mode", "all", "-n", "4611686018427387905", "--backend", "cpu"], p, 2, &["sum"]);
    only(p, &[]);
}

#[test]
fn huge_equal_weights_are_four_equal_modes() {
    let dir = tempfile::tempdir().unwrap();
    let out = ok(
        &[
            "sample",
            "--weights",
            "1e308,1e308,1e308,1e308",
            "-n",
            "400",
            "--steps",
            "10",
            "--backend",
            "cpu",
            "--json",
        ],
        dir.path(),
    );
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    let counts: Vec<u64> =
        v["counts_per_mode"].as_array().unwrap().iter().map(|c| c.as_u64().unwrap()).collect();
    assert_eq!(counts.iter().sum::<u64>(), 400);
    assert!(counts.iter().all(|&c| c > 60), "{counts:?}");
}

#[test]
fn model_ratio_that_wraps_the_hidden_width_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    model_with_meta(dir.path(), "r.safetensors", |v| v["arch"]["ratio"] = 1152921504606846978u64.into());
    fails(&["sample", "--model", "r.safetensors", "--backend", "cpu"], dir.path(), 1, &["arch.ratio"]);
}

#[test]
fn stratified_quotas_of_a_huge_n_sum_to_n_without_hanging() {
    let n = 851818122920018212usize;
    for w in [vec![0.25; 4], vec![0.1, 0.2, 0.3, 0.4], vec![1.0, 1e-300, 3.0, 0.0]] {
        let q = dmc::prior::stratified_quotas(n, &w).unwrap();
        assert_eq!(q.iter().map(|&v| v as u128).sum::<u128>(), n as u128, "{w:?}: {q:?}");
    }
    assert_eq!(dmc::prior::stratified_quotas(10, &[1.0, 1.0, 1.0]).unwrap(), vec![4, 3, 3]);
    let dir = tempfile::tempdir().unwrap();
    fails(
        &["sample", "--stratified", "-n", "851818122920018212", "--backend", "cpu"],
        dir.path(),
        1,
        &["bytes"],
    );
    only(dir.path(), &[]);
}

// ---------- 2. size limits before allocating ----------

#[test]
fn model_with_2_pow_40_blocks_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    model_with_meta(dir.path(), "b.safetensors", |v| v["arch"]["blocks"] = (1u64 << 40).into());
    assert!(std::fs::metadata(dir.path().join("b.safetensors")).unwrap().len() < 2_000_000);
    fails(&["sample", "--model", "b.safetensors", "--backend", "cpu"], dir.path(), 1, &["arch.blocks"]);
}

#[test]
fn oversized_requests_are_refused_with_the_bytes_they_need() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path();
    fails(&["schedule", "--train-steps", "1000000000000"], p, 2, &["1000000000000", "bytes"]);
    fails(
        &[
            "init",
            "--arch",
            "mlp",
            "--dim",
            "2",
            "--hidden",
            "1000000",
            "--blocks",
            "1",
            "--modes",
            "2",
            "-o",
            "m.safetensors",
        ],
        p,
        2,
        &["bytes of memory"],
    );
    fails(
        &["data", "--task", "toy2d", "-n", "1000000000000", "-o", "d.safetensors"],
        p,
        2,
        &["bytes of memory"],
    );
    fails(&["prior", "--modes", "20000", "--dim", "2"], p, 2, &["20000"]);
    fails(&["sample", "-n", "100000000000", "--backend", "cpu"], p, 1, &["bytes", "free"]);
    fails(&["sample", "--threads", "100000", "--backend", "cpu"], p, 2, &["--threads 100000"]);
    fails(&["train", "--task", "toy2d", "--threads", "100000", "-o", "m.safetensors"], p, 2, &["--threads"]);
    only(p, &[]);
}

#[test]
fn memory_budget_bounds_every_file_read() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path();
    fails(&["sample", "--model", "/dev/zero", "--backend", "cpu"], p, 1, &["/dev/zero", "not a safetensors"]);
    std::fs::write(p.join("m.safetensors"), DEFAULT_MODEL).unwrap();
    fails_env(
        &["sample", "--model", "m.safetensors", "--backend", "cpu"],
        p,
        &[("DMC_MEMORY_BUDGET", "1000")],
        1,
        &["m.safetensors", "bytes of memory"],
    );
}

#[test]
fn data_file_with_label_u32_max_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path();
    let x: Vec<f32> = (0..8).map(|i| i as f32).collect();
    let labels: Vec<u8> = [0i64, 1, 0, 4294967295].iter().flat_map(|v| v.to_le_bytes()).collect();
    let t = BTreeMap::from([
        ("x".to_string(), f32_raw(vec![4, 2], &x)),
        ("labels".to_string(), Raw { dtype: Dtype::I64, shape: vec![4], data: labels }),
    ]);
    std::fs::write(p.join("d.safetensors"), safetensors::serialize(t, None).unwrap()).unwrap();
    let args =
        ["train", "--data", "d.safetensors", "--arch", "mlp", "--dim", "2", "--hidden", "8", "--blocks", "1"];
    fails(&[&args[..], &["-o", "m.safetensors"]].concat(), p, 1, &["4294967295", "row 3"]);
}

// ---------- 3. NaN and non-finite samples ----------

#[test]
fn clip_x0_nan_and_negative_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    fails(&["sample", "--clip-x0", "NaN", "--backend", "cpu"], dir.path(), 2, &["--clip-x0", "NaN"]);
    fails(&["sample", "--clip-x0=-1", "--backend", "cpu"], dir.path(), 2, &["--clip-x0", "-1"]);
    fails(&["sample", "--clip-x0", "-1", "--backend", "cpu"], dir.path(), 2, &["--clip-x0"]);
    only(dir.path(), &[]);
}

#[test]
fn non_finite_samples_are_never_written() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path();
    let args = ["sample", "--method", "cg", "--guidance-scale", "1e308", "-n", "10", "--backend", "cpu"];
    fails(&args, p, 1, &["non-finite", "trajectory 0"]);
    only(p, &[]);
    // a finite but extreme prior: every mean 3e38
    let (mut t, meta) = explode(DEFAULT_MODEL);
    let means = &t["prior.means"];
    let n = means.data.len() / 4;
    let shape = means.shape.clone();
    t.insert("prior.means".into(), f32_raw(shape, &vec![3e38; n]));
    std::fs::write(p.join("m.safetensors"), assemble((t, meta))).unwrap();
    fails(&["sample", "--model", "m.safetensors", "--steps", "5", "--backend", "cpu"], p, 1, &["non-finite"]);
    only(p, &["m.safetensors"]);
}

// ---------- 4. signals ----------

/// Signal a long `dmc sample -o output` once its temporary files exist; it must exit `expect`
/// and leave only `left` (the resumable state; nothing with `--no-resume`).
fn interrupted(signal: &str, output: &str, extra: &[&str], expect: i32, left: &[&str]) {
    let dir = tempfile::tempdir().unwrap();
    let mut child = Command::new(env!("CARGO_BIN_EXE_dmc"))
        .args([
            "sample",
            "-n",
            "2000000",
            "--batch-size",
            "256",
            "--backend",
            "cpu",
            "--threads",
            "1",
            "-o",
            output,
        ])
        .args(extra)
        .current_dir(dir.path())
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    // wait until the partial files exist, then signal
    let t0 = Instant::now();
    loop {
        let partial = std::fs::read_dir(dir.path()).unwrap().any(|e| {
            let n = e.unwrap().file_name();
            n.to_string_lossy().contains(".partial")
        });
        if partial || t0.elapsed() > Duration::from_secs(30) {
            break;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    std::thread::sleep(Duration::from_millis(100));
    let pid = child.id().to_string();
    assert!(Command::new("kill").args([signal, &pid]).status().unwrap().success());
    let status = child.wait().unwrap();
    assert_eq!(status.code(), Some(expect), "{signal}: {status:?}");
    let mut names: Vec<String> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    names.sort();
    assert_eq!(names, left, "{signal}");
}

#[test]
fn sigterm_keeps_only_the_resumable_state() {
    let left = [".out.safetensors.journal", ".out.safetensors.partial"];
    interrupted("-TERM", "out.safetensors", &[], 143, &left);
}

#[test]
fn sigint_keeps_the_four_npy_partials_and_the_journal() {
    let left = [
        ".out.meta.json.partial",
        ".out.modes.npy.partial",
        ".out.npy.journal",
        ".out.npy.partial",
        ".out.scene.npy.partial",
    ];
    interrupted("-INT", "out.npy", &[], 130, &left);
}

#[test]
fn sighup_with_no_resume_removes_the_partial_and_exits_129() {
    interrupted("-HUP", "out.safetensors", &["--no-resume"], 129, &[]);
}

// ---------- 5. training values and checkpoints ----------

const TRAIN: [&str; 10] =
    ["train", "--task", "toy2d", "--steps", "4", "--batch-size", "16", "-n", "300", "--checkpoint-every"];

#[test]
fn training_hyperparameters_are_checked() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path();
    let base = ["train", "--task", "toy2d", "--steps", "2", "-n", "100", "-o", "m.safetensors"];
    for (flag, words) in [
        (&["--lr=-1"][..], &["--lr", "-1"][..]),
        (&["--lr", "-1"], &["--lr"]),
        (&["--ema", "2"], &["--ema", "2"]),
        (&["--ema", "NaN"], &["--ema", "NaN"]),
        (&["--clip=-1"], &["--clip", "-1"]),
        (&["--weight-decay=-1"], &["--weight-decay"]),
        (&["--threads", "0"], &["--threads"]),
        (&["--state-loss=-1"], &["--state-loss", "-1"]),
        (&["--state-loss", "inf"], &["--state-loss", "inf"]),
        (&["--state-loss", "1"], &["--state-loss", "toy2d", "no state loss"]),
        (&["--min-snr-gamma=-1"], &["--min-snr-gamma", "-1"]),
        (&["--min-snr-gamma", "inf"], &["--min-snr-gamma", "inf"]),
    ] {
        fails(&[&base[..], flag].concat(), p, 2, words);
    }
    only(p, &[]);
}

/// Train 4 steps with a checkpoint at step 2; returns the checkpoint's parts.
fn checkpoint(dir: &Path) -> Parts {
    ok(&[&TRAIN[..], &["2", "-o", "m.safetensors"]].concat(), dir);
    explode(&std::fs::read(dir.join("m.ckpt")).unwrap())
}

fn edit_ckpt(dir: &Path, name: &str, (t, mut meta): Parts, f: impl FnOnce(&mut serde_json::Value)) {
    let mut v: serde_json::Value = serde_json::from_str(&meta["dmc_checkpoint"]).unwrap();
    f(&mut v);
    meta.insert("dmc_checkpoint".into(), v.to_string());
    std::fs::write(dir.join(name), assemble((t, meta))).unwrap();
}

fn resume(ck: &str) -> Vec<&str> {
    [&TRAIN[..], &["2", "-o", "r.safetensors", "--resume", ck]].concat()
}

#[test]
fn checkpoint_contents_are_checked_on_resume() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path();
    // step beyond --steps
    edit_ckpt(p, "past.ckpt", checkpoint(p), |v| {
        v["step"] = 6.into();
        v["adam_step"] = 6.into();
        v["losses"] = serde_json::json!([1.0, 1.0, 1.0, 1.0, 1.0, 1.0]);
    });
    fails(&resume("past.ckpt"), p, 1, &["step 6", "1..=4"]);
    // a step of 10^15 (the lists it implies would not fit in memory)
    edit_ckpt(p, "huge.ckpt", checkpoint(p), |v| {
        v["step"] = 1_000_000_000_000_000u64.into();
        v["adam_step"] = 1_000_000_000_000_000u64.into();
    });
    fails(&resume("huge.ckpt"), p, 1, &["1000000000000000"]);
    // a truncated loss list
    edit_ckpt(p, "short.ckpt", checkpoint(p), |v| v["losses"] = serde_json::json!([1.0]));
    fails(&resume("short.ckpt"), p, 1, &["1 losses for 2 steps"]);
    // a tensor too many
    let (mut t, meta) = checkpoint(p);
    t.insert("ema/extra.weight".into(), f32_raw(vec![1], &[0.0]));
    std::fs::write(p.join("extra.ckpt"), assemble((t, meta))).unwrap();
    fails(&resume("extra.ckpt"), p, 1, &["ema/"]);
    // a tensor missing
    let (mut t, meta) = checkpoint(p);
    t.remove("adam_v/out_proj.bias");
    std::fs::write(p.join("missing.ckpt"), assemble((t, meta))).unwrap();
    fails(&resume("missing.ckpt"), p, 1, &["adam_v/"]);
    // the untouched checkpoint resumes to the uninterrupted result
    checkpoint(p);
    ok(&resume("m.ckpt"), p);
    assert_eq!(std::fs::read(p.join("r.loss.csv")).unwrap(), std::fs::read(p.join("m.loss.csv")).unwrap());
}

// ---------- 6. npy outputs ----------

#[test]
fn npy_output_onto_a_directory_leaves_no_sidecars() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path();
    std::fs::create_dir(p.join("out.npy")).unwrap();
    fails(
        &["sample", "-n", "10", "--steps", "5", "--backend", "cpu", "-o", "out.npy"],
        p,
        1,
        &["out.npy", "directory"],
    );
    only(p, &["out.npy"]);
    assert_eq!(std::fs::read_dir(p.join("out.npy")).unwrap().count(), 0);
    // a sidecar name taken by a directory: the main file is not written either
    std::fs::remove_dir(p.join("out.npy")).unwrap();
    std::fs::create_dir(p.join("out.scene.npy")).unwrap();
    fails(
        &["sample", "-n", "10", "--steps", "5", "--backend", "cpu", "-o", "out.npy"],
        p,
        1,
        &["out.scene.npy"],
    );
    only(p, &["out.scene.npy"]);
}

// ---------- 7. messages ----------

#[test]
fn negative_weight_is_named_as_a_weight() {
    let dir = tempfile::tempdir().unwrap();
    let e = fails(&["sample", "--weights", "-0.5,1,1,1", "--backend", "cpu"], dir.path(), 2, &["--weights"]);
    assert!(!e.contains("unexpected argument"), "{e}");
}

#[test]
fn huge_n_names_the_bytes_it_needs() {
    let dir = tempfile::tempdir().unwrap();
    let e = fails(&["sample", "-n", "1152921504606846976", "--backend", "cpu"], dir.path(), 1, &["bytes"]);
    assert!(!e.contains("integral type conversion"), "{e}");
    only(dir.path(), &[]);
}

#[test]
fn context_file_with_no_tokens_says_so() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path();
    ok(
        &[
            "init",
            "--arch",
            "transformer",
            "--dim",
            "4",
            "--tokens",
            "2",
            "--width",
            "8",
            "--heads",
            "2",
            "--layers",
            "1",
            "--ctx-dim",
            "3",
            "--modes",
            "2",
            "-o",
            "t.safetensors",
        ],
        p,
    );
    let t = BTreeMap::from([
        ("ctx".to_string(), f32_raw(vec![1, 0, 3], &[])),
        ("ctx_mask".to_string(), Raw { dtype: Dtype::BOOL, shape: vec![1, 0], data: vec![] }),
    ]);
    std::fs::write(p.join("c.safetensors"), safetensors::serialize(t, None).unwrap()).unwrap();
    let e = fails(
        &["sample", "--model", "t.safetensors", "--context", "c.safetensors", "--backend", "cpu", "-n", "2"],
        p,
        2,
        &["M = 0"],
    );
    assert!(!e.contains("(--context FILE)"), "{e}");
}

// ---------- crashes the fuzz loop found (tests/fuzz_parsers.rs) ----------

/// An npy header of `dict` (padded to 64 bytes) followed by `data`.
fn npy_bytes(dict: &str, data: &[u8]) -> Vec<u8> {
    let mut h = dict.to_string();
    while (10 + h.len() + 1) % 64 != 0 {
        h.push(' ');
    }
    h.push('\n');
    let mut b = b"\x93NUMPY\x01\x00".to_vec();
    b.extend_from_slice(&(h.len() as u16).to_le_bytes());
    b.extend_from_slice(h.as_bytes());
    b.extend_from_slice(data);
    b
}

#[test]
fn npy_shape_whose_byte_count_overflows_is_refused() {
    // found by the fuzz loop: the element count fits in usize, times 4 bytes it wrapped
    let b =
        npy_bytes("{'descr': '<f4', 'fortran_order': False, 'shape': (9223372036854775807, 2), }", &[0; 24]);
    let e = dmc::data::npy::parse(&b, "x.npy").unwrap_err().to_string();
    assert!(e.contains("overflows"), "{e}");
    let dir = tempfile::tempdir().unwrap();
    std::fs::create_dir(dir.path().join("d")).unwrap();
    std::fs::write(dir.path().join("d/x.npy"), &b).unwrap();
    std::fs::write(dir.path().join("d/labels.npy"), dmc::data::npy::encode_i64(&[2], &[0, 1])).unwrap();
    let args = ["train", "--data", "d", "--arch", "mlp", "--dim", "2", "--hidden", "8", "--blocks", "1"];
    fails(&[&args[..], &["-o", "m.safetensors"]].concat(), dir.path(), 1, &["overflows"]);
}
