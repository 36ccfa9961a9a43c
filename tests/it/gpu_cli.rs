//! The GPU engine end to end through the command line: the same `dmc sample` request on
//! `--backend gpu` and `--backend cpu` gives the same trajectories within f32 tolerance
//! (mlp and transformer with context; coupled and unimodal; DDPM and DDIM; cfg and conditional;
//! classifier guidance and maze inpainting), and the no-adapter behaviour of `gpu` and `auto`.

use crate::common::gpu;

use crate::common::cli::dmc_env as dmc;

use std::path::Path;

use dmc::testing::{assert_close, tol};
use safetensors::SafeTensors;

fn samples(path: &Path) -> Vec<f32> {
    let bytes = std::fs::read(path).unwrap();
    let st = SafeTensors::deserialize(&bytes).unwrap();
    st.tensor("samples")
        .unwrap()
        .data()
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect()
}

fn write_scenes(path: &Path, s: usize, m: usize, c: usize) {
    let mut g = dmc::rng::PhiloxStream::new(17, 3);
    let ctx: Vec<u8> = (0..s * m * c).flat_map(|_| (g.normal() as f32).to_le_bytes()).collect();
    let mask: Vec<u8> = (0..s * m).map(|i| (i % 4 != 3) as u8).collect();
    let views = vec![
        ("ctx", safetensors::tensor::TensorView::new(safetensors::Dtype::F32, vec![s, m, c], &ctx).unwrap()),
        (
            "ctx_mask",
            safetensors::tensor::TensorView::new(safetensors::Dtype::U8, vec![s, m], &mask).unwrap(),
        ),
    ];
    std::fs::write(path, safetensors::serialize(views, None).unwrap()).unwrap();
}

#[test]
fn same_request_on_gpu_and_cpu() {
    if gpu::gpu_or_skip().is_none() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path();
    let init = |args: &[&str]| {
        let (code, _, err) = dmc(args, p, &[]);
        assert_eq!(code, 0, "{err}");
    };
    init(&[
        "init",
        "--arch",
        "mlp",
        "--dim",
        "6",
        "--hidden",
        "40",
        "--blocks",
        "2",
        "--modes",
        "3",
        "--delta",
        "2",
        "--sigma",
        "0.6",
        "--train-steps",
        "100",
        "-o",
        "mlp.safetensors",
    ]);
    init(&[
        "init",
        "--arch",
        "transformer",
        "--dim",
        "12",
        "--tokens",
        "4",
        "--width",
        "16",
        "--heads",
        "2",
        "--layers",
        "2",
        "--ctx-dim",
        "5",
        "--ctx-layers",
        "1",
        "--modes",
        "3",
        "--delta",
        "2",
        "--train-steps",
        "100",
        "-o",
        "tf.safetensors",
    ]);
    write_scenes(&p.join("scenes.safetensors"), 2, 7, 5);
    for (model, extra) in
        [("mlp.safetensors", vec![]), ("tf.safetensors", vec!["--context", "scenes.safetensors"])]
    {
        for method in ["coupled", "unimodal"] {
            // leading spacing: the chain starts below T, at m_tau mu_L + sigma_L z (docs/method.md)
            for sampler in [
                &["--sampler", "ddpm", "--steps", "12"][..],
                &["--sampler", "ddim", "--steps", "8"],
                &["--sampler", "dpm++2m", "--steps", "5", "--spacing", "leading"],
            ] {
                let run = |backend: &str| {
                    let out = format!("{backend}.safetensors");
                    let mut a = vec![
                        "sample",
                        "--model",
                        model,
                        "--method",
                        method,
                        "--mode",
                        "all",
                        "-n",
                        "9",
                        "--seed",
                        "3",
                        "--backend",
                        backend,
                        "-o",
                        &out,
                    ];
                    a.extend_from_slice(sampler);
                    a.extend_from_slice(&extra);
                    let (code, _, err) = dmc(&a, p, &[]);
                    assert_eq!(code, 0, "{model} {method} {sampler:?} {backend}: {err}");
                    samples(&p.join(&out))
                };
                let (g, c) = (run("gpu"), run("cpu"));
                assert_close(&g, &c, tol::GPU_F32, &format!("{model} {method} {sampler:?}: gpu vs cpu"));
            }
        }
    }
}

#[test]
fn without_an_adapter_gpu_fails_in_one_line_and_auto_falls_back() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path();
    // Linux has no DX12: wgpu then sees no adapter at all.
    let no_gpu = [("WGPU_BACKEND", "dx12")];
    let (code, out, err) =
        dmc(&["sample", "--backend", "gpu", "-n", "4", "--steps", "3", "-o", "g.safetensors"], p, &no_gpu);
    assert_eq!(code, 1, "{err}");
    assert!(out.is_empty() && err.trim().lines().count() == 1 && err.contains("no GPU adapter"), "{err}");
    assert!(!p.join("g.safetensors").exists());
    let (code, _, err) = dmc(&["sample", "-n", "4", "--steps", "3", "-o", "a.safetensors"], p, &no_gpu);
    assert_eq!(code, 0, "{err}");
    assert!(err.contains("backend: cpu"), "{err}");
    assert!(p.join("a.safetensors").exists());
}

#[test]
fn cfg_and_conditional_on_gpu_and_cpu() {
    if gpu::gpu_or_skip().is_none() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path();
    let init = |args: &[&str]| {
        let (code, _, err) = dmc(args, p, &[]);
        assert_eq!(code, 0, "{err}");
    };
    init(&[
        "init",
        "--arch",
        "mlp",
        "--dim",
        "5",
        "--hidden",
        "32",
        "--blocks",
        "2",
        "--modes",
        "3",
        "--labels",
        "3",
        "--delta",
        "2",
        "--train-steps",
        "100",
        "-o",
        "mlp.safetensors",
    ]);
    init(&[
        "init",
        "--arch",
        "transformer",
        "--dim",
        "9",
        "--tokens",
        "3",
        "--width",
        "24",
        "--heads",
        "3",
        "--layers",
        "2",
        "--ctx-dim",
        "5",
        "--ctx-layers",
        "1",
        "--modes",
        "3",
        "--labels",
        "3",
        "--delta",
        "2",
        "--train-steps",
        "100",
        "-o",
        "tf.safetensors",
    ]);
    write_scenes(&p.join("scenes.safetensors"), 2, 6, 5);
    for (model, extra) in
        [("mlp.safetensors", vec![]), ("tf.safetensors", vec!["--context", "scenes.safetensors"])]
    {
        for (method, scale) in [("cfg", "2.5"), ("cfg", "1"), ("conditional", "1")] {
            let run = |backend: &str| {
                let out = format!("{method}-{scale}-{backend}.safetensors");
                let mut a = vec![
                    "sample",
                    "--model",
                    model,
                    "--method",
                    method,
                    "--guidance-scale",
                    scale,
                    "--mode",
                    "all",
                    "-n",
                    "7",
                    "--seed",
                    "5",
                    "--steps",
                    "10",
                    "--backend",
                    backend,
                    "-o",
                    &out,
                ];
                a.extend_from_slice(&extra);
                let (code, _, err) = dmc(&a, p, &[]);
                assert_eq!(code, 0, "{model} {method} {scale} {backend}: {err}");
                samples(&p.join(&out))
            };
            let (g, c) = (run("gpu"), run("cpu"));
            assert_close(&g, &c, tol::GPU_F32, &format!("{model} {method} {scale}: gpu vs cpu"));
        }
        // lambda = 1 on the GPU is the conditional method's trajectories
        let read = |name: &str| samples(&p.join(name));
        assert_eq!(read("cfg-1-gpu.safetensors"), read("conditional-1-gpu.safetensors"), "{model}");
    }
}

fn json(out: &str) -> serde_json::Value {
    serde_json::from_str(out.trim()).unwrap_or_else(|e| panic!("{e}: {out}"))
}

#[test]
fn cg_and_inpainting_on_gpu_and_cpu() {
    if gpu::gpu_or_skip().is_none() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path();
    // classifier guidance on the embedded toy2d model: same trajectories and counters
    let cg = |backend: &str| {
        let out = format!("cg-{backend}.safetensors");
        let (code, stdout, err) = dmc(
            &[
                "sample",
                "--method",
                "cg",
                "--guidance-scale",
                "2",
                "--guidance-iters",
                "2",
                "--guidance-window",
                "1:500",
                "--sampler",
                "ddpm",
                "--steps",
                "20",
                "--mode",
                "all",
                "-n",
                "13",
                "--json",
                "--backend",
                backend,
                "-o",
                &out,
            ],
            p,
            &[],
        );
        assert_eq!(code, 0, "cg {backend}: {err}");
        (samples(&p.join(&out)), json(&stdout))
    };
    let ((g, gv), (c, cv)) = (cg("gpu"), cg("cpu"));
    assert!(gv["backend"].as_str().is_some_and(|b| b.starts_with("gpu")), "{gv}");
    let trajectories = gv["trajectories"].as_u64().unwrap();
    // 20 trailing steps of 1000: 10 of them in 1..=500, 9 with a variance, 2 iterations each
    assert_eq!(gv["network_evaluations"]["backward_rows"], trajectories * 2 * 9, "{gv}");
    assert_eq!(gv["network_evaluations"]["forward_rows"], trajectories * (11 + 2 * 9), "{gv}");
    assert_eq!(gv["network_evaluations"], cv["network_evaluations"]);
    assert_close(&g, &c, tol::GPU_F32, "cg: gpu vs cpu");

    // maze start/goal inpainting: same trajectories, pinned to the scene's condition
    let (code, _, err) = dmc(
        &[
            "train",
            "--task",
            "maze",
            "--horizon",
            "8",
            "-n",
            "200",
            "--steps",
            "3",
            "--batch-size",
            "16",
            "-o",
            "m.safetensors",
        ],
        p,
        &[],
    );
    assert_eq!(code, 0, "{err}");
    let (code, _, err) =
        dmc(&["data", "--task", "maze", "--horizon", "8", "-n", "3", "-o", "starts.safetensors"], p, &[]);
    assert_eq!(code, 0, "{err}");
    let inpaint = |backend: &str| {
        let out = format!("plans-{backend}.safetensors");
        let (code, _, err) = dmc(
            &[
                "sample",
                "--model",
                "m.safetensors",
                "--context",
                "starts.safetensors",
                "--mode",
                "1",
                "-n",
                "4",
                "--steps",
                "6",
                "--inpaint",
                "--backend",
                backend,
                "-o",
                &out,
            ],
            p,
            &[],
        );
        assert_eq!(code, 0, "inpaint {backend}: {err}");
        samples(&p.join(&out))
    };
    let (g, c) = (inpaint("gpu"), inpaint("cpu"));
    assert_close(&g, &c, tol::GPU_F32, "inpainting: gpu vs cpu");
    let bytes = std::fs::read(p.join("starts.safetensors")).unwrap();
    let st = SafeTensors::deserialize(&bytes).unwrap();
    let cond: Vec<f32> = st
        .tensor("cond")
        .unwrap()
        .data()
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect();
    let d = 6 * 8;
    assert_eq!(g.len(), 12 * d);
    for r in 0..12 {
        let (x, s) = (&g[r * d..(r + 1) * d], &cond[(r / 4) * 4..(r / 4) * 4 + 4]);
        for (got, want) in [(x[0], s[0]), (x[1], s[1]), (x[d - 6], s[2]), (x[d - 5], s[3])] {
            assert!((got - want).abs() < 1e-4 * want.abs().max(1.0), "plan {r}: {got} vs {want}");
        }
    }
}

#[test]
fn devices_adapter_and_profile_from_the_command_line() {
    let Some(ctx) = gpu::gpu_or_skip() else { return };
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path();
    // `dmc devices --json` lists the adapters with their features; the test's adapter is one
    let (code, out, err) = dmc(&["devices", "--json"], p, &[]);
    assert_eq!(code, 0, "{err}");
    let list: serde_json::Value = serde_json::from_str(&out).unwrap_or_else(|e| panic!("{e}: {out}"));
    let list = list.as_array().unwrap_or_else(|| panic!("not a list: {out}"));
    let me = list
        .iter()
        .find(|a| a["name"] == ctx.adapter.name.as_str())
        .unwrap_or_else(|| panic!("{} is not listed: {out}", ctx.adapter.name));
    for key in ["shader_f16", "subgroups", "timestamps", "is_real_gpu"] {
        assert!(me[key].is_boolean(), "{key}: {me}");
    }
    assert_eq!(me["shader_f16"], ctx.features.contains(wgpu::Features::SHADER_F16), "{me}");
    assert!(me["max_buffer_size"].as_u64().is_some_and(|b| b > 0), "{me}");
    // the plain listing names the same adapters with their f16 / timestamps flags
    let (code, text, err) = dmc(&["devices"], p, &[]);
    assert_eq!(code, 0, "{err}");
    for a in list {
        assert!(text.contains(a["name"].as_str().unwrap()), "{text}");
    }
    assert!(text.contains("f16 ") && text.contains("timestamps "), "{text}");

    // --adapter picks the adapter by name (and implies a GPU backend); a name matching none
    // fails in one line and writes nothing
    let name = ctx.adapter.name.as_str();
    let sample = |extra: &[&str], out: &str| {
        let mut a = vec!["sample", "-n", "5", "--steps", "4", "--json", "-o", out];
        a.extend_from_slice(extra);
        dmc(&a, p, &[])
    };
    let (code, out, err) = sample(&["--adapter", name, "--profile"], "a.safetensors");
    assert_eq!(code, 0, "{err}");
    let v: serde_json::Value = serde_json::from_str(out.trim()).unwrap_or_else(|e| panic!("{e}: {out}"));
    assert!(v["backend"].as_str().is_some_and(|b| b.starts_with("gpu") && b.contains(name)), "{v}");
    // --profile: per-kernel (name, calls, device ms) where the adapter has timestamp queries
    if me["timestamps"] == true {
        let prof = v["profile"].as_array().unwrap_or_else(|| panic!("no profile: {v}"));
        assert!(!prof.is_empty(), "{v}");
        for k in prof {
            assert!(k[0].as_str().is_some_and(|s| !s.is_empty()), "{k}");
            assert!(k[1].as_u64().is_some_and(|c| c > 0), "{k}");
            assert!(k[2].as_f64().is_some_and(|ms| ms.is_finite() && ms >= 0.0), "{k}");
        }
        // without --json the table goes to stderr
        let (code, _, err) = dmc(
            &["sample", "-n", "5", "--steps", "4", "--adapter", name, "--profile", "-o", "t.safetensors"],
            p,
            &[],
        );
        assert_eq!(code, 0, "{err}");
        assert!(err.contains("kernel") && err.contains("device ms"), "{err}");
    } else {
        assert!(v["profile"].is_null(), "{v}");
    }
    let (code, out, err) = sample(&["--adapter", "no-such-adapter-xyz"], "none.safetensors");
    assert_eq!(code, 1, "{err}");
    assert!(
        out.is_empty() && err.trim().lines().count() == 1 && err.contains("no-such-adapter-xyz"),
        "{err}"
    );
    assert!(!p.join("none.safetensors").exists());
    let (code, _, err) = sample(&["--adapter", name, "--backend", "cpu"], "cpu.safetensors");
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("--adapter"), "{err}");
}

#[test]
fn tiles_are_tuned_cached_printed_and_never_change_results() {
    let Some(ctx) = gpu::gpu_or_skip() else { return };
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path();
    let cache = p.join("cache");
    let env = [("XDG_CACHE_HOME", cache.to_str().unwrap())];
    let file = cache.join("dmc/gpu-tiles.json");
    let name = ctx.adapter.name.as_str();
    let mine = |out: &str| -> serde_json::Value {
        let list: serde_json::Value = serde_json::from_str(out).unwrap_or_else(|e| panic!("{e}: {out}"));
        list.as_array()
            .unwrap()
            .iter()
            .find(|a| a["name"] == name)
            .cloned()
            .unwrap_or_else(|| panic!("{out}"))
    };
    // before tuning: every class at its default, nothing written
    let (code, out, err) = dmc(&["devices", "--json"], p, &env);
    assert_eq!(code, 0, "{err}");
    let tiles = mine(&out)["tiles"].as_array().unwrap().clone();
    assert_eq!(tiles.len(), 13, "{tiles:?}");
    assert!(tiles.iter().all(|t| t["source"] == "default"), "{tiles:?}");
    assert!(!file.exists());
    // --tune measures every class and caches it; the plain listing then shows the cached choice
    let (code, out, err) = dmc(&["devices", "--tune", "--json"], p, &env);
    assert_eq!(code, 0, "{err}");
    let tuned = mine(&out)["tiles"].as_array().unwrap().clone();
    assert!(
        tuned
            .iter()
            .all(|t| t["source"] == "measured" && t["candidates"].as_array().is_some_and(|c| !c.is_empty())),
        "{tuned:?}"
    );
    assert!(file.exists());
    let (code, text, err) = dmc(&["devices"], p, &env);
    assert_eq!(code, 0, "{err}");
    assert!(text.contains("gemm n<=64 k<=64: ") && text.contains("(cached"), "{text}");
    // a sample with the tuned tiles equals one with the fixed default, bit for bit
    let run = |extra: &[&str], out: &str| {
        let mut a = vec!["sample", "--backend", "gpu", "-n", "9", "--steps", "3", "-q", "-o", out];
        a.extend_from_slice(extra);
        let (code, _, err) = dmc(&a, p, &env);
        assert_eq!(code, 0, "{err}");
        assert!(err.is_empty(), "{err}");
        samples(&p.join(out))
    };
    assert_eq!(run(&[], "tuned.safetensors"), run(&["--no-tune"], "fixed.safetensors"));
    // a corrupt cache is one warning line and the default, never a failure
    std::fs::write(&file, b"{ not json").unwrap();
    let (code, _, err) =
        dmc(&["sample", "--backend", "gpu", "-n", "3", "--steps", "2", "-o", "c.safetensors"], p, &env);
    assert_eq!(code, 0, "{err}");
    assert!(
        err.lines().any(|l| l.starts_with("warning: the GPU tile cache") && l.contains("not valid")),
        "{err}"
    );
    let (code, _, err) = dmc(&["devices"], p, &env);
    assert_eq!(code, 0, "{err}");
    assert!(err.contains("warning: the GPU tile cache"), "{err}");
}

/// A distilled student (`dmc distill`, 8 -> 2 DDIM steps, or a consistency student of 2 steps)
/// is an ordinary model: with no sampler flags it samples its recorded chain alike on both
/// engines, and classifier guidance at its two steps (the clean-prediction correction the
/// samplers other than DDPM take) runs on both engines and agrees.
#[test]
fn a_distilled_student_samples_and_takes_guidance_alike_on_gpu_and_cpu() {
    if gpu::gpu_or_skip().is_none() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path();
    let ok = |args: &[&str]| {
        let (code, _, err) = dmc(args, p, &[]);
        assert_eq!(code, 0, "dmc {args:?}: {err}");
        err
    };
    ok(&[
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
        "v",
        "--seed",
        "3",
        "-o",
        "t.safetensors",
    ]);
    // a progressive student (DDIM) and a consistency one (the consistency sampler's re-noising)
    for (student, how, sampler) in [("s", "progressive", "ddim"), ("c", "consistency", "consistency")] {
        let model = format!("{student}.safetensors");
        ok(&[
            "distill",
            "--teacher",
            "t.safetensors",
            "--method",
            how,
            "--task",
            "toy2d",
            "-n",
            "200",
            "--from",
            "8",
            "--to",
            "2",
            "--steps",
            "4",
            "--batch-size",
            "16",
            "-o",
            &model,
        ]);
        for method in [
            &["--method", "coupled"][..],
            &["--method", "cg", "--guidance-scale", "0.5", "--classifier", "toy2d"],
        ] {
            let run = |backend: &str| {
                let out = format!("{backend}.safetensors");
                let mut a = vec!["sample", "--model", &model, "--mode", "all", "-n", "7", "--seed", "9"];
                a.extend_from_slice(method);
                a.extend(["--backend", backend, "--json", "-o", &out]);
                let (code, json, err) = dmc(&a, p, &[]);
                assert_eq!(code, 0, "{method:?} {backend}: {err}");
                let line = format!("sampler: {sampler}, 2 steps");
                assert!(err.contains(&line), "the recorded chain, said on stderr: {err}");
                let v: serde_json::Value = serde_json::from_str(json.trim()).unwrap();
                (samples(&p.join(&out)), v["network_evaluations"]["backward_rows"].as_u64().unwrap())
            };
            let ((g, gb), (c, cb)) = (run("gpu"), run("cpu"));
            assert_eq!(gb, cb, "{method:?}: the same backward rows on both engines");
            assert_eq!(cb > 0, method[1] == "cg", "{method:?}: guidance takes backward rows, coupling none");
            assert_close(&g, &c, tol::GPU_F32, &format!("{how} student {method:?}: gpu vs cpu"));
        }
    }
}
