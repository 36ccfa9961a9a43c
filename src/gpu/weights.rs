//! The model's weights packed for the device (names and shapes: docs/formats.md, "Model files"): GEMM weight
//! matrices in one buffer (f32 or f16), biases, LayerNorm parameters, embeddings and tables in another, and
//! per architecture the offsets of every layer ([`Net`]).

use crate::error::{Error, Result};
use crate::nn::config::ArchConfig;
use crate::nn::layers::{Linear, Time, TimeEmbed};
use crate::nn::mlp::{Mlp, MlpBlock};
use crate::nn::transformer::{
    Attention, ContextEncoder, CrossAttention, DecoderLayer, EncoderLayer, FeedForward, Transformer,
};

use crate::nn::ops::{self, Params};
use crate::tensor::Weights;

use super::ops::ATTENTION_MAX_HEAD;

mod unet;
pub(super) use unet::UnetNet;

/// A Linear layer: `w` an element offset into the GEMM weight buffer (f32 or f16 by precision),
/// `b` into the f32 parameter buffer.
#[derive(Clone, Copy, Debug)]
pub struct Lin {
    pub(super) w: u32,
    pub(super) b: u32,
    pub(super) out: usize,
    pub(super) inp: usize,
}

impl ops::Linear for Lin {
    fn inp(&self) -> usize {
        self.inp
    }
    fn out(&self) -> usize {
        self.out
    }

    /// Layers whose weight rows and biases lie one after another in the packed buffers (as
    /// [`Packer`] stacks an attention's q|k|v and k|v) are one layer.
    fn stacked(parts: &[&Self]) -> Option<Self> {
        let (first, inp) = (parts.first()?, parts[0].inp);
        let (mut w, mut b) = (first.w, first.b);
        for p in parts {
            if p.inp != inp || p.w != w || p.b != b {
                return None;
            }
            w += (p.out * inp) as u32;
            b += p.out as u32;
        }
        Some(Lin { w: first.w, b: first.b, out: parts.iter().map(|p| p.out).sum(), inp })
    }
}

impl Lin {
    /// The `n` layers of equal width stacked in this one.
    fn split(self, n: usize) -> Vec<Lin> {
        let out = self.out / n;
        (0..n)
            .map(|i| Lin {
                w: self.w + (i * out * self.inp) as u32,
                b: self.b + (i * out) as u32,
                out,
                inp: self.inp,
            })
            .collect()
    }
}

/// The GPU's parameter types ([`Params`]): offsets into the packed weight buffers.
#[derive(Clone, Copy, Debug)]
pub struct Gpu;

impl Params for Gpu {
    type Lin = Lin;
    type Norm = Ln;
    /// The table's offset in the f32 parameter buffer.
    type Emb = u32;
    type Conv = Cnv;
}

/// A Conv1d or ConvTranspose1d in the f32 parameter buffer: the offsets of its weight (in
/// PyTorch's layout for the kind) and bias.
#[derive(Clone, Copy, Debug)]
pub struct Cnv {
    pub(super) w: u32,
    pub(super) b: u32,
    pub(super) inp: usize,
    pub(super) out: usize,
    pub(super) kernel: usize,
}

impl ops::Conv for Cnv {
    fn inp(&self) -> usize {
        self.inp
    }
    fn out(&self) -> usize {
        self.out
    }
    fn kernel(&self) -> usize {
        self.kernel
    }
}

/// A LayerNorm in the packed weight buffer.
#[derive(Clone, Copy, Debug)]
pub struct Ln {
    pub(super) g: u32,
    pub(super) b: u32,
}

struct Packer<'a> {
    w: &'a Weights,
    /// Biases, LayerNorm parameters, embeddings and tables (always f32).
    data: Vec<f32>,
    /// GEMM weight matrices (uploaded as f32 or f16).
    mats: Vec<f32>,
}

/// Append `v` to `buf` at a 4-element boundary (so the GEMM can read weight rows as vec4).
fn put_aligned(buf: &mut Vec<f32>, v: &[f32]) -> u32 {
    buf.resize(buf.len().next_multiple_of(4), 0.0);
    let off = buf.len() as u32;
    buf.extend_from_slice(v);
    off
}

impl Packer<'_> {
    fn put(&mut self, v: &[f32]) -> u32 {
        put_aligned(&mut self.data, v)
    }
    fn put_mat(&mut self, v: &[f32]) -> u32 {
        put_aligned(&mut self.mats, v)
    }
    fn get(&self, name: &str, shape: &[usize]) -> Result<&[f32]> {
        let t = self
            .w
            .get(name)
            .ok_or_else(|| Error::model(format!("tensor `{name}` is missing (expected shape {shape:?})")))?;
        if t.shape != shape {
            return Err(Error::model(format!("tensor `{name}` has shape {:?}, expected {shape:?}", t.shape)));
        }
        Ok(&t.data)
    }
    fn tensor(&mut self, name: &str, shape: &[usize]) -> Result<u32> {
        let v = self.get(name, shape)?.to_vec();
        Ok(self.put(&v))
    }
    fn lin(&mut self, name: &str, out: usize, inp: usize) -> Result<Lin> {
        let v = self.get(&format!("{name}.weight"), &[out, inp])?.to_vec();
        let w = self.put_mat(&v);
        let b = self.tensor(&format!("{name}.bias"), &[out])?;
        Ok(Lin { w, b, out, inp })
    }
    /// Several Linear layers of the same input stacked into one (fused q|k|v, k|v).
    fn stacked(&mut self, names: &[String], out: usize, inp: usize) -> Result<Lin> {
        let mut w = Vec::new();
        let mut b = Vec::new();
        for n in names {
            w.extend_from_slice(self.get(&format!("{n}.weight"), &[out, inp])?);
        }
        for n in names {
            b.extend_from_slice(self.get(&format!("{n}.bias"), &[out])?);
        }
        Ok(Lin { w: self.put_mat(&w), b: self.put(&b), out: out * names.len(), inp })
    }
    fn ln(&mut self, name: &str, dim: usize) -> Result<Ln> {
        Ok(Ln {
            g: self.tensor(&format!("{name}.weight"), &[dim])?,
            b: self.tensor(&format!("{name}.bias"), &[dim])?,
        })
    }
}

/// The mlp on the device: its layers (the network itself is `nn::mlp`, written once) and the
/// host copies its per-step tables are computed from.
pub(super) struct MlpNet {
    pub(super) net: Mlp<Gpu>,
    /// CPU time path: `blocks.i.t` and the biases folded into the per-step tables.
    pub(super) block_t: Vec<Linear<f32>>,
    pub(super) in_bias: Vec<f32>,
    pub(super) ln_bias: Vec<Vec<f32>>,
}

pub(super) enum Net {
    Mlp(Box<MlpNet>),
    /// The transformer; its `pos_emb` is packed as the `[P, W]` table `tok_in.bias + pos_emb`,
    /// which [`crate::nn::ops::Ops::linear_pos`] adds as the GEMM's bias.
    Tf(Box<Transformer<Gpu>>),
    Unet(Box<UnetNet>),
}

/// The packed weights of `arch` (validated: names, shapes).
pub(super) struct Packed {
    pub(super) net: Net,
    pub(super) time: TimeEmbed<f32>,
    /// Biases, LayerNorm parameters, embeddings and tables (f32).
    pub(super) data: Vec<f32>,
    /// GEMM weight matrices (uploaded as f32 or f16).
    pub(super) mats: Vec<f32>,
}

/// Pack `weights` of `arch` for the device.
pub(super) fn pack(arch: &ArchConfig, weights: &Weights) -> Result<Packed> {
    let mut pk = Packer { w: weights, data: Vec::new(), mats: Vec::new() };
    let (net, time) = match arch {
        ArchConfig::Mlp(c) => {
            let h = c.hidden;
            let rh = c.ratio * h;
            let mut layers = Vec::new();
            let mut block_t = Vec::new();
            let mut ln_bias = Vec::new();
            for i in 0..c.blocks {
                let n = |s: &str| format!("blocks.{i}.{s}");
                layers.push((pk.ln(&n("ln"), h)?, pk.lin(&n("l1"), rh, h)?, pk.lin(&n("l2"), h, rh)?));
                block_t.push(Linear::load(weights, &n("t"), h, h)?);
                ln_bias.push(pk.get(&format!("{}.bias", n("ln")), &[h])?.to_vec());
            }
            let in_proj = pk.lin("in_proj", h, c.dim)?;
            let cond_proj = c.cond_dim.map(|cd| pk.lin("cond_proj", h, cd)).transpose()?;
            let label_emb = c.labels.map(|k| pk.tensor("label_emb.weight", &[k + 1, h])).transpose()?;
            let out_ln = pk.ln("out_ln", h)?;
            let out_proj = pk.lin("out_proj", c.dim, h)?;
            // the time path last: the device reads it only through the per-step tables
            let time = Time { l1: pk.lin("time.l1", h, c.time_dim)?, l2: pk.lin("time.l2", h, h)? };
            let mut blocks = Vec::new();
            for (i, (ln, l1, l2)) in layers.into_iter().enumerate() {
                blocks.push(MlpBlock { ln, t: pk.lin(&format!("blocks.{i}.t"), h, h)?, l1, l2 });
            }
            let net = Mlp { cfg: c.clone(), time, in_proj, cond_proj, label_emb, blocks, out_ln, out_proj };
            let net = MlpNet { net, block_t, in_bias: pk.get("in_proj.bias", &[h])?.to_vec(), ln_bias };
            (Net::Mlp(Box::new(net)), TimeEmbed::load(weights, c.time_dim, h)?)
        }
        ArchConfig::Unet1d(c) => {
            let u = unet::pack(&mut pk, c, weights)?;
            // the engine's time path of the other architectures; the unet's tables come from `host`
            let time = Time { l1: u.host.time.l1.clone(), l2: u.host.time.l2.clone() };
            (Net::Unet(Box::new(u)), time)
        }
        ArchConfig::Transformer(c) => {
            let (w, r, p) = (c.width, c.ratio, c.dim / c.tokens);
            if w / c.heads > ATTENTION_MAX_HEAD {
                return Err(Error::Gpu(format!(
                    "attention heads of width {} exceed the GPU kernel's {ATTENTION_MAX_HEAD}",
                    w / c.heads
                )));
            }
            let heads = c.heads;
            // q|k|v stacked, so that a self-attention projects with one GEMM ([`Lin::stacked`])
            let attn = |pk: &mut Packer, pre: &str| -> Result<Attention<Gpu>> {
                let names: Vec<String> = ["q", "k", "v"].iter().map(|n| format!("{pre}.{n}")).collect();
                let [q, k, v] = pk.stacked(&names, w, w)?.split(3)[..] else { unreachable!() };
                Ok(Attention { q, k, v, o: pk.lin(&format!("{pre}.o"), w, w)?, heads })
            };
            let mlp = |pk: &mut Packer, pre: &str| -> Result<FeedForward<Gpu>> {
                Ok(FeedForward {
                    l1: pk.lin(&format!("{pre}.l1"), r * w, w)?,
                    l2: pk.lin(&format!("{pre}.l2"), w, r * w)?,
                })
            };
            let tok_in = pk.lin("tok_in", w, p)?;
            let tb = pk.get("tok_in.bias", &[w])?.to_vec();
            let pe = pk.get("pos_emb", &[c.tokens, w])?.to_vec();
            let table: Vec<f32> = (0..c.tokens * w).map(|i| tb[i % w] + pe[i]).collect();
            let pos_emb = pk.put(&table);
            let label_emb = c.labels.map(|k| pk.tensor("label_emb.weight", &[k + 1, w])).transpose()?;
            let cond_proj = c.cond_dim.map(|cd| pk.lin("cond_proj", w, cd)).transpose()?;
            let ctx = match c.ctx_dim {
                Some(cd) => {
                    let ctx_in = pk.lin("ctx_in", w, cd)?;
                    let mut layers = Vec::new();
                    for i in 0..c.ctx_layers {
                        let n = |s: &str| format!("ctx_layers.{i}.{s}");
                        layers.push(EncoderLayer {
                            ln1: pk.ln(&n("ln1"), w)?,
                            attn: attn(&mut pk, &n("attn"))?,
                            ln2: pk.ln(&n("ln2"), w)?,
                            mlp: mlp(&mut pk, &n("mlp"))?,
                        });
                    }
                    Some(ContextEncoder { ctx_in, layers })
                }
                None => None,
            };
            let mut layers = Vec::new();
            for i in 0..c.layers {
                let n = |s: &str| format!("layers.{i}.{s}");
                let cross = match c.ctx_dim {
                    Some(_) => {
                        let ln2 = pk.ln(&n("ln2"), w)?;
                        let q = pk.lin(&n("cross_attn.q"), w, w)?;
                        // k|v stacked: the engine projects a scene's keys and values with one GEMM
                        let kv = pk.stacked(&[n("cross_attn.k"), n("cross_attn.v")], w, w)?;
                        let [k, v] = kv.split(2)[..] else { unreachable!() };
                        let o = pk.lin(&n("cross_attn.o"), w, w)?;
                        Some(CrossAttention { attn: Attention { q, k, v, o, heads }, ln2 })
                    }
                    None => None,
                };
                layers.push(DecoderLayer {
                    ln1: pk.ln(&n("ln1"), w)?,
                    self_attn: attn(&mut pk, &n("self_attn"))?,
                    cross,
                    ln3: pk.ln(&n("ln3"), w)?,
                    mlp: mlp(&mut pk, &n("mlp"))?,
                });
            }
            let out_ln = pk.ln("out_ln", w)?;
            let tok_out = pk.lin("tok_out", p, w)?;
            // the time path last: the device reads it only through the per-step tables
            let time = Time { l1: pk.lin("time.l1", w, c.time_dim)?, l2: pk.lin("time.l2", w, w)? };
            let net = Transformer {
                cfg: c.clone(),
                time,
                label_emb,
                cond_proj,
                tok_in,
                pos_emb,
                ctx,
                layers,
                out_ln,
                tok_out,
            };
            (Net::Tf(Box::new(net)), TimeEmbed::load(weights, c.time_dim, w)?)
        }
    };
    Ok(Packed { net, time, data: pk.data, mats: pk.mats })
}

#[cfg(test)]
mod tests {
    use super::Lin;
    use crate::nn::ops::Linear;

    #[test]
    fn only_layers_packed_one_after_another_stack() {
        let q = Lin { w: 16, b: 4, out: 4, inp: 3 };
        let k = Lin { w: 28, b: 8, out: 4, inp: 3 };
        let v = Lin { w: 40, b: 12, out: 4, inp: 3 };
        let qkv = Lin::stacked(&[&q, &k, &v]).expect("adjacent layers stack");
        assert_eq!((qkv.w, qkv.b, qkv.out, qkv.inp), (16, 4, 12, 3));
        let parts = qkv.split(3);
        assert!(parts.iter().zip([q, k, v]).all(|(a, b)| (a.w, a.b, a.out) == (b.w, b.b, b.out)));
        // a gap in the weights or the biases, another input width, another order: apart
        assert!(Lin::stacked(&[&q, &Lin { w: 32, ..k }]).is_none());
        assert!(Lin::stacked(&[&q, &Lin { b: 12, ..k }]).is_none());
        assert!(Lin::stacked(&[&q, &Lin { inp: 4, ..k }]).is_none());
        assert!(Lin::stacked(&[&k, &q]).is_none());
        assert!(Lin::stacked(&[]).is_none());
    }
}
