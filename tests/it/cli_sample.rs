//! Sampling from the command line: `dmc init` / `dmc sample` end to end — outputs, determinism across shards,
//! errors, streaming memory and killed runs.

use crate::common::cli::dmc;

use std::process::{Command, Stdio};

use safetensors::SafeTensors;

fn read_f32(bytes: &[u8], name: &str) -> (Vec<usize>, Vec<f32>) {
    let st = SafeTensors::deserialize(bytes).unwrap();
    let t = st.tensor(name).unwrap();
    (
        t.shape().to_vec(),
        t.data().chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect(),
    )
}

#[test]
fn sample_with_no_arguments_works() {
    let dir = tempfile::tempdir().unwrap();
    let (code, out, err) = dmc(&["sample", "--steps", "20", "--json"], dir.path());
    assert_eq!(code, 0, "{err}");
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(v["trajectories"], 1000);
    assert_eq!(v["network_evaluations"]["forward_rows"], 20_000);
    assert!(v["model_hash"].as_str().unwrap().starts_with("sha256:"));
    let bytes = std::fs::read(dir.path().join("samples.safetensors")).unwrap();
    let (shape, samples) = read_f32(&bytes, "samples");
    assert_eq!(shape, vec![1000, 2]);
    assert!(samples.iter().all(|x| x.is_finite()));
    let (_, meta) = SafeTensors::read_metadata(&bytes).unwrap();
    let meta = meta.metadata().clone().unwrap();
    assert_eq!(meta["model_hash"], v["model_hash"].as_str().unwrap());
    // the embedded model records its sampler (dpm++2m over 50 trailing steps): a flag replaces
    // only its own field
    assert!(meta["request"].contains("\"sampler\":\"dpm++2m\""), "{}", meta["request"]);
    // with no flags at all, the recorded sampler, said on stderr
    let (code, out, err) = dmc(&["sample", "-n", "4", "--json", "-o", "d.safetensors"], dir.path());
    assert_eq!(code, 0, "{err}");
    assert!(err.contains("dpm++2m, 50 steps, trailing (recorded in the model"), "{err}");
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(v["network_evaluations"]["forward_rows"], 4 * 50);
}

#[test]
fn init_then_sample_shards_concatenate_and_npy() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path();
    let (code, _, err) = dmc(
        &[
            "init",
            "--arch",
            "transformer",
            "--dim",
            "12",
            "--tokens",
            "3",
            "--width",
            "8",
            "--heads",
            "2",
            "--layers",
            "1",
            "--modes",
            "3",
            "--delta",
            "2",
            "--train-steps",
            "50",
            "--seed",
            "3",
            "-o",
            "m.safetensors",
        ],
        p,
    );
    assert_eq!(code, 0, "{err}");
    let base = [
        "sample",
        "--model",
        "m.safetensors",
        "--mode",
        "all",
        "-n",
        "40",
        "--sampler",
        "ddim",
        "--steps",
        "10",
        "--seed",
        "5",
    ];
    let run = |extra: &[&str], out: &str| {
        let mut a: Vec<&str> = base.to_vec();
        a.extend_from_slice(extra);
        a.extend_from_slice(&["-o", out]);
        let (code, _, err) = dmc(&a, p);
        assert_eq!(code, 0, "{err}");
        std::fs::read(p.join(out)).unwrap()
    };
    let full = read_f32(&run(&["--batch-size", "7"], "full.safetensors"), "samples");
    assert_eq!(full.0, vec![120, 12]);
    let mut cat = Vec::new();
    for i in 0..3 {
        cat.extend(
            read_f32(
                &run(&["--shard", &format!("{i}/3"), "--threads", "1"], &format!("s{i}.safetensors")),
                "samples",
            )
            .1,
        );
    }
    assert!(cat == full.1, "shards differ from the full run");
    run(&[], "out.npy");
    let npy = std::fs::read(p.join("out.npy")).unwrap();
    assert_eq!(&npy[..6], b"\x93NUMPY");
    assert!(p.join("out.modes.npy").exists());
}

#[test]
fn bad_requests_fail_cleanly() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path();
    std::fs::write(p.join("junk.safetensors"), b"not a model at all").unwrap();
    for (args, code, needle) in [
        (vec!["sample", "--mode", "9"], 2, "--mode 9 out of range"),
        (vec!["sample", "--steps", "0"], 2, "sampling steps"),
        (vec!["sample", "--steps", "5", "--eta-ddim", "2", "--sampler", "ddim"], 2, "eta_ddim"),
        (vec!["sample", "--shard", "3/3"], 2, "--shard"),
        (vec!["sample", "--weights", "1,2"], 2, "2 given for 4 modes"),
        (vec!["sample", "-o", "x.csv"], 2, "x.csv"),
        (vec!["sample", "-n", "0"], 2, "no trajectories"),
        (vec!["sample", "--model", "junk.safetensors"], 1, "junk.safetensors"),
        (vec!["sample", "--model", "missing.safetensors"], 1, "missing.safetensors"),
        (vec!["sample", "--method", "cfg", "--steps", "2"], 2, "needs a conditional model"),
        (vec!["sample", "--precision", "bf16", "--backend", "gpu", "--steps", "2"], 2, "bf16"),
        (vec!["eval", "--task", "drive", "--per-mode", "1"], 2, "does not fit task drive"),
        (vec!["init", "--arch", "mlp", "--dim", "2", "--modes", "3", "-o", "m.safetensors"], 2, "--hidden"),
        (
            vec![
                "init",
                "--arch",
                "transformer",
                "--dim",
                "10",
                "--tokens",
                "3",
                "--width",
                "8",
                "--heads",
                "2",
                "--layers",
                "1",
                "--modes",
                "2",
                "-o",
                "t.safetensors",
            ],
            2,
            "tokens = 3 must divide",
        ),
    ] {
        let (c, out, err) = dmc(&args, p);
        assert_eq!(c, code, "{args:?}: {err}");
        assert!(out.is_empty(), "{args:?}");
        assert_eq!(err.trim().lines().count(), 1, "{args:?}: {err}");
        assert!(err.contains(needle), "{args:?}: {err}");
    }
    // nothing was written by any failed run
    let left: Vec<_> = std::fs::read_dir(p).unwrap().map(|e| e.unwrap().file_name()).collect();
    assert_eq!(left, vec![std::ffi::OsString::from("junk.safetensors")]);
}

#[test]
fn streaming_keeps_memory_flat_and_a_killed_run_leaves_no_file() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path();
    let (code, _, err) = dmc(
        &[
            "init",
            "--arch",
            "mlp",
            "--dim",
            "160",
            "--hidden",
            "8",
            "--blocks",
            "1",
            "--modes",
            "2",
            "-o",
            "tiny.safetensors",
        ],
        p,
    );
    assert_eq!(code, 0, "{err}");
    let (code, out, err) = dmc(
        &[
            "sample",
            "--model",
            "tiny.safetensors",
            "-n",
            "2000000",
            "--steps",
            "1",
            "--json",
            "-o",
            "big.safetensors",
        ],
        p,
    );
    assert_eq!(code, 0, "{err}");
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    let size = std::fs::metadata(p.join("big.safetensors")).unwrap().len();
    assert!(size > 2_000_000 * 160 * 4);
    let rss = v["peak_rss_bytes"].as_u64().unwrap();
    assert!(rss < size / 4, "peak RSS {rss} vs output {size}");
    std::fs::remove_file(p.join("big.safetensors")).unwrap();

    let mut child = Command::new(env!("CARGO_BIN_EXE_dmc"))
        .args([
            "sample",
            "--model",
            "tiny.safetensors",
            "-n",
            "3000000",
            "--steps",
            "20",
            "-o",
            "killed.safetensors",
        ])
        .current_dir(p)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let t0 = std::time::Instant::now();
    let partial = loop {
        let partial = std::fs::read_dir(p)
            .unwrap()
            .any(|e| e.unwrap().file_name().to_string_lossy().contains(".partial"));
        if partial || t0.elapsed().as_secs() > 60 {
            break partial;
        }
        std::thread::sleep(std::time::Duration::from_millis(20));
    };
    std::thread::sleep(std::time::Duration::from_millis(300));
    // the kill has to land mid-write: a partial file existed and the run has not finished
    assert!(partial, "no partial file appeared within 60 s");
    assert!(child.try_wait().unwrap().is_none(), "the run finished before it could be killed");
    assert!(!p.join("killed.safetensors").exists(), "the output name appeared before the run finished");
    child.kill().unwrap();
    let status = child.wait().unwrap();
    assert!(!status.success(), "the killed run exited successfully");
    assert!(!p.join("killed.safetensors").exists(), "a killed run left a file under the output name");
}
