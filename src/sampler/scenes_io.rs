//! Reading scene files for `dmc sample --context FILE` (safetensors: `ctx [S,M,C]`,
//! `ctx_mask [S,M]`, optional `cond [S,C]`).

use std::path::Path;

use safetensors::{Dtype, SafeTensors};

use super::Scenes;
use crate::error::{Error, Result};

fn as_f32(name: &str, t: &safetensors::tensor::TensorView) -> Result<Vec<f32>> {
    let b = t.data();
    let v: Vec<f32> = match t.dtype() {
        Dtype::F32 => b.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect(),
        Dtype::F64 => b.chunks_exact(8).map(|c| f64::from_le_bytes(c.try_into().unwrap()) as f32).collect(),
        Dtype::F16 => b.chunks_exact(2).map(|c| half::f16::from_le_bytes([c[0], c[1]]).to_f32()).collect(),
        d => return Err(Error::data(format!("tensor `{name}` has dtype {d:?}; expected a float type"))),
    };
    if let Some(i) = v.iter().position(|x| !x.is_finite()) {
        return Err(Error::data(format!("tensor `{name}` has a non-finite value at index {i}")));
    }
    Ok(v)
}

fn as_bool(name: &str, t: &safetensors::tensor::TensorView) -> Result<Vec<bool>> {
    let b = t.data();
    Ok(match t.dtype() {
        Dtype::BOOL | Dtype::U8 | Dtype::I8 => b.iter().map(|&x| x != 0).collect(),
        Dtype::I32 | Dtype::U32 | Dtype::F32 => {
            b.chunks_exact(4).map(|c| c.iter().any(|&x| x != 0) && c != [0, 0, 0, 0x80]).collect()
        }
        Dtype::I64 | Dtype::U64 => b.chunks_exact(8).map(|c| c.iter().any(|&x| x != 0)).collect(),
        d => return Err(Error::data(format!("tensor `{name}` has dtype {d:?}; expected bool or integers"))),
    })
}

/// Load scenes from a safetensors file; every problem names the file and tensor.
pub fn load_scenes(path: &Path) -> Result<Scenes> {
    let bytes = crate::limits::read_safetensors(path)?;
    parse_scenes(&bytes, &path.display().to_string())
}

/// Parse the bytes of a scene file; errors name it as `name`.
pub fn parse_scenes(bytes: &[u8], name: &str) -> Result<Scenes> {
    let bad = |m: String| Error::data(format!("{name}: {m}"));
    let st = SafeTensors::deserialize(bytes).map_err(|e| bad(format!("not a safetensors file ({e})")))?;
    let (ctx, mask, s, m, c) = match st.tensor("ctx") {
        Ok(t) => {
            let sh = t.shape().to_vec();
            if sh.len() != 3 {
                return Err(bad(format!("tensor `ctx` has shape {sh:?}, expected [S, M, C]")));
            }
            let ctx = as_f32("ctx", &t).map_err(|e| bad(e.to_string()))?;
            let mt = st.tensor("ctx_mask").map_err(|_| bad("tensor `ctx_mask` [S, M] is missing".into()))?;
            if mt.shape() != [sh[0], sh[1]] {
                return Err(bad(format!(
                    "tensor `ctx_mask` has shape {:?}, expected [{}, {}]",
                    mt.shape(),
                    sh[0],
                    sh[1]
                )));
            }
            (ctx, as_bool("ctx_mask", &mt).map_err(|e| bad(e.to_string()))?, sh[0], sh[1], sh[2])
        }
        Err(_) => (Vec::new(), Vec::new(), 0, 0, 0),
    };
    let cond = match st.tensor("cond") {
        Ok(t) => {
            let sh = t.shape().to_vec();
            if sh.len() != 2 || (s > 0 && sh[0] != s) {
                return Err(bad(format!("tensor `cond` has shape {sh:?}, expected [S, C] with S = {s}")));
            }
            Some((as_f32("cond", &t).map_err(|e| bad(e.to_string()))?, sh[0]))
        }
        Err(_) => None,
    };
    let count = if s > 0 { s } else { cond.as_ref().map_or(0, |c| c.1) };
    if count == 0 {
        return Err(bad("holds neither `ctx` [S, M, C] nor `cond` [S, C]".into()));
    }
    Ok(Scenes { count, tokens: m, features: c, ctx, mask, cond: cond.map(|c| c.0) })
}
