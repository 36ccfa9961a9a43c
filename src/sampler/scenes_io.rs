//! Reading scene files for `dmc sample --context FILE` (safetensors: `ctx [S,M,C]`,
//! `ctx_mask [S,M]`, optional `cond [S,C]`).

use std::path::Path;

use safetensors::tensor::TensorView;
use safetensors::{Dtype, SafeTensors};

use super::Scenes;
use crate::data::npy::{NpyArray, NpyDtype};
use crate::error::{Error, Result};

fn as_f32(name: &str, t: &safetensors::tensor::TensorView) -> std::result::Result<Vec<f32>, String> {
    let b = t.data();
    let v: Vec<f32> = match t.dtype() {
        Dtype::F32 => b.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect(),
        Dtype::F64 => b.chunks_exact(8).map(|c| f64::from_le_bytes(c.try_into().unwrap()) as f32).collect(),
        Dtype::F16 => b.chunks_exact(2).map(|c| half::f16::from_le_bytes([c[0], c[1]]).to_f32()).collect(),
        d => return Err(format!("tensor `{name}` has dtype {d:?}; expected a float type")),
    };
    if let Some(i) = v.iter().position(|x| !x.is_finite()) {
        return Err(format!("tensor `{name}` has a non-finite value at index {i}"));
    }
    Ok(v)
}

fn as_bool(name: &str, t: &safetensors::tensor::TensorView) -> std::result::Result<Vec<bool>, String> {
    let b = t.data();
    Ok(match t.dtype() {
        Dtype::BOOL | Dtype::U8 | Dtype::I8 => b.iter().map(|&x| x != 0).collect(),
        Dtype::I32 | Dtype::U32 | Dtype::F32 => {
            b.chunks_exact(4).map(|c| c.iter().any(|&x| x != 0) && c != [0, 0, 0, 0x80]).collect()
        }
        Dtype::I64 | Dtype::U64 => b.chunks_exact(8).map(|c| c.iter().any(|&x| x != 0)).collect(),
        d => return Err(format!("tensor `{name}` has dtype {d:?}; expected bool or integers")),
    })
}

/// Load scenes from a safetensors file; every problem names the file and tensor.
pub fn load_scenes(path: &Path) -> Result<Scenes> {
    let bytes = crate::limits::read_safetensors(path)?;
    parse_scenes(&bytes, &path.display().to_string())
}

/// Parse the bytes of a scene file; errors name it as `name`.
pub fn parse_scenes(bytes: &[u8], name: &str) -> Result<Scenes> {
    let st = SafeTensors::deserialize(bytes)
        .map_err(|e| Error::data(format!("{name}: not a safetensors file ({e})")))?;
    scenes_of(st.tensor("ctx").ok(), st.tensor("ctx_mask").ok(), st.tensor("cond").ok(), name)
}

/// Scenes from arrays held in memory (the Python package's numpy arrays), checked as a scene
/// file's tensors of the same names are; errors name the scenes as `name`.
pub fn scenes_from_arrays(
    ctx: Option<&NpyArray>,
    ctx_mask: Option<&NpyArray>,
    cond: Option<&NpyArray>,
    name: &str,
) -> Result<Scenes> {
    if ctx.is_none() && ctx_mask.is_some() {
        return Err(Error::data(format!("{name}: ctx_mask is given without ctx")));
    }
    let view = |a| view_of(a, name);
    scenes_of(view(ctx)?, view(ctx_mask)?, view(cond)?, name)
}

/// An array held in memory as the tensor view a scene file's tensor gives.
fn view_of<'a>(a: Option<&'a NpyArray>, name: &str) -> Result<Option<TensorView<'a>>> {
    let Some(a) = a else { return Ok(None) };
    let dtype = match a.dtype {
        NpyDtype::F4 => Dtype::F32,
        NpyDtype::F8 => Dtype::F64,
        NpyDtype::I8 => Dtype::I64,
        NpyDtype::I4 => Dtype::I32,
        NpyDtype::I2 => Dtype::I16,
        NpyDtype::I1 => Dtype::I8,
        NpyDtype::U1 => Dtype::U8,
        NpyDtype::Bool => Dtype::BOOL,
    };
    let v =
        TensorView::new(dtype, a.shape.clone(), &a.data).map_err(|e| Error::data(format!("{name}: {e}")))?;
    Ok(Some(v))
}

/// Check and gather a scene file's tensors (`ctx [S,M,C]` with `ctx_mask [S,M]`, and / or
/// `cond [S,C]`); errors name the scenes as `name`.
fn scenes_of(
    ctx: Option<TensorView<'_>>,
    ctx_mask: Option<TensorView<'_>>,
    cond: Option<TensorView<'_>>,
    name: &str,
) -> Result<Scenes> {
    let bad = |m: String| Error::data(format!("{name}: {m}"));
    let (ctx, mask, s, m, c) = match ctx {
        Some(t) => {
            let sh = t.shape().to_vec();
            if sh.len() != 3 {
                return Err(bad(format!("tensor `ctx` has shape {sh:?}, expected [S, M, C]")));
            }
            let ctx = as_f32("ctx", &t).map_err(bad)?;
            let mt = ctx_mask.ok_or_else(|| bad("tensor `ctx_mask` [S, M] is missing".into()))?;
            if mt.shape() != [sh[0], sh[1]] {
                return Err(bad(format!(
                    "tensor `ctx_mask` has shape {:?}, expected [{}, {}]",
                    mt.shape(),
                    sh[0],
                    sh[1]
                )));
            }
            (ctx, as_bool("ctx_mask", &mt).map_err(bad)?, sh[0], sh[1], sh[2])
        }
        None => (Vec::new(), Vec::new(), 0, 0, 0),
    };
    let cond = match cond {
        Some(t) => {
            let sh = t.shape().to_vec();
            if sh.len() != 2 || (s > 0 && sh[0] != s) {
                return Err(bad(format!("tensor `cond` has shape {sh:?}, expected [S, C] with S = {s}")));
            }
            Some((as_f32("cond", &t).map_err(bad)?, sh[0]))
        }
        None => None,
    };
    let count = if s > 0 { s } else { cond.as_ref().map_or(0, |c| c.1) };
    if count == 0 {
        return Err(bad("holds neither `ctx` [S, M, C] nor `cond` [S, C]".into()));
    }
    Ok(Scenes { count, tokens: m, features: c, ctx, mask, cond: cond.map(|c| c.0) })
}
