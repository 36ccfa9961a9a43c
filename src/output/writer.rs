//! [`SampleWriter`]: the fixed layout of an output, its temporary files, the positioned writes of
//! each chunk, the journal of a resumable writer, and the final fsync and rename; `resume`
//! opens a resumable writer (and checks for a complete output).

mod resume;

use std::collections::BTreeMap;
use std::fs::File;
use std::io;
use std::os::unix::fs::FileExt;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use sha2::{Digest, Sha256};

use super::journal::{hex, Journal};
use super::{
    npy_header, output_paths, partial_path, safetensors_header, sidecar, sync_dir, Metadata, OutputFormat,
};
use crate::error::{Error, Result};

pub use self::resume::{run_of, Resumed};

/// One file of an output's fixed layout: its target name, length, and the header at offset 0.
struct Planned {
    target: PathBuf,
    len: u64,
    header: Vec<u8>,
}

/// Where an array's data starts: the part (file) and the byte offset in it.
#[derive(Clone, Copy)]
struct Region {
    part: usize,
    offset: u64,
}

/// The whole layout of an output of `n` rows of `d` values, fixed before anything is written.
struct FileLayout {
    planned: Vec<Planned>,
    samples: Region,
    modes: Region,
    scene: Region,
}

/// Refuse rows of no values, sizes that overflow, and a target that is a directory.
fn check_shape(path: &Path, format: OutputFormat, n: usize, d: usize, with_metadata: bool) -> Result<()> {
    if d == 0 {
        return Err(Error::invalid(format!("output {}: rows must have at least 1 value", path.display())));
    }
    if n.checked_mul(d).and_then(|nd| nd.checked_mul(4)).is_none() {
        return Err(Error::invalid(format!("output {}: {n} x {d} values overflow", path.display())));
    }
    let paths = output_paths(path, format, with_metadata);
    if let Some(dir) = paths.iter().find(|p| p.is_dir()) {
        return Err(Error::io(dir, io::Error::other("is a directory; the output cannot replace it")));
    }
    Ok(())
}

/// The layout; after [`check_shape`] (and the disk check, for a new output).
fn layout(path: &Path, format: OutputFormat, n: usize, d: usize, metadata: &Metadata) -> Result<FileLayout> {
    check_shape(path, format, n, d, !metadata.is_empty())?;
    if (n as u128) * (d as u128 * 4 + 16) > u64::MAX as u128 / 2 {
        return Err(Error::invalid(format!("output {}: {n} rows of {d} values overflow", path.display())));
    }
    let nd = n * d;
    let region = |part, offset| Region { part, offset };
    Ok(match format {
        OutputFormat::Safetensors => {
            let header = safetensors_header(n, d, metadata)?;
            let base = (8 + header.len()) as u64;
            let (n8, nd4) = (8 * n as u64, 4 * nd as u64);
            let mut head = (header.len() as u64).to_le_bytes().to_vec();
            head.extend_from_slice(&header);
            FileLayout {
                planned: vec![Planned { target: path.to_path_buf(), len: base + 2 * n8 + nd4, header: head }],
                modes: region(0, base),
                scene: region(0, base + n8),
                samples: region(0, base + 2 * n8),
            }
        }
        OutputFormat::Npy => {
            let files: [(PathBuf, &str, Vec<usize>, usize); 3] = [
                (path.to_path_buf(), "<f4", vec![n, d], 4 * nd),
                (sidecar(path, "modes.npy"), "<i8", vec![n], 8 * n),
                (sidecar(path, "scene.npy"), "<i8", vec![n], 8 * n),
            ];
            let mut planned = Vec::with_capacity(4);
            for (target, descr, shape, data_len) in files {
                let header = npy_header(descr, &shape);
                planned.push(Planned { target, len: (header.len() + data_len) as u64, header });
            }
            let starts: Vec<u64> = planned.iter().map(|p| p.header.len() as u64).collect();
            if !metadata.is_empty() {
                let json = serde_json::to_vec_pretty(metadata)
                    .map_err(|e| Error::invalid(format!("output metadata: {e}")))?;
                planned.push(Planned {
                    target: sidecar(path, "meta.json"),
                    len: json.len() as u64,
                    header: json,
                });
            }
            FileLayout {
                planned,
                samples: region(0, starts[0]),
                modes: region(1, starts[1]),
                scene: region(2, starts[2]),
            }
        }
    })
}

impl FileLayout {
    /// A digest of everything the layout fixes: sizes and every header byte (metadata included).
    fn identity(&self, n: usize, d: usize) -> String {
        let mut h = Sha256::new();
        h.update((n as u64).to_le_bytes());
        h.update((d as u64).to_le_bytes());
        for p in &self.planned {
            h.update(p.len.to_le_bytes());
            h.update((p.header.len() as u64).to_le_bytes());
            h.update(&p.header);
        }
        hex(&h.finalize())
    }
}

/// One file of an output being written: its temporary name, its target, and the open file.
struct Part {
    tmp: PathBuf,
    target: PathBuf,
    file: File,
    renamed: bool,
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
    /// The journal of a resumable writer.
    journal: Option<Journal>,
    /// A resumable writer's state is removed on drop (see [`SampleWriter::abandon`]).
    discard: bool,
    /// Time spent on resume bookkeeping: verifying, checksums, per-chunk fsyncs, journal lines.
    bookkeeping: Duration,
}

impl SampleWriter {
    /// Lay out the output at `path` for `n` rows of `d` values and write its header(s) under the
    /// temporary name(s) `.{name}.partial-{pid}`. `metadata` goes into the safetensors
    /// `__metadata__` (for npy, into the `{stem}.meta.json` sidecar when not empty). The
    /// temporary files are removed when the writer is dropped unfinished, or by a signal.
    pub fn create(
        path: impl AsRef<Path>,
        format: OutputFormat,
        n: usize,
        d: usize,
        metadata: Metadata,
    ) -> Result<Self> {
        let path = path.as_ref();
        check_shape(path, format, n, d, !metadata.is_empty())?;
        check_disk(path, n, d)?;
        let lay = layout(path, format, n, d, &metadata)?;
        let mut w = Self::empty(path, n, d, &lay, None);
        for p in &lay.planned {
            let tmp = partial_path(&p.target)?;
            crate::signals::track(&tmp);
            let file = match File::create(&tmp) {
                Ok(f) => f,
                Err(e) => {
                    crate::signals::forget(&tmp);
                    return Err(Error::io(&p.target, e));
                }
            };
            // Registered before anything else can fail, so Drop removes it.
            w.parts.push(Part { tmp, target: p.target.clone(), file, renamed: false });
            w.init_part(w.parts.len() - 1, p)?;
        }
        Ok(w)
    }

    fn empty(path: &Path, n: usize, d: usize, lay: &FileLayout, journal: Option<Journal>) -> Self {
        Self {
            path: path.to_path_buf(),
            n,
            d,
            parts: Vec::new(),
            samples: lay.samples,
            modes: lay.modes,
            scene: lay.scene,
            written: BTreeMap::new(),
            rows_written: 0,
            journal,
            discard: false,
            bookkeeping: Duration::ZERO,
        }
    }

    fn journal_mut(&mut self) -> &mut Journal {
        self.journal.as_mut().expect("a resumable writer has a journal")
    }

    /// Size part `i` to `p.len` and write its header.
    fn init_part(&mut self, i: usize, p: &Planned) -> Result<()> {
        self.parts[i].file.set_len(p.len).map_err(|e| Error::io(&p.target, e))?;
        self.write_at(i, &p.header, 0)
    }

    /// Rows in the output (N).
    pub fn rows(&self) -> usize {
        self.n
    }

    /// Values per row (D).
    pub fn dim(&self) -> usize {
        self.d
    }

    /// Rows written so far (with a resumed writer, the verified rows included).
    pub fn rows_written(&self) -> usize {
        self.rows_written
    }

    /// The files the finished output will consist of, the samples file first.
    pub fn paths(&self) -> Vec<PathBuf> {
        self.parts.iter().map(|p| p.target.clone()).collect()
    }

    /// The journal of a resumable writer.
    pub fn journal_path(&self) -> Option<&Path> {
        self.journal.as_ref().map(|j| j.path())
    }

    /// Seconds spent on resume bookkeeping so far: verifying an earlier run's chunks, the
    /// checksum and fsyncs of every chunk and its journal line (0 for a plain writer).
    pub fn bookkeeping_seconds(&self) -> f64 {
        self.bookkeeping.as_secs_f64()
    }

    /// Write rows `start_row .. start_row + modes.len()`: `samples` holds those rows `[rows, D]`,
    /// `modes` and `scene` one value per row. Chunks may come in any order; each row once. A
    /// resumable writer fsyncs the rows and then journals them before it returns.
    pub fn write_rows(
        &mut self,
        start_row: usize,
        samples: &[f32],
        modes: &[i64],
        scene: &[i64],
    ) -> Result<()> {
        let rows = modes.len();
        if scene.len() != rows || samples.len() != rows * self.d {
            return Err(Error::invalid(format!(
                "output {}: a chunk of {rows} modes needs {rows} scenes and {} sample values, got {} and {}",
                self.path.display(),
                rows * self.d,
                scene.len(),
                samples.len()
            )));
        }
        let sample_bytes: Vec<u8> = samples.iter().flat_map(|v| v.to_le_bytes()).collect();
        let mode_bytes: Vec<u8> = modes.iter().flat_map(|v| v.to_le_bytes()).collect();
        let scene_bytes: Vec<u8> = scene.iter().flat_map(|v| v.to_le_bytes()).collect();
        self.write_raw_rows(start_row, &sample_bytes, &mode_bytes, &scene_bytes)
    }

    /// [`SampleWriter::write_rows`] with the rows already as little-endian bytes: `samples`
    /// `rows * D * 4` bytes of f32, `modes` and `scene` `rows * 8` bytes of i64 each.
    pub fn write_raw_rows(
        &mut self,
        start_row: usize,
        samples: &[u8],
        modes: &[u8],
        scene: &[u8],
    ) -> Result<()> {
        let bad = |msg: String| Err(Error::invalid(format!("output {}: {msg}", self.path.display())));
        if modes.len() % 8 != 0 || scene.len() != modes.len() || samples.len() != modes.len() / 2 * self.d {
            return bad(format!(
                "a chunk of {} mode bytes needs as many scene bytes and {} sample bytes, got {} and {}",
                modes.len(),
                modes.len() / 2 * self.d,
                scene.len(),
                samples.len()
            ));
        }
        let rows = modes.len() / 8;
        let Some(end) = start_row.checked_add(rows).filter(|&e| e <= self.n) else {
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
        let (sr, mr, cr) = (self.samples, self.modes, self.scene);
        self.write_at(sr.part, samples, sr.offset + (start_row * self.d * 4) as u64)?;
        self.write_at(mr.part, modes, mr.offset + (start_row * 8) as u64)?;
        self.write_at(cr.part, scene, cr.offset + (start_row * 8) as u64)?;
        if self.journal.is_some() {
            let t0 = Instant::now();
            let digest: [u8; 32] =
                Sha256::new().chain_update(samples).chain_update(modes).chain_update(scene).finalize().into();
            for i in [sr.part, mr.part, cr.part].into_iter().collect::<std::collections::BTreeSet<_>>() {
                self.parts[i].file.sync_data().map_err(|e| Error::io(&self.parts[i].tmp, e))?;
            }
            self.journal_mut().append(start_row, end, &digest)?;
            self.bookkeeping += t0.elapsed();
        }
        self.mark_written(start_row, end);
        Ok(())
    }

    /// The sha256 of rows `start..end` as they are on disk (samples, modes, scene).
    fn digest_rows(&self, start: usize, end: usize) -> Result<[u8; 32]> {
        let mut h = Sha256::new();
        let d = self.d as u64;
        let (s, e) = (start as u64, end as u64);
        for (r, from, to) in
            [(self.samples, s * d * 4, e * d * 4), (self.modes, s * 8, e * 8), (self.scene, s * 8, e * 8)]
        {
            let p = &self.parts[r.part];
            let mut buf = vec![0u8; (to - from).min(1 << 22) as usize];
            let mut at = from;
            while at < to {
                let k = (to - at).min(buf.len() as u64) as usize;
                p.file.read_exact_at(&mut buf[..k], r.offset + at).map_err(|e| Error::io(&p.tmp, e))?;
                h.update(&buf[..k]);
                at += k as u64;
            }
        }
        Ok(h.finalize().into())
    }

    /// Check every row was written, fsync, and rename the temporary file(s) onto the target(s)
    /// (sidecars first, the samples file last), then drop a resumable writer's journal. On
    /// error nothing is left under the target name.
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
        if let Some(j) = self.journal.take() {
            crate::signals::forget_resumable(j.path());
            j.remove();
        }
        drop(held);
        sync_dir(&self.path);
        Ok(())
    }

    /// Give up a resumable writer's output (a failure a rerun would repeat): its temporary
    /// files and journal are removed. A plain writer does this whenever it is dropped.
    pub fn abandon(mut self) {
        self.discard = true;
    }

    fn write_at(&self, part: usize, bytes: &[u8], offset: u64) -> Result<()> {
        let p = &self.parts[part];
        p.file.write_all_at(bytes, offset).map_err(|e| Error::io(&p.tmp, e))
    }

    /// Record rows `start..end` (known not to overlap), merging with touching neighbours.
    fn mark_written(&mut self, start: usize, end: usize) {
        if start == end {
            return;
        }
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

/// The arrays' bytes must fit the file system (headers and metadata add at most a few MB).
fn check_disk(path: &Path, n: usize, d: usize) -> Result<()> {
    let data_bytes = (n as u128) * (d as u128) * 4 + (n as u128) * 16;
    crate::limits::check_disk(path, data_bytes.checked_add(1 << 20))
}

impl Drop for SampleWriter {
    /// An unfinished plain writer removes its temporary files; a resumable one keeps them and
    /// its journal for the next run, unless abandoned.
    fn drop(&mut self) {
        let Some(journal) = self.journal.take() else {
            for p in self.parts.iter().filter(|p| !p.renamed) {
                let _ = std::fs::remove_file(&p.tmp);
                crate::signals::forget(&p.tmp);
            }
            return;
        };
        crate::signals::forget_resumable(journal.path());
        if self.discard {
            for p in self.parts.iter().filter(|p| !p.renamed) {
                let _ = std::fs::remove_file(&p.tmp);
            }
            journal.remove();
        }
    }
}
