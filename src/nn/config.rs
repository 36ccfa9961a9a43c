//! Architecture configurations and the tensor names and shapes they imply (SPEC §2).

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};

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
    /// SPEC §2 `mlp`.
    Mlp(MlpConfig),
    /// SPEC §2 `transformer`.
    Transformer(TransformerConfig),
}

/// SPEC §2 mlp: D, hidden H, blocks B, ratio r, optional global condition C, optional K labels.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MlpConfig {
    pub dim: usize,
    pub hidden: usize,
    pub blocks: usize,
    #[serde(default = "default_mlp_ratio")]
    pub ratio: usize,
    #[serde(default = "default_time_dim")]
    pub time_dim: usize,
    #[serde(default)]
    pub cond_dim: Option<usize>,
    #[serde(default)]
    pub labels: Option<usize>,
}

/// SPEC §2 transformer: D in P tokens, width W, heads h, layers N, ratio r, context C x Ne layers.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TransformerConfig {
    pub dim: usize,
    pub tokens: usize,
    pub width: usize,
    pub heads: usize,
    pub layers: usize,
    #[serde(default = "default_tf_ratio")]
    pub ratio: usize,
    #[serde(default = "default_time_dim")]
    pub time_dim: usize,
    /// Feature width of a context token; `None` means no context (no cross-attention).
    #[serde(default)]
    pub ctx_dim: Option<usize>,
    #[serde(default)]
    pub ctx_layers: usize,
    #[serde(default)]
    pub labels: Option<usize>,
}

impl ArchConfig {
    /// The data dimension D.
    pub fn dim(&self) -> usize {
        match self {
            ArchConfig::Mlp(c) => c.dim,
            ArchConfig::Transformer(c) => c.dim,
        }
    }
    /// The number of labels K of a conditional model (`None`: no label embedding).
    pub fn labels(&self) -> Option<usize> {
        match self {
            ArchConfig::Mlp(c) => c.labels,
            ArchConfig::Transformer(c) => c.labels,
        }
    }
    /// Width of the global condition (mlp `cond_proj`), if any.
    pub fn cond_dim(&self) -> Option<usize> {
        match self {
            ArchConfig::Mlp(c) => c.cond_dim,
            ArchConfig::Transformer(_) => None,
        }
    }
    /// Feature width of context tokens (transformer cross-attention), if any.
    pub fn ctx_dim(&self) -> Option<usize> {
        match self {
            ArchConfig::Mlp(_) => None,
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
                if let Some(v) = c.labels {
                    pos("labels", v)?;
                }
            }
        }
        Ok(())
    }

    /// Every weight tensor the architecture has, with its shape, in SPEC §2 naming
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
        assert!(ArchConfig::Mlp(c).validate().is_ok());
    }
}
