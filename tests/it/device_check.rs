//! The device check (docs/perf.md, "The device check"): the run half of `scripts/device-check.sh` on the
//! software adapter (lavapipe) at tiny sizes: the same script a GPU machine runs, stage by stage, into its
//! output folder. It needs the prepared kit (`scripts/device-check.sh prepare`, which `.ci/run` does with
//! `--profile test` before `cargo test`); without bash, the kit, python3 with numpy or an
//! adapter it skips with the reason printed, which under CI (`CI=true`) is a failure.

use std::path::{Path, PathBuf};
use std::process::Command;

fn root() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

fn kit() -> PathBuf {
    let target =
        std::env::var_os("CARGO_TARGET_DIR").map(PathBuf::from).unwrap_or_else(|| root().join("target"));
    target.join("device-kit")
}

fn have(cmd: &str, arg: &str) -> bool {
    Command::new(cmd).arg(arg).output().is_ok_and(|o| o.status.success())
}

#[test]
fn the_run_half_on_the_software_adapter() {
    let kit = kit();
    if !have("bash", "--version") {
        return dmc::testing::skip("the device check: no bash");
    }
    if !kit.join("bin/dmc").exists() {
        return dmc::testing::skip(&format!(
            "the device check: no kit at {} (run scripts/device-check.sh prepare --profile test)",
            kit.display()
        ));
    }
    if !Command::new("python3").args(["-c", "import numpy"]).output().is_ok_and(|o| o.status.success()) {
        return dmc::testing::skip("the device check: python3 with numpy is missing");
    }
    if !Path::new("/usr/share/vulkan/icd.d").exists() {
        return dmc::testing::skip("the device check: no Vulkan drivers (mesa-vulkan-drivers)");
    }
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out");
    let o = Command::new("bash")
        .arg(root().join("scripts/device-check.sh"))
        .args(["run", "--software", "--kit"])
        .arg(&kit)
        .arg("--out")
        .arg(&out)
        // the binary this test run built, not an older one in the kit
        .env("DMC_CHECK_DMC", env!("CARGO_BIN_EXE_dmc"))
        .env("DMC_CHECK_BUDGET", "240")
        .env_remove("VK_ICD_FILENAMES")
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "run half failed: {err}");
    let read =
        |f: &str| std::fs::read_to_string(out.join(f)).unwrap_or_else(|e| panic!("{f}: {e}; stderr: {err}"));
    // every stage ran and passed
    let stages = read("stages.tsv");
    for want in [
        "devices",
        "tune",
        "agree-drive-tf",
        "dmc-drive-tf-8-f32",
        "dmc-drive-tf-8-f16",
        "torch-drive-tf-8-f32",
        "profile-drive-tf",
        "bench",
        "tests-parity",
        "report",
    ] {
        let line = stages
            .lines()
            .find(|l| l.split('\t').next() == Some(want))
            .unwrap_or_else(|| panic!("no stage {want}: {stages}"));
        assert_eq!(
            line.split('\t').nth(1),
            Some("0"),
            "stage {want} failed: {stages}\n{}",
            read(&format!("{want}.log"))
        );
    }
    // the adapters with their tiles, the tuned tiles, the loader set-up
    let devices: serde_json::Value = serde_json::from_str(&read("devices.json")).unwrap();
    assert!(
        devices
            .as_array()
            .is_some_and(|d| !d.is_empty() && d[0]["tiles"].as_array().is_some_and(|t| t.len() == 13)),
        "{devices}"
    );
    let tuned: serde_json::Value = serde_json::from_str(&read("tune.json")).unwrap();
    assert!(tuned[0]["tiles"].as_array().unwrap().iter().all(|t| t["source"] == "measured"), "{tuned}");
    assert!(read("vulkan-setup.txt").contains("VK_ICD_FILENAMES=/"), "{}", read("vulkan-setup.txt"));
    assert!(out.join("cache/dmc/gpu-tiles.json").exists(), "the tuning cache stays in the output folder");
    // the PyTorch (here numpy) sampler on dmc's noise agrees with dmc on the device
    let agree: serde_json::Value =
        serde_json::from_str(read("agree-drive-tf.log").lines().last().unwrap()).unwrap();
    let e = agree["rel_err_vs_compare"].as_f64().unwrap();
    assert!(e <= dmc::testing::tol::GPU_F32, "the sampler disagrees with dmc: {e}");
    // both sides of the timing and the bench's lines are there, and the summary says what it
    // could not measure
    let dmc_run: serde_json::Value =
        serde_json::from_str(read("dmc-drive-tf-8-f32.log").trim().lines().last().unwrap()).unwrap();
    assert!(dmc_run["trajectory_steps_per_second"].as_f64().is_some_and(|v| v > 0.0), "{dmc_run}");
    let bench = read("bench.jsonl");
    assert!(
        bench.lines().any(|l| l.contains("\"gemm_peak\"")) && bench.lines().any(|l| l.contains("\"model\"")),
        "{bench}"
    );
    assert!(read("profile-drive-tf.log").contains("device ms"));
    let summary = read("summary.md");
    for want in [
        "## Goals",
        "unmeasured",
        "dmc against eager PyTorch",
        "| drive-tf | 8 | f32 |",
        "## Tuned tiles",
        "## Stages",
    ] {
        assert!(summary.contains(want), "summary lacks {want}:\n{summary}");
    }
}

#[test]
fn prepare_and_run_refuse_bad_arguments_in_one_line() {
    if !have("bash", "--version") {
        return dmc::testing::skip("the device check: no bash");
    }
    let script = root().join("scripts/device-check.sh");
    for (args, code) in
        [(vec!["bogus"], 2), (vec!["run", "--frobnicate"], 2), (vec!["run", "--kit", "/nonexistent/kit"], 1)]
    {
        let o = Command::new("bash").arg(&script).args(&args).output().unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(code), "{args:?}: {err}");
        assert_eq!(err.trim().lines().count(), 1, "{args:?}: {err}");
    }
}
