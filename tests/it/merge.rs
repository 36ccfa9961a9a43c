//! `dmc merge`: shards of one request (both formats, given as files, a directory or a glob)
//! assemble into the unsharded run's output byte for byte; gaps, overlaps, mixed requests and
//! other mistakes are refused with one line and no output; memory stays flat.

use std::path::Path;

use crate::common::cli::{dmc, ok};
use dmc::output::read::OutputFile;
use dmc::output::{Metadata, OutputFormat, SampleWriter};
use serde_json::json;

const REQ: [&str; 8] = ["sample", "--mode", "all", "-n", "30", "--steps", "10", "--batch-size"];

/// `dmc sample` of the test request (120 trajectories) with `extra`, quietly.
fn sample(dir: &Path, out: &str, extra: &[&str]) {
    let args: Vec<&str> = REQ
        .iter()
        .copied()
        .chain(["16", "--backend", "cpu", "-q", "-o", out])
        .chain(extra.iter().copied())
        .collect();
    ok(&args, dir);
}

/// (code, stderr) of a merge that must fail, and no output left behind.
fn refused(dir: &Path, args: &[&str], code: i32, needles: &[&str]) {
    let all: Vec<&str> = ["merge", "-o", "bad.safetensors"].into_iter().chain(args.iter().copied()).collect();
    let (c, _, err) = dmc(&all, dir);
    assert_eq!(c, code, "{args:?}: {err}");
    assert_eq!(err.lines().count(), 1, "one line: {err}");
    for n in needles {
        assert!(err.contains(n), "{args:?}: {err:?} does not say {n:?}");
    }
    let left: Vec<_> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.contains("bad."))
        .collect();
    assert!(left.is_empty(), "{left:?}");
}

#[test]
fn shards_merge_into_the_unsharded_run_and_mistakes_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path();
    sample(p, "full.safetensors", &[]);
    std::fs::create_dir(p.join("shards")).unwrap();
    for i in 0..4 {
        // shard 2 as npy: a merge reads both formats
        let name = if i == 2 { "shards/s2.npy".to_string() } else { format!("shards/s{i}.safetensors") };
        sample(p, &name, &["--shard", &format!("{i}/4")]);
    }
    // every shard says where it lies; .meta.json keeps JSON types
    let s1 = OutputFile::open(&p.join("shards/s1.safetensors")).unwrap();
    let r = s1.index().unwrap();
    assert_eq!((r.start, r.end, r.total), (30, 60, 120));
    assert_eq!(s1.metadata["label_names"], json!(["NE", "NW", "SW", "SE"]));
    assert_eq!(s1.metadata["request"]["shard"], json!([1, 4]));
    let meta: serde_json::Value =
        serde_json::from_slice(&std::fs::read(p.join("shards/s2.meta.json")).unwrap()).unwrap();
    assert_eq!(meta["index"], json!({"start": 60, "end": 90, "total": 120}));
    assert!(meta["seed"].is_u64() && meta["request"].is_object(), "{meta}");
    assert_eq!(meta["engine"], "cpu");

    // a directory (in any order), into safetensors: the unsharded run's file, byte for byte
    ok(&["merge", "-o", "merged.safetensors", "shards"], p);
    assert!(
        std::fs::read(p.join("merged.safetensors")).unwrap()
            == std::fs::read(p.join("full.safetensors")).unwrap()
    );
    // a quoted glob and files in reverse order, into npy: the same arrays
    let out = ok(&["merge", "-o", "merged.npy", "--json", "shards/s3.safetensors", "shards/s[0-2]*"], p);
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!((v["shards"].as_u64(), v["trajectories"].as_u64()), (Some(4), Some(120)));
    let (a, b) = (
        OutputFile::open(&p.join("merged.npy")).unwrap(),
        OutputFile::open(&p.join("full.safetensors")).unwrap(),
    );
    let read = |f: &OutputFile| {
        let (mut s, mut m, mut c) = (Vec::new(), Vec::new(), Vec::new());
        f.read_rows(0, f.rows, &mut s, &mut m, &mut c).unwrap();
        (s, m, c)
    };
    assert!(read(&a) == read(&b));

    // refusals: a gap, an overlap, two requests, one file twice, the output among the shards
    let s = |i: usize| if i == 2 { "shards/s2.npy".to_string() } else { format!("shards/s{i}.safetensors") };
    refused(
        p,
        &[&s(0), &s(1), &s(3)],
        1,
        &["gap: trajectories 60..90 of 120 are in no shard", "s1.safetensors", "s3"],
    );
    refused(p, &[&s(0), &s(1), &s(2)], 1, &["gap: trajectories 90..120 of 120", "the last shard"]);
    sample(p, "half.safetensors", &["--shard", "1/2"]);
    refused(p, &["shards", "half.safetensors"], 1, &["overlap:", "half.safetensors (60..120)", "60..90"]);
    sample(p, "seed1.safetensors", &["--shard", "1/4", "--seed", "1"]);
    refused(
        p,
        &[&s(0), "seed1.safetensors", &s(2), &s(3)],
        1,
        &["different requests", "request.seed: 0 vs 1"],
    );
    sample(p, "leading.safetensors", &["--shard", "1/4", "--spacing", "leading"]);
    refused(
        p,
        &[&s(0), "leading.safetensors", &s(2), &s(3)],
        1,
        &[r#"request.spacing: "trailing" vs "leading""#],
    );
    refused(p, &[&s(0), &s(0)], 2, &["given twice"]);
    refused(p, &["empty-dir-does-not-exist/*.safetensors"], 2, &["matches no dmc output"]);
    let (c, _, err) = dmc(&["merge", "-o", "shards/s0.safetensors", "shards/s0.safetensors", &s(1)], p);
    assert_eq!(c, 2, "{err}");
    assert!(err.contains("is one of the shards"), "{err}");
    std::fs::write(p.join("junk.safetensors"), b"12345678").unwrap();
    refused(p, &["junk.safetensors"], 1, &["junk.safetensors"]);
}

#[test]
fn merging_streams_with_flat_memory() {
    // 4 shards of 40 000 rows x 160 (26 MB each) written by the library, merged by the binary
    let (n, d, shards) = (40_000usize, 160usize, 4usize);
    let dir = tempfile::tempdir().unwrap();
    for i in 0..shards {
        let (start, end) = (i * n, (i + 1) * n);
        let meta = Metadata::from([
            ("model_hash".to_string(), json!("sha256:ab")),
            ("request".to_string(), json!({"seed": 3, "shard": [i, shards]})),
            ("index".to_string(), json!({"start": start, "end": end, "total": n * shards})),
        ]);
        let path = dir.path().join(format!("s{i}.safetensors"));
        let mut w = SampleWriter::create(&path, OutputFormat::Safetensors, n, d, meta).unwrap();
        for a in (0..n).step_by(5000) {
            let s: Vec<f32> = (a * d..(a + 5000) * d).map(|k| (start * d + k) as f32).collect();
            let m: Vec<i64> = (a..a + 5000).map(|k| (start + k) as i64).collect();
            w.write_rows(a, &s, &m, &m).unwrap();
        }
        w.finish().unwrap();
    }
    let out = ok(&["merge", "-o", "all.safetensors", "--json", "."], dir.path());
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    let size = std::fs::metadata(dir.path().join("all.safetensors")).unwrap().len();
    assert!(size > (n * shards * d * 4) as u64);
    let rss = v["peak_rss_bytes"].as_u64().unwrap();
    assert!(rss < size / 4, "peak RSS {rss} for a {size}-byte output");
    let f = OutputFile::open(&dir.path().join("all.safetensors")).unwrap();
    let (mut s, mut m, mut c) = (Vec::new(), Vec::new(), Vec::new());
    for row in [0, n - 1, n, 3 * n + 17, 4 * n - 1] {
        f.read_rows(row, 1, &mut s, &mut m, &mut c).unwrap();
        assert_eq!(i64::from_le_bytes(m[..8].try_into().unwrap()), row as i64);
        assert_eq!(f32::from_le_bytes(s[..4].try_into().unwrap()), (row * d) as f32);
    }
    assert_eq!(f.index().unwrap().total, (n * shards) as u64);
}
