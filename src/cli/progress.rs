//! Progress and log verbosity for long commands (`sample`, `merge`): a bar on a terminal, and
//! off a terminal (a scheduler's log file) one line every `--progress-every` seconds with the
//! rows done, the rate and the time left; `-q` silences both, `-v` adds detail.

use std::io::IsTerminal;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::{self, RecvTimeoutError, Sender};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use clap::Args as ClapArgs;
use dmc::{Error, Result};

/// `-q`, `-v` and `--progress-every`, shared by the long-running commands.
#[derive(ClapArgs, Debug, Clone)]
pub struct LogFlags {
    /// Print errors only: no progress, no summary lines on stderr.
    #[arg(short, long, conflicts_with = "verbose")]
    pub quiet: bool,
    /// Print more (sample: the shard and where it came from, resume details, the time resume
    /// bookkeeping took; merge: each shard's index range).
    #[arg(short, long)]
    pub verbose: bool,
    /// When stderr is not a terminal (a scheduler's log): seconds between progress lines (0: a
    /// line after every chunk).
    #[arg(long, value_name = "SECONDS", default_value_t = 30.0)]
    pub progress_every: f64,
}

impl LogFlags {
    /// Refuse an interval that is negative or not a number.
    pub fn check(&self) -> Result<()> {
        if !(self.progress_every >= 0.0 && self.progress_every.is_finite()) {
            return Err(Error::invalid(format!(
                "--progress-every must be a number of seconds >= 0, got {}",
                self.progress_every
            )));
        }
        Ok(())
    }

    /// Print `msg` on stderr unless `-q`.
    pub fn info(&self, msg: impl std::fmt::Display) {
        if !self.quiet {
            eprintln!("{msg}");
        }
    }

    /// Print `msg` on stderr with `-v` only.
    pub fn detail(&self, msg: impl std::fmt::Display) {
        if self.verbose {
            eprintln!("{msg}");
        }
    }
}

/// `H:MM:SS`.
fn clock(seconds: f64) -> String {
    let s = seconds.max(0.0).round() as u64;
    format!("{}:{:02}:{:02}", s / 3600, s / 60 % 60, s % 60)
}

/// One progress line: `done` of `total` rows, `already` of them done before this run started
/// (a resumed output), after `elapsed` seconds of this run.
pub fn line(what: &str, done: u64, total: u64, already: u64, elapsed: f64) -> String {
    let pct = if total == 0 { 100.0 } else { 100.0 * done as f64 / total as f64 };
    let rate = done.saturating_sub(already) as f64 / elapsed.max(1e-9);
    let eta = if done >= total {
        clock(0.0)
    } else if rate > 0.0 {
        clock((total - done) as f64 / rate)
    } else {
        "unknown".into()
    };
    format!(
        "progress: {done}/{total} {what} ({pct:.1}%), {rate:.1} {what}/s, elapsed {}, ETA {eta}",
        clock(elapsed)
    )
}

enum Mode {
    Off,
    Bar(indicatif::ProgressBar),
    /// A line at every update (`--progress-every 0`).
    EveryUpdate,
    /// A line every interval from a timer thread, stopped through `stop`.
    Timed(Sender<()>, JoinHandle<()>),
}

/// The progress display of one run.
pub struct Progress {
    mode: Mode,
    done: Arc<AtomicU64>,
    what: &'static str,
    total: u64,
    already: u64,
    t0: Instant,
}

impl Progress {
    /// Progress over `total` rows of which `already` are done: a bar on a terminal (not with
    /// `json`), timed lines off one, nothing with `-q`.
    pub fn new(flags: &LogFlags, json: bool, what: &'static str, total: u64, already: u64) -> Self {
        let done = Arc::new(AtomicU64::new(already));
        let t0 = Instant::now();
        let mode = if flags.quiet {
            Mode::Off
        } else if std::io::stderr().is_terminal() {
            if json {
                Mode::Off
            } else {
                let b = indicatif::ProgressBar::new(total);
                b.set_style(
                    indicatif::ProgressStyle::with_template(&format!(
                        "{{bar:40}} {{pos}}/{{len}} {what} [{{elapsed_precise}} < {{eta_precise}}]"
                    ))
                    .unwrap(),
                );
                b.set_position(already);
                Mode::Bar(b)
            }
        } else if flags.progress_every == 0.0 {
            Mode::EveryUpdate
        } else {
            let (tx, rx) = mpsc::channel::<()>();
            let every = Duration::from_secs_f64(flags.progress_every);
            let d = done.clone();
            let thread = std::thread::spawn(move || {
                while let Err(RecvTimeoutError::Timeout) = rx.recv_timeout(every) {
                    let el = t0.elapsed().as_secs_f64();
                    eprintln!("{}", line(what, d.load(Ordering::Relaxed), total, already, el));
                }
            });
            Mode::Timed(tx, thread)
        };
        Self { mode, done, what, total, already, t0 }
    }

    /// `done` rows are finished.
    pub fn set(&self, done: u64) {
        self.done.store(done, Ordering::Relaxed);
        match &self.mode {
            Mode::Bar(b) => b.set_position(done),
            Mode::EveryUpdate => {
                eprintln!(
                    "{}",
                    line(self.what, done, self.total, self.already, self.t0.elapsed().as_secs_f64())
                )
            }
            Mode::Off | Mode::Timed(..) => {}
        }
    }

    /// Stop the display (clears a bar, ends the timer thread).
    pub fn finish(self) {
        match self.mode {
            Mode::Bar(b) => b.finish_and_clear(),
            Mode::Timed(tx, thread) => {
                drop(tx);
                let _ = thread.join();
            }
            Mode::Off | Mode::EveryUpdate => {}
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lines_say_done_rate_and_time_left() {
        assert_eq!(
            line("trajectories", 2500, 10000, 0, 5.0),
            "progress: 2500/10000 trajectories (25.0%), 500.0 trajectories/s, elapsed 0:00:05, ETA 0:00:15"
        );
        // a resumed run: the rate counts this run's rows only
        assert_eq!(
            line("rows", 6000, 10000, 4000, 4.0),
            "progress: 6000/10000 rows (60.0%), 500.0 rows/s, elapsed 0:00:04, ETA 0:00:08"
        );
        assert!(line("rows", 0, 10, 0, 3.0).ends_with("ETA unknown"));
        assert!(line("rows", 10, 10, 0, 3.0).ends_with("(100.0%), 3.3 rows/s, elapsed 0:00:03, ETA 0:00:00"));
        assert_eq!(clock(3725.4), "1:02:05");
    }
}
