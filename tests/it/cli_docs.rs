//! The documentation checks: README's flags exist in the matching `--help`, nothing a user reads points
//! outside the repository, and the command-line polish (completions, man pages, `--json` of `data` and
//! `init`, integer data fields, `train --data` taking D from the data, `eval`'s flag names).

use crate::common::cli::{dmc, ok};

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

/// The pages a user reads commands from: README, the guide, the recipes and the results pages.
fn user_pages() -> String {
    let mut files =
        vec![root().join("README.md"), root().join("docs/guide.md"), root().join("docs/recipes.md")];
    let mut results: Vec<_> = std::fs::read_dir(root().join("docs/results"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "md"))
        .collect();
    results.sort();
    files.extend(results);
    files.iter().map(|p| std::fs::read_to_string(p).unwrap()).collect::<Vec<_>>().join("\n")
}

#[test]
fn every_flag_named_in_readme_exists_in_the_matching_help() {
    let readme = user_pages();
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
            "--no-deps",
            "--doc",
        ]
        .contains(&f.as_str());
        assert!(foreign || helps.values().any(|h| documents(h, &f)), "README names {f}, which no --help has");
    }
    assert!(checked > 150, "only {checked} flags found in README's commands");
}

/// Names of documents a user of this repository does not have (the team's private contract and
/// task notes, a style guide, the checkout beside this one), spelt in pieces so that this file
/// does not name them itself.
const OUTSIDE: [&str; 3] = [concat!("TASKS", ".md"), concat!("STYLE", ".md"), concat!("..", "/shared")];
/// The private contract's name, matched in capitals as a word of its own or after `_` (`ModelSpec`
/// and `PriorSpec` are types of ours, not pointers; a licence's "SPECIAL" is a word).
const CONTRACT: &str = concat!("SP", "EC");

/// The outside names in `line`.
fn outside_names(line: &str) -> Vec<&'static str> {
    let mut found: Vec<&'static str> = OUTSIDE.iter().copied().filter(|w| line.contains(w)).collect();
    let word_start = |at: usize| line[..at].chars().next_back().is_none_or(|c| !c.is_alphanumeric());
    // the word ends there, or after a plural `s`
    let word_end = |at: usize| {
        let mut rest = line[at + CONTRACT.len()..].chars();
        match rest.next() {
            Some('s' | 'S') => rest.next().is_none_or(|c| !c.is_alphabetic()),
            c => c.is_none_or(|c| !c.is_alphabetic()),
        }
    };
    if line.match_indices(CONTRACT).any(|(at, _)| word_start(at) && word_end(at)) {
        found.push(CONTRACT);
    }
    found
}

#[test]
fn nothing_in_the_repository_points_outside_it() {
    let out = std::process::Command::new("git").args(["ls-files", "-z"]).current_dir(root()).output();
    let files = match out {
        Ok(o) if o.status.success() => o.stdout,
        _ => return dmc::testing::skip("git ls-files failed: not a git checkout"),
    };
    let mut hits = Vec::new();
    let mut read = 0;
    for name in files.split(|&b| b == 0).filter(|n| !n.is_empty()) {
        let name = String::from_utf8_lossy(name);
        // a file deleted in the work tree but still in the index has nothing left to point anywhere
        let Ok(bytes) = std::fs::read(root().join(name.as_ref())) else { continue };
        read += 1;
        // a binary file (the embedded font, model files) holds no text a reader follows
        if bytes.contains(&0) {
            continue;
        }
        for (i, line) in String::from_utf8_lossy(&bytes).lines().enumerate() {
            for word in outside_names(line) {
                hits.push(format!("{name}:{}: {word}", i + 1));
            }
        }
    }
    assert!(read > 100, "only {read} tracked files read");
    assert!(hits.is_empty(), "tracked files point outside the repository:\n{}", hits.join("\n"));
}

#[test]
fn outside_names_are_found_as_words() {
    assert_eq!(outside_names(&format!("see {CONTRACT} §2")), [CONTRACT]);
    assert_eq!(outside_names(&format!("({CONTRACT}S)")), [CONTRACT]);
    assert_eq!(outside_names(&format!("DMC_{CONTRACT}_FILE")), [CONTRACT]);
    assert!(outside_names(&format!("ModelSpec, PriorSpec, spec, IN{CONTRACT}T")).is_empty());
    assert!(outside_names(&format!("ANY GENERAL, {CONTRACT}IAL, INDIRECT")).is_empty());
    assert_eq!(outside_names(&format!("in {}", OUTSIDE[2])), [OUTSIDE[2]]);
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
    // the tracked files are checked line by line above; the help texts are checked here, with the
    // checkout's shared folder besides
    for (what, text) in &texts {
        for outside in [CONTRACT, OUTSIDE[0], OUTSIDE[1], OUTSIDE[2], concat!("shared", "/")] {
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

/// The anchor GitHub gives a heading: lowercase, punctuation dropped (letters, digits, spaces,
/// `-` and `_` kept), spaces to `-`; repeated headings get `-1`, `-2`, ...
fn anchors(markdown: &str) -> std::collections::BTreeSet<String> {
    let mut seen: BTreeMap<String, usize> = BTreeMap::new();
    let mut out = std::collections::BTreeSet::new();
    let mut fenced = false;
    for line in markdown.lines() {
        if line.trim_start().starts_with("```") {
            fenced = !fenced;
            continue;
        }
        let Some(title) = line.strip_prefix('#').map(|t| t.trim_start_matches('#')) else { continue };
        if fenced || !title.starts_with(' ') {
            continue;
        }
        let slug: String = title
            .trim()
            .to_lowercase()
            .chars()
            .filter(|c| c.is_alphanumeric() || *c == ' ' || *c == '-' || *c == '_')
            .map(|c| if c == ' ' { '-' } else { c })
            .collect();
        let n = seen.entry(slug.clone()).or_insert(0);
        out.insert(if *n == 0 { slug.clone() } else { format!("{slug}-{n}") });
        *n += 1;
    }
    out
}

/// The `(target)` of every markdown link and image outside code: `[text](target)`.
fn links(markdown: &str) -> Vec<String> {
    let mut out = Vec::new();
    let mut fenced = false;
    for line in markdown.lines() {
        if line.trim_start().starts_with("```") {
            fenced = !fenced;
            continue;
        }
        if fenced {
            continue;
        }
        // inline code spans hold no links
        let prose: String = line.split('`').step_by(2).collect::<Vec<_>>().join(" ");
        let mut rest = prose.as_str();
        while let Some(i) = rest.find("](") {
            let after = &rest[i + 2..];
            let Some(end) = after.find(')') else { break };
            out.push(after[..end].to_string());
            rest = &after[end..];
        }
    }
    out
}

#[test]
fn every_link_in_readme_and_docs_resolves_to_a_file_and_heading() {
    fn pages(dir: &std::path::Path, out: &mut Vec<std::path::PathBuf>) {
        for e in std::fs::read_dir(dir).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                pages(&p, out);
            } else if p.extension().is_some_and(|x| x == "md") {
                out.push(p);
            }
        }
    }
    let mut files =
        vec![root().join("README.md"), root().join("CHANGELOG.md"), root().join("python/README.md")];
    pages(&root().join("docs"), &mut files);
    let mut checked = 0;
    for page in &files {
        let text = std::fs::read_to_string(page).unwrap();
        for target in links(&text) {
            if target.starts_with("http://")
                || target.starts_with("https://")
                || target.starts_with("mailto:")
            {
                continue;
            }
            let (path, anchor) =
                target.split_once('#').map_or((target.as_str(), None), |(p, a)| (p, Some(a)));
            let file = if path.is_empty() { page.clone() } else { page.parent().unwrap().join(path) };
            assert!(
                file.exists(),
                "{}: the link `{target}` names a file that does not exist",
                page.display()
            );
            if let Some(a) = anchor {
                let md = std::fs::read_to_string(&file).unwrap_or_default();
                assert!(
                    anchors(&md).contains(a),
                    "{}: the link `{target}` names a heading that {} does not have",
                    page.display(),
                    file.display()
                );
            }
            checked += 1;
        }
    }
    assert!(checked > 60, "only {checked} links checked");
}

#[test]
fn github_anchors_are_computed_as_github_does() {
    let md = "# A title\n## The shift's schedule, measured (`--shift-schedule revert`)\n```\n# not a heading\n```\n## A title\n";
    let a = anchors(md);
    assert!(a.contains("a-title") && a.contains("a-title-1"), "{a:?}");
    assert!(a.contains("the-shifts-schedule-measured---shift-schedule-revert"), "{a:?}");
    assert!(!a.contains("not-a-heading"));
    assert_eq!(links("see [x](a.md#b) and `[y](c.md)`\n```\n[z](d.md)\n```\n"), ["a.md#b"]);
}
