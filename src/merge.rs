//! `dmc merge`: the shards of one request assembled into one output in global index order.
//!
//! Every shard says what it is in its metadata: the model hash, the request, the seed, dmc's
//! version, the engine, and its `index` range `start..end` of `total` trajectories. A merge
//! checks that all shards agree on everything but their range (and the paths they name), and
//! that the ranges cover `0..total` exactly once, then streams the rows through a
//! [`SampleWriter`] a few MB at a time, so memory stays flat however large the shards are. The
//! result is the output one unsharded run writes: the same tensors bit for bit, with the
//! request's `shard` unset and the index range `0..total`.

use std::path::{Path, PathBuf};

use serde_json::Value;

use crate::error::{Error, Result};
use crate::output::read::{IndexRange, OutputFile};
use crate::output::{request_identity, sidecar, Metadata, OutputFormat, SampleWriter};

/// Bytes of rows copied per step.
const STEP_BYTES: usize = 4 << 20;

/// The shard list of the command line: files as given, every output in a directory (its
/// `.safetensors`, and each `.npy` with a `.meta.json` beside it; hidden files and `out`
/// skipped), and glob patterns (`'shards/*.safetensors'`, same rules) expanded in name order.
pub fn expand_inputs(args: &[PathBuf], out: &Path) -> Result<Vec<PathBuf>> {
    let mut inputs = Vec::new();
    let is_out = |p: &Path| same_file(p, out);
    for a in args {
        if a.is_dir() {
            let mut found: Vec<PathBuf> = std::fs::read_dir(a)
                .map_err(|e| Error::io(a, e))?
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|p| is_output(p) && !is_out(p))
                .collect();
            if found.is_empty() {
                return Err(Error::invalid(format!(
                    "{}: the directory holds no dmc outputs (.safetensors, or .npy with its .meta.json)",
                    a.display()
                )));
            }
            found.sort();
            inputs.extend(found);
        } else if a.exists() || !a.to_string_lossy().contains(['*', '?', '[']) {
            if is_out(a) {
                return Err(Error::invalid(format!("the output {} is one of the shards", a.display())));
            }
            inputs.push(a.clone());
        } else {
            let pattern = a.to_string_lossy();
            let opts = glob::MatchOptions { require_literal_leading_dot: true, ..Default::default() };
            let paths = glob::glob_with(&pattern, opts)
                .map_err(|e| Error::invalid(format!("pattern `{pattern}`: {e}")))?;
            let mut found: Vec<PathBuf> =
                paths.filter_map(|p| p.ok()).filter(|p| p.is_file() && is_output(p) && !is_out(p)).collect();
            if found.is_empty() {
                return Err(Error::invalid(format!("pattern `{pattern}` matches no dmc output")));
            }
            found.sort();
            inputs.extend(found);
        }
    }
    if inputs.is_empty() {
        return Err(Error::invalid("dmc merge needs at least one shard"));
    }
    Ok(inputs)
}

/// A dmc output found in a directory or by a pattern: not hidden, `.safetensors`, or `.npy`
/// with its `.meta.json` (which leaves out the `.modes.npy` and `.scene.npy` sidecars).
fn is_output(p: &Path) -> bool {
    let hidden = p.file_name().is_none_or(|n| n.to_string_lossy().starts_with('.'));
    !hidden
        && match OutputFormat::from_path(p) {
            Ok(OutputFormat::Safetensors) => p.is_file(),
            Ok(OutputFormat::Npy) => p.is_file() && sidecar(p, "meta.json").is_file(),
            Err(_) => false,
        }
}

fn same_file(a: &Path, b: &Path) -> bool {
    match (a.canonicalize(), b.canonicalize()) {
        (Ok(x), Ok(y)) => x == y,
        _ => false,
    }
}

/// The first place `a` and `b` differ, as `key.subkey: A vs B`.
fn difference(a: &Value, b: &Value, at: &str) -> Option<String> {
    match (a, b) {
        (Value::Object(x), Value::Object(y)) => {
            let keys: std::collections::BTreeSet<&String> = x.keys().chain(y.keys()).collect();
            keys.into_iter().find_map(|k| {
                let sub = if at.is_empty() { k.clone() } else { format!("{at}.{k}") };
                difference(x.get(k).unwrap_or(&Value::Null), y.get(k).unwrap_or(&Value::Null), &sub)
            })
        }
        _ if a == b => None,
        _ => {
            let show = |v: &Value| {
                let s = v.to_string();
                match s.chars().count() > 80 {
                    true => format!("{}…", s.chars().take(77).collect::<String>()),
                    false => s,
                }
            };
            Some(format!("{at}: {} vs {}", show(a), show(b)))
        }
    }
}

/// Checked shards, in index order, ready to be written.
pub struct Merge {
    shards: Vec<(OutputFile, IndexRange)>,
    total: u64,
    dim: usize,
    metadata: Metadata,
}

impl Merge {
    /// Open every shard and check that they are one request's and tile `0..total` exactly.
    pub fn plan(inputs: &[PathBuf]) -> Result<Self> {
        let mut shards = Vec::with_capacity(inputs.len());
        for (i, p) in inputs.iter().enumerate() {
            if let Some(q) = inputs[..i].iter().find(|q| same_file(p, q)) {
                return Err(Error::invalid(format!(
                    "{} is given twice (also as {})",
                    p.display(),
                    q.display()
                )));
            }
            let f = OutputFile::open(p)?;
            let r = f.index()?;
            shards.push((f, r));
        }
        let (first, r0) = &shards[0];
        let id0 = request_identity(&first.metadata);
        for (f, r) in &shards[1..] {
            if let Some(diff) = difference(&id0, &request_identity(&f.metadata), "") {
                return Err(Error::data(format!(
                    "{} and {} come from different requests ({diff}); a merge takes the shards of one request",
                    first.path.display(),
                    f.path.display()
                )));
            }
            if r.total != r0.total || f.dim != first.dim {
                return Err(Error::data(format!(
                    "{} ({} trajectories of D = {}) and {} ({} of D = {}) are not shards of one index space",
                    first.path.display(),
                    r0.total,
                    first.dim,
                    f.path.display(),
                    r.total,
                    f.dim
                )));
            }
        }
        let (total, dim) = (r0.total, first.dim);
        shards.sort_by_key(|(_, r)| (r.start, r.end));
        let mut covered: u64 = 0;
        let mut last: Option<&(OutputFile, IndexRange)> = None;
        for s in shards.iter().filter(|(_, r)| r.end > r.start) {
            let r = s.1;
            if r.start > covered {
                return Err(Error::data(format!(
                    "gap: trajectories {covered}..{} of {total} are in no shard{}",
                    r.start,
                    between(last, Some(s))
                )));
            }
            if let Some(prev) = last.filter(|_| r.start < covered) {
                return Err(Error::data(format!(
                    "overlap: {} ({}..{}) and {} ({}..{}) both hold trajectories {}..{}",
                    prev.0.path.display(),
                    prev.1.start,
                    prev.1.end,
                    s.0.path.display(),
                    r.start,
                    r.end,
                    r.start,
                    covered.min(r.end)
                )));
            }
            covered = r.end;
            last = Some(s);
        }
        if covered != total {
            return Err(Error::data(format!(
                "gap: trajectories {covered}..{total} of {total} are in no shard{}",
                between(last, None)
            )));
        }
        let mut metadata = shards[0].0.metadata.clone();
        metadata.insert("index".into(), serde_json::json!({ "start": 0, "end": total, "total": total }));
        if let Some(Value::Object(r)) = metadata.get_mut("request") {
            r.insert("shard".into(), Value::Null);
        }
        Ok(Self { shards, total, dim, metadata })
    }

    /// Trajectories in the merged output.
    pub fn total(&self) -> u64 {
        self.total
    }

    /// The shards in index order.
    pub fn inputs(&self) -> impl Iterator<Item = (&Path, IndexRange)> {
        self.shards.iter().map(|(f, r)| (f.path.as_path(), *r))
    }

    /// The merged output's metadata.
    pub fn metadata(&self) -> &Metadata {
        &self.metadata
    }

    /// Stream every shard into `out` (format from its name) through a temporary file renamed
    /// when complete; `progress` hears the rows written so far.
    pub fn write(&self, out: &Path, progress: &mut dyn FnMut(u64)) -> Result<()> {
        if let Some((f, _)) = self.shards.iter().find(|(f, _)| same_file(&f.path, out)) {
            return Err(Error::invalid(format!("the output {} is one of the shards", f.path.display())));
        }
        let format = OutputFormat::from_path(out)?;
        let total = usize::try_from(self.total)
            .map_err(|_| Error::invalid(format!("{} trajectories do not fit this machine", self.total)))?;
        let mut w = SampleWriter::create(out, format, total, self.dim, self.metadata.clone())?;
        let step = (STEP_BYTES / (self.dim * 4 + 16)).max(1);
        let (mut samples, mut modes, mut scene) = (Vec::new(), Vec::new(), Vec::new());
        for (f, r) in &self.shards {
            let mut row = 0;
            while row < f.rows {
                let k = step.min(f.rows - row);
                f.read_rows(row, k, &mut samples, &mut modes, &mut scene)?;
                w.write_raw_rows(r.start as usize + row, &samples, &modes, &scene)?;
                row += k;
                progress(w.rows_written() as u64);
            }
        }
        w.finish()
    }
}

/// ` (after A, before B)` for a gap message.
fn between(before: Option<&(OutputFile, IndexRange)>, after: Option<&(OutputFile, IndexRange)>) -> String {
    match (before, after) {
        (Some(a), Some(b)) => format!(" (after {}, before {})", a.0.path.display(), b.0.path.display()),
        (Some(a), None) => format!(" (after {}, the last shard)", a.0.path.display()),
        (None, Some(b)) => format!(" (before {}, the first shard)", b.0.path.display()),
        (None, None) => String::new(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    #[test]
    fn identity_ignores_paths_index_and_shard_only() {
        let m = |seed: u64, shard: Value, model: &str| {
            Metadata::from([
                ("model".into(), json!(model)),
                ("seed".into(), json!(seed)),
                ("index".into(), json!({"start": 0, "end": 5, "total": 10})),
                ("request".into(), json!({"seed": seed, "shard": shard, "steps": 50})),
            ])
        };
        let a = request_identity(&m(1, json!([0, 2]), "a.safetensors"));
        assert_eq!(a, request_identity(&m(1, json!([1, 2]), "/elsewhere/b.safetensors")));
        let b = request_identity(&m(2, json!([1, 2]), "a.safetensors"));
        assert_eq!(difference(&a, &b, "").unwrap(), "request.seed: 1 vs 2");
        let mut c = m(1, json!([1, 2]), "a");
        c.insert("engine".into(), json!("gpu f16"));
        assert_eq!(difference(&a, &request_identity(&c), "").unwrap(), "engine: null vs \"gpu f16\"");
    }
}
