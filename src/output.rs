//! Streaming sample output (SPEC §5): safetensors or npy, written to a temporary name and renamed.
//!
//! N and D are known up front, so the file layout is fixed when the writer is created: the
//! header is written first and every chunk of rows goes straight to its offset with positioned
//! writes. Memory stays flat in N; only the set of written row ranges is kept. Nothing appears
//! under the target name until [`SampleWriter::finish`] has checked, fsynced and renamed it.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::{self, Write};
use std::os::unix::fs::FileExt;
use std::path::{Path, PathBuf};

use crate::error::{Error, Result};

/// Largest safetensors header we write (the format's own limit).
const MAX_HEADER_BYTES: usize = 100_000_000;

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
fn sidecar(path: &Path, suffix: &str) -> PathBuf {
    let stem = path.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
    path.with_file_name(format!("{stem}.{suffix}"))
}

/// The temporary name `.{name}.partial-{pid}` beside `path`.
pub fn partial_path(path: &Path) -> Result<PathBuf> {
    let name = path
        .file_name()
        .ok_or_else(|| Error::invalid(format!("output {}: not a file name", path.display())))?;
    Ok(path.with_file_name(format!(".{}.partial-{}", name.to_string_lossy(), std::process::id())))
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

/// One file of an output being written: its temporary name, its target, and the open file.
struct Part {
    tmp: PathBuf,
    target: PathBuf,
    file: File,
    renamed: bool,
}

/// Where an array's data starts: the part (file) and the byte offset in it.
#[derive(Clone, Copy)]
struct Region {
    part: usize,
    offset: u64,
}

/// Streams `samples [N,D]`, `modes [N]` and `scene [N]` to disk in chunks of rows, in any order.
pub struct SampleWriter {
    path: PathBuf,
    n: usize,
    d: usize,
    parts: Vec<Part>,
    samples: Region,
    modes: Region,
    scene: Region,
    /// Written row ranges, disjoint and merged: start -> end.
    written: BTreeMap<usize, usize>,
    rows_written: usize,
}

impl SampleWriter {
    /// Lay out the output at `path` for `n` rows of `d` values and write its header(s) under the
    /// temporary name(s). `metadata` goes into the safetensors `__metadata__` (for npy, into the
    /// `{stem}.meta.json` sidecar when not empty).
    pub fn create(
        path: impl AsRef<Path>,
        format: OutputFormat,
        n: usize,
        d: usize,
        metadata: BTreeMap<String, String>,
    ) -> Result<Self> {
        let path = path.as_ref().to_path_buf();
        if d == 0 {
            return Err(Error::invalid(format!(
                "output {}: rows must have at least 1 value",
                path.display()
            )));
        }
        let nd = n.checked_mul(d).filter(|nd| nd.checked_mul(4).is_some());
        let Some(nd) = nd else {
            return Err(Error::invalid(format!("output {}: {n} x {d} values overflow", path.display())));
        };
        let paths = output_paths(&path, format, !metadata.is_empty());
        if let Some(dir) = paths.iter().find(|p| p.is_dir()) {
            return Err(Error::io(dir, io::Error::other("is a directory; the output cannot replace it")));
        }
        // headers and metadata add at most a few MB beyond the arrays
        let data_bytes = (nd as u128) * 4 + (n as u128) * 16;
        crate::limits::check_disk(&path, data_bytes.checked_add(1 << 20))?;
        let mut w = Self {
            path: path.clone(),
            n,
            d,
            parts: Vec::new(),
            samples: Region { part: 0, offset: 0 },
            modes: Region { part: 0, offset: 0 },
            scene: Region { part: 0, offset: 0 },
            written: BTreeMap::new(),
            rows_written: 0,
        };
        match format {
            OutputFormat::Safetensors => {
                let header = safetensors_header(n, d, &metadata)?;
                let base = (8 + header.len()) as u64;
                let (n8, nd4) = (8 * n as u64, 4 * nd as u64);
                let p = w.open_part(&path, base + 2 * n8 + nd4)?;
                w.modes = Region { part: p, offset: base };
                w.scene = Region { part: p, offset: base + n8 };
                w.samples = Region { part: p, offset: base + 2 * n8 };
                let mut head = (header.len() as u64).to_le_bytes().to_vec();
                head.extend_from_slice(&header);
                w.write_at(p, &head, 0)?;
            }
            OutputFormat::Npy => {
                let files: [(PathBuf, &str, Vec<usize>, usize); 3] = [
                    (path.clone(), "<f4", vec![n, d], 4 * nd),
                    (sidecar(&path, "modes.npy"), "<i8", vec![n], 8 * n),
                    (sidecar(&path, "scene.npy"), "<i8", vec![n], 8 * n),
                ];
                let mut regions = Vec::with_capacity(3);
                for (target, descr, shape, data_len) in files {
                    let header = npy_header(descr, &shape);
                    let p = w.open_part(&target, (header.len() + data_len) as u64)?;
                    w.write_at(p, &header, 0)?;
                    regions.push(Region { part: p, offset: header.len() as u64 });
                }
                (w.samples, w.modes, w.scene) = (regions[0], regions[1], regions[2]);
                if !metadata.is_empty() {
                    let json = serde_json::to_vec_pretty(&metadata)
                        .map_err(|e| Error::invalid(format!("output metadata: {e}")))?;
                    let p = w.open_part(&sidecar(&path, "meta.json"), json.len() as u64)?;
                    w.write_at(p, &json, 0)?;
                }
            }
        }
        Ok(w)
    }

    /// Rows in the output (N).
    pub fn rows(&self) -> usize {
        self.n
    }

    /// Values per row (D).
    pub fn dim(&self) -> usize {
        self.d
    }

    /// Rows written so far.
    pub fn rows_written(&self) -> usize {
        self.rows_written
    }

    /// The files the finished output will consist of, the samples file first.
    pub fn paths(&self) -> Vec<PathBuf> {
        self.parts.iter().map(|p| p.target.clone()).collect()
    }

    /// Write rows `start_row .. start_row + modes.len()`: `samples` holds those rows `[rows, D]`,
    /// `modes` and `scene` one value per row. Chunks may come in any order; each row once.
    pub fn write_rows(
        &mut self,
        start_row: usize,
        samples: &[f32],
        modes: &[i64],
        scene: &[i64],
    ) -> Result<()> {
        let rows = modes.len();
        let end = start_row.checked_add(rows).filter(|&e| e <= self.n);
        let bad = |msg: String| Err(Error::invalid(format!("output {}: {msg}", self.path.display())));
        if scene.len() != rows || samples.len() != rows * self.d {
            return bad(format!(
                "a chunk of {rows} modes needs {rows} scenes and {} sample values, got {} and {}",
                rows * self.d,
                scene.len(),
                samples.len()
            ));
        }
        let Some(end) = end else {
            return bad(format!(
                "rows {start_row}..{} are past the {} rows of the output",
                start_row + rows,
                self.n
            ));
        };
        if rows == 0 {
            return Ok(());
        }
        if let Some((&s, &e)) = self.written.range(..end).next_back() {
            if e > start_row {
                return bad(format!("rows {start_row}..{end} overlap rows {s}..{e} already written"));
            }
        }
        let sample_bytes: Vec<u8> = samples.iter().flat_map(|v| v.to_le_bytes()).collect();
        let mode_bytes: Vec<u8> = modes.iter().flat_map(|v| v.to_le_bytes()).collect();
        let scene_bytes: Vec<u8> = scene.iter().flat_map(|v| v.to_le_bytes()).collect();
        let (sr, mr, cr) = (self.samples, self.modes, self.scene);
        self.write_at(sr.part, &sample_bytes, sr.offset + (start_row * self.d * 4) as u64)?;
        self.write_at(mr.part, &mode_bytes, mr.offset + (start_row * 8) as u64)?;
        self.write_at(cr.part, &scene_bytes, cr.offset + (start_row * 8) as u64)?;
        self.mark_written(start_row, end);
        Ok(())
    }

    /// Check every row was written, fsync, and rename the temporary file(s) onto the target(s)
    /// (sidecars first, the samples file last). On error nothing is left under the target name.
    pub fn finish(mut self) -> Result<()> {
        if self.rows_written != self.n {
            let first_missing = match self.written.first_key_value() {
                Some((&0, &e)) => e,
                _ => 0,
            };
            let msg = format!(
                "incomplete output: {} of {} rows written (row {first_missing} missing)",
                self.rows_written, self.n
            );
            return Err(Error::io(&self.path, io::Error::other(msg)));
        }
        for p in &self.parts {
            p.file.sync_all().map_err(|e| Error::io(&p.tmp, e))?;
        }
        // A target that became a directory since `create` would fail its rename half-way.
        if let Some(p) = self.parts.iter().find(|p| p.target.is_dir()) {
            let e = io::Error::other("is a directory; the output cannot replace it");
            return Err(Error::io(&p.target, e));
        }
        let mut held = crate::signals::hold();
        for i in (1..self.parts.len()).chain([0]) {
            let p = &mut self.parts[i];
            if let Err(e) = std::fs::rename(&p.tmp, &p.target) {
                // Take back the sidecars already in place: no output is ever half there.
                for q in self.parts.iter().filter(|q| q.renamed) {
                    let _ = std::fs::remove_file(&q.target);
                }
                return Err(Error::io(&self.parts[i].target, e));
            }
            p.renamed = true;
            held.remove(&p.tmp);
        }
        drop(held);
        sync_dir(&self.path);
        Ok(())
    }

    /// Create the temporary file for `target`, sized to `len` bytes; returns its part index.
    fn open_part(&mut self, target: &Path, len: u64) -> Result<usize> {
        let tmp = partial_path(target)?;
        crate::signals::track(&tmp);
        let file = match File::create(&tmp) {
            Ok(f) => f,
            Err(e) => {
                crate::signals::forget(&tmp);
                return Err(Error::io(target, e));
            }
        };
        // Registered before anything else can fail, so Drop removes it.
        self.parts.push(Part { tmp, target: target.to_path_buf(), file, renamed: false });
        let p = self.parts.len() - 1;
        self.parts[p].file.set_len(len).map_err(|e| Error::io(target, e))?;
        Ok(p)
    }

    fn write_at(&self, part: usize, bytes: &[u8], offset: u64) -> Result<()> {
        let p = &self.parts[part];
        p.file.write_all_at(bytes, offset).map_err(|e| Error::io(&p.tmp, e))
    }

    /// Record rows `start..end` (known not to overlap), merging with touching neighbours.
    fn mark_written(&mut self, start: usize, end: usize) {
        self.rows_written += end - start;
        let (mut start, mut end) = (start, end);
        if let Some((&s, &e)) = self.written.range(..start).next_back() {
            if e == start {
                self.written.remove(&s);
                start = s;
            }
        }
        if let Some(e) = self.written.remove(&end) {
            end = e;
        }
        self.written.insert(start, end);
    }
}

impl Drop for SampleWriter {
    /// An unfinished writer removes its temporary files.
    fn drop(&mut self) {
        for p in self.parts.iter().filter(|p| !p.renamed) {
            let _ = std::fs::remove_file(&p.tmp);
            crate::signals::forget(&p.tmp);
        }
    }
}

/// The safetensors header JSON, padded with spaces to a multiple of 8 bytes. Data layout:
/// `modes`, `scene` (8-byte aligned), then `samples`.
fn safetensors_header(n: usize, d: usize, metadata: &BTreeMap<String, String>) -> Result<Vec<u8>> {
    let (n8, nd4) = (8 * n, 4 * n * d);
    let mut header = serde_json::Map::new();
    if !metadata.is_empty() {
        header.insert("__metadata__".into(), serde_json::json!(metadata));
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
    fn sidecar_names() {
        let v = output_paths(Path::new("d/run.npy"), OutputFormat::Npy, true);
        let names: Vec<_> = v.iter().map(|p| p.to_string_lossy().into_owned()).collect();
        assert_eq!(names, ["d/run.npy", "d/run.modes.npy", "d/run.scene.npy", "d/run.meta.json"]);
    }
}
