//! Finished sample outputs read back: their metadata, their place in the global index space,
//! and their rows by positioned reads (memory stays flat in N), for `dmc merge`.

use std::fs::File;
use std::io;
use std::os::unix::fs::FileExt;
use std::path::{Path, PathBuf};

use super::{sidecar, Metadata, OutputFormat, JSON_KEYS, MAX_HEADER_BYTES};
use crate::data::npy::{self, NpyDtype};
use crate::error::{Error, Result};

/// The slice of the global index space an output holds (`index` in its metadata):
/// trajectories `start..end` of `total`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct IndexRange {
    /// First global index held.
    pub start: u64,
    /// One past the last global index held.
    pub end: u64,
    /// Size of the whole index space.
    pub total: u64,
}

/// A finished output opened for reading.
pub struct OutputFile {
    /// The output's name (its samples file).
    pub path: PathBuf,
    /// safetensors or npy.
    pub format: OutputFormat,
    /// Rows N.
    pub rows: usize,
    /// Values per row D.
    pub dim: usize,
    /// The metadata, with the [`JSON_KEYS`] of a safetensors file decoded from their strings.
    pub metadata: Metadata,
    files: Vec<(PathBuf, File)>,
    /// (file, byte offset) of samples, modes and scene.
    regions: [(usize, u64); 3],
}

impl OutputFile {
    /// Open the output at `path` (`.safetensors`, or `.npy` with its sidecars) and check its
    /// layout: `samples [N,D]` f32, `modes [N]` and `scene [N]` i64, every file at its length.
    pub fn open(path: &Path) -> Result<Self> {
        match OutputFormat::from_path(path)? {
            OutputFormat::Safetensors => open_safetensors(path),
            OutputFormat::Npy => open_npy(path),
        }
    }

    /// The `index` range of the metadata; an error when there is none.
    pub fn index(&self) -> Result<IndexRange> {
        let bad = || {
            Error::data(format!(
                "{}: no index range in its metadata (`index`: start, end, total); it was not written by \
                 this version of dmc sample",
                self.path.display()
            ))
        };
        let v = self.metadata.get("index").ok_or_else(bad)?;
        let get = |k: &str| v.get(k).and_then(|x| x.as_u64()).ok_or_else(bad);
        let r = IndexRange { start: get("start")?, end: get("end")?, total: get("total")? };
        if r.start > r.end || r.end > r.total || r.end - r.start != self.rows as u64 {
            return Err(Error::data(format!(
                "{}: its index range {}..{} of {} does not match its {} rows",
                self.path.display(),
                r.start,
                r.end,
                r.total,
                self.rows
            )));
        }
        Ok(r)
    }

    /// Read rows `start..start + rows` as little-endian bytes into the three buffers.
    pub fn read_rows(
        &self,
        start: usize,
        rows: usize,
        samples: &mut Vec<u8>,
        modes: &mut Vec<u8>,
        scene: &mut Vec<u8>,
    ) -> Result<()> {
        let d = self.dim as u64;
        let (s, n) = (start as u64, rows as u64);
        let spans = [(s * d * 4, n * d * 4), (s * 8, n * 8), (s * 8, n * 8)];
        for ((buf, (file, offset)), (from, len)) in
            [samples, modes, scene].into_iter().zip(self.regions).zip(spans)
        {
            buf.resize(len as usize, 0);
            let (name, f) = &self.files[file];
            f.read_exact_at(buf, offset + from).map_err(|e| Error::io(name, e))?;
        }
        Ok(())
    }
}

fn open_file(path: &Path) -> Result<(File, u64)> {
    let f = File::open(path).map_err(|e| Error::io(path, e))?;
    let len = f.metadata().map_err(|e| Error::io(path, e))?.len();
    Ok((f, len))
}

fn read_at(f: &File, path: &Path, len: usize, offset: u64) -> Result<Vec<u8>> {
    let mut buf = vec![0u8; len];
    f.read_exact_at(&mut buf, offset).map_err(|e| match e.kind() {
        io::ErrorKind::UnexpectedEof => Error::data(format!("{}: truncated", path.display())),
        _ => Error::io(path, e),
    })?;
    Ok(buf)
}

fn open_safetensors(path: &Path) -> Result<OutputFile> {
    let bad = |m: String| Error::data(format!("{}: {m}", path.display()));
    let (f, file_len) = open_file(path)?;
    let n_bytes = read_at(&f, path, 8, 0)?;
    let hlen = u64::from_le_bytes(n_bytes.try_into().unwrap());
    if hlen > MAX_HEADER_BYTES as u64 || 8 + hlen > file_len {
        return Err(bad(format!("header length {hlen} does not fit the file of {file_len} bytes")));
    }
    let header: serde_json::Map<String, serde_json::Value> =
        serde_json::from_slice(&read_at(&f, path, hlen as usize, 8)?)
            .map_err(|e| bad(format!("header is not a JSON object ({e})")))?;
    let mut metadata = Metadata::new();
    for (name, v) in &header {
        if name == "__metadata__" {
            let strings: std::collections::BTreeMap<String, String> = serde_json::from_value(v.clone())
                .map_err(|e| bad(format!("__metadata__ must map names to strings ({e})")))?;
            metadata = decode(strings);
        } else if !["samples", "modes", "scene"].contains(&name.as_str()) {
            return Err(bad(format!("tensor `{name}` is not part of a dmc sample output")));
        }
    }
    let entry = |name: &str| -> Result<(String, Vec<usize>, u64, u64)> {
        let e =
            header.get(name).ok_or_else(|| bad(format!("no tensor `{name}`: not a dmc sample output")))?;
        let dtype = e["dtype"].as_str().unwrap_or_default().to_string();
        let shape: Vec<usize> = serde_json::from_value(e["shape"].clone()).unwrap_or_default();
        let off: Vec<u64> = serde_json::from_value(e["data_offsets"].clone()).unwrap_or_default();
        match off[..] {
            [a, b] if a <= b => Ok((dtype, shape, a, b)),
            _ => Err(bad(format!("tensor `{name}` has no valid data_offsets"))),
        }
    };
    let (sd, ss, s0, s1) = entry("samples")?;
    let (md, ms, m0, m1) = entry("modes")?;
    let (cd, cs, c0, c1) = entry("scene")?;
    let (n, d) = match ss[..] {
        [n, d] if sd == "F32" && d > 0 => (n, d),
        _ => return Err(bad(format!("tensor `samples` is {sd} {ss:?}, expected F32 [N, D]"))),
    };
    for (name, dt, sh) in [("modes", &md, &ms), ("scene", &cd, &cs)] {
        if dt != "I64" || sh[..] != [n] {
            return Err(bad(format!("tensor `{name}` is {dt} {sh:?}, expected I64 [{n}]")));
        }
    }
    let (nd4, n8) = ((n as u128) * (d as u128) * 4, 8 * n as u128);
    let data_len = file_len - 8 - hlen;
    let span = |a: u64, b: u64| (b - a) as u128;
    if span(s0, s1) != nd4
        || span(m0, m1) != n8
        || span(c0, c1) != n8
        || [s1, m1, c1].into_iter().max() != Some(data_len)
    {
        return Err(bad(format!(
            "data offsets do not match the shapes and the file's {data_len} data bytes"
        )));
    }
    let base = 8 + hlen;
    Ok(OutputFile {
        path: path.to_path_buf(),
        format: OutputFormat::Safetensors,
        rows: n,
        dim: d,
        metadata,
        files: vec![(path.to_path_buf(), f)],
        regions: [(0, base + s0), (0, base + m0), (0, base + c0)],
    })
}

/// The metadata of a safetensors output: the [`JSON_KEYS`] parsed back from their strings.
fn decode(strings: std::collections::BTreeMap<String, String>) -> Metadata {
    strings
        .into_iter()
        .map(|(k, s)| {
            let v = match JSON_KEYS.contains(&k.as_str()) {
                true => serde_json::from_str(&s).unwrap_or(serde_json::Value::String(s)),
                false => serde_json::Value::String(s),
            };
            (k, v)
        })
        .collect()
}

fn open_npy(path: &Path) -> Result<OutputFile> {
    let names = [path.to_path_buf(), sidecar(path, "modes.npy"), sidecar(path, "scene.npy")];
    let mut files = Vec::with_capacity(3);
    let mut headers = Vec::with_capacity(3);
    for name in &names {
        let (f, len) = open_file(name)?;
        let head = read_at(&f, name, (len as usize).min(4096), 0)?;
        let h = npy::parse_header(&head, &name.display().to_string())?;
        if (h.data_start + h.data_len) as u64 != len {
            return Err(Error::data(format!(
                "{}: shape {:?} needs {} data bytes, the file has {}",
                name.display(),
                h.shape,
                h.data_len,
                len - h.data_start as u64
            )));
        }
        headers.push(h);
        files.push((name.clone(), f));
    }
    let (n, d) = match (headers[0].dtype, &headers[0].shape[..]) {
        (NpyDtype::F4, &[n, d]) if d > 0 => (n, d),
        (t, s) => {
            return Err(Error::data(format!(
                "{}: samples are {t:?} {s:?}, expected <f4 [N, D]",
                path.display()
            )))
        }
    };
    for (name, h) in names.iter().zip(&headers).skip(1) {
        if h.dtype != NpyDtype::I8 || h.shape[..] != [n] {
            return Err(Error::data(format!(
                "{}: {:?} {:?}, expected <i8 [{n}]",
                name.display(),
                h.dtype,
                h.shape
            )));
        }
    }
    let meta_path = sidecar(path, "meta.json");
    let metadata = match std::fs::read(&meta_path) {
        Ok(bytes) => serde_json::from_slice(&bytes)
            .map_err(|e| Error::data(format!("{}: not a JSON object ({e})", meta_path.display())))?,
        Err(e) if e.kind() == io::ErrorKind::NotFound => Metadata::new(),
        Err(e) => return Err(Error::io(&meta_path, e)),
    };
    let start = |i: usize| headers[i].data_start as u64;
    Ok(OutputFile {
        path: path.to_path_buf(),
        format: OutputFormat::Npy,
        rows: n,
        dim: d,
        metadata,
        files,
        regions: [(0, start(0)), (1, start(1)), (2, start(2))],
    })
}
