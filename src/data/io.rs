//! Reading and writing data sets: one `.safetensors` file, or a directory of `.npy` files
//! named after the tensors (docs/formats.md, "Data files (`dmc data`, `dmc train --data`)").

use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use safetensors::tensor::{Dtype, TensorView};
use safetensors::SafeTensors;

use super::{default_label_names, npy, DataMeta, Dataset, META_KEY, RESERVED};
use crate::error::{Error, Result};
use crate::tensor::Raw;

impl Dataset {
    /// Load a data set and validate it, from a `.safetensors` file, a directory of `.npy`
    /// files (`x.npy`, `labels.npy`, ... and optional `meta.json`), or one `stem.npy` holding
    /// `x` with sidecars `stem.labels.npy` (or `stem.modes.npy`), `stem.ctx.npy`, ....
    /// Errors name the file.
    pub fn load(path: impl AsRef<Path>) -> Result<Dataset> {
        let path = path.as_ref();
        let is_npy = path.extension().is_some_and(|e| e.eq_ignore_ascii_case("npy"));
        let ds = if path.is_dir() {
            load_npy_dir(path)?
        } else if is_npy {
            load_npy_file(path)?
        } else {
            let bytes = crate::limits::read_safetensors(path)?;
            Self::from_safetensors(&bytes).map_err(|e| in_file(path, e))?
        };
        ds.validate().map_err(|e| in_file(path, e))?;
        Ok(ds)
    }

    /// A data set from arrays held in memory, by the names a directory of `.npy` files gives
    /// them (`x`, `labels`, optional `ctx`, `ctx_mask`, `cond`; any other name is an extra
    /// tensor): shapes, label values and every other check are the file readers', so arrays
    /// and files give the same data set. `label_names` plays `meta.json`'s part (k is their
    /// number); without it k is `max(label) + 1`. Validated.
    pub fn from_arrays(
        arrays: Vec<(String, npy::NpyArray)>,
        label_names: Option<Vec<String>>,
    ) -> Result<Dataset> {
        let mut tensors: BTreeMap<String, Tensor> =
            arrays.iter().map(|(name, a)| (name.clone(), Tensor::from_npy(name, a))).collect();
        let x = tensors.remove("x").ok_or_else(|| Error::data("x [N, D] is missing"))?;
        let labels = tensors.remove("labels").ok_or_else(|| Error::data("labels [N] is missing"))?;
        let (ctx, mask, cond) = (tensors.remove("ctx"), tensors.remove("ctx_mask"), tensors.remove("cond"));
        let meta = match label_names {
            Some(names) => DataMeta { k: Some(names.len()), label_names: names },
            None => DataMeta::default(),
        };
        let ds = assemble(x, labels, ctx, mask, cond, tensors, meta)?;
        ds.validate()?;
        Ok(ds)
    }

    /// Parse a data set from safetensors bytes (not validated).
    pub fn from_safetensors(bytes: &[u8]) -> Result<Dataset> {
        let st = SafeTensors::deserialize(bytes)
            .map_err(|e| Error::data(format!("not a safetensors file ({e})")))?;
        let (_, header) = SafeTensors::read_metadata(bytes)
            .map_err(|e| Error::data(format!("not a safetensors file ({e})")))?;
        let meta: DataMeta = match header.metadata().as_ref().and_then(|m| m.get(META_KEY)) {
            Some(s) => {
                serde_json::from_str(s).map_err(|e| Error::data(format!("bad `{META_KEY}` metadata: {e}")))?
            }
            None => DataMeta::default(),
        };
        let get = |name: &str| st.tensor(name).ok();
        let xt = get("x").ok_or_else(|| Error::data("tensor `x` [N, D] is missing"))?;
        let labels_t = get("labels").ok_or_else(|| Error::data("tensor `labels` [N] is missing"))?;
        let x = Tensor::from_view("x", &xt)?;
        let labels = Tensor::from_view("labels", &labels_t)?;
        let ctx = get("ctx").map(|t| Tensor::from_view("ctx", &t)).transpose()?;
        let mask = get("ctx_mask").map(|t| Tensor::from_view("ctx_mask", &t)).transpose()?;
        let cond = get("cond").map(|t| Tensor::from_view("cond", &t)).transpose()?;
        let mut extra = BTreeMap::new();
        for (name, t) in st.tensors() {
            if !RESERVED.contains(&name.as_str()) {
                let t = Tensor::from_view(&name, &t)?;
                extra.insert(name, t);
            }
        }
        assemble(x, labels, ctx, mask, cond, extra, meta)
    }

    /// The safetensors bytes of this data set: `x` F32, `labels` I64, `ctx` F32,
    /// `ctx_mask` BOOL, `cond` F32, extras F32 (I64 for [`Dataset::integer_extra`]), and `k` /
    /// label names as metadata.
    pub fn to_safetensors(&self) -> Result<Vec<u8>> {
        let n = self.len();
        let mut t: Vec<(String, Raw)> = vec![
            ("x".into(), Raw::f32(vec![n, self.dim], &self.x)),
            ("labels".into(), Raw::i64(vec![n], &self.labels.iter().map(|&l| l as i64).collect::<Vec<_>>())),
        ];
        if let Some((m, c, v)) = &self.ctx {
            t.push(("ctx".into(), Raw::f32(vec![n, *m, *c], v)));
        }
        if let (Some(mask), Some((m, _, _))) = (&self.ctx_mask, &self.ctx) {
            t.push(("ctx_mask".into(), Raw::bool(vec![n, *m], mask)));
        }
        if let Some((c, v)) = &self.cond {
            t.push(("cond".into(), Raw::f32(vec![n, *c], v)));
        }
        for (name, (shape, v)) in &self.extra {
            let raw = match self.integer_extra.contains(name) {
                true => Raw::i64(shape.clone(), &as_integers(v)),
                false => Raw::f32(shape.clone(), v),
            };
            t.push((name.clone(), raw));
        }
        let meta = DataMeta { k: Some(self.k), label_names: self.label_names.clone() };
        let info = HashMap::from([(META_KEY.to_string(), serde_json::to_string(&meta).expect("plain JSON"))]);
        safetensors::serialize(t, Some(info))
            .map_err(|e| Error::data(format!("cannot encode the data set: {e}")))
    }

    /// Validate and write the data set to a `.safetensors` file through a temporary name.
    pub fn save(&self, path: impl AsRef<Path>) -> Result<()> {
        let path = path.as_ref();
        self.validate()?;
        crate::output::write_file_atomic(path, &self.to_safetensors()?)
    }

    /// Validate and write the data set as a directory of `.npy` files (`x.npy` `<f4`,
    /// `labels.npy` and integer extras `<i8`, `ctx_mask.npy` `|b1`, the rest `<f4`) and
    /// `meta.json`; each
    /// file is written atomically. The directory is created if needed.
    pub fn save_npy_dir(&self, dir: impl AsRef<Path>) -> Result<()> {
        let dir = dir.as_ref();
        self.validate()?;
        std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
        let n = self.len();
        let put = |name: &str, bytes: Vec<u8>| crate::output::write_file_atomic(&dir.join(name), &bytes);
        put("x.npy", npy::encode_f32(&[n, self.dim], &self.x))?;
        put("labels.npy", npy::encode_i64(&[n], &self.labels.iter().map(|&l| l as i64).collect::<Vec<_>>()))?;
        if let Some((m, c, v)) = &self.ctx {
            put("ctx.npy", npy::encode_f32(&[n, *m, *c], v))?;
            if let Some(mask) = &self.ctx_mask {
                put("ctx_mask.npy", npy::encode_bool(&[n, *m], mask))?;
            }
        }
        if let Some((c, v)) = &self.cond {
            put("cond.npy", npy::encode_f32(&[n, *c], v))?;
        }
        for (name, (shape, v)) in &self.extra {
            let bytes = match self.integer_extra.contains(name) {
                true => npy::encode_i64(shape, &as_integers(v)),
                false => npy::encode_f32(shape, v),
            };
            put(&format!("{name}.npy"), bytes)?;
        }
        let meta = DataMeta { k: Some(self.k), label_names: self.label_names.clone() };
        put("meta.json", serde_json::to_vec_pretty(&meta).expect("plain JSON"))
    }
}

/// The values of an integer tensor (held as f32, so exact up to 2^24) as integers.
fn as_integers(v: &[f32]) -> Vec<i64> {
    v.iter().map(|&x| x as i64).collect()
}

/// Prefix a data error's message with the file it concerns.
fn in_file(path: &Path, e: Error) -> Error {
    match e {
        Error::Data(m) => Error::Data(format!("{}: {m}", path.display())),
        other => other,
    }
}

/// A tensor read from a file, before it is given its meaning.
struct Tensor {
    name: String,
    shape: Vec<usize>,
    /// Float values (integers converted), or the integers themselves for integer dtypes.
    values: Values,
}

enum Values {
    Float(Vec<f64>),
    Int(Vec<i64>),
}

impl Tensor {
    fn from_view(name: &str, t: &TensorView) -> Result<Self> {
        let b = t.data();
        let values = match t.dtype() {
            Dtype::F32 => Values::Float(
                b.chunks_exact(4).map(|c| f32::from_le_bytes(c.try_into().unwrap()) as f64).collect(),
            ),
            Dtype::F64 => {
                Values::Float(b.chunks_exact(8).map(|c| f64::from_le_bytes(c.try_into().unwrap())).collect())
            }
            Dtype::F16 => Values::Float(
                b.chunks_exact(2).map(|c| half::f16::from_le_bytes([c[0], c[1]]).to_f64()).collect(),
            ),
            Dtype::BF16 => Values::Float(
                b.chunks_exact(2).map(|c| half::bf16::from_le_bytes([c[0], c[1]]).to_f64()).collect(),
            ),
            Dtype::I64 => {
                Values::Int(b.chunks_exact(8).map(|c| i64::from_le_bytes(c.try_into().unwrap())).collect())
            }
            Dtype::U64 => Values::Int(
                b.chunks_exact(8)
                    .map(|c| u64::from_le_bytes(c.try_into().unwrap()).min(i64::MAX as u64) as i64)
                    .collect(),
            ),
            Dtype::I32 => Values::Int(
                b.chunks_exact(4).map(|c| i32::from_le_bytes(c.try_into().unwrap()) as i64).collect(),
            ),
            Dtype::U32 => Values::Int(
                b.chunks_exact(4).map(|c| u32::from_le_bytes(c.try_into().unwrap()) as i64).collect(),
            ),
            Dtype::I16 => {
                Values::Int(b.chunks_exact(2).map(|c| i16::from_le_bytes([c[0], c[1]]) as i64).collect())
            }
            Dtype::U16 => {
                Values::Int(b.chunks_exact(2).map(|c| u16::from_le_bytes([c[0], c[1]]) as i64).collect())
            }
            Dtype::I8 => Values::Int(b.iter().map(|&x| x as i8 as i64).collect()),
            Dtype::U8 | Dtype::BOOL => Values::Int(b.iter().map(|&x| x as i64).collect()),
            d => return Err(Error::data(format!("tensor `{name}` has unsupported dtype {d:?}"))),
        };
        Ok(Self { name: name.to_string(), shape: t.shape().to_vec(), values })
    }

    fn from_npy(name: &str, a: &npy::NpyArray) -> Self {
        let values = if a.dtype.is_float() { Values::Float(a.to_f64()) } else { Values::Int(a.to_i64()) };
        Self { name: name.to_string(), shape: a.shape.clone(), values }
    }

    /// Values as f32; non-finite values are kept so `validate` can say where they are.
    fn floats(&self) -> Vec<f32> {
        match &self.values {
            Values::Float(v) => v.iter().map(|&x| x as f32).collect(),
            Values::Int(v) => v.iter().map(|&x| x as f32).collect(),
        }
    }

    fn expect_rank(&self, rank: usize, dims: &str) -> Result<()> {
        if self.shape.len() != rank {
            return Err(Error::data(format!(
                "tensor `{}` has shape {:?}, expected {dims}",
                self.name, self.shape
            )));
        }
        Ok(())
    }
}

/// Build a data set from its tensors, checking shapes and label values.
fn assemble(
    x: Tensor,
    labels: Tensor,
    ctx: Option<Tensor>,
    mask: Option<Tensor>,
    cond: Option<Tensor>,
    extra: BTreeMap<String, Tensor>,
    meta: DataMeta,
) -> Result<Dataset> {
    x.expect_rank(2, "[N, D]")?;
    if labels.shape.len() == 2 && labels.shape[1] == 1 {
        // [N, 1] columns are common; accept them as [N].
    } else {
        labels.expect_rank(1, "[N]")?;
    }
    let (n, dim) = (x.shape[0], x.shape[1]);
    let raw = match &labels.values {
        Values::Int(v) => v.clone(),
        Values::Float(_) => {
            return Err(Error::data("tensor `labels` has a float dtype; labels must be integers".to_string()))
        }
    };
    if raw.len() != n {
        return Err(Error::data(format!("x has {n} rows but labels has {} entries", raw.len())));
    }
    if let Some(i) = raw.iter().position(|&l| l < 0 || l > u32::MAX as i64) {
        return Err(Error::data(format!("label {} at row {i} is out of range", raw[i])));
    }
    let labels: Vec<u32> = raw.iter().map(|&l| l as u32).collect();
    let k = meta.k.unwrap_or_else(|| labels.iter().max().map_or(0, |&m| m as usize + 1));
    if k > crate::limits::MAX_MODES {
        let why = match labels.iter().position(|&l| l as usize >= crate::limits::MAX_MODES) {
            Some(i) => format!("label {} at row {i} implies", labels[i]),
            None => "the metadata says".to_string(),
        };
        return Err(Error::data(format!("{why} k = {k} modes, more than {}", crate::limits::MAX_MODES)));
    }
    let ctx = match ctx {
        Some(t) => {
            t.expect_rank(3, "[N, M, C]")?;
            if t.shape[0] != n {
                return Err(Error::data(format!("x has {n} rows but ctx has {}", t.shape[0])));
            }
            Some((t.shape[1], t.shape[2], t.floats()))
        }
        None => None,
    };
    let ctx_mask = match mask {
        Some(t) => {
            let m = ctx.as_ref().map(|c| c.0).ok_or_else(|| Error::data("ctx_mask is given without ctx"))?;
            if t.shape != [n, m] {
                return Err(Error::data(format!(
                    "tensor `ctx_mask` has shape {:?}, expected [{n}, {m}]",
                    t.shape
                )));
            }
            Some(t.floats().iter().map(|&v| v != 0.0).collect())
        }
        None => None,
    };
    let cond = match cond {
        Some(t) => {
            t.expect_rank(2, "[N, C]")?;
            if t.shape[0] != n {
                return Err(Error::data(format!("x has {n} rows but cond has {}", t.shape[0])));
            }
            Some((t.shape[1], t.floats()))
        }
        None => None,
    };
    let integer_extra =
        extra.iter().filter(|(_, t)| matches!(t.values, Values::Int(_))).map(|(n, _)| n.clone()).collect();
    let extra = extra.into_iter().map(|(name, t)| (name, (t.shape.clone(), t.floats()))).collect();
    let label_names = if meta.label_names.is_empty() { default_label_names(k) } else { meta.label_names };
    Ok(Dataset { dim, x: x.floats(), labels, k, ctx, ctx_mask, cond, label_names, extra, integer_extra })
}

/// Read `x` from `stem.npy` and the other tensors from the sidecars `stem.labels.npy` (or
/// `stem.modes.npy`, as `dmc sample` writes), `stem.ctx.npy`, `stem.ctx_mask.npy`,
/// `stem.cond.npy`.
fn load_npy_file(path: &Path) -> Result<Dataset> {
    let stem = path.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
    let read = |name: &str| -> Result<Option<Tensor>> {
        let p = path.with_file_name(format!("{stem}.{name}.npy"));
        Ok(if p.exists() { Some(Tensor::from_npy(name, &npy::read(&p)?)) } else { None })
    };
    let x = Tensor::from_npy("x", &npy::read(path)?);
    let labels = match read("labels")? {
        Some(t) => t,
        None => read("modes")?.ok_or_else(|| {
            in_file(
                path,
                Error::data(format!("neither {stem}.labels.npy nor {stem}.modes.npy [N] is beside it")),
            )
        })?,
    };
    let (ctx, mask, cond) = (read("ctx")?, read("ctx_mask")?, read("cond")?);
    assemble(x, labels, ctx, mask, cond, BTreeMap::new(), DataMeta::default()).map_err(|e| in_file(path, e))
}

/// Read a directory of `.npy` files (`x.npy` and `labels.npy` required).
fn load_npy_dir(dir: &Path) -> Result<Dataset> {
    let read = |name: &str| -> Result<Option<Tensor>> {
        let p = dir.join(format!("{name}.npy"));
        if !p.exists() {
            return Ok(None);
        }
        Ok(Some(Tensor::from_npy(name, &npy::read(&p)?)))
    };
    let ctx_err = |e: Error| in_file(dir, e);
    let x = read("x")?.ok_or_else(|| ctx_err(Error::data("x.npy [N, D] is missing")))?;
    let labels = read("labels")?.ok_or_else(|| ctx_err(Error::data("labels.npy [N] is missing")))?;
    let (ctx, mask, cond) = (read("ctx")?, read("ctx_mask")?, read("cond")?);
    let mut extra = BTreeMap::new();
    let entries = std::fs::read_dir(dir).map_err(|e| Error::io(dir, e))?;
    for entry in entries {
        let p = entry.map_err(|e| Error::io(dir, e))?.path();
        let (Some(stem), Some("npy")) =
            (p.file_stem().and_then(|s| s.to_str()), p.extension().and_then(|s| s.to_str()))
        else {
            continue;
        };
        if !RESERVED.contains(&stem) {
            extra.insert(stem.to_string(), Tensor::from_npy(stem, &npy::read(&p)?));
        }
    }
    let meta_path = dir.join("meta.json");
    let meta = if meta_path.exists() {
        let s = crate::limits::read_file(&meta_path)?;
        serde_json::from_slice(&s)
            .map_err(|e| in_file(&meta_path, Error::data(format!("bad meta.json: {e}"))))?
    } else {
        DataMeta::default()
    };
    assemble(x, labels, ctx, mask, cond, extra, meta).map_err(ctx_err)
}
