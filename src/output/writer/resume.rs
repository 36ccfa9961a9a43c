//! The resumable side of [`SampleWriter`] (module docs of [`crate::output`]): opening an output
//! under its fixed temporary names with its journal, keeping the chunks of an earlier run whose
//! checksums verify, starting the state over when it cannot be used, and the check that a
//! complete output is already there.

use std::fs::{File, OpenOptions};
use std::io;
use std::os::unix::fs::FileExt;
use std::path::Path;
use std::time::Instant;

use sha2::{Digest, Sha256};

use super::super::journal::{hex, Header, Journal};
use super::super::{journal_path, resumable_partial_path, sync_dir, Metadata, OutputFormat};
use super::{check_disk, check_shape, layout, FileLayout, Part, SampleWriter};
use crate::error::{Error, Result};

/// The request an output's `metadata` describes, whatever its shard, and the shard: a sha256 of
/// its [`crate::output::request_identity`], and `request.shard` as `[I, N]` (0/1 when absent). A
/// resumable writer records both in its journal, so that another shard's run of the same
/// request can recognise the state.
pub fn run_of(metadata: &Metadata) -> (String, (usize, usize)) {
    let shard = metadata
        .get("request")
        .and_then(|r| r.get("shard"))
        .and_then(|s| serde_json::from_value::<(usize, usize)>(s.clone()).ok())
        .unwrap_or((0, 1));
    let bytes = serde_json::to_vec(&super::super::request_identity(metadata)).unwrap_or_default();
    (hex(&Sha256::digest(&bytes)), shard)
}

/// What [`SampleWriter::resume_or_create`] found: the rows it kept, and why it started over.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Resumed {
    /// Rows `0..rows` are already written and verified.
    pub rows: usize,
    /// Journal chunks that verified.
    pub chunks: usize,
    /// Resumable state was found but not usable (another request, a missing file): why.
    pub discarded: Option<String>,
}

impl SampleWriter {
    /// A resumable writer: like [`SampleWriter::create`], but under the fixed names
    /// `.{name}.partial` with the journal `.{name}.journal` (module docs). When that state is
    /// there from an earlier run of the same output (same layout, metadata and headers), the
    /// chunks whose checksums verify are kept and [`Resumed::rows`] says where to continue; an
    /// unusable state is replaced. The state stays on disk when the writer is dropped
    /// unfinished (or the process is killed), unless [`SampleWriter::abandon`] is called. A
    /// second process opening the same output while the first writes it gets an error.
    pub fn resume_or_create(
        path: impl AsRef<Path>,
        format: OutputFormat,
        n: usize,
        d: usize,
        metadata: Metadata,
    ) -> Result<(Self, Resumed)> {
        let t0 = Instant::now();
        let path = path.as_ref();
        check_shape(path, format, n, d, !metadata.is_empty())?;
        check_disk(path, n, d)?;
        let lay = layout(path, format, n, d, &metadata)?;
        // a missing directory is the output's problem, not the journal's: name the output
        let jpath = journal_path(path)?;
        let (journal, content) = Journal::open(&jpath).map_err(|e| match e {
            Error::Io { source, .. } if source.kind() == io::ErrorKind::NotFound => Error::io(path, source),
            e => e,
        })?;
        let (request, shard) = run_of(&metadata);
        let header = Header::new(&lay.identity(n, d), &request, shard);
        // another shard's state of the same request is never discarded: that run is not this one
        if let Some(found) = Header::read(&content).filter(|h| h.request == request && h.shard != shard) {
            let (i, k) = found.shard;
            return Err(Error::invalid(format!(
                "{}: the resumable state beside it ({}) is shard {i}/{k} of this request, but this run is \
                 shard {}/{}: run shard {i}/{k} to resume it (--shard {i}/{k}, or --shard auto with \
                 --shard-count {k}), or remove {} and the .partial files beside it to start over",
                path.display(),
                jpath.display(),
                shard.0,
                shard.1,
                jpath.display()
            )));
        }
        let identity = header.line;
        let mut w = Self::empty(path, n, d, &lay, Some(journal));
        let mut resumed = Resumed::default();
        match Journal::entries(&content, &identity) {
            Some(entries) => match w.reopen(&lay) {
                Ok(()) => {
                    let mut kept = Journal::header_len(&identity);
                    for e in entries {
                        if e.start != resumed.rows
                            || e.end > n
                            || w.digest_rows(e.start, e.end).ok() != Some(e.digest)
                        {
                            break;
                        }
                        (resumed.rows, kept) = (e.end, e.end_offset);
                        resumed.chunks += 1;
                    }
                    w.journal_mut().truncate(kept)?;
                    w.mark_written(0, resumed.rows);
                }
                Err(why) => resumed.discarded = Some(why),
            },
            None if !content.is_empty() => {
                resumed.discarded = Some("its journal is of another request or layout".into())
            }
            None => {}
        }
        if w.parts.is_empty() {
            // half-made new state is removed if this fails
            w.discard = true;
            w.fresh(&lay, &identity)?;
            w.discard = false;
        }
        crate::signals::note_resumable(w.journal_mut().path());
        w.bookkeeping = t0.elapsed();
        Ok((w, resumed))
    }

    /// The shard whose resumable state lies beside `path` when it is of the same request as
    /// `metadata` (any shard; see [`run_of`]), else `None`. Reads the journal without taking it.
    pub fn resumable_shard(path: impl AsRef<Path>, metadata: &Metadata) -> Option<(usize, usize)> {
        let content = std::fs::read(journal_path(path.as_ref()).ok()?).ok()?;
        let found = Header::read(&content)?;
        (found.request == run_of(metadata).0).then_some(found.shard)
    }

    /// True when the complete output at `path` is already there with exactly this layout and
    /// metadata (every file present, at its full length, its header byte for byte). Stale
    /// resumable state beside it (a run killed after its final rename) is removed.
    pub fn complete(
        path: impl AsRef<Path>,
        format: OutputFormat,
        n: usize,
        d: usize,
        metadata: &Metadata,
    ) -> Result<bool> {
        let path = path.as_ref();
        // no output, or one that cannot be this one's (a size that overflows): not complete
        let lay = match path.is_file().then(|| layout(path, format, n, d, metadata)) {
            Some(Ok(lay)) => lay,
            _ => return Ok(false),
        };
        for p in &lay.planned {
            let Ok(f) = File::open(&p.target) else { return Ok(false) };
            let mut head = vec![0u8; p.header.len()];
            let same_len = f.metadata().map(|m| m.is_file() && m.len() == p.len).unwrap_or(false);
            if !same_len || f.read_exact_at(&mut head, 0).is_err() || head != p.header {
                return Ok(false);
            }
        }
        let jpath = journal_path(path)?;
        if jpath.exists() {
            if let Ok((journal, _)) = Journal::open(&jpath) {
                for p in &lay.planned {
                    let _ = std::fs::remove_file(resumable_partial_path(&p.target)?);
                }
                journal.remove();
            }
        }
        Ok(true)
    }

    /// Open the fixed temporary files of an earlier run; `Err` says why they cannot be used.
    fn reopen(&mut self, lay: &FileLayout) -> std::result::Result<(), String> {
        for p in &lay.planned {
            let tmp = resumable_partial_path(&p.target).map_err(|e| e.to_string())?;
            let name = tmp.display();
            let file = OpenOptions::new()
                .read(true)
                .write(true)
                .open(&tmp)
                .map_err(|e| format!("its partial file {name} cannot be opened ({e})"))?;
            let len = file.metadata().map(|m| m.len()).unwrap_or(0);
            let mut head = vec![0u8; p.header.len()];
            if len != p.len || file.read_exact_at(&mut head, 0).is_err() || head != p.header {
                self.parts.clear();
                return Err(format!("its partial file {name} does not have this request's layout"));
            }
            self.parts.push(Part { tmp, target: p.target.clone(), file, renamed: false });
        }
        Ok(())
    }

    /// Start the resumable state over: new temporary files with their headers, fsynced, then a
    /// journal with only its identity line.
    fn fresh(&mut self, lay: &FileLayout, identity: &str) -> Result<()> {
        for p in &lay.planned {
            let tmp = resumable_partial_path(&p.target)?;
            let file = OpenOptions::new()
                .read(true)
                .write(true)
                .create(true)
                .truncate(true)
                .open(&tmp)
                .map_err(|e| Error::io(&tmp, e))?;
            self.parts.push(Part { tmp, target: p.target.clone(), file, renamed: false });
            self.init_part(self.parts.len() - 1, p)?;
        }
        for p in &self.parts {
            p.file.sync_all().map_err(|e| Error::io(&p.tmp, e))?;
        }
        self.journal_mut().reset(identity)?;
        sync_dir(&self.path);
        Ok(())
    }
}
