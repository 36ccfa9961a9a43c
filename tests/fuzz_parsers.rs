//! Fuzzing (docs/reliability.md, "Fuzzing"): a seeded mutational fuzz loop over every parser of outside bytes
//! (model file, data file, checkpoint, scene file, npy, a sample output as `dmc merge` reads it). Each
//! execution mutates a valid seed file (bit flips, interesting bytes and u64s, truncation, insertion,
//! deletion, and numbers in the JSON / npy header replaced by extreme values) and parses it; a panic fails
//! the run, a parse slower than 10 s aborts it with the input saved. `fuzz_smoke` runs 2 000 executions per
//! parser in the normal suite; the long run (docs/reliability.md):
//!
//! ```text
//! FUZZ_ITERS=1000000 cargo test --test fuzz_parsers -- --ignored --nocapture
//! ```

use std::collections::{BTreeMap, HashMap};
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use dmc::data::{npy, Dataset};
use dmc::model::{random_model, ModelFile, WeightDtype};
use dmc::nn::{init_weights, ArchConfig, MlpConfig, TransformerConfig};
use dmc::sampler::{parse_scenes, ModelSpec};
use dmc::train::checkpoint::{Checkpoint, CheckpointMeta};
use dmc::train::optim::{AdamW, OptimConfig};

const DEFAULT_MODEL: &[u8] = include_bytes!("../assets/default-toy2d.safetensors");

/// SplitMix64: a small seeded generator, so every run is reproducible from (seed, iteration).
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    fn below(&mut self, n: usize) -> usize {
        (self.next() % n.max(1) as u64) as usize
    }
}

const NUMBERS: &[&str] = &[
    "0",
    "1",
    "-1",
    "2",
    "18446744073709551615",
    "18446744073709551616",
    "9223372036854775807",
    "4294967295",
    "4294967296",
    "1152921504606846978",
    "2305843009213693952",
    "1099511627776",
    "1000000000000",
    "1e308",
    "-1e308",
    "NaN",
    "-0.5",
    "1e-320",
    "99999999999999999999999",
];

const BYTES: &[u8] = &[0, 1, 0x7f, 0x80, 0xff, b'"', b'{', b'[', b'-', b'9'];

/// Replace one run of ASCII digits in `b[start..end]` with an extreme number; returns the
/// change in length.
fn replace_number(b: &mut Vec<u8>, start: usize, end: usize, rng: &mut Rng) -> isize {
    let runs: Vec<(usize, usize)> = {
        let mut v = Vec::new();
        let mut i = start;
        while i < end.min(b.len()) {
            if b[i].is_ascii_digit() {
                let s = i;
                while i < end.min(b.len()) && b[i].is_ascii_digit() {
                    i += 1;
                }
                v.push((s, i));
            } else {
                i += 1;
            }
        }
        v
    };
    if runs.is_empty() {
        return 0;
    }
    let (s, e) = runs[rng.below(runs.len())];
    let with = NUMBERS[rng.below(NUMBERS.len())].as_bytes();
    b.splice(s..e, with.iter().copied());
    with.len() as isize - (e - s) as isize
}

#[derive(Clone, Copy)]
enum Framing {
    /// u64 little-endian header length, then a JSON header.
    Safetensors,
    /// magic, version, u16 header length at 8, then a Python dict header.
    Npy,
}

fn mutate(seed: &[u8], framing: Framing, rng: &mut Rng) -> Vec<u8> {
    let mut b = seed.to_vec();
    for _ in 0..1 + rng.below(3) {
        let len = b.len().max(1);
        match rng.below(10) {
            0 => {
                let i = rng.below(len);
                if i < b.len() {
                    b[i] ^= 1 << rng.below(8);
                }
            }
            1 => {
                let i = rng.below(len);
                if i < b.len() {
                    b[i] = BYTES[rng.below(BYTES.len())];
                }
            }
            2 => {
                let v: u64 = [0, 1, u64::MAX, 1 << 40, i64::MAX as u64, b.len() as u64, 7][rng.below(7)];
                let i = if rng.below(2) == 0 { 0 } else { rng.below(len) };
                for (j, x) in v.to_le_bytes().iter().enumerate() {
                    if let Some(y) = b.get_mut(i + j) {
                        *y = *x;
                    }
                }
            }
            3 => b.truncate(rng.below(len)),
            4 => {
                let i = rng.below(len + 1).min(b.len());
                let n = 1 + rng.below(16);
                let chunk: Vec<u8> = (0..n).map(|_| rng.next() as u8).collect();
                b.splice(i..i, chunk);
            }
            5 => {
                let i = rng.below(len).min(b.len());
                let e = (i + 1 + rng.below(64)).min(b.len());
                b.drain(i..e);
            }
            _ => match framing {
                Framing::Safetensors if b.len() >= 8 => {
                    let n = u64::from_le_bytes(b[..8].try_into().unwrap()) as usize;
                    if n.checked_add(8).is_some_and(|e| e <= b.len()) {
                        let d = replace_number(&mut b, 8, 8 + n, rng);
                        let n = (n as isize + d) as u64;
                        b[..8].copy_from_slice(&n.to_le_bytes());
                    }
                }
                Framing::Npy if b.len() >= 10 => {
                    let n = u16::from_le_bytes([b[8], b[9]]) as usize;
                    if 10 + n <= b.len() {
                        let d = replace_number(&mut b, 10, 10 + n, rng);
                        let n = (n as isize + d).clamp(0, u16::MAX as isize) as u16;
                        b[8..10].copy_from_slice(&n.to_le_bytes());
                    }
                }
                _ => {}
            },
        }
    }
    b
}

fn model_seeds() -> Vec<Vec<u8>> {
    let tf = ArchConfig::Transformer(TransformerConfig {
        dim: 8,
        tokens: 4,
        width: 8,
        heads: 2,
        layers: 1,
        ratio: 2,
        time_dim: 8,
        ctx_dim: Some(5),
        ctx_layers: 1,
        cond_dim: None,
        labels: Some(3),
    });
    let mlp = ArchConfig::Mlp(MlpConfig {
        dim: 2,
        hidden: 8,
        blocks: 1,
        ratio: 2,
        time_dim: 8,
        cond_dim: Some(2),
        labels: None,
    });
    // The embedded model's metadata (task, training record) on a small network: the parser sees
    // every field while an execution stays fast.
    let mut small = random_model(mlp, 4, 2);
    small.meta.training = ModelFile::from_bytes(DEFAULT_MODEL).unwrap().model.meta.training;
    vec![
        small.to_bytes(WeightDtype::F32).unwrap(),
        random_model(tf, 3, 1).to_bytes(WeightDtype::F16).unwrap(),
    ]
}

fn data_seeds() -> Vec<Vec<u8>> {
    let toy = dmc::task::task_with("toy2d", None).unwrap().generate(40, 0).unwrap();
    let drive = dmc::task::task_with("drive", None).unwrap().generate(4, 0).unwrap();
    vec![toy.to_safetensors().unwrap(), drive.to_safetensors().unwrap()]
}

fn checkpoint_seeds() -> Vec<Vec<u8>> {
    let arch = ArchConfig::Mlp(MlpConfig {
        dim: 2,
        hidden: 4,
        blocks: 1,
        ratio: 2,
        time_dim: 4,
        cond_dim: None,
        labels: None,
    });
    let params = init_weights(&arch, 3);
    let adam = AdamW::new(OptimConfig::default(), &params);
    let meta = CheckpointMeta {
        step: 2,
        config: serde_json::json!({"steps": 4}),
        losses: vec![1.0, 0.5],
        lrs: vec![0.1, 0.2],
    };
    let c = Checkpoint { meta, params: params.clone(), ema: params, adam };
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("c.ckpt");
    c.save(&p).unwrap();
    vec![std::fs::read(&p).unwrap()]
}

fn f32_view(shape: Vec<usize>, v: &[f32]) -> (Vec<usize>, Vec<u8>) {
    (shape, v.iter().flat_map(|x| x.to_le_bytes()).collect())
}

fn scene_seeds() -> Vec<Vec<u8>> {
    struct Raw(safetensors::Dtype, Vec<usize>, Vec<u8>);
    impl safetensors::View for Raw {
        fn dtype(&self) -> safetensors::Dtype {
            self.0
        }
        fn shape(&self) -> &[usize] {
            &self.1
        }
        fn data(&self) -> std::borrow::Cow<'_, [u8]> {
            std::borrow::Cow::Borrowed(&self.2)
        }
        fn data_len(&self) -> usize {
            self.2.len()
        }
    }
    let (cs, cd) = f32_view(vec![2, 3, 4], &(0..24).map(|i| i as f32 * 0.1).collect::<Vec<_>>());
    let (gs, gd) = f32_view(vec![2, 2], &[0.5, -0.5, 1.0, 2.0]);
    let t = BTreeMap::from([
        ("ctx".to_string(), Raw(safetensors::Dtype::F32, cs, cd)),
        ("ctx_mask".to_string(), Raw(safetensors::Dtype::BOOL, vec![2, 3], vec![1, 1, 0, 1, 0, 0])),
        ("cond".to_string(), Raw(safetensors::Dtype::F32, gs, gd)),
    ]);
    let info = HashMap::from([("note".to_string(), "scene seed".to_string())]);
    vec![safetensors::serialize(t, Some(info)).unwrap()]
}

fn npy_seeds() -> Vec<Vec<u8>> {
    vec![
        npy::encode_f32(&[3, 2], &[0.0, 1.0, 2.0, 3.0, 4.0, 5.0]),
        npy::encode_i64(&[4], &[0, 1, 2, 3]),
        npy::encode_bool(&[2, 2], &[true, false, false, true]),
    ]
}

/// A `dmc sample` output with metadata (what `dmc merge` reads), written by the library.
fn output_seeds() -> Vec<Vec<u8>> {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("s.safetensors");
    let meta = dmc::output::Metadata::from([
        ("seed".to_string(), serde_json::json!(7)),
        ("request".to_string(), serde_json::json!({"steps": 10, "shard": [1, 3]})),
        ("index".to_string(), serde_json::json!({"start": 4, "end": 9, "total": 15})),
    ]);
    let mut w =
        dmc::output::SampleWriter::create(&path, dmc::output::OutputFormat::Safetensors, 5, 2, meta).unwrap();
    w.write_rows(0, &[0.5; 10], &[1; 5], &[0; 5]).unwrap();
    w.finish().unwrap();
    vec![std::fs::read(&path).unwrap()]
}

type Parser = fn(&[u8]) -> bool;

fn parse_model(b: &[u8]) -> bool {
    match ModelFile::from_bytes(b) {
        Ok(m) => ModelSpec::from_model(&m.model).is_ok(),
        Err(_) => false,
    }
}

fn parse_data(b: &[u8]) -> bool {
    Dataset::from_safetensors(b).is_ok_and(|d| d.validate().is_ok())
}

fn parse_checkpoint(b: &[u8]) -> bool {
    Checkpoint::from_bytes(b, "fuzz").is_ok()
}

fn parse_scene(b: &[u8]) -> bool {
    parse_scenes(b, "fuzz").is_ok()
}

fn parse_npy(b: &[u8]) -> bool {
    npy::parse(b, "fuzz").is_ok()
}

/// `OutputFile::open` reads a path: the input goes to a file first (one per process, in
/// memory where the machine has /dev/shm).
fn parse_output(b: &[u8]) -> bool {
    let dir =
        if std::path::Path::new("/dev/shm").is_dir() { "/dev/shm" } else { env!("CARGO_TARGET_TMPDIR") };
    let path = std::path::PathBuf::from(format!("{dir}/dmc-fuzz-output-{}.safetensors", std::process::id()));
    std::fs::write(&path, b).unwrap();
    let ok = dmc::output::read::OutputFile::open(&path).is_ok_and(|f| {
        let (mut s, mut m, mut c) = (Vec::new(), Vec::new(), Vec::new());
        f.index().is_ok() && f.read_rows(0, f.rows.min(4), &mut s, &mut m, &mut c).is_ok()
    });
    let _ = std::fs::remove_file(&path);
    ok
}

struct Outcome {
    execs: u64,
    accepted: u64,
    refused: u64,
    panics: Vec<Vec<u8>>,
    slowest: Duration,
    seconds: f64,
}

/// Run `iters` mutated inputs through `parse`; a watchdog aborts the process (input saved under
/// target/fuzz-hang-NAME.bin) when one parse takes longer than 10 s.
fn fuzz(
    name: &'static str,
    seeds: Vec<Vec<u8>>,
    framing: Framing,
    parse: Parser,
    iters: u64,
    seed: u64,
) -> Outcome {
    let mut rng = Rng(seed);
    let progress = Arc::new(AtomicU64::new(0));
    let current = Arc::new(Mutex::new(Vec::new()));
    let done = Arc::new(AtomicU64::new(0));
    let watchdog = {
        let (progress, current, done) = (progress.clone(), current.clone(), done.clone());
        std::thread::spawn(move || {
            let mut last = (0, Instant::now());
            while done.load(Ordering::Relaxed) == 0 {
                std::thread::sleep(Duration::from_millis(200));
                let p = progress.load(Ordering::Relaxed);
                if p != last.0 {
                    last = (p, Instant::now());
                } else if last.1.elapsed() > Duration::from_secs(10) {
                    let path = format!("{}/fuzz-hang-{name}.bin", env!("CARGO_TARGET_TMPDIR"));
                    let _ = std::fs::write(&path, &*current.lock().unwrap());
                    eprintln!("fuzz {name}: execution {p} hangs; input saved to {path}");
                    std::process::abort();
                }
            }
        })
    };
    let t0 = Instant::now();
    let mut o = Outcome {
        execs: 0,
        accepted: 0,
        refused: 0,
        panics: Vec::new(),
        slowest: Duration::ZERO,
        seconds: 0.0,
    };
    for i in 0..iters {
        let s = &seeds[rng.below(seeds.len())];
        // every 16th input is a seed mutated twice over, for depth
        let mut input = mutate(s, framing, &mut rng);
        if i % 16 == 0 {
            input = mutate(&input, framing, &mut rng);
        }
        if i % 1024 == 0 {
            *current.lock().unwrap() = input.clone();
        }
        let t = Instant::now();
        match catch_unwind(AssertUnwindSafe(|| parse(&input))) {
            Ok(true) => o.accepted += 1,
            Ok(false) => o.refused += 1,
            Err(_) => o.panics.push(input),
        }
        o.slowest = o.slowest.max(t.elapsed());
        o.execs += 1;
        progress.store(o.execs, Ordering::Relaxed);
    }
    done.store(1, Ordering::Relaxed);
    watchdog.join().unwrap();
    o.seconds = t0.elapsed().as_secs_f64();
    o
}

fn run_all(iters: u64) {
    // Keep every planned allocation small: a parser that asks for more is refused, not run.
    std::env::set_var("DMC_MEMORY_BUDGET", "2000000000");
    let seed = std::env::var("FUZZ_SEED").ok().and_then(|s| s.parse().ok()).unwrap_or(14);
    let targets: [(&'static str, Vec<Vec<u8>>, Framing, Parser); 6] = [
        ("model", model_seeds(), Framing::Safetensors, parse_model),
        ("data", data_seeds(), Framing::Safetensors, parse_data),
        ("checkpoint", checkpoint_seeds(), Framing::Safetensors, parse_checkpoint),
        ("scene", scene_seeds(), Framing::Safetensors, parse_scene),
        ("npy", npy_seeds(), Framing::Npy, parse_npy),
        ("output", output_seeds(), Framing::Safetensors, parse_output),
    ];
    let mut failed = Vec::new();
    for (name, seeds, framing, parse) in targets {
        let o = fuzz(name, seeds, framing, parse, iters, seed);
        println!(
            "fuzz {name:<10} seed {seed}: {} executions in {:.1} s ({:.0}/s), {} accepted, {} refused, {} panics, slowest {:.2} ms",
            o.execs,
            o.seconds,
            o.execs as f64 / o.seconds.max(1e-9),
            o.accepted,
            o.refused,
            o.panics.len(),
            o.slowest.as_secs_f64() * 1e3
        );
        for (i, p) in o.panics.iter().take(5).enumerate() {
            let path = format!("{}/fuzz-panic-{name}-{i}.bin", env!("CARGO_TARGET_TMPDIR"));
            std::fs::write(&path, p).unwrap();
            println!("  panic input saved to {path}");
        }
        if !o.panics.is_empty() {
            failed.push(name);
        }
    }
    assert!(failed.is_empty(), "parsers that panicked: {failed:?}");
}

#[test]
fn fuzz_smoke() {
    run_all(2_000);
}

#[test]
#[ignore = "long: FUZZ_ITERS=1000000 cargo test --test fuzz_parsers -- --ignored --nocapture"]
fn fuzz_long() {
    let iters = std::env::var("FUZZ_ITERS").ok().and_then(|s| s.parse().ok()).unwrap_or(1_000_000);
    run_all(iters);
}
