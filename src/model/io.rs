//! Reading and writing the model file (docs/formats.md, "Model files"): safetensors with the `dmc` JSON
//! metadata.
//!
//! The header is parsed and checked here before the safetensors crate sees the bytes, so every
//! failure names its tensor or field in our words rather than the crate's.

use std::collections::HashMap;
use std::fs::File;
use std::io::{Read, Seek, SeekFrom};
use std::path::Path;

use safetensors::tensor::Dtype;
use safetensors::{SafeTensorError, SafeTensors};
use serde::Deserialize;
use sha2::{Digest, Sha256};

use super::{
    LoadedModel, ModelFile, ModelMeta, Normalizer, PriorTensors, WeightDtype, FORMAT_VERSION, META_KEY,
    NORMALIZER_SCALE, NORMALIZER_SHIFT, PRIOR_MEANS, PRIOR_SIGMAS, PRIOR_WEIGHTS,
};
use crate::error::{Error, Result};
use crate::tensor::{Raw, Tensor, Weights};

/// Largest header accepted, as in the safetensors format (100 MB).
pub(crate) const MAX_HEADER_BYTES: u64 = 100_000_000;

/// `"sha256:"` + lowercase hex of the SHA-256 of `bytes`: the model hash reported with outputs.
pub fn file_hash(bytes: &[u8]) -> String {
    let digest = Sha256::digest(bytes);
    let mut s = String::with_capacity(7 + 64);
    s.push_str("sha256:");
    for b in digest {
        s.push_str(&format!("{b:02x}"));
    }
    s
}

impl ModelFile {
    /// The file's bytes: weights in `dtype`, prior and normaliser in f32, metadata under `dmc`.
    /// The model is validated first, so an invalid model is never written.
    pub fn to_bytes(&self, dtype: WeightDtype) -> Result<Vec<u8>> {
        self.validate()?;
        let mut tensors: Vec<(String, Raw)> = Vec::with_capacity(self.weights.len() + 5);
        for (name, t) in &self.weights {
            tensors.push((name.clone(), encode(name, t.shape.clone(), &t.data, dtype)?));
        }
        let (k, d) = (self.prior.k, self.meta.arch.dim());
        let f32s: [(&str, Vec<usize>, &[f32]); 5] = [
            (PRIOR_MEANS, vec![k, d], &self.prior.means),
            (PRIOR_SIGMAS, vec![k], &self.prior.sigmas),
            (PRIOR_WEIGHTS, vec![k], &self.prior.weights),
            (NORMALIZER_SHIFT, vec![d], &self.normalizer.shift),
            (NORMALIZER_SCALE, vec![d], &self.normalizer.scale),
        ];
        for (name, shape, data) in f32s {
            tensors.push((name.to_string(), encode(name, shape, data, WeightDtype::F32)?));
        }
        let meta = serde_json::to_string(&self.meta)
            .map_err(|e| Error::model(format!("cannot encode the `dmc` metadata: {e}")))?;
        let info = HashMap::from([(META_KEY.to_string(), meta)]);
        safetensors::serialize(tensors, Some(info)).map_err(|e| Error::model(st_message(&e)))
    }

    /// Write the model to `path`: to `.{name}.partial-{pid}` beside it, fsynced, then renamed, so
    /// a file under `path` is always complete.
    pub fn save(&self, path: impl AsRef<Path>, dtype: WeightDtype) -> Result<()> {
        let path = path.as_ref();
        let bytes = self.to_bytes(dtype).map_err(|e| with_path(path, e))?;
        crate::output::write_file_atomic(path, &bytes)
    }

    /// Parse and validate a model from the bytes of a file; the hash is of exactly these bytes.
    pub fn from_bytes(bytes: &[u8]) -> Result<LoadedModel> {
        let model = parse(bytes)?;
        Ok(LoadedModel { model, hash: file_hash(bytes) })
    }

    /// Read, parse and validate the model file at `path`; errors name the path. The length
    /// prefix is checked against the file size before the file is read.
    pub fn load(path: impl AsRef<Path>) -> Result<LoadedModel> {
        let path = path.as_ref();
        let io_err = |e| Error::io(path, e);
        let mut file = File::open(path).map_err(io_err)?;
        let len = file.metadata().map_err(io_err)?.len();
        let mut prefix = [0u8; 8];
        if len >= 8 {
            file.read_exact(&mut prefix).map_err(io_err)?;
            check_prefix(&prefix, len).map_err(|e| with_path(path, e))?;
            file.seek(SeekFrom::Start(0)).map_err(io_err)?;
        }
        drop(file);
        // capped at the memory budget; devices and pipes (no length) are checked by their prefix
        let bytes = crate::limits::read_safetensors(path)?;
        Self::from_bytes(&bytes).map_err(|e| with_path(path, e))
    }
}

/// Prefix a model error's message with the file it concerns.
fn with_path(path: &Path, e: Error) -> Error {
    match e {
        Error::Model(m) => Error::Model(format!("{}: {m}", path.display())),
        other => other,
    }
}

/// `values` encoded in `dtype` for writing; a value outside the f16 range is refused by name.
fn encode<'a>(name: &str, shape: Vec<usize>, values: &'a [f32], dtype: WeightDtype) -> Result<Raw<'a>> {
    match dtype {
        WeightDtype::F32 => Ok(Raw::f32(shape, values)),
        WeightDtype::F16 => Raw::f16(shape, values).map_err(|i| {
            Error::model(format!(
                "tensor `{name}` has {} at index {i}, outside the f16 range; save as f32",
                values[i]
            ))
        }),
    }
}

/// A header entry as declared (dtype kept as text so an unknown one can be named).
#[derive(Deserialize)]
struct Declared {
    dtype: String,
    shape: Vec<usize>,
    data_offsets: (usize, usize),
}

/// The header length of a file of `len` bytes from its 8-byte prefix: at most 100 MB and
/// within the file.
fn check_prefix(prefix: &[u8], len: u64) -> Result<usize> {
    let n = u64::from_le_bytes(prefix[..8].try_into().expect("8 bytes"));
    if n > MAX_HEADER_BYTES {
        return Err(Error::model(format!(
            "header declares {n} bytes, more than the {MAX_HEADER_BYTES}-byte limit (not a safetensors file?)"
        )));
    }
    if n > len - 8 {
        return Err(Error::model(format!(
            "file is truncated: header declares {n} bytes but only {} follow the length",
            len - 8
        )));
    }
    Ok(n as usize)
}

/// Check the safetensors framing ourselves: length prefix, header JSON, dtypes, offsets, data
/// size. Returns the `__metadata__` map.
fn check_framing(bytes: &[u8]) -> Result<HashMap<String, String>> {
    let len = bytes.len();
    if len < 8 {
        return Err(Error::model(format!(
            "file is truncated: {len} bytes, shorter than the 8-byte header length"
        )));
    }
    let n = check_prefix(&bytes[..8], len as u64)?;
    let text = std::str::from_utf8(&bytes[8..8 + n])
        .map_err(|e| Error::model(format!("header is not valid UTF-8: {e}")))?;
    let header: serde_json::Map<String, serde_json::Value> =
        serde_json::from_str(text).map_err(|e| Error::model(format!("header is not valid JSON: {e}")))?;

    let mut metadata = HashMap::new();
    let mut entries: Vec<(String, Declared)> = Vec::with_capacity(header.len());
    for (name, value) in header {
        if name == "__metadata__" {
            metadata = serde_json::from_value(value)
                .map_err(|e| Error::model(format!("header __metadata__ must map names to strings: {e}")))?;
            continue;
        }
        let decl: Declared = serde_json::from_value(value)
            .map_err(|e| Error::model(format!("header entry for tensor `{name}` is malformed: {e}")))?;
        let size = match decl.dtype.as_str() {
            "F32" => 4,
            "F16" | "BF16" => 2,
            other => {
                return Err(Error::model(format!(
                    "tensor `{name}` has dtype {other}; model tensors must be F32, F16 or BF16"
                )))
            }
        };
        let bytes_needed = decl.shape.iter().try_fold(size, |a: usize, &b| a.checked_mul(b));
        let (s, e) = decl.data_offsets;
        if bytes_needed != e.checked_sub(s) {
            return Err(Error::model(format!(
                "tensor `{name}` declares data offsets [{s}, {e}], which do not hold shape {:?} of {}",
                decl.shape, decl.dtype
            )));
        }
        entries.push((name, decl));
    }
    entries.sort_by_key(|(_, d)| d.data_offsets);
    let mut end = 0;
    for (name, decl) in &entries {
        if decl.data_offsets.0 != end {
            return Err(Error::model(format!(
                "tensor `{name}` starts at data offset {} but the previous tensor ends at {end} (overlap or gap)",
                decl.data_offsets.0
            )));
        }
        end = decl.data_offsets.1;
    }
    let present = len - 8 - n;
    if end > present {
        return Err(Error::model(format!(
            "file is truncated: the tensors need {end} bytes of data after the header, {present} are present"
        )));
    }
    if end < present {
        return Err(Error::model(format!("file has {} stray bytes after the last tensor", present - end)));
    }
    Ok(metadata)
}

/// Our words for the safetensors crate's errors (its Debug output never reaches the user).
fn st_message(e: &SafeTensorError) -> String {
    match e {
        SafeTensorError::InvalidHeader(_) => "header is not valid UTF-8".into(),
        SafeTensorError::InvalidHeaderDeserialization(e) | SafeTensorError::JsonError(e) => {
            format!("header is not valid JSON: {e}")
        }
        SafeTensorError::HeaderTooLarge => "header is larger than the 100 MB limit".into(),
        SafeTensorError::HeaderTooSmall => "file is truncated: shorter than the 8-byte header length".into(),
        SafeTensorError::InvalidHeaderLength => "file is truncated: header length exceeds the file".into(),
        SafeTensorError::TensorNotFound(n) => format!("tensor `{n}` is missing"),
        SafeTensorError::TensorInvalidInfo => "a tensor's shape, dtype and data offsets disagree".into(),
        SafeTensorError::InvalidOffset(n) => format!("tensor `{n}` has invalid data offsets"),
        SafeTensorError::IoError(e) => format!("i/o error: {e}"),
        SafeTensorError::InvalidTensorView(d, s, n) => {
            format!("tensor of dtype {d} and shape {s:?} does not fit {n} bytes")
        }
        SafeTensorError::MetadataIncompleteBuffer => {
            "file is truncated or has stray bytes: tensor data does not cover the file".into()
        }
        SafeTensorError::ValidationOverflow => "a tensor's declared size overflows".into(),
        SafeTensorError::MisalignedSlice => "a tensor's data is not byte aligned".into(),
    }
}

fn parse_meta(metadata: &HashMap<String, String>) -> Result<ModelMeta> {
    let text = metadata
        .get(META_KEY)
        .ok_or_else(|| Error::model(format!("metadata has no `{META_KEY}` key (not a dmc model file?)")))?;
    let value: serde_json::Value = serde_json::from_str(text)
        .map_err(|e| Error::model(format!("`{META_KEY}` metadata is not valid JSON: {e}")))?;
    match value.get("format_version").map(|v| v.as_u64()) {
        None => return Err(Error::model(format!("`{META_KEY}` metadata has no format_version"))),
        Some(Some(v)) if v == FORMAT_VERSION as u64 => {}
        Some(v) => {
            let shown = v.map_or_else(|| value["format_version"].to_string(), |v| v.to_string());
            return Err(Error::model(format!(
                "metadata format_version {shown} is not supported (this dmc reads {FORMAT_VERSION})"
            )));
        }
    }
    // key by key first, so that a bad sampler or step count is named by its key
    if let Some(s) = value.get("sampling").filter(|s| !s.is_null()) {
        super::SamplingMeta::from_json(s)?;
    }
    let meta: ModelMeta = serde_json::from_value(value)
        .map_err(|e| Error::model(format!("`{META_KEY}` metadata is invalid: {e}")))?;
    meta.validate()?;
    Ok(meta)
}

/// Decode a tensor of a dtype [`check_framing`] accepted into f32.
fn decode(dtype: Dtype, data: &[u8]) -> Vec<f32> {
    match dtype {
        Dtype::F32 => data.chunks_exact(4).map(|c| f32::from_le_bytes(c.try_into().unwrap())).collect(),
        Dtype::F16 => data.chunks_exact(2).map(|c| half::f16::from_le_bytes([c[0], c[1]]).to_f32()).collect(),
        Dtype::BF16 => {
            data.chunks_exact(2).map(|c| half::bf16::from_le_bytes([c[0], c[1]]).to_f32()).collect()
        }
        other => unreachable!("dtype {other:?} rejected by check_framing"),
    }
}

fn parse(bytes: &[u8]) -> Result<ModelFile> {
    let metadata = check_framing(bytes)?;
    let meta = parse_meta(&metadata)?;
    let st = SafeTensors::deserialize(bytes).map_err(|e| Error::model(st_message(&e)))?;
    let mut all = Weights::new();
    for (name, view) in st.iter() {
        all.insert(
            name.to_string(),
            Tensor { shape: view.shape().to_vec(), data: decode(view.dtype(), view.data()) },
        );
    }
    let d = meta.arch.dim();
    let mut take =
        |name: &str| all.remove(name).ok_or_else(|| Error::model(format!("tensor `{name}` is missing")));
    let means = take(PRIOR_MEANS)?;
    let sigmas = take(PRIOR_SIGMAS)?;
    let weights = take(PRIOR_WEIGHTS)?;
    let shift = take(NORMALIZER_SHIFT)?;
    let scale = take(NORMALIZER_SCALE)?;
    let k = match means.shape[..] {
        [k, dd] if dd == d => k,
        _ => {
            let k = means.shape.first().copied().unwrap_or(0);
            return Err(Error::model(format!(
                "tensor `{PRIOR_MEANS}` has shape {:?}, expected [{k}, {d}] (k modes x D = arch.dim)",
                means.shape
            )));
        }
    };
    for (name, t, n) in [
        (PRIOR_SIGMAS, &sigmas, k),
        (PRIOR_WEIGHTS, &weights, k),
        (NORMALIZER_SHIFT, &shift, d),
        (NORMALIZER_SCALE, &scale, d),
    ] {
        if t.shape != [n] {
            return Err(Error::model(format!("tensor `{name}` has shape {:?}, expected [{n}]", t.shape)));
        }
    }
    let model = ModelFile {
        meta,
        weights: all,
        prior: PriorTensors { means: means.data, k, sigmas: sigmas.data, weights: weights.data },
        normalizer: Normalizer { shift: shift.data, scale: scale.data },
    };
    model.validate()?;
    Ok(model)
}
