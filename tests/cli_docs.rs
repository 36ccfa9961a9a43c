//! Issue #16: README's flags exist in the matching `--help`, nothing a user reads points outside
//! the repository, and the command-line polish (completions, man pages, `--json` of `data` and
//! `init`, integer data fields, `train --data` taking D from the data, `eval`'s flag names).

mod cli_common;
use cli_common::{dmc, ok};

use std::collections::BTreeMap;

const COMMANDS: [&str; 14] = [
    "sample",
    "schedule",
    "prior",
    "train",
    "distill",
    "devices",
    "data",
    "eval",
    "bench",
    "init",
    "merge",
    "record-sampler",
    "completions",
    "man",
];

fn root() -> &'static std::path::Path {
    std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
}

/// Every command's `--help`, by name ("" for `dmc --help`).
fn helps() -> BTreeMap<&'static str, String> {
    let dir = std::env::temp_dir();
    let mut h = BTreeMap::from([("", ok(&["--help"], &dir))]);
    for c in COMMANDS {
        h.insert(c, ok(&[c, "--help"], &dir));
    }
    h
}

/// The `--flag`s in `text` (a letter after the dashes: not `--` alone or table rules).
fn flags(text: &str) -> Vec<String> {
    let b = text.as_bytes();
    let mut out = Vec::new();
    let mut i = 0;
    while let Some(p) = text[i..].find("--") {
        let s = i + p;
        let before = s.checked_sub(1).map(|j| b[j]);
        let mut e = s + 2;
        while e < b.len() && (b[e].is_ascii_alphanumeric() || b[e] == b'-') {
            e += 1;
        }
        let word = &text[s..e];
        if before.is_none_or(|c| !c.is_ascii_alphanumeric() && c != b'-')
            && word.len() > 2
            && word.as_bytes()[2].is_ascii_lowercase()
        {
            out.push(word.trim_end_matches('-').to_string());
        }
        i = e.max(s + 2);
    }
    out
}

/// Whether `help` documents `flag` (as `--flag` followed by a space, `=`, `,`, `<`, `[` or a line end).
fn documents(help: &str, flag: &str) -> bool {
    help.match_indices(flag)
        .any(|(i, _)| help[i + flag.len()..].chars().next().is_none_or(|c| " =,<[\n".contains(c)))
}

/// README's code: fenced blocks and inline spans, `cargo run --release --` read as `dmc`.
fn code_segments(readme: &str) -> Vec<String> {
    let mut out = Vec::new();
    let mut rest = readme;
    while let Some(p) = rest.find('`') {
        rest = &rest[p..];
        let fence = rest.starts_with("```");
        let (open, close) = if fence { ("```", "\n```") } else { ("`", "`") };
        let body = &rest[open.len()..];
        let Some(end) = body.find(close) else { break };
        out.push(body[..end].replace("cargo run --release --", "dmc"));
        rest = &body[end + close.len()..];
    }
    out
}

#[test]
fn every_flag_named_in_readme_exists_in_the_matching_help() {
    let readme = std::fs::read_to_string(root().join("README.md")).unwrap();
    let helps = helps();
    let mut checked = 0;
    // inside code: the flags after `dmc SUB` (up to the next command) belong to SUB
    for seg in code_segments(&readme) {
        let mut owner: Option<&str> = None;
        for word in seg.split(|c: char| c.is_whitespace() || c == '`') {
            if owner == Some("dmc") {
                owner = Some(COMMANDS.iter().copied().find(|&c| c == word).unwrap_or("?"));
                continue;
            }
            // `job=$(sbatch ...`: the command is what follows `$(`
            match word.rsplit("$(").next().unwrap_or(word) {
                "dmc" => owner = Some("dmc"),
                "cargo" | "pip" | "maturin" | "python3" | "pytest" | "sbatch" | "scontrol" | "squeue"
                | "kubectl" => owner = Some("other"),
                _ => {}
            }
            for f in flags(word) {
                match owner {
                    Some(sub) if helps.contains_key(sub) => {
                        assert!(
                            documents(&helps[sub], &f),
                            "README: `dmc {sub} ... {f}` is not in `dmc {sub} --help`"
                        );
                        checked += 1;
                    }
                    Some("other") => {}
                    _ => {
                        assert!(
                            helps.values().any(|h| documents(h, &f)),
                            "README: {f} is in no command's --help"
                        );
                        checked += 1;
                    }
                }
            }
        }
    }
    // in prose: every flag exists in some command
    for f in flags(&readme) {
        // cargo's own flags, named where README says how CI runs, and sbatch's in the job array
        let foreign = [
            "--parsable",
            "--dependency",
            "--wrap",
            "--test",
            "--ignored",
            "--nocapture",
            "--release",
            "--check",
            "--all-targets",
            "--workspace",
            "--example",
            "--bench",
        ]
        .contains(&f.as_str());
        assert!(foreign || helps.values().any(|h| documents(h, &f)), "README names {f}, which no --help has");
    }
    assert!(checked > 150, "only {checked} flags found in README's commands");
}

#[test]
fn nothing_a_user_reads_points_outside_the_repository() {
    let mut texts: Vec<(String, String)> =
        helps().into_iter().map(|(c, h)| (format!("dmc {c} --help"), h)).collect();
    let docs = std::fs::read_dir(root().join("docs")).unwrap();
    let mut files: Vec<_> =
        docs.map(|e| e.unwrap().path()).filter(|p| p.extension().is_some_and(|e| e == "md")).collect();
    files.extend([root().join("README.md"), root().join("python/README.md"), root().join("python/dmc.pyi")]);
    for p in files {
        texts.push((p.display().to_string(), std::fs::read_to_string(&p).unwrap()));
    }
    for (what, text) in &texts {
        for outside in ["SPEC", "TASKS.md", "../shared", "shared/"] {
            assert!(!text.contains(outside), "{what} mentions {outside}");
        }
    }
    for doc in ["docs/method.md", "docs/formats.md"] {
        assert!(
            texts.iter().any(|(w, t)| w.contains("README") && t.contains(doc)),
            "README does not point to {doc}"
        );
        assert!(helps()[""].contains(doc), "dmc --help does not point to {doc}");
    }
}

#[test]
fn completions_and_man_pages() {
    let dir = tempfile::tempdir().unwrap();
    let bash = ok(&["completions", "bash"], dir.path());
    assert!(bash.contains("_dmc()") && bash.contains("--per-mode"), "bash completion without dmc's flags");
    assert!(ok(&["completions", "zsh"], dir.path()).starts_with("#compdef dmc"));
    let man = ok(&["man"], dir.path());
    assert!(man.contains(".TH dmc 1") && man.contains("sample"), "{}", &man[..man.len().min(300)]);
    let (code, _, err) = dmc(&["completions", "tcsh"], dir.path());
    assert_eq!(code, 2, "{err}");
    ok(&["man", "--dir", "pages"], dir.path());
    let page = std::fs::read_to_string(dir.path().join("pages/dmc-sample.1")).unwrap();
    assert!(
        page.contains("guidance\\-scale") || page.contains("guidance-scale"),
        "dmc-sample.1 lacks its flags"
    );
    assert_eq!(std::fs::read_dir(dir.path().join("pages")).unwrap().count(), COMMANDS.len() + 1);
}

/// A command line written as one string.
fn words(s: &str) -> Vec<&str> {
    s.split_whitespace().collect()
}

#[test]
fn data_init_and_train_polish() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path();
    // `dmc data --json` and integer fields stored as integers
    let line = ok(&words("data --task maze --horizon 8 -n 30 -o maze.safetensors --json"), p);
    let v: serde_json::Value = serde_json::from_str(line.trim()).unwrap();
    assert_eq!(
        (v["samples"].as_u64(), v["dim"].as_u64(), v["modes"].as_u64()),
        (Some(30), Some(48), Some(3))
    );
    let bytes = std::fs::read(p.join("maze.safetensors")).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    assert_eq!(st.tensor("maze").unwrap().dtype(), safetensors::Dtype::I64);
    assert_eq!(st.tensor("labels").unwrap().dtype(), safetensors::Dtype::I64);
    assert_eq!(st.tensor("cond").unwrap().dtype(), safetensors::Dtype::F32);
    let back = dmc::data::Dataset::load(p.join("maze.safetensors")).unwrap();
    assert!(back.integer_extra.contains("maze") && !back.integer_extra.contains("episode_goal"));
    let maze = &back.extra["maze"].1;
    assert!(maze.iter().zip(&back.labels).all(|(&m, &l)| m == l as f32), "the maze ids came back changed");
    // `dmc init --json`
    let line =
        ok(&words("init --arch mlp --dim 2 --hidden 8 --blocks 1 --modes 4 -o m.safetensors --json"), p);
    let v: serde_json::Value = serde_json::from_str(line.trim()).unwrap();
    assert_eq!(v["arch"]["kind"], "mlp");
    assert!(
        v["model_hash"].as_str().unwrap().starts_with("sha256:") && v["parameters"].as_u64().unwrap() > 0
    );
    // `train --data` takes D from the data; a --dim that disagrees is refused
    ok(&words("data --task toy2d -n 400 -o toy.safetensors"), p);
    let train = "train --data toy.safetensors --arch mlp --hidden 8 --blocks 1 --steps 3 --batch-size 16 --train-steps 20";
    ok(&words(&format!("{train} -o t.safetensors")), p);
    assert_eq!(dmc::model::ModelFile::load(p.join("t.safetensors")).unwrap().model.meta.arch.dim(), 2);
    let (code, _, err) = dmc(&words(&format!("{train} --dim 3 -o u.safetensors")), p);
    assert_eq!(code, 1, "{err}");
    assert!(err.contains("D = 2 columns, expected D = 3"), "{err}");
    // eval names its method and sampler as the flags do
    let eval = "eval --task toy2d --per-mode 20 --steps 3 --held-out 100 --no-reference --sampler dpm++2m --backend cpu";
    let out = ok(&words(eval), p);
    assert!(out.lines().next().unwrap().contains(", coupled dpm++2m, 20 per mode"), "{out}");
}
