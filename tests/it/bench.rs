//! `dmc bench` (docs/architecture.md, "How `dmc eval` and `dmc bench` flow"): one table comparing coupling,
//! classifier guidance and classifier-free guidance — its lines equal the `dmc eval` runs they stand for (cfg
//! at 1 is the conditional model, cg at 0 the unimodal one), its cost columns follow the accounting (cfg 2x
//! the forward rows, cg one backward row per move), and a bad line fails before any line runs.

use crate::common::cli::{dmc, ok};

use std::path::Path;

fn train(objective: &str, out: &str, dir: &Path) {
    ok(
        &[
            "train",
            "--task",
            "toy2d",
            "--objective",
            objective,
            "-n",
            "400",
            "--steps",
            "20",
            "--batch-size",
            "32",
            "-o",
            out,
        ],
        dir,
    );
}

const SAMPLING: [&str; 8] = ["--per-mode", "12", "--sampler", "ddpm", "--steps", "10", "--backend", "cpu"];

#[test]
fn bench_lines_are_the_evaluations_they_stand_for_with_honest_costs() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path();
    train("unimodal", "u.safetensors", p);
    train("conditional", "c.safetensors", p);
    let mut args = vec![
        "bench",
        "--task",
        "toy2d",
        "--unimodal",
        "u.safetensors",
        "--conditional",
        "c.safetensors",
        "--cg-scales",
        "0,3",
        "--cfg-scales",
        "1,2",
        "--json",
    ];
    args.extend(SAMPLING);
    let out = ok(&args, p);
    let lines: Vec<serde_json::Value> = out.lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    let methods: Vec<(&str, f64)> = lines
        .iter()
        .map(|l| (l["options"]["method"].as_str().unwrap(), l["options"]["guidance_scale"].as_f64().unwrap()))
        .collect();
    assert_eq!(
        methods,
        [
            ("coupled", 1.0),
            ("unimodal", 1.0),
            ("cg", 0.0),
            ("cg", 3.0),
            ("conditional", 1.0),
            ("cfg", 1.0),
            ("cfg", 2.0)
        ]
    );
    // each line is the dmc eval it stands for
    let mut eval = vec![
        "eval",
        "--task",
        "toy2d",
        "--model",
        "u.safetensors",
        "--method",
        "cg",
        "--guidance-scale",
        "3",
        "--json",
    ];
    eval.extend(SAMPLING);
    let e: serde_json::Value = serde_json::from_str(ok(&eval, p).trim()).unwrap();
    assert_eq!(e["metrics"], lines[3]["metrics"]);
    assert_eq!(e["network_evaluations"], lines[3]["network_evaluations"]);
    // cg at eta 0 samples like the unimodal model, cfg at lambda 1 like the conditional one
    assert_eq!(lines[2]["metrics"], lines[1]["metrics"]);
    assert_eq!(lines[5]["metrics"], lines[4]["metrics"]);
    assert_ne!(lines[6]["metrics"], lines[4]["metrics"]);
    // the cost accounting: 48 trajectories of 10 moves (cg: the last, noise-free, runs plain)
    let rows = |l: &serde_json::Value| {
        let n = &l["network_evaluations"];
        (n["forward_rows"].as_u64().unwrap(), n["backward_rows"].as_u64().unwrap())
    };
    let plain = 48 * 10;
    for (l, want) in lines.iter().zip([
        (plain, 0),
        (plain, 0),
        (plain, 48 * 9),
        (plain, 48 * 9),
        (plain, 0),
        (2 * plain, 0),
        (2 * plain, 0),
    ]) {
        assert_eq!(rows(l), want, "{}", l["options"]);
    }

    // stored lines tabulate without running anything; a bad line is named
    std::fs::write(p.join("lines.jsonl"), &out).unwrap();
    let stored = ok(&["bench", "--from", "lines.jsonl"], p);
    let rows: Vec<&str> = stored.lines().collect();
    // header, 7 lines, the data row, then a blank line and the coupled : cfg : cg time ratio
    assert_eq!(rows.len(), 2 + 7 + 1 + 2, "{stored}");
    assert!(rows[11].contains("coupled : cfg : cg = ") && rows[11].contains(" = 1 : "), "{stored}");
    // 12 samples a mode are too few for precision and recall (20 a side), enough for covariances
    assert!(
        rows[0].starts_with("| method | scale | accuracy | spurious | energy | cov ratio 1 | cov ratio 2 |"),
        "{stored}"
    );
    assert!(
        rows[9].starts_with("| data (held-out) | - | 1.000 | 0.0% |") && rows[9].ends_with("| - | - | - |")
    );
    assert!(rows[5].starts_with("| cg | 3 |") && rows[8].starts_with("| cfg | 2 |"), "{stored}");
    assert!(rows[5].contains("| 10 | 9 |") && rows[8].contains("| 20 | 0 |"), "row costs: {stored}");
    std::fs::write(p.join("bad.jsonl"), format!("{}\nnot json\n", out.lines().next().unwrap())).unwrap();
    let (code, _, err) = dmc(&["bench", "--from", "bad.jsonl"], p);
    assert_eq!(code, 1, "{err}");
    assert!(err.contains("bad.jsonl line 2"), "{err}");

    // the table: a header, a rule and one row per line, with the cost columns
    let mut args = vec!["bench", "--task", "toy2d", "--conditional", "c.safetensors", "--cfg-scales", "0,4"];
    args.extend(SAMPLING);
    let out = ok(&args, p);
    let table: Vec<&str> = out.lines().filter(|l| l.starts_with('|')).collect();
    assert_eq!(table.len(), 2 + 4 + 1, "{out}");
    assert!(
        table[0].contains("| accuracy | spurious | energy |") && table[0].ends_with("| ms / traj |"),
        "{out}"
    );
    assert!(table[2].starts_with("| coupled | - |") && table[5].starts_with("| cfg | 4 |"), "{out}");
    assert!(table[5].contains("| 20 | 0 |"), "cfg: 2 x 10 forward rows per trajectory: {out}");

    // the matched control of a live run: the cfg sweep at the coupled model's accuracy, one
    // row (or one `not matched` row naming the scales) after the table; with --json, one
    // matched_control object after the lines
    args.extend(["--matched-control", "--matched-metrics", "energy"]);
    let out = ok(&args, p);
    let after: Vec<&str> = out.lines().skip_while(|l| !l.starts_with("matched control")).collect();
    let rows: Vec<&&str> = after.iter().filter(|l| l.contains("| cfg c |")).collect();
    assert_eq!(rows.len(), 1, "{out}");
    assert!(
        rows[0].contains("| energy |") && (rows[0].ends_with(" | 1 |") || rows[0].contains("scales 0, 1, 4")),
        "one seed, or a refusal naming the sweep's scales: {out}"
    );
    args.push("--json");
    let out = ok(&args, p);
    let last: serde_json::Value = serde_json::from_str(out.lines().last().unwrap()).unwrap();
    assert_eq!(last["matched_control"]["metric"], "energy", "{out}");
    assert_eq!(out.lines().count(), 4 + 1, "{out}");
}

#[test]
fn models_that_record_different_samplers_are_not_compared() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path();
    train("unimodal", "u.safetensors", p);
    // the embedded model records dpm++2m over 50 trailing steps, the trained one nothing
    let base =
        ["bench", "--task", "toy2d", "--unimodal", "u.safetensors", "--per-mode", "12", "--backend", "cpu"];
    let (code, out, err) = dmc(&base, p);
    assert_eq!(code, 2, "{err}");
    assert!(out.is_empty() && !err.contains("bench 1/"), "no line may run: {out} {err}");
    assert!(
        err.contains("<embedded toy2d>: dpm++2m, 50 steps, trailing (sampler, steps, spacing recorded)")
            && err.contains("u.safetensors: ddpm, all steps, trailing")
            && err.contains("give --sampler, --steps and --spacing"),
        "{err}"
    );
    assert_eq!(err.trim().lines().count(), 1, "{err}");
    // one flag is not enough where the other fields still differ; all three are
    let mut one = base.to_vec();
    one.extend(["--sampler", "ddim"]);
    assert_eq!(dmc(&one, p).0, 2);
    let mut all = base.to_vec();
    all.extend(["--sampler", "ddpm", "--steps", "10", "--spacing", "trailing"]);
    let (code, _, err) = dmc(&all, p);
    assert_eq!(code, 0, "{err}");
}

#[test]
fn a_bad_line_fails_before_any_line_runs() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path();
    train("unimodal", "u.safetensors", p);
    // a unimodal model given as the conditional one: its conditional and cfg lines cannot run
    let mut args =
        vec!["bench", "--task", "toy2d", "--unimodal", "u.safetensors", "--conditional", "u.safetensors"];
    args.extend(SAMPLING);
    let (code, out, err) = dmc(&args, p);
    assert_eq!(code, 2, "{err}");
    assert!(out.is_empty() && !err.contains("bench 1/"), "no line may run: {out} {err}");
    assert!(err.contains("conditional line") && err.contains("needs a conditional model"), "{err}");
    assert_eq!(err.trim().lines().count(), 1, "{err}");

    let cases: [(&[&str], &str); 5] = [
        (&["bench", "--task", "drive"], "needs models to compare"),
        // the embedded coupled model alone has no sweep to match
        (&["bench", "--task", "toy2d", "--matched-control"], "--matched-control needs"),
        (&["bench", "--task", "toy2d", "--cg-scales", "1,x", "--unimodal", "u.safetensors"], "--cg-scales"),
        (
            &[
                "bench",
                "--task",
                "toy2d",
                "--unimodal",
                "u.safetensors",
                "--sampler",
                "ddpm",
                "--steps",
                "10",
                "--guidance-iters",
                "0",
            ],
            "--guidance-iters",
        ),
        (&["bench", "--task", "maze", "--unimodal", "u.safetensors"], "D = 2"),
    ];
    for (args, want) in cases {
        let (code, out, err) = dmc(args, p);
        assert_ne!(code, 0, "{args:?}");
        assert!(out.is_empty() && !err.contains("bench 1/"), "{args:?}: {out} {err}");
        assert!(err.contains(want), "{args:?}: {err}");
    }
}

#[test]
fn the_markdown_table_keeps_the_columns_some_line_has() {
    use dmc::bench::{markdown_table, BenchLine};
    use dmc::sampler::{Method, Summary};
    use dmc::task::Metrics;
    let metrics = |acc: f64, extra: &[(&str, f64)]| Metrics {
        task: "t".into(),
        samples: 10,
        label_names: vec!["a".into()],
        per_mode: Vec::new(),
        confusion: Vec::new(),
        accuracy: acc,
        pooled_accuracy: acc,
        extra: extra.iter().map(|(k, v)| (k.to_string(), *v)).collect(),
        ..Metrics::default()
    };
    let summary = |f: u64, b: u64| Summary {
        trajectories: 10,
        counts_per_mode: vec![10],
        steps: 5,
        forward_rows: f,
        backward_rows: b,
        seconds: 0.02,
        trajectory_steps_per_second: 0.0,
        backend: "cpu".into(),
    };
    let lines = [
        BenchLine {
            method: Method::Coupled,
            scale: None,
            sampler: None,
            steps: None,
            metrics: metrics(0.9, &[("min_ade", 8.6784), ("collision_rate", 0.2588)]),
            summary: summary(50, 0),
            model: "coupled".into(),
            only_mode: None,
            run: Default::default(),
        },
        BenchLine {
            method: Method::Cg,
            scale: Some(0.5),
            sampler: None,
            steps: None,
            metrics: metrics(1.0, &[("score", 84.73)]),
            summary: summary(50, 50),
            model: "unimodal".into(),
            only_mode: None,
            run: Default::default(),
        },
    ];
    let t = markdown_table(&lines);
    let rows: Vec<&str> = t.lines().collect();
    assert_eq!(
        rows,
        [
            "| method | scale | accuracy | collision_rate | min_ade | score | forward rows / traj | backward rows / traj | ms / traj |",
            "|---|---|---|---|---|---|---|---|---|",
            "| coupled | - | 0.900 | 25.9% | 8.678 | - | 5 | 0 | 2.00 |",
            "| cg | 0.5 | 1.000 | - | - | 84.73 | 5 | 5 | 2.00 |",
        ]
    );
    // precision and recall columns, and the data reference as a last row in the same columns
    let mut with_ref = lines.clone();
    with_ref[0].metrics.precision = Some(0.9);
    with_ref[0].metrics.recall = Some(f64::NAN);
    with_ref[1].metrics.reference = Some(Box::new(Metrics {
        precision: Some(0.99),
        recall: Some(0.98),
        ..metrics(1.0, &[("collision_rate", 0.0)])
    }));
    let t = markdown_table(&with_ref);
    let rows: Vec<&str> = t.lines().collect();
    assert_eq!(
        rows,
        [
            "| method | scale | accuracy | precision | recall | collision_rate | min_ade | score | forward rows / traj | backward rows / traj | ms / traj |",
            "|---|---|---|---|---|---|---|---|---|---|---|",
            "| coupled | - | 0.900 | 0.900 | NaN | 25.9% | 8.678 | - | 5 | 0 | 2.00 |",
            "| cg | 0.5 | 1.000 | - | - | - | - | 84.73 | 5 | 5 | 2.00 |",
            "| data (held-out) | - | 1.000 | 0.990 | 0.980 | 0.0% | - | - | - | - | - |",
        ]
    );
}

/// The results pages' sweep tables and paper tables are `dmc bench --from
/// docs/{sweep-*,paper-table-*}.jsonl`, verbatim, each on the page it belongs to.
#[test]
fn results_tables_are_the_stored_sweep_lines() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let page = |name: &str| std::fs::read_to_string(root.join("docs/results").join(name)).unwrap();
    let sweeps = [
        ("toy2d", "guidance.md"),
        ("drive", "guidance.md"),
        ("solvers-toy2d", "samplers.md"),
        ("solvers-drive", "samplers.md"),
        ("drive-cg-recipe", "guidance.md"),
        ("drive-cg-state-loss", "guidance.md"),
        ("drive-states-cg", "guidance.md"),
        ("drive-yield-cg", "guidance.md"),
        ("drive-states-yield-cg", "guidance.md"),
        ("drive-states-yield-cg-seed1", "guidance.md"),
    ]
    .map(|(t, p)| (format!("docs/sweep-{t}.jsonl"), p))
    .into_iter()
    .chain([
        ("docs/few-step-toy2d.jsonl".to_string(), "few-step.md"),
        ("docs/few-step-toy2d-consistency.jsonl".to_string(), "few-step.md"),
        ("docs/few-step-drive.jsonl".to_string(), "few-step.md"),
        ("docs/paper-table-1-cfg-balanced.jsonl".to_string(), "paper-tables.md"),
        ("docs/paper-table-3-unet1d.jsonl".to_string(), "paper-tables.md"),
    ]);
    let papers = [1, 2, 3].map(|n| (format!("docs/paper-table-{n}.jsonl"), "paper-tables.md"));
    for (file, name) in sweeps.chain(papers) {
        let table = ok(&["bench", "--from", &file], root);
        let table = table.trim_end();
        assert!(table.lines().count() > 2, "{file}: {table}");
        let text = page(name);
        assert!(
            text.contains(table),
            "docs/results/{name}'s table is not `dmc bench --from {file}`:\n{table}"
        );
        // and the page names the command that regenerates it
        assert!(text.contains(file.as_str()), "docs/results/{name} does not name {file}");
    }
}

/// `--samplers` / `--sampler-steps` (docs/perf.md, "Samplers: quality per network evaluation"): one plain
/// line per sampler and step count, each costing exactly its steps in forward rows, with sampler and steps
/// columns in the table; an unknown sampler is a usage error before anything runs.
#[test]
fn a_sampler_sweep_runs_every_sampler_at_every_step_count() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path();
    let args = [
        "bench",
        "--task",
        "toy2d",
        "--samplers",
        "ddpm,dpm++2m,dpm++2m-sde",
        "--sampler-steps",
        "5,12",
        "--per-mode",
        "30",
        "--held-out",
        "200",
        "--backend",
        "cpu",
        "--json",
    ];
    let out = ok(&args, p);
    let lines: Vec<serde_json::Value> = out.lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    assert_eq!(lines.len(), 6, "{out}");
    let mut seen = Vec::new();
    for l in &lines {
        let (sampler, steps) =
            (l["options"]["sampler"].as_str().unwrap(), l["options"]["steps"].as_u64().unwrap());
        let n = l["metrics"]["samples"].as_u64().unwrap();
        assert_eq!(
            l["network_evaluations"]["forward_rows"].as_u64().unwrap(),
            n * steps,
            "{sampler} {steps}"
        );
        assert!(l["metrics"]["accuracy"].as_f64().unwrap() > 0.9, "{sampler} {steps}: {}", l["metrics"]);
        seen.push(format!("{sampler} {steps}"));
    }
    assert_eq!(seen, ["ddpm 5", "ddpm 12", "dpm++2m 5", "dpm++2m 12", "dpm++2m-sde 5", "dpm++2m-sde 12"]);
    let file = p.join("sweep.jsonl");
    std::fs::write(&file, &out).unwrap();
    let table = ok(&["bench", "--from", file.to_str().unwrap()], p);
    assert!(
        table.contains("| sampler | steps |") && table.contains("| coupled | - | dpm++2m | 12 |"),
        "{table}"
    );
    // the quality-per-evaluation figure of the stored lines
    let png = p.join("nfe.png");
    let plot = |metric: &str| {
        let args = [
            "bench",
            "--from",
            file.to_str().unwrap(),
            "--plot",
            png.to_str().unwrap(),
            "--plot-metric",
            metric,
        ];
        dmc(&args, p)
    };
    let (code, _, err) = plot("energy");
    assert_eq!(code, 0, "{err}");
    assert_eq!(&std::fs::read(&png).unwrap()[..4], b"\x89PNG");
    let (code, _, err) = plot("nope");
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("nope"), "{err}");
    let (code, _, err) = dmc(&["bench", "--task", "toy2d", "--samplers", "ddpm,heun", "--per-mode", "5"], p);
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("heun"), "{err}");
}

/// A line whose samples diverge (here classifier guidance at an absurd scale) is reported and
/// left out; the other lines of the sweep still run and print.
#[test]
fn a_diverging_line_is_left_out_and_the_sweep_goes_on() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let model = root.join("assets/default-toy2d.safetensors");
    let dir = tempfile::tempdir().unwrap();
    let args = [
        "bench",
        "--task",
        "toy2d",
        "--unimodal",
        model.to_str().unwrap(),
        "--cg-scales",
        "0.1,1e30",
        "--per-mode",
        "20",
        "--held-out",
        "200",
        "--steps",
        "20",
        "--backend",
        "cpu",
    ];
    let (code, out, err) = dmc(&args, dir.path());
    assert_eq!(code, 0, "{err}");
    assert!(out.contains("| cg | 0.1 |"), "{out}");
    assert!(!out.contains("| cg | 1000000000000000000000000000000 |"), "{out}");
    assert!(
        out.contains("diverged (non-finite samples, left out): cg 1000000000000000000000000000000"),
        "{out}"
    );
    assert!(err.contains("diverged"), "{err}");
}

/// `--plot-x` (the paper tables' figures): the trade-off figure of Table I's stored lines draws every
/// method in its own colour and the data's point; a metric no line has is named in the error,
/// and `--plot-x` without `--plot` is a usage error.
#[test]
fn the_tradeoff_figure_draws_every_method() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let lines = root.join("docs/paper-table-1.jsonl");
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path();
    let png = p.join("t.png");
    let args = |x: &str| {
        vec![
            "bench".to_string(),
            "--from".into(),
            lines.display().to_string(),
            "--plot".into(),
            png.display().to_string(),
            "--plot-x".into(),
            x.into(),
            "--plot-metric".into(),
            "offroad_rate".into(),
        ]
    };
    let run = |a: Vec<String>| dmc(&a.iter().map(String::as_str).collect::<Vec<_>>(), p);
    let (code, _, err) = run(args("accuracy"));
    assert_eq!(code, 0, "{err}");
    let decoder = png::Decoder::new(std::io::BufReader::new(std::fs::File::open(&png).unwrap()));
    let mut reader = decoder.read_info().unwrap();
    let mut buf = vec![0; reader.output_buffer_size().unwrap()];
    let info = reader.next_frame(&mut buf).unwrap();
    assert_eq!((info.width, info.height), (1100, 700));
    let has = |c: [u8; 3]| buf.chunks_exact(3).any(|px| px == c);
    // coupled, unimodal, cg, conditional, cfg: the first five palette colours; the data in grey
    for i in 0..5 {
        assert!(has(dmc::task::plot::mode_color(i)), "colour {i} missing");
    }
    assert!(has([120, 120, 120]), "the data's point is missing");
    let (code, _, err) = run(args("nope"));
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("nope") && err.contains("offroad_rate"), "{err}");
    let (code, _, err) = dmc(&["bench", "--from", lines.to_str().unwrap(), "--plot-x", "accuracy"], p);
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("--plot"), "{err}");

    // the same lines over three training seeds, spread about the same means: every point gets
    // its error bars (the figure changes), and the points stay where they were
    let one_seed = std::fs::read(&png).unwrap();
    let (code, _, err) = run(args("accuracy"));
    assert_eq!(code, 0, "{err}");
    assert_eq!(std::fs::read(&png).unwrap(), one_seed, "the figure is deterministic");
    let text = std::fs::read_to_string(&lines).unwrap();
    let mut out = Vec::new();
    for (r, d) in [-0.02, 0.0, 0.02].iter().enumerate() {
        for l in text.lines() {
            let mut v: serde_json::Value = serde_json::from_str(l).unwrap();
            v["training_seed"] = serde_json::json!(r);
            let off = v["metrics"]["extra"]["offroad_rate"].as_f64().unwrap() + d;
            v["metrics"]["extra"]["offroad_rate"] = serde_json::json!(off);
            out.push(v.to_string());
        }
    }
    let seeds = p.join("seeds.jsonl");
    std::fs::write(&seeds, out.join("\n")).unwrap();
    let mut a = args("accuracy");
    a[2] = seeds.display().to_string();
    let (code, _, err) = run(a);
    assert_eq!(code, 0, "{err}");
    assert_ne!(std::fs::read(&png).unwrap(), one_seed, "no error bars were drawn");
}

/// Seeds and intervals: Table I's stored lines replicated over 3 training seeds (the lines'
/// `training_seed`) and 2 sampling seeds (`options.seed`), the accuracy shifted by a known
/// amount per seed, tabulate as one row per configuration with a `seeds` column, mean ± the t
/// interval over the training seeds (t_0.975,2 = 4.302653) and a note saying so; `--json`
/// carries mean, half-width and n; the matched control interpolates each sweep at the coupled
/// accuracy and names the scales where it cannot; a bad --matched-metrics is a usage error.
#[test]
fn replicate_lines_aggregate_over_training_and_sampling_seeds() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let text = std::fs::read_to_string(root.join("docs/paper-table-1.jsonl")).unwrap();
    let base: Vec<serde_json::Value> = text.lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    let (train_shift, sample_shift) = ([0.0, 0.01, -0.02], [0.0, 0.004]);
    let mut out = Vec::new();
    for (r, a) in train_shift.iter().enumerate() {
        for (s, b) in sample_shift.iter().enumerate() {
            for l in &base {
                let mut l = l.clone();
                l["training_seed"] = serde_json::json!(r as u64 + 7);
                l["options"]["seed"] = serde_json::json!(s as u64);
                let acc = l["metrics"]["accuracy"].as_f64().unwrap() + a + b;
                l["metrics"]["accuracy"] = serde_json::json!(acc);
                // one of drive-d2's six lines lacks the on-road collision rate
                if (r, s) == (2, 1) && l["model"].as_str().unwrap().ends_with("drive-d2.safetensors") {
                    l["metrics"]["extra"].as_object_mut().unwrap().remove("onroad_collision_rate");
                }
                out.push(l.to_string());
            }
        }
    }
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path();
    std::fs::write(p.join("seeds.jsonl"), out.join("\n")).unwrap();
    let table = ok(&["bench", "--from", "seeds.jsonl"], p);
    let rows: Vec<&str> = table.lines().filter(|l| l.starts_with("| ")).collect();
    assert_eq!(rows.len(), 1 + 14 + 1, "one row per configuration:\n{table}");
    assert!(rows[0].starts_with("| method | model | scale | seeds | accuracy |"), "{table}");
    // the expected interval: per training seed the mean of its two sampling seeds, then t over 3
    let acc0 = base[1]["metrics"]["accuracy"].as_f64().unwrap();
    let per_seed: Vec<f64> = train_shift.iter().map(|a| acc0 + a + 0.002).collect();
    let mean = per_seed.iter().sum::<f64>() / 3.0;
    let sd = (per_seed.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / 2.0).sqrt();
    let half = 4.302652729749464 * sd / 3f64.sqrt();
    let d1 = rows.iter().find(|r| r.starts_with("| coupled | drive-d1 |")).unwrap();
    assert!(d1.starts_with(&format!("| coupled | drive-d1 | - | 3 × 2 | {mean:.3} ± {half:.3} |")), "{d1}");
    // a metric the seeds share exactly: zero width
    assert!(d1.contains(" ± 0.0 |"), "{d1}");
    assert!(
        table.contains("over each row's 3 training seed(s)") && table.contains("not a bootstrap"),
        "{table}"
    );
    let d2 = rows.iter().find(|r| r.starts_with("| coupled | drive-d2 |")).unwrap();
    assert!(d2.contains(" (5/6 lines) |") && !d1.contains("lines)"), "{d2}");
    assert!(rows[15].starts_with("| data (held-out) | - | - | - | 1.000 |"), "{table}");

    let json = ok(&["bench", "--from", "seeds.jsonl", "--json"], p);
    let conf: Vec<serde_json::Value> = json.lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    assert_eq!(conf.len(), 14);
    let c = &conf[1];
    assert_eq!(c["configuration"]["model"], "drive-d1");
    assert_eq!((c["lines"].as_u64(), c["training_seeds"].as_array().unwrap().len()), (Some(6), 3));
    let a = &c["metrics"]["accuracy"];
    assert!((a["mean"].as_f64().unwrap() - mean).abs() < 1e-12, "{a}");
    assert!((a["half_width"].as_f64().unwrap() - half).abs() < 1e-9, "{a}");
    assert_eq!((a["n"].as_u64(), a["interval"].as_str()), (Some(3), Some("training seeds")));
    // the sampling part: +-0.002 around each seed's mean, so s_p^2 = 6 * 0.002^2 / 3 over 3
    // dof, for the mean of 6 lines
    let sampling = 3.182446305284263 * 0.002f64 * 2f64.sqrt() / 6f64.sqrt();
    assert!((a["sampling_half_width"].as_f64().unwrap() - sampling).abs() < 1e-9, "{a}");
    assert_eq!(a["sampling_dof"], 3);

    // the matched control: drive-d1 (accuracy ~0.787) lies between cg at 10 and 100
    let m =
        ok(&["bench", "--from", "seeds.jsonl", "--matched-control", "--matched-metrics", "offroad_rate"], p);
    let matched: Vec<&str> = m.lines().skip_while(|l| !l.starts_with("matched control")).collect();
    let d1 = matched.iter().find(|r| r.starts_with("| drive-d1 | cg drive-uni | offroad_rate |")).unwrap();
    assert!(d1.contains("| 10..100 |") && d1.ends_with(" | 3 |"), "{d1}");
    // the offroad rates are the seeds' alike, so the difference has no spread, and it is the
    // interpolation of the stored sweep at each seed's accuracy
    assert!(d1.contains(" ± 0.0 | 3 |"), "{d1}");
    let em = matched.iter().find(|r| r.starts_with("| drive-em | cg drive-uni |")).unwrap();
    assert!(
        em.contains("not matched:") && em.contains("outside") && em.contains("scales 0, 1, 10, 100"),
        "{em}"
    );
    let mj = ok(
        &[
            "bench",
            "--from",
            "seeds.jsonl",
            "--json",
            "--matched-control",
            "--matched-metrics",
            "offroad_rate",
        ],
        p,
    );
    let mj: Vec<serde_json::Value> = mj
        .lines()
        .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap())
        .filter(|v| v.get("matched_control").is_some())
        .collect();
    assert_eq!(mj.len(), 5 * 2, "one per (coupled model, baseline) for one metric");
    let d1 = &mj[2]["matched_control"];
    assert_eq!((d1["coupled"].as_str(), d1["baseline"].as_str()), (Some("drive-d1"), Some("cg")));
    assert_eq!(d1["difference"]["n"], 3);
    assert!(d1["difference"]["half_width"].as_f64().unwrap().abs() < 1e-12, "{d1}");
    // and the file with matched-control lines still tabulates (they are skipped)
    std::fs::write(p.join("with-matched.jsonl"), format!("{}\n{}\n", out.join("\n"), mj[0])).unwrap();
    assert_eq!(ok(&["bench", "--from", "with-matched.jsonl"], p), table);
    let (code, _, err) =
        dmc(&["bench", "--from", "seeds.jsonl", "--matched-control", "--matched-metrics", "nope"], p);
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("--matched-metrics") && err.contains("nope"), "{err}");
    assert_eq!(err.trim().lines().count(), 1, "{err}");
}
