//! SIGINT / SIGTERM / SIGHUP (Ctrl-C, Slurm preemption or requeue, a closed terminal): every
//! temporary file registered here is removed and the process exits with 128 + the signal number
//! (130, 143, 129), so an interrupted run leaves no half-written output (docs/reliability.md, "Signals").
//!
//! A resumable output's state (its fixed `.partial` files and journal, `output` module) is not
//! registered for removal: it is consistent at every instant, so it stays for the rerun, and the
//! handler says on stderr where it is kept.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};
use std::sync::{Mutex, MutexGuard, Once};

use signal_hook::consts::{SIGHUP, SIGINT, SIGTERM};
use signal_hook::iterator::Signals;

static PARTIALS: Mutex<BTreeSet<PathBuf>> = Mutex::new(BTreeSet::new());
static RESUMABLE: Mutex<BTreeSet<PathBuf>> = Mutex::new(BTreeSet::new());
static INSTALL: Once = Once::new();

fn partials() -> MutexGuard<'static, BTreeSet<PathBuf>> {
    PARTIALS.lock().unwrap_or_else(|e| e.into_inner())
}

fn resumable() -> MutexGuard<'static, BTreeSet<PathBuf>> {
    RESUMABLE.lock().unwrap_or_else(|e| e.into_inner())
}

/// Handle SIGINT, SIGTERM and SIGHUP on a watcher thread from now on (idempotent). Returns
/// false when the handlers could not be registered (the default actions stay).
pub fn install() -> bool {
    let mut ok = true;
    INSTALL.call_once(|| match Signals::new([SIGINT, SIGTERM, SIGHUP]) {
        Ok(mut signals) => {
            std::thread::spawn(move || {
                if let Some(sig) = signals.forever().next() {
                    // Holding the lock: a writer renaming its files finishes first.
                    let files = partials();
                    for p in files.iter() {
                        let _ = std::fs::remove_file(p);
                    }
                    for j in resumable().iter() {
                        eprintln!(
                            "interrupted by signal {sig}: the finished chunks are kept ({}); run the same \
                             command again to continue",
                            j.display()
                        );
                    }
                    std::process::exit(128 + sig);
                }
            });
        }
        Err(_) => ok = false,
    });
    ok
}

/// Remove `path` if a signal ends the process before [`forget`] is called.
pub fn track(path: &Path) {
    partials().insert(path.to_path_buf());
}

/// `path` is renamed or removed: a signal no longer concerns it.
pub fn forget(path: &Path) {
    partials().remove(path);
}

/// A resumable output's journal at `journal`: kept on a signal, and named in the message.
pub fn note_resumable(journal: &Path) {
    resumable().insert(journal.to_path_buf());
}

/// The resumable output of `journal` is finished or given up.
pub fn forget_resumable(journal: &Path) {
    resumable().remove(journal);
}

/// Hold off signal handling (the removal of temporary files) while the guard lives: renames
/// of a finished output happen under it, so they are never cut in half. Forget renamed files
/// through the guard (`remove`), not [`forget`], which would wait for it.
pub fn hold() -> MutexGuard<'static, BTreeSet<PathBuf>> {
    partials()
}
