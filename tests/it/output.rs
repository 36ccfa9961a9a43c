//! Streaming sample output (docs/formats.md, "Sample outputs"): readable by the safetensors crate and as npy,
//! independent of chunk order, and never a partial file under the target name.

use std::collections::BTreeMap;
use std::path::Path;

use dmc::output::{output_paths, Metadata, OutputFormat, SampleWriter};
use safetensors::tensor::Dtype;
use safetensors::SafeTensors;
use serde_json::json;

/// Deterministic test rows: sample values, modes and scenes for `n` rows of `d`.
fn rows(n: usize, d: usize) -> (Vec<f32>, Vec<i64>, Vec<i64>) {
    let samples = (0..n * d).map(|i| ((i * 7919) % 1000) as f32 * 0.013 - 6.5).collect();
    let modes = (0..n).map(|i| (i % 9) as i64).collect();
    let scene = (0..n).map(|i| (i / 4) as i64 - 3).collect();
    (samples, modes, scene)
}

fn meta() -> Metadata {
    Metadata::from([
        ("model_hash".to_string(), json!("sha256:00ff")),
        ("seed".to_string(), json!(42)),
        ("request".to_string(), json!({"steps": 50, "shard": [1, 3]})),
    ])
}

/// The same metadata as safetensors stores it: every value a string, JSON for the others.
fn meta_strings() -> BTreeMap<String, String> {
    BTreeMap::from([
        ("model_hash".to_string(), "sha256:00ff".to_string()),
        ("seed".to_string(), "42".to_string()),
        ("request".to_string(), r#"{"shard":[1,3],"steps":50}"#.to_string()),
    ])
}

/// Write rows `0..n` in chunks of `chunk`, in the given chunk order.
fn write_all(w: &mut SampleWriter, d: usize, chunk: usize, order: &[usize]) {
    let n = w.rows();
    let (s, m, c) = rows(n, d);
    for &j in order {
        let (a, b) = (j * chunk, ((j + 1) * chunk).min(n));
        w.write_rows(a, &s[a * d..b * d], &m[a..b], &c[a..b]).unwrap();
    }
}

fn entries(dir: &Path) -> Vec<String> {
    let mut v: Vec<String> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    v.sort();
    v
}

fn i64s(b: &[u8]) -> Vec<i64> {
    b.chunks_exact(8).map(|c| i64::from_le_bytes(c.try_into().unwrap())).collect()
}

fn f32s(b: &[u8]) -> Vec<f32> {
    b.chunks_exact(4).map(|c| f32::from_le_bytes(c.try_into().unwrap())).collect()
}

#[test]
fn safetensors_round_trip() {
    let (n, d) = (37, 5);
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("out.safetensors");
    let mut w = SampleWriter::create(&path, OutputFormat::Safetensors, n, d, meta()).unwrap();
    write_all(&mut w, d, 8, &[0, 1, 2, 3, 4]);
    assert_eq!(w.rows_written(), n);
    w.finish().unwrap();
    assert_eq!(entries(dir.path()), ["out.safetensors"]);

    let bytes = std::fs::read(&path).unwrap();
    let st = SafeTensors::deserialize(&bytes).unwrap();
    let (s, m, c) = rows(n, d);
    let samples = st.tensor("samples").unwrap();
    assert_eq!((samples.dtype(), samples.shape()), (Dtype::F32, &[n, d][..]));
    assert_eq!(f32s(samples.data()), s);
    let modes = st.tensor("modes").unwrap();
    assert_eq!((modes.dtype(), modes.shape()), (Dtype::I64, &[n][..]));
    assert_eq!(i64s(modes.data()), m);
    let scene = st.tensor("scene").unwrap();
    assert_eq!((scene.dtype(), scene.shape()), (Dtype::I64, &[n][..]));
    assert_eq!(i64s(scene.data()), c);
    let (_, header) = SafeTensors::read_metadata(&bytes).unwrap();
    let got = header.metadata().clone().unwrap();
    assert_eq!(got.into_iter().collect::<BTreeMap<_, _>>(), meta_strings());
}

#[test]
fn chunk_order_does_not_change_the_file() {
    let (n, d) = (50, 3);
    let dir = tempfile::tempdir().unwrap();
    let mut outputs = Vec::new();
    for (i, order) in
        [vec![0, 1, 2, 3, 4, 5, 6], vec![6, 2, 0, 5, 3, 1, 4], vec![3, 4, 5, 6, 2, 1, 0]].iter().enumerate()
    {
        for format in [OutputFormat::Safetensors, OutputFormat::Npy] {
            let ext = if format == OutputFormat::Npy { "npy" } else { "safetensors" };
            let path = dir.path().join(format!("o{i}.{ext}"));
            let mut w = SampleWriter::create(&path, format, n, d, meta()).unwrap();
            write_all(&mut w, d, 8, order);
            w.finish().unwrap();
            let all: Vec<Vec<u8>> =
                output_paths(&path, format, true).iter().map(|p| std::fs::read(p).unwrap()).collect();
            outputs.push((format, all));
        }
    }
    for (f, bytes) in &outputs[2..] {
        let first = if *f == OutputFormat::Safetensors { &outputs[0].1 } else { &outputs[1].1 };
        assert_eq!(bytes, first, "{f:?} output depends on chunk order");
    }
}

#[test]
fn dropped_writer_leaves_no_target_and_no_temp() {
    for (name, format) in [("a.safetensors", OutputFormat::Safetensors), ("a.npy", OutputFormat::Npy)] {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join(name);
        let mut w = SampleWriter::create(&path, format, 10, 2, meta()).unwrap();
        assert!(!entries(dir.path()).is_empty(), "temporary files exist while writing");
        assert!(!path.exists(), "nothing under the target name while writing");
        let (s, m, c) = rows(4, 2);
        w.write_rows(0, &s, &m, &c).unwrap();
        drop(w);
        assert!(entries(dir.path()).is_empty(), "{format:?}: left {:?}", entries(dir.path()));
    }
}

#[test]
fn finish_with_missing_rows_fails_and_leaves_nothing() {
    for (name, format) in [("b.safetensors", OutputFormat::Safetensors), ("b.npy", OutputFormat::Npy)] {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join(name);
        let mut w = SampleWriter::create(&path, format, 10, 2, BTreeMap::new()).unwrap();
        let (s, m, c) = rows(10, 2);
        w.write_rows(0, &s[..6], &m[..3], &c[..3]).unwrap();
        w.write_rows(7, &s[14..], &m[7..], &c[7..]).unwrap();
        let msg = w.finish().unwrap_err().to_string();
        assert!(msg.contains("6 of 10 rows") && msg.contains("row 3 missing"), "{msg}");
        assert!(msg.contains(name), "{msg}");
        assert!(entries(dir.path()).is_empty(), "{format:?}: left {:?}", entries(dir.path()));
    }
}

#[test]
fn existing_target_is_replaced_only_at_finish() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("c.safetensors");
    std::fs::write(&path, b"old").unwrap();
    let mut w = SampleWriter::create(&path, OutputFormat::Safetensors, 3, 1, meta()).unwrap();
    let (s, m, c) = rows(3, 1);
    w.write_rows(0, &s, &m, &c).unwrap();
    assert_eq!(std::fs::read(&path).unwrap(), b"old");
    w.finish().unwrap();
    assert!(SafeTensors::deserialize(&std::fs::read(&path).unwrap()).is_ok());
    assert_eq!(entries(dir.path()), ["c.safetensors"]);
}

#[test]
fn overlapping_or_out_of_range_rows_are_rejected() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("d.safetensors");
    let mut w = SampleWriter::create(&path, OutputFormat::Safetensors, 10, 2, meta()).unwrap();
    let (s, m, c) = rows(10, 2);
    w.write_rows(2, &s[4..10], &m[2..5], &c[2..5]).unwrap();
    let e = w.write_rows(4, &s[..4], &m[..2], &c[..2]).unwrap_err().to_string();
    assert!(e.contains("overlap"), "{e}");
    let e = w.write_rows(9, &s[..4], &m[..2], &c[..2]).unwrap_err().to_string();
    assert!(e.contains("past the 10 rows"), "{e}");
    let e = w.write_rows(0, &s[..3], &m[..2], &c[..2]).unwrap_err().to_string();
    assert!(e.contains("sample values"), "{e}");
    let e = w.write_rows(0, &s[..4], &m[..2], &c[..1]).unwrap_err().to_string();
    assert!(e.contains("scenes"), "{e}");
    // The rejected writes did not count: rows 0..2 and 5..10 are still owed.
    w.write_rows(0, &s[..4], &m[..2], &c[..2]).unwrap();
    w.write_rows(5, &s[10..], &m[5..], &c[5..]).unwrap();
    w.finish().unwrap();
}

/// Parse an npy v1.0 file: (header dict text, data bytes); checks magic, length and alignment.
fn parse_npy(bytes: &[u8]) -> (String, &[u8]) {
    assert_eq!(&bytes[..8], b"\x93NUMPY\x01\x00", "magic and version 1.0");
    let hlen = u16::from_le_bytes([bytes[8], bytes[9]]) as usize;
    assert_eq!((10 + hlen) % 64, 0, "data is 64-byte aligned");
    let header = std::str::from_utf8(&bytes[10..10 + hlen]).unwrap();
    assert!(header.ends_with('\n'));
    (header.trim_end().to_string(), &bytes[10 + hlen..])
}

#[test]
fn npy_header_and_content() {
    let (n, d) = (21, 4);
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("run.npy");
    let mut w = SampleWriter::create(&path, OutputFormat::Npy, n, d, meta()).unwrap();
    write_all(&mut w, d, 5, &[4, 0, 3, 1, 2]);
    w.finish().unwrap();
    assert_eq!(entries(dir.path()), ["run.meta.json", "run.modes.npy", "run.npy", "run.scene.npy"]);
    let (s, m, c) = rows(n, d);

    let bytes = std::fs::read(&path).unwrap();
    let (h, data) = parse_npy(&bytes);
    assert_eq!(h, "{'descr': '<f4', 'fortran_order': False, 'shape': (21, 4), }");
    assert_eq!(f32s(data), s);
    let bytes = std::fs::read(dir.path().join("run.modes.npy")).unwrap();
    let (h, data) = parse_npy(&bytes);
    assert_eq!(h, "{'descr': '<i8', 'fortran_order': False, 'shape': (21,), }");
    assert_eq!(i64s(data), m);
    let bytes = std::fs::read(dir.path().join("run.scene.npy")).unwrap();
    let (h, data) = parse_npy(&bytes);
    assert_eq!(h, "{'descr': '<i8', 'fortran_order': False, 'shape': (21,), }");
    assert_eq!(i64s(data), c);
    // .meta.json keeps each value's JSON type: the request an object, the seed a number
    let json: Metadata =
        serde_json::from_slice(&std::fs::read(dir.path().join("run.meta.json")).unwrap()).unwrap();
    assert_eq!(json, meta());
    assert!(json["request"].is_object() && json["seed"].is_u64());
}

#[test]
fn empty_output_is_valid() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("e.safetensors");
    SampleWriter::create(&path, OutputFormat::Safetensors, 0, 3, BTreeMap::new()).unwrap().finish().unwrap();
    let bytes = std::fs::read(&path).unwrap();
    let st = SafeTensors::deserialize(&bytes).unwrap();
    assert_eq!(st.tensor("samples").unwrap().shape(), [0, 3]);
    let npy = dir.path().join("e.npy");
    SampleWriter::create(&npy, OutputFormat::Npy, 0, 3, BTreeMap::new()).unwrap().finish().unwrap();
    assert_eq!(entries(dir.path()), ["e.modes.npy", "e.npy", "e.safetensors", "e.scene.npy"]);
}

#[test]
fn many_rows_stream_in_small_chunks() {
    // 200k rows x 16 in 1000-row chunks: the file is exactly header + data, all rows land.
    let (n, d, chunk) = (200_000, 16, 1000);
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("big.safetensors");
    let mut w = SampleWriter::create(&path, OutputFormat::Safetensors, n, d, meta()).unwrap();
    let s: Vec<f32> = (0..chunk * d).map(|i| i as f32).collect();
    for j in 0..n / chunk {
        let m = vec![j as i64; chunk];
        w.write_rows(j * chunk, &s, &m, &m).unwrap();
    }
    w.finish().unwrap();
    let bytes = std::fs::read(&path).unwrap();
    let n_header = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    assert_eq!(bytes.len(), 8 + n_header + n * (4 * d + 16));
    let st = SafeTensors::deserialize(&bytes).unwrap();
    let modes = i64s(st.tensor("modes").unwrap().data());
    assert_eq!(modes[n - 1], (n / chunk - 1) as i64);
}

#[test]
fn create_fails_cleanly_in_a_missing_directory() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("no/such/dir/x.safetensors");
    let e = SampleWriter::create(&path, OutputFormat::Safetensors, 2, 2, meta()).err().unwrap();
    assert!(e.to_string().contains("x.safetensors"), "{e}");
    assert!(SampleWriter::create(dir.path().join("y.npy"), OutputFormat::Npy, 2, 0, meta()).is_err());
    assert!(entries(dir.path()).is_empty());
}

/// Interop: numpy and the Python safetensors package read our files (skipped when absent).
#[test]
fn python_reads_both_formats() {
    let probe =
        std::process::Command::new("python3").args(["-c", "import numpy, safetensors.numpy"]).output();
    if !probe.map(|o| o.status.success()).unwrap_or(false) {
        // under CI (CI=true) this is a failure: .ci/run installs both
        dmc::testing::skip("python3 with numpy and safetensors not available");
        return;
    }
    let (n, d) = (13, 3);
    let dir = tempfile::tempdir().unwrap();
    for name in ["p.safetensors", "p.npy"] {
        let path = dir.path().join(name);
        let mut w =
            SampleWriter::create(&path, OutputFormat::from_path(&path).unwrap(), n, d, meta()).unwrap();
        write_all(&mut w, d, 4, &[3, 1, 0, 2]);
        w.finish().unwrap();
    }
    let (s, m, c) = rows(n, d);
    let script = r#"
import json, sys, numpy as np
from safetensors.numpy import load_file
from safetensors import safe_open
d = sys.argv[1]
st = load_file(d + "/p.safetensors")
with safe_open(d + "/p.safetensors", "np") as f:
    meta = f.metadata()
out = {
  "st": [st["samples"].dtype.str, list(st["samples"].shape), st["samples"].ravel().tolist(),
         st["modes"].dtype.str, st["modes"].tolist(), st["scene"].tolist(), meta],
  "npy": [np.load(d + "/p.npy").dtype.str, list(np.load(d + "/p.npy").shape), np.load(d + "/p.npy").ravel().tolist(),
          np.load(d + "/p.modes.npy").dtype.str, np.load(d + "/p.modes.npy").tolist(), np.load(d + "/p.scene.npy").tolist()],
}
print(json.dumps(out))
"#;
    let out = std::process::Command::new("python3").args(["-c", script]).arg(dir.path()).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let samples: Vec<f32> = s.clone();
    for key in ["st", "npy"] {
        let r = &v[key];
        assert_eq!(r[0], "<f4", "{key}");
        assert_eq!(r[1], serde_json::json!([n, d]), "{key}");
        let got: Vec<f32> = serde_json::from_value(r[2].clone()).unwrap();
        assert_eq!(got, samples, "{key}");
        assert_eq!(r[3], "<i8", "{key}");
        assert_eq!(r[4], serde_json::json!(m), "{key}");
        assert_eq!(r[5], serde_json::json!(c), "{key}");
    }
    assert_eq!(v["st"][6], serde_json::json!(meta_strings()));
}
