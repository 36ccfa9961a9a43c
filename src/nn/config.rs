//! Architecture configurations and the tensor names and shapes they imply (docs/formats.md, "Model files").

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};

pub use super::unet1d::config::Unet1dConfig;

/// Largest width, dimension, ratio or label count an architecture may name.
pub const MAX_SIZE: usize = 1 << 24;
/// Largest number of blocks or layers.
pub const MAX_DEPTH: usize = 1 << 16;

fn default_time_dim() -> usize {
    64
}
fn default_mlp_ratio() -> usize {
    2
}
fn default_tf_ratio() -> usize {
    4
}

/// The denoiser architecture, stored as `arch` in the model file's `dmc` metadata.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "lowercase")]
pub enum ArchConfig {
    /// The `mlp` of docs/formats.md, "Model files".
    Mlp(MlpConfig),
    /// The `transformer` of docs/formats.md, "Model files".
    Transformer(TransformerConfig),
    /// The `unet1d` of docs/formats.md, "unet1d".
    Unet1d(Unet1dConfig),
}

/// The mlp (docs/formats.md, "Model files"): D, hidden H, blocks B, ratio r, optional global condition C,
/// optional K labels.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MlpConfig {
    /// Data dimension D.
    pub dim: usize,
    /// Hidden width H.
    pub hidden: usize,
    /// Number of residual blocks B.
    pub blocks: usize,
    /// The blocks' expansion ratio r (inner width rH).
    #[serde(default = "default_mlp_ratio")]
    pub ratio: usize,
    /// Width E of the sinusoidal time embedding (even).
    #[serde(default = "default_time_dim")]
    pub time_dim: usize,
    /// Width C of a global condition per row (`cond_proj`); `None`: none.
    #[serde(default)]
    pub cond_dim: Option<usize>,
    /// Number K of labels of a conditional model (`label_emb`, K + 1 rows); `None`: no labels.
    #[serde(default)]
    pub labels: Option<usize>,
}

/// The transformer (docs/formats.md, "Model files"): D in P tokens, width W, heads h, layers N, ratio r,
/// context C x Ne layers.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TransformerConfig {
    /// Data dimension D.
    pub dim: usize,
    /// Number of data tokens P (D splits into P chunks of D / P numbers).
    pub tokens: usize,
    /// Token width W.
    pub width: usize,
    /// Attention heads h (W splits evenly among them).
    pub heads: usize,
    /// Number of denoiser layers N.
    pub layers: usize,
    /// The feed-forward expansion ratio r (inner width rW).
    #[serde(default = "default_tf_ratio")]
    pub ratio: usize,
    /// Width E of the sinusoidal time embedding (even).
    #[serde(default = "default_time_dim")]
    pub time_dim: usize,
    /// Feature width of a context token; `None` means no context (no cross-attention).
    #[serde(default)]
    pub ctx_dim: Option<usize>,
    /// Number of context encoder layers Ne.
    #[serde(default)]
    pub ctx_layers: usize,
    /// Width of a global condition per row, added to the time token through `cond_proj`;
    /// `None` means none (and the key is left out of the file, so older files read the same).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub cond_dim: Option<usize>,
    /// Number K of labels of a conditional model (`label_emb`, K + 1 rows); `None`: no labels.
    #[serde(default)]
    pub labels: Option<usize>,
}

impl ArchConfig {
    /// The data dimension D.
    pub fn dim(&self) -> usize {
        match self {
            ArchConfig::Mlp(c) => c.dim,
            ArchConfig::Transformer(c) => c.dim,
            ArchConfig::Unet1d(c) => c.dim,
        }
    }
    /// The number of labels K of a conditional model (`None`: no label embedding).
    pub fn labels(&self) -> Option<usize> {
        match self {
            ArchConfig::Mlp(c) => c.labels,
            ArchConfig::Transformer(c) => c.labels,
            ArchConfig::Unet1d(c) => c.labels,
        }
    }
    /// Width of the global condition (`cond_proj`: added to the mlp's hidden state or the
    /// transformer's time token), if any.
    pub fn cond_dim(&self) -> Option<usize> {
        match self {
            ArchConfig::Mlp(c) => c.cond_dim,
            ArchConfig::Transformer(c) => c.cond_dim,
            ArchConfig::Unet1d(c) => c.cond_dim,
        }
    }
    /// Feature width of context tokens (transformer cross-attention), if any.
    pub fn ctx_dim(&self) -> Option<usize> {
        match self {
            ArchConfig::Mlp(_) | ArchConfig::Unet1d(_) => None,
            ArchConfig::Transformer(c) => c.ctx_dim,
        }
    }

    /// Check the sizes are usable: every size positive, heads divide the width, tokens divide D,
    /// the time embedding width even.
    pub fn validate(&self) -> Result<()> {
        let pos = |name: &str, v: usize| {
            if v == 0 {
                Err(Error::invalid(format!("arch.{name} must be at least 1")))
            } else {
                Ok(())
            }
        };
        let even_time = |e: usize| {
            if e == 0 || e % 2 != 0 {
                Err(Error::invalid(format!("arch.time_dim must be a positive even number, got {e}")))
            } else {
                Ok(())
            }
        };
        match self {
            ArchConfig::Mlp(c) => {
                pos("dim", c.dim)?;
                pos("hidden", c.hidden)?;
                pos("ratio", c.ratio)?;
                even_time(c.time_dim)?;
                if let Some(v) = c.cond_dim {
                    pos("cond_dim", v)?;
                }
                if let Some(v) = c.labels {
                    pos("labels", v)?;
                }
            }
            ArchConfig::Transformer(c) => {
                pos("dim", c.dim)?;
                pos("tokens", c.tokens)?;
                pos("width", c.width)?;
                pos("heads", c.heads)?;
                pos("ratio", c.ratio)?;
                even_time(c.time_dim)?;
                if c.dim % c.tokens != 0 {
                    return Err(Error::invalid(format!(
                        "arch.tokens = {} must divide arch.dim = {}",
                        c.tokens, c.dim
                    )));
                }
                if c.width % c.heads != 0 {
                    return Err(Error::invalid(format!(
                        "arch.heads = {} must divide arch.width = {}",
                        c.heads, c.width
                    )));
                }
                if let Some(v) = c.ctx_dim {
                    pos("ctx_dim", v)?;
                } else if c.ctx_layers > 0 {
                    return Err(Error::invalid("arch.ctx_layers > 0 needs arch.ctx_dim"));
                }
                if let Some(v) = c.cond_dim {
                    pos("cond_dim", v)?;
                }
                if let Some(v) = c.labels {
                    pos("labels", v)?;
                }
            }
            ArchConfig::Unet1d(c) => c.validate()?,
        }
        self.check_sizes()
    }

    /// Every size at most [`MAX_SIZE`], blocks / layers at most [`MAX_DEPTH`], and the weights
    /// within the memory budget, so no product of sizes wraps and no weight buffer is larger
    /// than the machine (docs/reliability.md, "Counts from outside").
    fn check_sizes(&self) -> Result<()> {
        type Named<'a> = Vec<(&'a str, usize)>;
        let (sizes, depths): (Named, Named) = match self {
            ArchConfig::Mlp(c) => (
                vec![
                    ("dim", c.dim),
                    ("hidden", c.hidden),
                    ("ratio", c.ratio),
                    ("time_dim", c.time_dim),
                    ("cond_dim", c.cond_dim.unwrap_or(0)),
                    ("labels", c.labels.unwrap_or(0)),
                ],
                vec![("blocks", c.blocks)],
            ),
            ArchConfig::Transformer(c) => (
                vec![
                    ("dim", c.dim),
                    ("tokens", c.tokens),
                    ("width", c.width),
                    ("heads", c.heads),
                    ("ratio", c.ratio),
                    ("time_dim", c.time_dim),
                    ("ctx_dim", c.ctx_dim.unwrap_or(0)),
                    ("cond_dim", c.cond_dim.unwrap_or(0)),
                    ("labels", c.labels.unwrap_or(0)),
                ],
                vec![("layers", c.layers), ("ctx_layers", c.ctx_layers)],
            ),
            ArchConfig::Unet1d(c) => c.sizes(),
        };
        for (name, v) in sizes {
            if v > MAX_SIZE {
                return Err(Error::invalid(format!("arch.{name} = {v} is more than {MAX_SIZE}")));
            }
        }
        for (name, v) in depths {
            if v > MAX_DEPTH {
                return Err(Error::invalid(format!("arch.{name} = {v} is more than {MAX_DEPTH}")));
            }
        }
        let n = self.parameter_count();
        crate::limits::check_memory(&format!("the architecture's {n} weights"), n.checked_mul(4))
    }

    /// The number of weights (all of [`ArchConfig::expected_tensors`]), computed without listing
    /// them; exact in u128 for sizes within [`MAX_SIZE`] and [`MAX_DEPTH`].
    pub fn parameter_count(&self) -> u128 {
        let lin = |o: usize, i: usize| o as u128 * i as u128 + o as u128;
        match self {
            ArchConfig::Mlp(c) => {
                let (h, r) = (c.hidden, c.ratio as u128 * c.hidden as u128);
                let block = 2 * h as u128 + lin(h, h) + r * h as u128 + r + h as u128 * r + h as u128;
                lin(h, c.time_dim)
                    + lin(h, h)
                    + lin(h, c.dim)
                    + c.cond_dim.map_or(0, |cd| lin(h, cd))
                    + c.labels.map_or(0, |k| (k as u128 + 1) * h as u128)
                    + c.blocks as u128 * block
                    + 2 * h as u128
                    + lin(c.dim, h)
            }
            ArchConfig::Transformer(c) => {
                let w = c.width;
                let wu = w as u128;
                let p = c.dim / c.tokens.max(1);
                let r = c.ratio as u128 * wu;
                let attn = 4 * lin(w, w);
                let mlp = r * wu + r + wu * r + wu;
                let ctx = c.ctx_dim.map_or(0, |cd| lin(w, cd) + c.ctx_layers as u128 * (attn + 4 * wu + mlp));
                let cross = if c.ctx_dim.is_some() { attn + 2 * wu } else { 0 };
                lin(w, c.time_dim)
                    + lin(w, w)
                    + c.labels.map_or(0, |k| (k as u128 + 1) * wu)
                    + lin(w, p)
                    + c.tokens as u128 * wu
                    + ctx
                    + c.layers as u128 * (attn + 2 * wu + cross + 2 * wu + mlp)
                    + 2 * wu
                    + lin(p, w)
            }
            ArchConfig::Unet1d(c) => {
                c.expected_tensors().iter().map(|(_, s)| s.iter().map(|&d| d as u128).product::<u128>()).sum()
            }
        }
    }

    /// Every weight tensor the architecture has, with its shape, named as in docs/formats.md, "Model files"
    /// (`Linear` as `name.weight [out,in]` + `name.bias [out]`, `LayerNorm` as `.weight`/`.bias`).
    pub fn expected_tensors(&self) -> Vec<(String, Vec<usize>)> {
        let mut v: Vec<(String, Vec<usize>)> = Vec::new();
        let lin = |v: &mut Vec<(String, Vec<usize>)>, name: &str, out: usize, inp: usize| {
            v.push((format!("{name}.weight"), vec![out, inp]));
            v.push((format!("{name}.bias"), vec![out]));
        };
        let ln = |v: &mut Vec<(String, Vec<usize>)>, name: &str, w: usize| {
            v.push((format!("{name}.weight"), vec![w]));
            v.push((format!("{name}.bias"), vec![w]));
        };
        match self {
            ArchConfig::Mlp(c) => {
                let h = c.hidden;
                lin(&mut v, "time.l1", h, c.time_dim);
                lin(&mut v, "time.l2", h, h);
                lin(&mut v, "in_proj", h, c.dim);
                if let Some(cd) = c.cond_dim {
                    lin(&mut v, "cond_proj", h, cd);
                }
                if let Some(k) = c.labels {
                    v.push(("label_emb.weight".into(), vec![k + 1, h]));
                }
                for i in 0..c.blocks {
                    ln(&mut v, &format!("blocks.{i}.ln"), h);
                    lin(&mut v, &format!("blocks.{i}.t"), h, h);
                    lin(&mut v, &format!("blocks.{i}.l1"), c.ratio * h, h);
                    lin(&mut v, &format!("blocks.{i}.l2"), h, c.ratio * h);
                }
                ln(&mut v, "out_ln", h);
                lin(&mut v, "out_proj", c.dim, h);
            }
            ArchConfig::Transformer(c) => {
                let w = c.width;
                let p = c.dim / c.tokens.max(1);
                lin(&mut v, "time.l1", w, c.time_dim);
                lin(&mut v, "time.l2", w, w);
                if let Some(k) = c.labels {
                    v.push(("label_emb.weight".into(), vec![k + 1, w]));
                }
                if let Some(cd) = c.cond_dim {
                    lin(&mut v, "cond_proj", w, cd);
                }
                lin(&mut v, "tok_in", w, p);
                v.push(("pos_emb".into(), vec![c.tokens, w]));
                let attn = |v: &mut Vec<(String, Vec<usize>)>, pre: &str| {
                    for n in ["q", "k", "v", "o"] {
                        v.push((format!("{pre}.{n}.weight"), vec![w, w]));
                        v.push((format!("{pre}.{n}.bias"), vec![w]));
                    }
                };
                if let Some(cd) = c.ctx_dim {
                    lin(&mut v, "ctx_in", w, cd);
                    for i in 0..c.ctx_layers {
                        attn(&mut v, &format!("ctx_layers.{i}.attn"));
                        ln(&mut v, &format!("ctx_layers.{i}.ln1"), w);
                        ln(&mut v, &format!("ctx_layers.{i}.ln2"), w);
                        lin(&mut v, &format!("ctx_layers.{i}.mlp.l1"), c.ratio * w, w);
                        lin(&mut v, &format!("ctx_layers.{i}.mlp.l2"), w, c.ratio * w);
                    }
                }
                for i in 0..c.layers {
                    attn(&mut v, &format!("layers.{i}.self_attn"));
                    ln(&mut v, &format!("layers.{i}.ln1"), w);
                    if c.ctx_dim.is_some() {
                        attn(&mut v, &format!("layers.{i}.cross_attn"));
                        ln(&mut v, &format!("layers.{i}.ln2"), w);
                    }
                    ln(&mut v, &format!("layers.{i}.ln3"), w);
                    lin(&mut v, &format!("layers.{i}.mlp.l1"), c.ratio * w, w);
                    lin(&mut v, &format!("layers.{i}.mlp.l2"), w, c.ratio * w);
                }
                ln(&mut v, "out_ln", w);
                lin(&mut v, "tok_out", p, w);
            }
            ArchConfig::Unet1d(c) => return c.expected_tensors(),
        }
        v
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn json_roundtrip_and_names() {
        let a = ArchConfig::Transformer(TransformerConfig {
            dim: 160,
            tokens: 20,
            width: 128,
            heads: 4,
            layers: 2,
            ratio: 4,
            time_dim: 64,
            ctx_dim: Some(8),
            ctx_layers: 1,
            cond_dim: None,
            labels: None,
        });
        let s = serde_json::to_string(&a).unwrap();
        assert!(s.contains("\"kind\":\"transformer\"") && s.contains("\"heads\":4"));
        assert_eq!(serde_json::from_str::<ArchConfig>(&s).unwrap(), a);
        let names = a.expected_tensors();
        assert!(names.iter().any(|(n, s)| n == "layers.1.cross_attn.o.weight" && s == &vec![128, 128]));
        assert!(names.iter().any(|(n, s)| n == "tok_out.weight" && s == &vec![8, 128]));
    }

    #[test]
    fn validate_rejects_bad_sizes() {
        let mut c =
            MlpConfig { dim: 2, hidden: 8, blocks: 1, ratio: 2, time_dim: 63, cond_dim: None, labels: None };
        assert!(ArchConfig::Mlp(c.clone()).validate().unwrap_err().to_string().contains("time_dim"));
        c.time_dim = 64;
        assert!(ArchConfig::Mlp(c.clone()).validate().is_ok());
        let mut big = c.clone();
        big.ratio = 1152921504606846978;
        assert!(ArchConfig::Mlp(big).validate().unwrap_err().to_string().contains("arch.ratio"));
        let mut deep = c;
        deep.blocks = 1 << 40;
        assert!(ArchConfig::Mlp(deep).validate().unwrap_err().to_string().contains("arch.blocks"));
    }

    #[test]
    fn parameter_count_matches_the_tensor_list() {
        let mlp = ArchConfig::Mlp(MlpConfig {
            dim: 6,
            hidden: 8,
            blocks: 2,
            ratio: 3,
            time_dim: 16,
            cond_dim: Some(4),
            labels: Some(3),
        });
        let tf = ArchConfig::Transformer(TransformerConfig {
            dim: 12,
            tokens: 3,
            width: 8,
            heads: 2,
            layers: 2,
            ratio: 2,
            time_dim: 16,
            ctx_dim: Some(5),
            ctx_layers: 1,
            cond_dim: None,
            labels: Some(2),
        });
        for a in [mlp, tf] {
            let listed: usize = a.expected_tensors().iter().map(|(_, s)| s.iter().product::<usize>()).sum();
            assert_eq!(a.parameter_count(), listed as u128, "{a:?}");
        }
    }
}
