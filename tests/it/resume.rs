//! Resumable outputs: the journal's checks in the library writer (torn lines, corrupted chunks,
//! another request's state, a second writer), and `dmc sample` killed by SIGKILL at several
//! points and by SIGTERM, then rerun with the same command: the output is byte for byte the
//! uninterrupted run's. Also the "already complete" exit and the progress lines off a terminal.

use crate::common::cli;

use std::os::unix::fs::FileExt;
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use crate::common::cli::dmc;
use dmc::output::{journal_path, resumable_partial_path, Metadata, OutputFormat, SampleWriter};
use serde_json::json;

fn meta(seed: u64) -> Metadata {
    Metadata::from([("seed".to_string(), json!(seed)), ("request".to_string(), json!({"steps": 5}))])
}

/// Deterministic rows `a..b` of D values.
fn rows(a: usize, b: usize, d: usize) -> (Vec<f32>, Vec<i64>, Vec<i64>) {
    let s = (a * d..b * d).map(|i| (i as f32 * 0.37).sin()).collect();
    (s, (a..b).map(|i| (i % 3) as i64).collect(), (a..b).map(|i| (i / 7) as i64).collect())
}

fn write_chunks(w: &mut SampleWriter, chunks: std::ops::Range<usize>, chunk: usize, d: usize) {
    for j in chunks {
        let (a, b) = (j * chunk, ((j + 1) * chunk).min(w.rows()));
        let (s, m, c) = rows(a, b, d);
        w.write_rows(a, &s, &m, &c).unwrap();
    }
}

fn names(dir: &Path) -> Vec<String> {
    let mut v: Vec<String> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    v.sort();
    v
}

#[test]
fn the_writer_resumes_after_the_last_chunk_that_verifies() {
    let (n, d, chunk) = (50, 3, 8);
    let dir = tempfile::tempdir().unwrap();
    for format in [OutputFormat::Safetensors, OutputFormat::Npy] {
        let ext = if format == OutputFormat::Npy { "npy" } else { "safetensors" };
        let (plain, path) = (dir.path().join(format!("plain.{ext}")), dir.path().join(format!("r.{ext}")));
        let mut w = SampleWriter::create(&plain, format, n, d, meta(1)).unwrap();
        write_chunks(&mut w, 0..7, chunk, d);
        w.finish().unwrap();

        // a run that wrote 5 of 7 chunks and died: its state stays
        let (mut w, r) = SampleWriter::resume_or_create(&path, format, n, d, meta(1)).unwrap();
        assert_eq!((r.rows, r.discarded.clone()), (0, None));
        write_chunks(&mut w, 0..5, chunk, d);
        drop(w);
        let partial = resumable_partial_path(&path).unwrap();
        assert!(partial.exists() && journal_path(&path).unwrap().exists() && !path.exists());
        // a torn line at the end, and chunk 4's bytes damaged on disk: chunks 0..4 remain
        let j = journal_path(&path).unwrap();
        let mut text = std::fs::read(&j).unwrap();
        text.extend_from_slice(b"40 48 00ab");
        std::fs::write(&j, &text).unwrap();
        let f = std::fs::OpenOptions::new().write(true).open(&partial).unwrap();
        let len = f.metadata().unwrap().len();
        // samples come last in both layouts: the last value of row 32, in chunk 4 (rows 32..40)
        let at = len - ((n - 33) * d * 4) as u64 - 4;
        f.write_all_at(&[0xff, 0xff, 0xff, 0x7f], at).unwrap();
        drop(f);
        let (mut w, r) = SampleWriter::resume_or_create(&path, format, n, d, meta(1)).unwrap();
        assert_eq!((r.rows, r.chunks), (32, 4), "{format:?}");
        assert_eq!(w.rows_written(), 32);
        write_chunks(&mut w, 4..7, chunk, d);
        w.finish().unwrap();
        for (a, b) in dmc::output::output_paths(&plain, format, true)
            .iter()
            .zip(dmc::output::output_paths(&path, format, true))
        {
            assert_eq!(std::fs::read(a).unwrap(), std::fs::read(&b).unwrap(), "{}", b.display());
        }
        assert!(!j.exists() && !partial.exists(), "finish leaves no state");
        assert!(SampleWriter::complete(&path, format, n, d, &meta(1)).unwrap());
        assert!(!SampleWriter::complete(&path, format, n, d, &meta(2)).unwrap(), "another request");
        assert!(!SampleWriter::complete(&path, format, n + 1, d, &meta(1)).unwrap(), "another size");
    }
    let f = std::fs::OpenOptions::new().write(true).open(dir.path().join("r.safetensors")).unwrap();
    f.set_len(100).unwrap();
    let p = dir.path().join("r.safetensors");
    assert!(!SampleWriter::complete(&p, OutputFormat::Safetensors, n, d, &meta(1)).unwrap(), "truncated");
}

#[test]
fn another_requests_state_is_replaced_and_a_second_writer_refused() {
    let (n, d) = (20, 2);
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("x.safetensors");
    let (mut w, _) = SampleWriter::resume_or_create(&path, OutputFormat::Safetensors, n, d, meta(1)).unwrap();
    write_chunks(&mut w, 0..2, 5, d);
    let e = SampleWriter::resume_or_create(&path, OutputFormat::Safetensors, n, d, meta(1)).err().unwrap();
    assert!(e.to_string().contains("another dmc process is writing"), "{e}");
    drop(w);
    let (w, r) = SampleWriter::resume_or_create(&path, OutputFormat::Safetensors, n, d, meta(2)).unwrap();
    assert_eq!(r.rows, 0);
    assert!(r.discarded.unwrap().contains("another request"));
    // given up: nothing is left
    w.abandon();
    assert!(names(dir.path()).is_empty(), "{:?}", names(dir.path()));
    // the partial file gone but the journal there: start over, say why
    let (mut w, _) = SampleWriter::resume_or_create(&path, OutputFormat::Safetensors, n, d, meta(1)).unwrap();
    write_chunks(&mut w, 0..1, 5, d);
    drop(w);
    std::fs::remove_file(resumable_partial_path(&path).unwrap()).unwrap();
    let (_, r) = SampleWriter::resume_or_create(&path, OutputFormat::Safetensors, n, d, meta(1)).unwrap();
    assert_eq!(r.rows, 0);
    assert!(r.discarded.unwrap().contains("cannot be opened"));
}

// ---------- the command line ----------

/// The embedded model (16 chunks of 32 trajectories in the tests), 100 DDPM steps, one thread; a progress
/// line every `every` seconds.
fn job(n: &str, batch: &str, every: &str) -> Vec<String> {
    let a =
        ["sample", "-n", n, "--steps", "100", "--batch-size", batch, "--threads", "1", "--backend", "cpu"];
    let b = ["-o", "out.safetensors", "--progress-every", every];
    a.iter().chain(&b).map(|s| s.to_string()).collect()
}

fn run(args: &[String], extra: &[&str], dir: &Path) -> (i32, String, String) {
    let all: Vec<&str> = args.iter().map(String::as_str).chain(extra.iter().copied()).collect();
    dmc(&all, dir)
}

fn spawn(dir: &Path, every: &str) -> Child {
    Command::new(env!("CARGO_BIN_EXE_dmc"))
        .args(job("512", "32", every))
        .current_dir(dir)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap()
}

/// Chunks the journal of `out.safetensors` in `dir` vouches for.
fn journaled(dir: &Path) -> usize {
    let text = std::fs::read_to_string(dir.join(".out.safetensors.journal")).unwrap_or_default();
    text.lines().count().saturating_sub(1)
}

/// Run `child` until its journal holds at least `chunks` chunks, then send `signal`; returns
/// its exit code (None: killed by the signal) and stderr.
fn interrupt(mut child: Child, dir: &Path, chunks: usize, signal: &str) -> (Option<i32>, String) {
    let t0 = Instant::now();
    while journaled(dir) < chunks {
        assert!(child.try_wait().unwrap().is_none(), "the run ended before it could be interrupted");
        assert!(t0.elapsed() < Duration::from_secs(120), "no progress in 120 s");
        std::thread::sleep(Duration::from_millis(5));
    }
    let pid = child.id().to_string();
    assert!(Command::new("kill").args([signal, &pid]).status().unwrap().success());
    let out = child.wait_with_output().unwrap();
    (out.status.code(), String::from_utf8_lossy(&out.stderr).into_owned())
}

/// Progress lines of a stderr: (done, total) of each.
fn progress_lines(err: &str) -> Vec<(u64, u64)> {
    err.lines()
        .filter_map(|l| l.strip_prefix("progress: "))
        .map(|l| {
            let (frac, rest) = l.split_once(' ').unwrap();
            let (done, total) = frac.split_once('/').unwrap();
            assert!(rest.starts_with("trajectories (") && rest.contains(" trajectories/s, elapsed "), "{l}");
            assert!(rest.contains(", ETA "), "{l}");
            (done.parse().unwrap(), total.parse().unwrap())
        })
        .collect()
}

#[test]
fn killed_runs_resume_to_the_same_bytes() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path();
    // the uninterrupted run, a progress line after every chunk
    let (code, _, err) = run(&job("512", "32", "0"), &["-v"], p);
    assert_eq!(code, 0, "{err}");
    let lines = progress_lines(&err);
    assert_eq!(lines, (1..=16).map(|k| (32 * k, 512)).collect::<Vec<_>>(), "{err}");
    assert!(err.contains("resume bookkeeping: "), "{err}");
    let want = std::fs::read(p.join("out.safetensors")).unwrap();
    std::fs::rename(p.join("out.safetensors"), p.join("want.safetensors")).unwrap();

    // SIGKILL after 1, 7 and 15 chunks (the last rerun with another batch size: resuming goes
    // by rows, not chunks); SIGTERM after 4, through the signal handler
    for (chunks, signal, rerun) in
        [(1, "-KILL", "32"), (7, "-KILL", "32"), (15, "-KILL", "50"), (4, "-TERM", "32")]
    {
        let (code, err) = interrupt(spawn(p, "0.05"), p, chunks, signal);
        if signal == "-TERM" {
            assert_eq!(code, Some(143), "{err}");
            assert!(
                err.contains("interrupted by signal 15") && err.contains(".out.safetensors.journal"),
                "{err}"
            );
            assert!(progress_lines(&err).len() >= 2, "timed progress lines: {err}");
        } else {
            assert_eq!(code, None, "killed by the signal");
        }
        assert!(!p.join("out.safetensors").exists(), "an interrupted run left its output name");
        let kept = journaled(p);
        assert!(kept >= chunks, "{kept} chunks journaled, {chunks} seen before the kill");
        let (code, _, err) = run(&job("512", rerun, "0"), &[], p);
        assert_eq!(code, 0, "{err}");
        assert!(err.contains(&format!("resuming after trajectory {}", 32 * kept)), "{err}");
        assert_eq!(progress_lines(&err).first().map(|l| l.0 > 32 * kept as u64), Some(true), "{err}");
        assert!(std::fs::read(p.join("out.safetensors")).unwrap() == want, "{signal} after {chunks} chunks");
        assert_eq!(names(p), ["out.safetensors", "want.safetensors"], "no state is left");
        // the same command once more: complete already, nothing computed, the file untouched
        let before = std::fs::metadata(p.join("out.safetensors")).unwrap().modified().unwrap();
        let (code, out, err) = run(&job("512", "32", "0"), &["--json"], p);
        assert_eq!(code, 0, "{err}");
        assert!(err.contains("already complete") && !err.contains("progress:"), "{err}");
        let v: serde_json::Value = serde_json::from_str(&out).unwrap();
        assert_eq!((v["already_complete"].as_bool(), v["trajectories"].as_u64()), (Some(true), Some(512)));
        assert_eq!(std::fs::metadata(p.join("out.safetensors")).unwrap().modified().unwrap(), before);
        std::fs::remove_file(p.join("out.safetensors")).unwrap();
    }
    // -q: nothing on stderr at all
    let (code, _, err) = run(&job("32", "32", "0"), &["-q"], p);
    assert_eq!((code, err.as_str()), (0, ""));
}

// ---------- another shard's state ----------

fn shard_meta(shard: Option<(usize, usize)>, start: usize, end: usize) -> Metadata {
    Metadata::from([
        ("seed".to_string(), json!(1)),
        ("request".to_string(), json!({"steps": 5, "shard": shard})),
        ("index".to_string(), json!({"start": start, "end": end, "total": 40})),
    ])
}

#[test]
fn another_shards_state_of_the_same_request_is_refused_not_discarded() {
    let d = 2;
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("x.safetensors");
    let fmt = OutputFormat::Safetensors;
    let (mut w, _) =
        SampleWriter::resume_or_create(&path, fmt, 10, d, shard_meta(Some((1, 4)), 10, 20)).unwrap();
    write_chunks(&mut w, 0..1, 5, d);
    drop(w);
    // the same request as shard 0/1: refused, naming both shards and the fix; nothing lost
    let whole = shard_meta(None, 0, 40);
    assert_eq!(SampleWriter::resumable_shard(&path, &whole), Some((1, 4)));
    let e = SampleWriter::resume_or_create(&path, fmt, 40, d, whole).err().unwrap();
    let msg = e.to_string();
    assert_eq!(e.exit_code(), 2, "{msg}");
    assert!(!msg.contains('\n'), "{msg}");
    for needle in ["shard 1/4 of this request", "this run is shard 0/1", "--shard 1/4", "--shard-count 4"] {
        assert!(msg.contains(needle), "{msg:?} does not say {needle:?}");
    }
    let (_, r) = SampleWriter::resume_or_create(&path, fmt, 10, d, shard_meta(Some((1, 4)), 10, 20)).unwrap();
    assert_eq!((r.rows, r.discarded), (5, None), "shard 1/4 resumes where it stopped");
    // another request is not this one's business: its state is replaced, as before
    let mut other = shard_meta(Some((1, 4)), 10, 20);
    other.insert("seed".into(), json!(2));
    assert_eq!(SampleWriter::resumable_shard(&path, &other), None);
}

/// A 1-task Slurm array with a task id past 0 (`sbatch --array=1 job.sh`, a resubmitted task).
const LONE_TASK: [(&str, &str); 4] = [
    ("SLURM_ARRAY_TASK_ID", "1"),
    ("SLURM_ARRAY_TASK_COUNT", "1"),
    ("SLURM_ARRAY_TASK_MIN", "1"),
    ("SLURM_ARRAY_TASK_MAX", "1"),
];

#[test]
fn a_resubmitted_slurm_task_resumes_its_shard_or_refuses() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path();
    let args = |out: &str, shard: &str| -> Vec<String> {
        [
            "sample",
            "-n",
            "16384",
            "--steps",
            "100",
            "--batch-size",
            "32",
            "--threads",
            "1",
            "--backend",
            "cpu",
        ]
        .iter()
        .map(|s| s.to_string())
        .chain([
            "--shard".into(),
            shard.into(),
            "-o".into(),
            out.into(),
            "--progress-every".into(),
            "0.2".into(),
        ])
        .collect()
    };
    let (code, _, err) = run(&args("ref.safetensors", "1/4"), &[], p);
    assert_eq!(code, 0, "{err}");
    // shard 1/4 killed mid-run leaves its state beside out.safetensors
    let child = Command::new(env!("CARGO_BIN_EXE_dmc"))
        .args(args("out.safetensors", "1/4"))
        .current_dir(p)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let (code, _) = interrupt(child, p, 2, "-KILL");
    assert_eq!(code, None);
    let before = journaled(p);
    // another shard of the same request onto that output: refused, one line, the state kept
    let (code, _, err) = run(&args("out.safetensors", "0/1"), &[], p);
    assert_eq!(code, 2, "{err}");
    assert_eq!(err.trim().lines().count(), 1, "{err}");
    assert!(err.contains("shard 1/4 of this request") && err.contains("this run is shard 0/1"), "{err}");
    assert!(journaled(p) >= before && !p.join("out.safetensors").exists());
    // the lone task with no state beside its output: ambiguous, refused before anything is made
    let all = args("fresh.safetensors", "auto");
    let all: Vec<&str> = all.iter().map(String::as_str).collect();
    let (code, _, err) = cli::dmc_env(&all, p, &LONE_TASK);
    assert_eq!(code, 2, "{err}");
    assert!(
        err.contains("SLURM_ARRAY_TASK_ID=1")
            && err.contains("--shard-count")
            && err.contains("DMC_SHARD_COUNT"),
        "{err}"
    );
    assert!(!names(p).iter().any(|n| n.contains("fresh")), "{:?}", names(p));
    // the lone task beside shard 1/4's state: takes shard 1/4, says so, resumes, equals the reference
    let all = args("out.safetensors", "auto");
    let all: Vec<&str> = all.iter().map(String::as_str).collect();
    let (code, _, err) = cli::dmc_env(&all, p, &LONE_TASK);
    assert_eq!(code, 0, "{err}");
    assert!(err.contains("is the only task of its array; resuming shard 1/4"), "{err}");
    assert!(err.contains("resuming after trajectory"), "{err}");
    assert!(
        std::fs::read(p.join("out.safetensors")).unwrap()
            == std::fs::read(p.join("ref.safetensors")).unwrap(),
        "the resumed shard differs from an uninterrupted run of shard 1/4"
    );
}
