//! Issue #6: the drive and maze recipes end to end at tiny budgets (CI): `dmc train --task T`
//! with the recipe's architecture, `dmc data` scene files fed to `dmc sample --context`, and
//! `dmc eval` with its per-mode tables. The recipes at full budget are recorded in README.

mod cli_common;
use cli_common::{dmc, ok};

fn json(s: &str) -> serde_json::Value {
    serde_json::from_str(s.trim().lines().last().unwrap()).unwrap()
}

#[test]
fn drive_recipe_trains_a_context_transformer_that_samples_dmc_data_scenes() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path();
    let out = ok(
        &[
            "train",
            "--task",
            "drive",
            "-n",
            "400",
            "--steps",
            "3",
            "--batch-size",
            "16",
            "-o",
            "d.safetensors",
            "--json",
        ],
        p,
    );
    let v = json(&out);
    assert_eq!(v["steps"], 3, "{v}");
    // scene files of any size (modes may be missing from a handful of scenes)
    ok(&["data", "--task", "drive", "-n", "3", "--seed", "5", "-o", "scenes.safetensors"], p);
    let out = ok(
        &[
            "sample",
            "--model",
            "d.safetensors",
            "--context",
            "scenes.safetensors",
            "--mode",
            "all",
            "-n",
            "2",
            "--steps",
            "4",
            "--backend",
            "cpu",
            "--json",
            "-o",
            "s.safetensors",
        ],
        p,
    );
    let v = json(&out);
    assert_eq!(v["trajectories"], 3 * 9 * 2, "{v}");
    assert_eq!(v["network_evaluations"]["forward_rows"], 3 * 9 * 2 * 4);
    // the model without context fails with one line naming the flag
    let (code, _, err) = dmc(&["sample", "--model", "d.safetensors", "-n", "1", "-o", "x.safetensors"], p);
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("--context"), "{err}");
    // dmc eval: the per-mode table with the drive metrics, coupled and CG
    let out = ok(
        &[
            "eval",
            "--task",
            "drive",
            "--model",
            "d.safetensors",
            "--per-mode",
            "2",
            "--scenes",
            "2",
            "--held-out",
            "40",
            "--steps",
            "3",
            "--backend",
            "cpu",
            "--json",
        ],
        p,
    );
    let v = json(&out);
    for key in ["acc_st", "acc_sp", "min_ade", "min_fde", "collision_rate", "offroad_rate"] {
        assert!(v["metrics"]["extra"][key].is_number(), "{key}: {v}");
    }
    let out = ok(
        &[
            "eval",
            "--task",
            "drive",
            "--model",
            "d.safetensors",
            "--per-mode",
            "1",
            "--scenes",
            "2",
            "--held-out",
            "40",
            "--steps",
            "3",
            "--backend",
            "cpu",
            "--method",
            "cg",
            "--guidance-scale",
            "5",
            "--json",
        ],
        p,
    );
    let v = json(&out);
    assert!(v["network_evaluations"]["backward_rows"].as_u64().unwrap() > 0, "{v}");
}

#[test]
fn maze_recipe_follows_the_horizon_and_inpaints_start_and_goal() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path();
    ok(
        &[
            "train",
            "--task",
            "maze",
            "--horizon",
            "16",
            "-n",
            "300",
            "--steps",
            "3",
            "--batch-size",
            "16",
            "-o",
            "m.safetensors",
        ],
        p,
    );
    ok(&["data", "--task", "maze", "--horizon", "16", "-n", "4", "-o", "starts.safetensors"], p);
    let out = ok(
        &[
            "sample",
            "--model",
            "m.safetensors",
            "--context",
            "starts.safetensors",
            "--mode",
            "1",
            "-n",
            "3",
            "--steps",
            "5",
            "--inpaint",
            "--backend",
            "cpu",
            "--json",
            "-o",
            "plans.safetensors",
        ],
        p,
    );
    assert_eq!(json(&out)["trajectories"], 12);
    // the plans start and end at the scene's start and goal (cond = start xy, goal xy)
    let read = |file: &str, name: &str| -> Vec<f32> {
        let bytes = std::fs::read(p.join(file)).unwrap();
        let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
        let t = st.tensor(name).unwrap();
        t.data().chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect()
    };
    let (plans, cond) = (read("plans.safetensors", "samples"), read("starts.safetensors", "cond"));
    let d = 6 * 16;
    for r in 0..12 {
        let (x, c) = (&plans[r * d..(r + 1) * d], &cond[(r / 3) * 4..(r / 3) * 4 + 4]);
        for (got, want) in [(x[0], c[0]), (x[1], c[1]), (x[d - 6], c[2]), (x[d - 5], c[3])] {
            assert!((got - want).abs() < 1e-4 * want.abs().max(1.0), "plan {r}: {got} vs {want}");
        }
    }
    // eval infers the horizon from the model and reports the maze metrics
    let out = ok(
        &[
            "eval",
            "--task",
            "maze",
            "--model",
            "m.safetensors",
            "--per-mode",
            "1",
            "--scenes",
            "3",
            "--held-out",
            "30",
            "--steps",
            "3",
            "--inpaint",
            "--backend",
            "cpu",
            "--json",
        ],
        p,
    );
    let v = json(&out);
    assert!(v["metrics"]["extra"].is_object(), "{v}");
    // inpainting a task without a condition is one clear line
    let (code, _, err) = dmc(&["sample", "--inpaint", "-n", "2", "-o", "x.safetensors"], p);
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("--inpaint"), "{err}");
}

#[test]
fn every_recipe_serves_the_conditional_and_unimodal_objectives() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path();
    ok(&["data", "--task", "drive", "-n", "2", "--seed", "9", "-o", "scenes.safetensors"], p);
    for task in ["toy2d", "drive"] {
        for objective in ["conditional", "unimodal"] {
            let file = format!("{task}-{objective}.safetensors");
            ok(
                &[
                    "train",
                    "--task",
                    task,
                    "--objective",
                    objective,
                    "-n",
                    "300",
                    "--steps",
                    "2",
                    "--batch-size",
                    "8",
                    "-o",
                    &file,
                ],
                p,
            );
            let method = if objective == "conditional" { "cfg" } else { "cg" };
            let mut args = vec![
                "sample",
                "--model",
                &file,
                "--method",
                method,
                "--guidance-scale",
                "2",
                "--mode",
                "0",
                "-n",
                "3",
                "--steps",
                "3",
                "--backend",
                "cpu",
                "--json",
                "-o",
                "s.safetensors",
            ];
            if task == "drive" {
                args.extend(["--context", "scenes.safetensors"]);
            }
            let v = json(&ok(&args, p));
            let n = v["trajectories"].as_u64().unwrap();
            let ev = &v["network_evaluations"];
            if method == "cfg" {
                assert_eq!(ev["forward_rows"].as_u64().unwrap(), 2 * 3 * n, "{task}: {v}");
            } else {
                // 3 moves, the last one (to t = 0) noise-free and so unguided
                assert_eq!(ev["backward_rows"].as_u64().unwrap(), 2 * n, "{task}: {v}");
            }
        }
    }
}
