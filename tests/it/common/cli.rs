//! Running the `dmc` binary from the integration tests (shared by the command-line test modules).

use std::path::Path;
use std::process::Command;

/// The `dmc` binary under test: `DMC_BIN` when set (the device check runs these test binaries
/// on a machine where cargo's build path does not exist), else the one cargo built.
pub fn dmc_bin() -> std::path::PathBuf {
    std::env::var_os("DMC_BIN").map(Into::into).unwrap_or_else(|| env!("CARGO_BIN_EXE_dmc").into())
}

/// Run `dmc ARGS` in `dir` with extra environment variables: (exit code, stdout, stderr); a
/// process killed by a signal reports -1.
pub fn dmc_env(args: &[&str], dir: &Path, env: &[(&str, &str)]) -> (i32, String, String) {
    let mut c = Command::new(dmc_bin());
    c.args(args).current_dir(dir);
    for (k, v) in env {
        c.env(k, v);
    }
    let o = c.output().unwrap();
    (
        o.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&o.stdout).into_owned(),
        String::from_utf8_lossy(&o.stderr).into_owned(),
    )
}

/// Run `dmc ARGS` in `dir`: (exit code, stdout, stderr).
pub fn dmc(args: &[&str], dir: &Path) -> (i32, String, String) {
    dmc_env(args, dir, &[])
}

/// Run `dmc ARGS` in `dir`, assert it succeeds and return its stdout.
pub fn ok(args: &[&str], dir: &Path) -> String {
    let (code, out, err) = dmc(args, dir);
    assert_eq!(code, 0, "dmc {args:?}: {err}");
    out
}
