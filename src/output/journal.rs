//! The journal of a resumable output: `.{name}.journal` beside it, a text file of
//!
//! ```text
//! dmc-journal 2 IDENTITY REQUEST I/N
//! START END SHA256
//! ...
//! ```
//!
//! IDENTITY is a sha256 over the output's layout and every header byte (so metadata, request,
//! seed and sizes); REQUEST is a sha256 of the same request whatever its shard, and I/N the shard
//! the rows belong to, so a run of another shard of the same request can tell that this state is
//! not its own (and refuse rather than discard it). Each further line says that rows `START..END` were written with those
//! bytes' sha256 (samples, then modes, then scene). A line is appended only after its rows are
//! fsynced, and the journal is fsynced after it, so a line that survives a crash describes data
//! that did too; a torn last line, or one whose checksum does not match the data, ends what a
//! rerun trusts. The open journal holds an exclusive `flock`, so two processes never write the
//! same output.

use std::fs::{File, OpenOptions};
use std::io::{self, Read};
use std::os::unix::fs::FileExt;
use std::path::{Path, PathBuf};

use crate::error::{Error, Result};

const MAGIC: &str = "dmc-journal 2";

/// What a journal's first line says: the output it belongs to, its request and its shard.
#[derive(Clone, Debug, PartialEq, Eq)]
pub(super) struct Header {
    /// The layout's digest, the request's digest and the shard, `"IDENTITY REQUEST I/N"`.
    pub line: String,
    /// The request's digest, the same for every shard.
    pub request: String,
    /// The shard `(I, N)` the state belongs to.
    pub shard: (usize, usize),
}

impl Header {
    pub fn new(identity: &str, request: &str, shard: (usize, usize)) -> Self {
        Self { line: format!("{identity} {request} {}/{}", shard.0, shard.1), request: request.into(), shard }
    }

    /// The header of a journal's `content`, if its first line is one.
    pub fn read(content: &[u8]) -> Option<Self> {
        let first = content.split_inclusive(|&b| b == b'\n').next()?.strip_suffix(b"\n")?;
        let text = std::str::from_utf8(first).ok()?.strip_prefix(MAGIC)?.strip_prefix(' ')?;
        let mut f = text.split(' ');
        let (identity, request, shard) = (f.next()?, f.next()?, f.next()?);
        let shard = crate::shard::parse("journal", shard).ok()?;
        (f.next().is_none() && !identity.is_empty()).then(|| Self::new(identity, request, shard))
    }
}

/// The open, locked journal and the length of the content it vouches for.
pub(super) struct Journal {
    path: PathBuf,
    file: File,
    len: u64,
}

/// One chunk line: rows `start..end`, their digest, and where the line ends in the file.
pub(super) struct Entry {
    pub start: usize,
    pub end: usize,
    pub digest: [u8; 32],
    pub end_offset: u64,
}

/// Lowercase hex of `bytes`.
pub(super) fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

fn unhex(s: &str) -> Option<[u8; 32]> {
    if s.len() != 64 || !s.is_ascii() {
        return None;
    }
    let mut out = [0u8; 32];
    for (i, o) in out.iter_mut().enumerate() {
        *o = u8::from_str_radix(&s[2 * i..2 * i + 2], 16).ok()?;
    }
    Some(out)
}

impl Journal {
    /// Open (or create) the journal at `path` and lock it; returns it with its content.
    pub fn open(path: &Path) -> Result<(Self, Vec<u8>)> {
        let io_err = |e| Error::io(path, e);
        let mut file = OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(false)
            .open(path)
            .map_err(io_err)?;
        match rustix::fs::flock(&file, rustix::fs::FlockOperation::NonBlockingLockExclusive) {
            Ok(()) => {}
            Err(rustix::io::Errno::WOULDBLOCK) => {
                return Err(Error::io(
                    path,
                    io::Error::other("locked: another dmc process is writing this output right now"),
                ))
            }
            // file systems without flock (some cluster mounts): go on unlocked
            Err(_) => {}
        }
        let mut content = Vec::new();
        file.read_to_end(&mut content).map_err(io_err)?;
        Ok((Self { path: path.to_path_buf(), file, len: 0 }, content))
    }

    /// The chunk lines of `content` if its first line names `identity` (else `None`), up to
    /// the first line that is torn or does not parse.
    pub fn entries(content: &[u8], identity: &str) -> Option<Vec<Entry>> {
        let mut lines = content.split_inclusive(|&b| b == b'\n');
        let first = lines.next()?;
        if first != format!("{MAGIC} {identity}\n").as_bytes() {
            return None;
        }
        let mut offset = first.len() as u64;
        let mut out = Vec::new();
        for line in lines {
            let Some(entry) = parse_line(line, offset + line.len() as u64) else { break };
            offset = entry.end_offset;
            out.push(entry);
        }
        Some(out)
    }

    /// The length of the first line for `identity`: what a journal without chunks holds.
    pub fn header_len(identity: &str) -> u64 {
        (MAGIC.len() + 1 + identity.len() + 1) as u64
    }

    /// Start over for `identity`: the journal holds its first line only, fsynced.
    pub fn reset(&mut self, identity: &str) -> Result<()> {
        self.truncate(0)?;
        self.write(format!("{MAGIC} {identity}\n").as_bytes())
    }

    /// Keep the first `len` bytes (the lines that verified) and append after them.
    pub fn truncate(&mut self, len: u64) -> Result<()> {
        self.file.set_len(len).map_err(|e| Error::io(&self.path, e))?;
        self.len = len;
        Ok(())
    }

    /// Record rows `start..end` with `digest`; fsynced before it returns.
    pub fn append(&mut self, start: usize, end: usize, digest: &[u8; 32]) -> Result<()> {
        self.write(format!("{start} {end} {}\n", hex(digest)).as_bytes())
    }

    fn write(&mut self, bytes: &[u8]) -> Result<()> {
        let io_err = |e| Error::io(&self.path, e);
        self.file.write_all_at(bytes, self.len).map_err(io_err)?;
        self.file.sync_data().map_err(io_err)?;
        self.len += bytes.len() as u64;
        Ok(())
    }

    /// The journal's path.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Delete the journal (its output is complete or abandoned); the lock goes with the file.
    pub fn remove(self) {
        let _ = std::fs::remove_file(&self.path);
    }
}

fn parse_line(line: &[u8], end_offset: u64) -> Option<Entry> {
    let text = std::str::from_utf8(line.strip_suffix(b"\n")?).ok()?;
    let mut f = text.split(' ');
    let (start, end, digest) = (f.next()?.parse().ok()?, f.next()?.parse().ok()?, unhex(f.next()?)?);
    if f.next().is_some() || end <= start {
        return None;
    }
    Some(Entry { start, end, digest, end_offset })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lines_parse_up_to_the_first_torn_or_bad_one() {
        let d = hex(&[0xab; 32]);
        let good = format!("{MAGIC} id1\n0 8 {d}\n8 16 {d}\n");
        let e = Journal::entries(good.as_bytes(), "id1").unwrap();
        assert_eq!(e.iter().map(|e| (e.start, e.end)).collect::<Vec<_>>(), [(0, 8), (8, 16)]);
        assert_eq!(e[1].end_offset, good.len() as u64);
        assert_eq!(e[0].digest, [0xab; 32]);
        assert!(Journal::entries(good.as_bytes(), "id2").is_none(), "another identity");
        assert!(Journal::entries(b"", "id1").is_none());
        for tail in [format!("16 24 {}", &d[..10]), format!("16 24 {d}"), "16 x\n".into(), "9 9 \n".into()] {
            let torn = format!("{good}{tail}");
            assert_eq!(Journal::entries(torn.as_bytes(), "id1").unwrap().len(), 2, "{tail:?}");
        }
        let after_bad = format!("{MAGIC} id1\n0 8 zz\n8 16 {d}\n");
        assert!(Journal::entries(after_bad.as_bytes(), "id1").unwrap().is_empty());
    }

    #[test]
    fn the_header_names_the_request_and_the_shard() {
        let h = Header::new("abc", "def", (1, 4));
        let content = format!("{MAGIC} {}\n0 5 {}\n", h.line, hex(&[1; 32]));
        assert_eq!(Header::read(content.as_bytes()), Some(h.clone()));
        assert_eq!(Journal::entries(content.as_bytes(), &h.line).map(|e| e.len()), Some(1));
        // a torn first line, an older journal, a bad shard: no header
        let torn = format!("{MAGIC} {}", h.line);
        for bad in [&torn[..torn.len() - 1], "dmc-journal 1 abc\n", &format!("{MAGIC} abc def 4/4\n")] {
            assert_eq!(Header::read(bad.as_bytes()), None, "{bad:?}");
        }
    }

    #[test]
    fn a_second_open_is_refused_while_the_first_holds_the_lock() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join(".x.journal");
        let (mut j, content) = Journal::open(&p).unwrap();
        assert!(content.is_empty());
        j.reset("id").unwrap();
        j.append(0, 4, &[1; 32]).unwrap();
        let e = Journal::open(&p).err().unwrap().to_string();
        assert!(e.contains(".x.journal") && e.contains("another dmc process"), "{e}");
        j.remove();
        assert!(!p.exists());
        let (_, content) = Journal::open(&p).unwrap();
        assert!(content.is_empty());
    }
}
