//! The drive and maze recipes end to end at tiny budgets (CI): `dmc train --task T`
//! with the recipe's architecture, `dmc data` scene files fed to `dmc sample --context`, and
//! `dmc eval` with its per-mode tables. The recipes at full budget are recorded in docs/recipes.md and docs/results/.

use crate::common::cli::{dmc, ok};

fn json(s: &str) -> serde_json::Value {
    serde_json::from_str(s.trim().lines().last().unwrap()).unwrap()
}

/// `eval --plot` wrote a decodable PNG of a plausible size with more than one colour.
fn assert_png(path: &std::path::Path) {
    let file = std::fs::File::open(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let mut r = png::Decoder::new(std::io::BufReader::new(file)).read_info().unwrap();
    let mut buf = vec![0; r.output_buffer_size().unwrap()];
    let info = r.next_frame(&mut buf).unwrap();
    assert!(info.width >= 100 && info.height >= 100, "{}x{}", info.width, info.height);
    let px = &buf[..info.buffer_size()];
    let first = &px[..info.line_size / info.width as usize];
    assert!(px.chunks(first.len()).any(|c| c != first), "{}: a blank image", path.display());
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
    // the recipe's state loss is on, and stays an x0 network's: `--prediction v` trains without it by default
    let state_loss = |file: &str| {
        let m = dmc::model::ModelFile::load(p.join(file)).unwrap();
        m.model.meta.training.unwrap()["config"]["state_loss"].as_f64().unwrap_or(0.0)
    };
    assert_eq!(state_loss("d.safetensors"), dmc::train::recipe::recipe("drive").unwrap().state_loss);
    assert!(state_loss("d.safetensors") > 0.0);
    let tiny = ["train", "--task", "drive", "-n", "400", "--steps", "1", "--batch-size", "4"];
    ok(&[&tiny[..], &["--prediction", "v", "-o", "v.safetensors"]].concat(), p);
    assert_eq!(state_loss("v.safetensors"), 0.0);
    // ... and takes one when asked, on the xhat_0 its output converts to
    ok(&[&tiny[..], &["--prediction", "v", "--state-loss", "0.5", "-o", "vs.safetensors"]].concat(), p);
    assert_eq!(state_loss("vs.safetensors"), 0.5);
    ok(&[&tiny[..], &["--state-loss", "0", "-o", "z.safetensors"]].concat(), p);
    assert_eq!(state_loss("z.safetensors"), 0.0);
    // --balance-modes: the recipe's for the coupled objective, `--balance-modes [true|false]`
    // overrides it, and the baselines never take it by default and refuse it when asked
    let balanced = |file: &str| {
        let m = dmc::model::ModelFile::load(p.join(file)).unwrap();
        m.model.meta.training.unwrap()["config"]["balance_modes"].as_bool().unwrap_or(false)
    };
    let drive = dmc::train::recipe::recipe("drive").unwrap();
    assert_eq!(balanced("d.safetensors"), drive.balance_modes);
    ok(&[&tiny[..], &["--balance-modes", "-o", "b.safetensors"]].concat(), p);
    assert!(balanced("b.safetensors"));
    ok(&[&tiny[..], &["--balance-modes", "false", "-o", "nb.safetensors"]].concat(), p);
    assert!(!balanced("nb.safetensors"));
    ok(&[&tiny[..], &["--objective", "unimodal", "-o", "u.safetensors"]].concat(), p);
    assert!(!balanced("u.safetensors"));
    // the conditional objective takes it when asked (its label-kept rows), never by default
    ok(&[&tiny[..], &["--objective", "conditional", "-o", "c.safetensors"]].concat(), p);
    assert!(!balanced("c.safetensors"));
    ok(&[&tiny[..], &["--objective", "conditional", "--balance-modes", "-o", "cb.safetensors"]].concat(), p);
    assert!(balanced("cb.safetensors"));
    let (code, _, err) = dmc(
        &[&tiny[..], &["--objective", "unimodal", "--balance-modes", "-o", "ub.safetensors"]].concat(),
        p,
    );
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("--balance-modes") && err.contains("coupled"), "{err}");
    assert!(!p.join("ub.safetensors").exists(), "a refused run wrote its output");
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
            "--plot",
            "drive.png",
        ],
        p,
    );
    assert_png(&p.join("drive.png"));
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
            "--plot",
            "maze.png",
        ],
        p,
    );
    assert_png(&p.join("maze.png"));
    let v = json(&out);
    let m = &v["metrics"];
    assert_eq!(m["task"], "maze", "{v}");
    let per_mode = m["per_mode"].as_array().unwrap_or_else(|| panic!("no per_mode: {v}"));
    assert_eq!(per_mode.len(), 3, "{v}");
    let count: u64 = per_mode.iter().map(|pm| pm["count"].as_u64().unwrap()).sum();
    assert!(count > 0 && m["samples"].as_u64() == Some(count), "{v}");
    let num = |x: &serde_json::Value, what: &str| -> f64 {
        x.as_f64().filter(|f| f.is_finite()).unwrap_or_else(|| panic!("{what} is not a finite number: {v}"))
    };
    for key in ["success", "reward", "score", "wall_cross"] {
        let overall = num(&m["extra"][key], key);
        // the overall figure is the mean over the modes that were sampled
        let sampled: Vec<f64> = per_mode
            .iter()
            .filter(|pm| pm["count"].as_u64().unwrap() > 0)
            .map(|pm| num(&pm["extra"][key], key))
            .collect();
        let mean = sampled.iter().sum::<f64>() / sampled.len() as f64;
        assert!((overall - mean).abs() <= 1e-9 * mean.abs().max(1.0), "{key}: {overall} vs {mean}");
        if key == "success" || key == "wall_cross" {
            assert!((0.0..=1.0).contains(&overall), "{key} = {overall}");
        }
    }
    // each mode's score is its mean reward on the D4RL scale of that mode's references
    for pm in per_mode.iter().filter(|pm| pm["count"].as_u64().unwrap() > 0) {
        let (lo, hi) = (num(&pm["extra"]["r_min"], "r_min"), num(&pm["extra"]["r_max"], "r_max"));
        let want = 100.0 * (num(&pm["extra"]["reward"], "reward") - lo) / (hi - lo);
        let got = num(&pm["extra"]["score"], "score");
        assert!((got - want).abs() <= 1e-9 * want.abs().max(1.0), "score {got} vs {want}");
    }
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

/// docs/recipes.md states the values `dmc train --task T` uses (train/recipe.rs).
#[test]
fn documented_recipes_are_the_code_recipes() {
    use dmc::nn::ArchConfig;
    use dmc::train::recipe::recipe;
    let readme = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/docs/recipes.md")).unwrap();
    // one line, single spaces: the paragraphs wrap anywhere
    let readme = readme.split_whitespace().collect::<Vec<_>>().join(" ");
    let thousands =
        |n: usize| if n >= 1000 { format!("{} {:03}", n / 1000, n % 1000) } else { n.to_string() };
    let has = |task: &str, phrase: String| {
        assert!(readme.contains(&phrase), "docs/recipes.md's {task} recipe does not say `{phrase}`");
    };
    let default = dmc::train::optim::OptimConfig::default();
    for task in ["toy2d", "drive", "maze"] {
        let r = recipe(task).unwrap();
        assert_eq!(r.schedule, dmc::schedule::ScheduleKind::Linear, "{task}");
        assert_eq!(r.train_steps, 1000, "{task}");
        // what docs/recipes.md leaves unsaid is the optimiser default
        let o = &r.optim;
        assert_eq!(
            (o.ema, o.clip, o.weight_decay),
            (default.ema, default.clip, default.weight_decay),
            "{task}"
        );
        match (task, &r.arch) {
            ("toy2d", ArchConfig::Mlp(c)) => {
                assert_eq!(r.state_loss, 0.0, "docs/recipes.md: toy2d has no state loss");
                has(task, format!("mlp D={}, H={}, {} blocks", c.dim, c.hidden, c.blocks));
                has(task, format!("radius delta = {}", r.delta));
                has(task, format!("sigma = {}", r.sigma));
                has(task, format!("linear schedule, T = {}", r.train_steps));
                has(task, format!("{} samples (seed 0)", thousands(r.data)));
                has(
                    task,
                    format!(
                        "{} steps of {} rows, AdamW lr {:e}, {} warm-up steps",
                        thousands(r.steps),
                        r.batch,
                        o.lr,
                        o.warmup
                    ),
                );
                has(task, format!("EMA {}", o.ema));
                assert!(c.cond_dim.is_none() && c.labels.is_none());
            }
            ("drive", ArchConfig::Transformer(c)) => {
                has(task, format!("{} scenes of `dmc data --task drive`", thousands(r.data)));
                has(
                    task,
                    format!(
                        "transformer over {} tokens of {} numbers, width {}, {} heads, {} layers, MLP ratio {}",
                        c.tokens,
                        c.dim / c.tokens,
                        c.width,
                        c.heads,
                        c.layers,
                        c.ratio
                    ),
                );
                has(task, format!("D = {}", c.dim));
                has(task, format!("x {} features", c.ctx_dim.unwrap()));
                assert_eq!(c.ctx_layers, 1, "docs/recipes.md: through one encoder layer");
                has(task, format!("delta = {}, sigma = {}", r.delta, r.sigma));
                has(
                    task,
                    format!(
                        "{} steps of {} rows, AdamW lr {:e}, {} warm-up steps",
                        r.steps, r.batch, o.lr, o.warmup
                    ),
                );
                has(task, format!("with the state loss (`--state-loss {}`", r.state_loss));
                assert!(r.balance_modes, "docs/recipes.md: the drive recipe balances the modes");
                has(task, "every mode drawn alike in a batch (`--balance-modes`".to_string());
            }
            ("maze", ArchConfig::Mlp(c)) => {
                assert_eq!(r.state_loss, 0.0, "docs/recipes.md: maze has no state loss");
                has(task, format!("{} windows of H = {} steps", thousands(r.data), c.dim / 6));
                has(task, format!("(D = {})", c.dim));
                has(task, format!("mlp, hidden {}, {} blocks, cond_proj", c.hidden, c.blocks));
                assert_eq!(c.cond_dim, Some(4), "docs/recipes.md: a global condition of 4 numbers");
                has(task, format!("delta {}, sigma {}", r.delta, r.sigma));
                has(task, format!("{} steps of {} rows, lr {:e}", r.steps, r.batch, o.lr));
                assert_eq!(o.warmup, default.warmup, "{task}");
            }
            (t, a) => panic!("{t}: unexpected architecture {a:?}"),
        }
    }
}

/// Architecture flags without `--arch` change the recipe's network (they were once ignored
/// silently); a flag of the other kind is a usage error naming it, and nothing is written.
#[test]
fn architecture_flags_override_the_recipe_and_wrong_kind_flags_are_named() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path();
    let base = ["train", "--task", "toy2d", "-n", "200", "--steps", "2", "--batch-size", "16"];
    let with = |extra: &[&str]| -> Vec<String> { base.iter().chain(extra).map(|s| s.to_string()).collect() };
    let args = with(&["--hidden", "24", "--blocks", "2", "--time-dim", "16", "-o", "m.safetensors"]);
    ok(&args.iter().map(String::as_str).collect::<Vec<_>>(), p);
    let bytes = std::fs::read(p.join("m.safetensors")).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    assert_eq!(st.tensor("in_proj.weight").unwrap().shape(), &[24, 2]);
    assert!(st.tensor("blocks.1.ln.weight").is_ok() && st.tensor("blocks.2.ln.weight").is_err());
    assert_eq!(st.tensor("time.l1.weight").unwrap().shape(), &[24, 16]);

    let args = with(&["--width", "32", "-o", "bad.safetensors"]);
    let (code, _, err) = dmc(&args.iter().map(String::as_str).collect::<Vec<_>>(), p);
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("--width") && err.contains("toy2d") && err.contains("mlp"), "{err}");
    assert!(!p.join("bad.safetensors").exists());

    // with --arch too, a flag of the other kind is named, not dropped
    let (code, _, err) = dmc(
        &[
            "init",
            "--modes",
            "2",
            "--arch",
            "mlp",
            "--dim",
            "2",
            "--hidden",
            "8",
            "--blocks",
            "1",
            "--ctx-dim",
            "5",
            "-o",
            "bad.safetensors",
        ],
        p,
    );
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("--ctx-dim is not an option of --arch mlp"), "{err}");
    assert!(!p.join("bad.safetensors").exists());
}

/// A transformer on maze: `--arch transformer` takes the global condition's width (start and goal)
/// from the data, the model stores `cond_proj`, and `dmc eval` conditions its plans on it.
#[test]
fn a_transformer_trains_on_maze_with_the_condition_on_its_time_token() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path();
    #[rustfmt::skip]
    let train = [
        "train", "--task", "maze", "--horizon", "16", "-n", "200", "--steps", "2", "--batch-size", "8",
        "--arch", "transformer", "--tokens", "8", "--width", "16", "--heads", "2", "--layers", "1",
        "-o", "tf.safetensors",
    ];
    ok(&train, p);
    let bytes = std::fs::read(p.join("tf.safetensors")).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    assert_eq!(st.tensor("cond_proj.weight").unwrap().shape(), &[16, 4]);
    assert!(st.tensor("ctx_in.weight").is_err(), "no scene context: the condition is global");
    #[rustfmt::skip]
    let eval = [
        "eval", "--task", "maze", "--horizon", "16", "--model", "tf.safetensors", "--scenes", "2",
        "--per-mode", "1", "--held-out", "30", "--steps", "3", "--no-reference", "--json",
    ];
    let out = ok(&eval, p);
    assert!(json(&out)["metrics"]["extra"]["wall_cross"].is_number(), "{out}");
}

/// `drive-xy`, `drive-smooth`, `drive-states` and `drive-states-routes` end to end at a tiny
/// budget: the drive recipe's network trains on the other representations (and on the context
/// with routes) and `dmc eval` scores and plots them with drive's metrics.
#[test]
fn the_path_representations_of_drive_train_and_evaluate() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path();
    for task in ["drive-xy", "drive-smooth", "drive-states", "drive-states-routes"] {
        let model = format!("{task}.safetensors");
        let plot = format!("{task}.png");
        let out = ok(
            &[
                "train",
                "--task",
                task,
                "-n",
                "300",
                "--steps",
                "2",
                "--batch-size",
                "16",
                "-o",
                &model,
                "--json",
            ],
            p,
        );
        assert_eq!(json(&out)["steps"], 2, "{task}: {out}");
        let args = [
            "eval",
            "--task",
            task,
            "--model",
            &model,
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
            "--json",
            "--plot",
            &plot,
        ];
        let v = json(&ok(&args, p));
        assert_png(&p.join(&plot));
        for key in ["acc_st", "acc_sp", "min_ade", "min_fde", "collision_rate", "offroad_rate"] {
            assert!(v["metrics"]["extra"][key].is_number(), "{task} {key}: {v}");
        }
        // the data's own row reads back to zero off-road through each representation
        assert_eq!(v["metrics"]["reference"]["extra"]["offroad_rate"], 0.0, "{task}: {v}");
    }
}

/// The `-routes` tasks train by their base task's recipe, with the context width of the route
/// tokens (29 features against 28).
#[test]
fn the_routes_tasks_use_their_base_recipe_with_one_more_context_feature() {
    use dmc::nn::ArchConfig;
    use dmc::task::drive::{FEATURES, ROUTE_FEATURES};
    let ctx_dim = |r: &dmc::train::recipe::Recipe| match &r.arch {
        ArchConfig::Transformer(t) => t.ctx_dim,
        other => panic!("not a transformer: {other:?}"),
    };
    for base in ["drive", "drive-xy", "drive-smooth", "drive-states"] {
        let plain = dmc::train::recipe::recipe(base).unwrap();
        let routes = dmc::train::recipe::recipe(&format!("{base}-routes")).unwrap();
        assert_eq!(ctx_dim(&plain), Some(FEATURES), "{base}");
        assert_eq!(ctx_dim(&routes), Some(ROUTE_FEATURES), "{base}-routes");
        assert_eq!(
            (routes.steps, routes.state_loss, routes.balance_modes, routes.prediction),
            (plain.steps, plain.state_loss, plain.balance_modes, plain.prediction),
            "{base}-routes"
        );
        let task = dmc::task::task_by_name(&format!("{base}-routes")).unwrap();
        assert_eq!(task.context_shape().unwrap().1, ROUTE_FEATURES);
    }
}
