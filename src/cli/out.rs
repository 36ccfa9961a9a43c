//! Writing to stdout without panicking when the reader goes away (`dmc prior | head`).

use std::io::Write;

/// Print one line to stdout; a closed pipe ends the process quietly with status 0.
pub fn line(s: impl std::fmt::Display) {
    let mut o = std::io::stdout().lock();
    if writeln!(o, "{s}").is_err() {
        std::process::exit(0);
    }
}

/// Write raw bytes to stdout (a completion script, a man page); a closed pipe ends quietly.
pub fn bytes(b: &[u8]) {
    let mut o = std::io::stdout().lock();
    if o.write_all(b).and_then(|_| o.flush()).is_err() {
        std::process::exit(0);
    }
}
