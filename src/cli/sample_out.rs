//! `dmc sample`'s output: its metadata, the "already complete" check, the resumable writer and
//! what a failed run leaves behind.

use std::path::Path;

use dmc::output::{Metadata, OutputFormat, Resumed, SampleWriter};
use dmc::sampler::{Request, RequestLayout};
use dmc::{Error, Result};
use serde_json::{json, Value};

use super::progress::LogFlags;

/// What an output's metadata says about its run.
pub struct Described<'a> {
    pub model_name: &'a str,
    pub model_hash: &'a str,
    pub label_names: &'a [String],
    pub req: &'a Request,
    pub lay: &'a RequestLayout,
    /// `cpu`, `gpu f32` or `gpu f16`: runs on different engines agree within tolerance, not bitwise.
    pub engine: &'a str,
    /// The scene file and the sha256 of its bytes.
    pub context: Option<(&'a Path, &'a str)>,
}

/// The metadata of a sample output: dmc's version, the model (name and hash), the seed, the
/// request (without `batch_size`, which never changes a result), the index range of this shard,
/// the label names, the engine and the scene file. With the same command it is the same bytes,
/// which is what resuming and the "already complete" check compare.
pub fn metadata(d: &Described) -> Metadata {
    let mut request = serde_json::to_value(d.req).unwrap_or(Value::Null);
    if let Value::Object(m) = &mut request {
        m.remove("batch_size");
    }
    let mut meta = Metadata::from([
        ("dmc_version".into(), json!(env!("CARGO_PKG_VERSION"))),
        ("model_hash".into(), json!(d.model_hash)),
        ("model".into(), json!(d.model_name)),
        ("seed".into(), json!(d.req.seed)),
        ("request".into(), request),
        ("index".into(), json!({ "start": d.lay.start, "end": d.lay.end, "total": d.lay.total() })),
        ("engine".into(), json!(d.engine)),
    ]);
    if !d.label_names.is_empty() {
        meta.insert("label_names".into(), json!(d.label_names));
    }
    if let Some((path, hash)) = d.context {
        meta.insert("context".into(), json!(path.display().to_string()));
        meta.insert("context_hash".into(), json!(hash));
    }
    meta
}

/// Where and how a run writes.
pub struct Output<'a> {
    pub path: &'a Path,
    pub format: OutputFormat,
    pub rows: usize,
    pub dim: usize,
    /// Resumable state beside the output (not `--no-resume`).
    pub resumable: bool,
}

impl Output<'_> {
    /// The complete output with exactly this metadata is already there.
    pub fn complete(&self, meta: &Metadata) -> Result<bool> {
        SampleWriter::complete(self.path, self.format, self.rows, self.dim, meta)
    }

    /// The writer, resumed from an earlier run's state where there is one (said on stderr).
    pub fn open(&self, meta: Metadata, log: &LogFlags) -> Result<(SampleWriter, Resumed)> {
        if !self.resumable {
            let w = SampleWriter::create(self.path, self.format, self.rows, self.dim, meta)?;
            return Ok((w, Resumed::default()));
        }
        let (w, resumed) = SampleWriter::resume_or_create(self.path, self.format, self.rows, self.dim, meta)?;
        let name = self.path.display();
        if let Some(why) = &resumed.discarded {
            log.info(format!(
                "{name}: starting over: the resumable state beside it is not this run's ({why})"
            ));
        }
        if resumed.rows > 0 {
            log.info(format!(
                "{name}: resuming after trajectory {} of {} ({} chunks verified)",
                resumed.rows, self.rows, resumed.chunks
            ));
        }
        if let Some(j) = w.journal_path() {
            log.detail(format!("resumable state: {} and the .partial files beside it", j.display()));
        }
        Ok((w, resumed))
    }
}

/// A run stopped by `e`: a failure that a rerun would repeat (bad data, divergence) gives up the
/// resumable state; others (I/O, the GPU) keep it for the rerun, and say so.
pub fn failed(writer: SampleWriter, e: Error, log: &LogFlags) -> Error {
    match (&e, writer.journal_path()) {
        (Error::Io { .. } | Error::Gpu(_), Some(j)) => {
            log.info(format!(
                "the finished chunks ({} trajectories) are kept ({}); run the same command again to continue",
                writer.rows_written(),
                j.display()
            ));
        }
        _ => writer.abandon(),
    }
    e
}
