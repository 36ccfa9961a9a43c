//! The layout of the integration tests (docs/architecture.md, "Tests"): every file under
//! `tests/it/` is a module its parent declares, so none drops out of the build unnoticed, and
//! the only test crates beside `tests/it` are the ones that need a process of their own.

use std::path::Path;

/// The test crates beside `tests/it`, each with why it needs its own process.
const APART: [(&str, &str); 1] = [(
    "fuzz_parsers.rs",
    "sets DMC_MEMORY_BUDGET for the library with std::env::set_var, and its watchdog aborts the process",
)];

fn root() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

/// `mod NAME;` lines of a module's source.
fn declared(source: &str) -> Vec<String> {
    source
        .lines()
        .filter_map(|l| {
            let l = l.trim();
            let l = l.strip_prefix("pub ").unwrap_or(l);
            l.strip_prefix("mod ")?.strip_suffix(';').map(str::to_string)
        })
        .collect()
}

/// Check that `dir`'s parent module (`parent`, its source) declares every `.rs` file and every
/// folder with a `mod.rs` in `dir`, recursively; the undeclared ones go to `missing`.
fn check(dir: &Path, parent: &Path, missing: &mut Vec<String>) {
    let mods = declared(&std::fs::read_to_string(parent).unwrap());
    let mut entries: Vec<_> = std::fs::read_dir(dir).unwrap().map(|e| e.unwrap().path()).collect();
    entries.sort();
    for p in entries {
        let name = p.file_name().unwrap().to_string_lossy().into_owned();
        if p.is_dir() {
            let m = p.join("mod.rs");
            assert!(m.is_file(), "{} is a folder without mod.rs", p.display());
            if !mods.contains(&name) {
                missing.push(format!("{}: mod {name};", parent.display()));
            }
            check(&p, &m, missing);
        } else if let Some(stem) = name.strip_suffix(".rs") {
            if p != parent && stem != "mod" && !mods.iter().any(|m| m == stem) {
                missing.push(format!("{}: mod {stem};", parent.display()));
            }
        }
    }
}

#[test]
fn every_file_under_tests_it_is_a_declared_module() {
    let it = root().join("tests/it");
    let mut missing = Vec::new();
    check(&it, &it.join("main.rs"), &mut missing);
    assert!(
        missing.is_empty(),
        "files no module declares (they would never compile or run):\n{}",
        missing.join("\n")
    );
    assert!(declared(&std::fs::read_to_string(it.join("main.rs")).unwrap()).len() > 30);
}

#[test]
fn only_the_crates_that_need_their_own_process_stand_beside_tests_it() {
    let mut top: Vec<String> = std::fs::read_dir(root().join("tests"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "rs") || p.join("main.rs").is_file())
        .map(|p| p.file_name().unwrap().to_string_lossy().into_owned())
        .filter(|n| n != "it")
        .collect();
    top.sort();
    let apart: Vec<&str> = APART.iter().map(|(n, _)| *n).collect();
    assert_eq!(
        top, apart,
        "a new integration test is a module of tests/it (tests/it/main.rs); a crate of its own only \
         when it needs its own process (listed in APART with the reason)"
    );
}
