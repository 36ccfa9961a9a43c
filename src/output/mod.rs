//! Streaming sample output (docs/formats.md, "Sample outputs"): safetensors or npy, written to a temporary
//! name and renamed.
//!
//! N and D are known up front, so the file layout is fixed when the writer is created: the
//! header is written first and every chunk of rows goes straight to its offset with positioned
//! writes. Memory stays flat in N; only the set of written row ranges is kept. Nothing appears
//! under the target name until [`SampleWriter::finish`] has checked, fsynced and renamed it.
//!
//! A *resumable* writer ([`SampleWriter::resume_or_create`]) writes under fixed temporary names
//! and keeps a journal beside them (`journal`): one line per finished chunk with its checksum,
//! appended only after the chunk's bytes are fsynced. A run killed in any way (a signal, SIGKILL,
//! the node lost) leaves that state behind, and the same command run again verifies it and
//! continues after the last chunk that checks out. [`read`] opens finished outputs again (for
//! `dmc merge` and the "already complete" check).

mod journal;
pub mod read;
mod writer;

use std::collections::BTreeMap;
use std::fs::File;
use std::io::{self, Write};
use std::path::{Path, PathBuf};

use crate::error::{Error, Result};

pub use writer::{run_of, Resumed, SampleWriter};

/// Largest safetensors header we write (the format's own limit).
const MAX_HEADER_BYTES: usize = 100_000_000;

/// An output's metadata: safetensors stores each value as a string (a JSON value other than a
/// string as its compact JSON text); npy's `{stem}.meta.json` stores the values as they are.
pub type Metadata = BTreeMap<String, serde_json::Value>;

/// The metadata keys that name files (the model, the scene file): shards of one request may be
/// made with them at other paths.
pub const PATH_KEYS: [&str; 2] = ["model", "context"];

/// What must agree between shards of one request (`dmc merge`, and a resumable writer telling
/// another shard's state from another request's): the metadata without its paths and index
/// range, and the request without its `shard`.
pub fn request_identity(meta: &Metadata) -> serde_json::Value {
    let mut m = meta.clone();
    for k in PATH_KEYS.iter().chain(&["index"]) {
        m.remove(*k);
    }
    if let Some(serde_json::Value::Object(r)) = m.get_mut("request") {
        r.remove("shard");
    }
    serde_json::to_value(m).unwrap_or(serde_json::Value::Null)
}

/// The metadata keys whose safetensors strings hold JSON (objects, arrays, numbers), decoded
/// back by [`read`]: `request`, `index` (`{"start", "end", "total"}`), `label_names`, `seed`.
pub const JSON_KEYS: [&str; 4] = ["request", "index", "label_names", "seed"];

/// The output container, chosen from the file extension.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum OutputFormat {
    /// One file: `samples [N,D]` F32, `modes [N]` I64, `scene [N]` I64, metadata strings.
    Safetensors,
    /// `path` holds samples `[N,D]` `<f4`; `{stem}.modes.npy` and `{stem}.scene.npy` (`<i8`)
    /// beside it, and `{stem}.meta.json` when there is metadata.
    Npy,
}

impl OutputFormat {
    /// `.safetensors` or `.npy` (any case); anything else is a usage error naming the path.
    pub fn from_path(path: &Path) -> Result<Self> {
        match path.extension().and_then(|e| e.to_str()) {
            Some(e) if e.eq_ignore_ascii_case("safetensors") => Ok(Self::Safetensors),
            Some(e) if e.eq_ignore_ascii_case("npy") => Ok(Self::Npy),
            _ => Err(Error::invalid(format!(
                "output {}: unknown format, the name must end in .safetensors or .npy",
                path.display()
            ))),
        }
    }
}

/// Every file an output at `path` consists of, the samples file first.
pub fn output_paths(path: &Path, format: OutputFormat, with_metadata: bool) -> Vec<PathBuf> {
    match format {
        OutputFormat::Safetensors => vec![path.to_path_buf()],
        OutputFormat::Npy => {
            let mut v = vec![path.to_path_buf(), sidecar(path, "modes.npy"), sidecar(path, "scene.npy")];
            if with_metadata {
                v.push(sidecar(path, "meta.json"));
            }
            v
        }
    }
}

/// `{stem}.{suffix}` beside `path` (`run.npy` -> `run.modes.npy`).
pub(crate) fn sidecar(path: &Path, suffix: &str) -> PathBuf {
    let stem = path.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
    path.with_file_name(format!("{stem}.{suffix}"))
}

/// `.{name}{suffix}` beside `path`: the hidden names of temporary and resumable state.
fn hidden(path: &Path, suffix: &str) -> Result<PathBuf> {
    let name = path
        .file_name()
        .ok_or_else(|| Error::invalid(format!("output {}: not a file name", path.display())))?;
    Ok(path.with_file_name(format!(".{}{suffix}", name.to_string_lossy())))
}

/// The temporary name `.{name}.partial-{pid}` beside `path`.
pub fn partial_path(path: &Path) -> Result<PathBuf> {
    hidden(path, &format!(".partial-{}", std::process::id()))
}

/// The fixed temporary name `.{name}.partial` a resumable writer uses for `path`.
pub fn resumable_partial_path(path: &Path) -> Result<PathBuf> {
    hidden(path, ".partial")
}

/// The journal `.{name}.journal` of a resumable output at `path` (its samples file).
pub fn journal_path(path: &Path) -> Result<PathBuf> {
    hidden(path, ".journal")
}

/// Write `bytes` to `path` through a fsynced temporary file and a rename, so `path` is never
/// a partial file.
pub fn write_file_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let tmp = partial_path(path)?;
    crate::signals::track(&tmp);
    let result = (|| -> io::Result<()> {
        let mut f = File::create(&tmp)?;
        f.write_all(bytes)?;
        f.sync_all()?;
        let mut held = crate::signals::hold();
        std::fs::rename(&tmp, path)?;
        held.remove(&tmp);
        Ok(())
    })();
    if let Err(e) = result {
        let _ = std::fs::remove_file(&tmp);
        crate::signals::forget(&tmp);
        return Err(Error::io(path, e));
    }
    sync_dir(path);
    Ok(())
}

/// Best effort: make a rename durable by syncing the directory that holds `path`.
fn sync_dir(path: &Path) {
    let dir = match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p,
        _ => Path::new("."),
    };
    if let Ok(d) = File::open(dir) {
        let _ = d.sync_all();
    }
}

/// The safetensors `__metadata__` strings of `metadata`: strings as they are, other values as
/// compact JSON.
fn metadata_strings(metadata: &Metadata) -> BTreeMap<&str, String> {
    let text = |v: &serde_json::Value| match v {
        serde_json::Value::String(s) => s.clone(),
        v => v.to_string(),
    };
    metadata.iter().map(|(k, v)| (k.as_str(), text(v))).collect()
}

/// The safetensors header JSON, padded with spaces to a multiple of 8 bytes. Data layout:
/// `modes`, `scene` (8-byte aligned), then `samples`.
fn safetensors_header(n: usize, d: usize, metadata: &Metadata) -> Result<Vec<u8>> {
    let (n8, nd4) = (8 * n, 4 * n * d);
    let mut header = serde_json::Map::new();
    if !metadata.is_empty() {
        header.insert("__metadata__".into(), serde_json::json!(metadata_strings(metadata)));
    }
    let entry = |dtype: &str, shape: Vec<usize>, s: usize, e: usize| serde_json::json!({ "dtype": dtype, "shape": shape, "data_offsets": [s, e] });
    header.insert("modes".into(), entry("I64", vec![n], 0, n8));
    header.insert("scene".into(), entry("I64", vec![n], n8, 2 * n8));
    header.insert("samples".into(), entry("F32", vec![n, d], 2 * n8, 2 * n8 + nd4));
    let mut bytes = serde_json::to_vec(&header).map_err(|e| Error::invalid(format!("output header: {e}")))?;
    bytes.resize(bytes.len().next_multiple_of(8), b' ');
    if bytes.len() > MAX_HEADER_BYTES {
        return Err(Error::invalid("output metadata is larger than the 100 MB safetensors header limit"));
    }
    Ok(bytes)
}

/// An npy v1.0 header for a C-order array, padded so the data starts at a multiple of 64.
fn npy_header(descr: &str, shape: &[usize]) -> Vec<u8> {
    let dims: Vec<String> = shape.iter().map(|s| s.to_string()).collect();
    let shape = if dims.len() == 1 { format!("({},)", dims[0]) } else { format!("({})", dims.join(", ")) };
    let dict = format!("{{'descr': '{descr}', 'fortran_order': False, 'shape': {shape}, }}");
    let unpadded = 10 + dict.len() + 1;
    let pad = unpadded.next_multiple_of(64) - unpadded;
    let header_len = (dict.len() + pad + 1) as u16;
    let mut out = b"\x93NUMPY\x01\x00".to_vec();
    out.extend_from_slice(&header_len.to_le_bytes());
    out.extend_from_slice(dict.as_bytes());
    out.resize(out.len() + pad, b' ');
    out.push(b'\n');
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn npy_header_is_aligned_and_well_formed() {
        let h = npy_header("<f4", &[3, 2]);
        assert_eq!(h.len() % 64, 0);
        assert_eq!(&h[..8], b"\x93NUMPY\x01\x00");
        assert_eq!(u16::from_le_bytes([h[8], h[9]]) as usize, h.len() - 10);
        let text = std::str::from_utf8(&h[10..]).unwrap();
        assert!(text.starts_with("{'descr': '<f4', 'fortran_order': False, 'shape': (3, 2), }"));
        assert!(text.ends_with('\n'));
        assert!(std::str::from_utf8(&npy_header("<i8", &[5])[10..]).unwrap().contains("'shape': (5,)"));
    }

    #[test]
    fn format_from_extension() {
        assert_eq!(OutputFormat::from_path(Path::new("a/b.safetensors")).unwrap(), OutputFormat::Safetensors);
        assert_eq!(OutputFormat::from_path(Path::new("b.NPY")).unwrap(), OutputFormat::Npy);
        let e = OutputFormat::from_path(Path::new("out.csv")).unwrap_err();
        assert!(matches!(e, Error::Invalid(_)) && e.to_string().contains("out.csv"));
    }

    #[test]
    fn sidecar_and_state_names() {
        let v = output_paths(Path::new("d/run.npy"), OutputFormat::Npy, true);
        let names: Vec<_> = v.iter().map(|p| p.to_string_lossy().into_owned()).collect();
        assert_eq!(names, ["d/run.npy", "d/run.modes.npy", "d/run.scene.npy", "d/run.meta.json"]);
        let p = Path::new("d/run.safetensors");
        assert_eq!(journal_path(p).unwrap(), Path::new("d/.run.safetensors.journal"));
        assert_eq!(resumable_partial_path(p).unwrap(), Path::new("d/.run.safetensors.partial"));
    }

    #[test]
    fn safetensors_metadata_strings() {
        let m = Metadata::from([
            ("model".to_string(), serde_json::json!("a.safetensors")),
            ("seed".to_string(), serde_json::json!(18446744073709551615u64)),
            ("request".to_string(), serde_json::json!({"steps": null, "shard": [1, 4]})),
        ]);
        let s = metadata_strings(&m);
        assert_eq!(s["model"], "a.safetensors");
        assert_eq!(s["seed"], "18446744073709551615");
        assert_eq!(s["request"], r#"{"shard":[1,4],"steps":null}"#);
    }
}
