//! Named parameters of the CPU engine (names of docs/formats.md, "Model files", in
//! `ArchConfig::expected_tensors()` order) and the gradient store [`Grads`], a zeroed mirror of the network's
//! layer structs, so that every backward routine writes the gradient of a layer into the same-shaped layer.

use crate::error::{Error, Result};
use crate::tensor::{Tensor, Weights};

use super::cpu_ops::Cpu;
use super::denoiser::{Denoiser, Net};
use super::layers::{LayerNorm, Linear, TimeEmbed};
use super::mlp::{Mlp, MlpBlock};
use super::scalar::Scalar;
use super::transformer::{
    Attention, ContextEncoder, CrossAttention, DecoderLayer, EncoderLayer, FeedForward, Transformer,
};

/// One walker per borrow kind (`&` and `&mut`), generated from one body so the two cannot drift:
/// each layer pushes `(name, tensor)` for its parameters in `expected_tensors()` order.
macro_rules! walkers {
    ($walk:ident $(, $m:tt)?) => {
        impl<F: Scalar> Linear<F> {
            pub(crate) fn $walk<'a>(&'a $($m)? self, name: &str, out: &mut Vec<(String, &'a $($m)? Vec<F>)>) {
                out.push((format!("{name}.weight"), &$($m)? self.weight));
                out.push((format!("{name}.bias"), &$($m)? self.bias));
            }
        }
        impl<F: Scalar> LayerNorm<F> {
            pub(crate) fn $walk<'a>(&'a $($m)? self, name: &str, out: &mut Vec<(String, &'a $($m)? Vec<F>)>) {
                out.push((format!("{name}.weight"), &$($m)? self.weight));
                out.push((format!("{name}.bias"), &$($m)? self.bias));
            }
        }
        impl<F: Scalar> TimeEmbed<F> {
            fn $walk<'a>(&'a $($m)? self, out: &mut Vec<(String, &'a $($m)? Vec<F>)>) {
                self.l1.$walk("time.l1", out);
                self.l2.$walk("time.l2", out);
            }
        }
        impl<F: Scalar> Attention<Cpu<F>> {
            pub(crate) fn $walk<'a>(&'a $($m)? self, pre: &str, out: &mut Vec<(String, &'a $($m)? Vec<F>)>) {
                self.q.$walk(&format!("{pre}.q"), out);
                self.k.$walk(&format!("{pre}.k"), out);
                self.v.$walk(&format!("{pre}.v"), out);
                self.o.$walk(&format!("{pre}.o"), out);
            }
        }
        impl<F: Scalar> FeedForward<Cpu<F>> {
            fn $walk<'a>(&'a $($m)? self, pre: &str, out: &mut Vec<(String, &'a $($m)? Vec<F>)>) {
                self.l1.$walk(&format!("{pre}.l1"), out);
                self.l2.$walk(&format!("{pre}.l2"), out);
            }
        }
        impl<F: Scalar> Mlp<Cpu<F>> {
            fn $walk<'a>(&'a $($m)? self, out: &mut Vec<(String, &'a $($m)? Vec<F>)>) {
                self.time.$walk(out);
                self.in_proj.$walk("in_proj", out);
                if let Some(c) = &$($m)? self.cond_proj {
                    c.$walk("cond_proj", out);
                }
                if let Some(e) = &$($m)? self.label_emb {
                    out.push(("label_emb.weight".into(), e));
                }
                for (i, b) in (&$($m)? self.blocks).into_iter().enumerate() {
                    let MlpBlock { ln, t, l1, l2 } = b;
                    ln.$walk(&format!("blocks.{i}.ln"), out);
                    t.$walk(&format!("blocks.{i}.t"), out);
                    l1.$walk(&format!("blocks.{i}.l1"), out);
                    l2.$walk(&format!("blocks.{i}.l2"), out);
                }
                self.out_ln.$walk("out_ln", out);
                self.out_proj.$walk("out_proj", out);
            }
        }
        impl<F: Scalar> Transformer<Cpu<F>> {
            fn $walk<'a>(&'a $($m)? self, out: &mut Vec<(String, &'a $($m)? Vec<F>)>) {
                self.time.$walk(out);
                if let Some(e) = &$($m)? self.label_emb {
                    out.push(("label_emb.weight".into(), e));
                }
                if let Some(c) = &$($m)? self.cond_proj {
                    c.$walk("cond_proj", out);
                }
                self.tok_in.$walk("tok_in", out);
                out.push(("pos_emb".into(), &$($m)? self.pos_emb));
                if let Some(ContextEncoder { ctx_in, layers }) = &$($m)? self.ctx {
                    ctx_in.$walk("ctx_in", out);
                    for (i, l) in layers.into_iter().enumerate() {
                        let EncoderLayer { attn, ln1, ln2, mlp } = l;
                        attn.$walk(&format!("ctx_layers.{i}.attn"), out);
                        ln1.$walk(&format!("ctx_layers.{i}.ln1"), out);
                        ln2.$walk(&format!("ctx_layers.{i}.ln2"), out);
                        mlp.$walk(&format!("ctx_layers.{i}.mlp"), out);
                    }
                }
                for (i, l) in (&$($m)? self.layers).into_iter().enumerate() {
                    let DecoderLayer { self_attn, ln1, cross, ln3, mlp } = l;
                    self_attn.$walk(&format!("layers.{i}.self_attn"), out);
                    ln1.$walk(&format!("layers.{i}.ln1"), out);
                    if let Some(CrossAttention { attn, ln2 }) = cross {
                        attn.$walk(&format!("layers.{i}.cross_attn"), out);
                        ln2.$walk(&format!("layers.{i}.ln2"), out);
                    }
                    ln3.$walk(&format!("layers.{i}.ln3"), out);
                    mlp.$walk(&format!("layers.{i}.mlp"), out);
                }
                self.out_ln.$walk("out_ln", out);
                self.tok_out.$walk("tok_out", out);
            }
        }
        impl<F: Scalar> Net<F> {
            fn $walk(&$($m)? self) -> Vec<(String, &$($m)? Vec<F>)> {
                let mut out = Vec::new();
                match self {
                    Net::Mlp(m) => m.$walk(&mut out),
                    Net::Transformer(t) => t.$walk(&mut out),
                    Net::Unet1d(u) => u.$walk(&mut out),
                }
                out
            }
        }
    };
}

walkers!(walk);
walkers!(walk_mut, mut);

fn to_weights<F: Scalar>(d: &Denoiser<F>) -> Weights {
    let shapes = d.arch.expected_tensors();
    let params = d.net.walk();
    debug_assert_eq!(params.len(), shapes.len());
    params
        .into_iter()
        .zip(shapes)
        .map(|((name, v), (n2, shape))| {
            debug_assert_eq!(name, n2);
            (name, Tensor::new(shape, v.iter().map(|&x| Scalar::to_f64(x) as f32).collect()))
        })
        .collect()
}

impl<F: Scalar> Denoiser<F> {
    /// Every parameter by name, in `ArchConfig::expected_tensors()` order (flat, row-major).
    pub fn params(&self) -> Vec<(String, &[F])> {
        self.net.walk().into_iter().map(|(n, v)| (n, v.as_slice())).collect()
    }

    /// Every parameter by name for in-place updates (an optimiser step), in
    /// `ArchConfig::expected_tensors()` order. Lengths are fixed; only values may change.
    pub fn params_mut(&mut self) -> Vec<(String, &mut [F])> {
        self.net.walk_mut().into_iter().map(|(n, v)| (n, v.as_mut_slice())).collect()
    }

    /// The parameters as f32 `Weights` with the names and shapes of docs/formats.md, "Model files" (what
    /// [`Denoiser::new`] reads).
    pub fn to_weights(&self) -> Weights {
        to_weights(self)
    }

    /// Overwrite every parameter from `w` in place (no reallocation): each expected tensor must be
    /// present with its shape; extra tensors are ignored. On error nothing has changed.
    pub fn load_from(&mut self, w: &Weights) -> Result<()> {
        let shapes = self.arch.expected_tensors();
        for (name, shape) in &shapes {
            match w.get(name) {
                None => {
                    return Err(Error::model(format!(
                        "tensor `{name}` is missing (expected shape {shape:?})"
                    )))
                }
                Some(t) if &t.shape != shape => {
                    return Err(Error::model(format!(
                        "tensor `{name}` has shape {:?}, expected {shape:?}",
                        t.shape
                    )))
                }
                _ => {}
            }
        }
        for (name, p) in self.net.walk_mut() {
            for (d, &s) in p.iter_mut().zip(&w[&name].data) {
                *d = F::from_f64(s as f64);
            }
        }
        Ok(())
    }
}

/// Weight gradients of a [`Denoiser`]: the same layers, the same names and shapes, initially zero.
/// Backward passes add into it (call [`Grads::zero`] between optimiser steps).
#[derive(Clone, Debug)]
pub struct Grads<F> {
    pub(crate) of: Denoiser<F>,
}

impl<F: Scalar> Grads<F> {
    /// A zero gradient for `model`'s parameters.
    pub fn new(model: &Denoiser<F>) -> Self {
        let mut g = Self { of: model.clone() };
        g.zero();
        g
    }

    /// Set every gradient to zero (no reallocation).
    pub fn zero(&mut self) {
        for (_, v) in self.of.net.walk_mut() {
            v.fill(F::zero());
        }
    }

    /// Every gradient by name, in `ArchConfig::expected_tensors()` order, aligned with
    /// [`Denoiser::params_mut`].
    pub fn params(&self) -> Vec<(String, &[F])> {
        self.of.params()
    }

    /// Mutable gradients by name (e.g. for clipping), in `expected_tensors()` order.
    pub fn params_mut(&mut self) -> Vec<(String, &mut [F])> {
        self.of.params_mut()
    }

    /// The gradients as f32 tensors keyed and shaped as `ArchConfig::expected_tensors()`.
    pub fn to_weights(&self) -> Weights {
        to_weights(&self.of)
    }

    /// `self += other` (summing the gradients of batch shards computed on different threads).
    pub fn add(&mut self, other: &Grads<F>) {
        for ((_, a), (_, b)) in self.of.net.walk_mut().into_iter().zip(other.of.net.walk()) {
            for (x, &y) in a.iter_mut().zip(b) {
                *x = *x + y;
            }
        }
    }

    /// Multiply every gradient by `s`.
    pub fn scale(&mut self, s: F) {
        for (_, v) in self.of.net.walk_mut() {
            for x in v.iter_mut() {
                *x = *x * s;
            }
        }
    }

    /// The global L2 norm over every gradient (for clipping), accumulated in f64.
    pub fn norm(&self) -> f64 {
        let ss: f64 =
            self.of.net.walk().iter().flat_map(|(_, v)| v.iter()).map(|&x| Scalar::to_f64(x).powi(2)).sum();
        ss.sqrt()
    }

    /// The network mirror the backward routines write into.
    pub(crate) fn net_mut(&mut self) -> &mut Net<F> {
        &mut self.of.net
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::reference::{mlp_arch, random_weights, tf_arch};

    #[test]
    fn params_follow_expected_tensors_and_round_trip() {
        for (arch, seed) in [(mlp_arch(), 1u64), (tf_arch(), 2)] {
            let w = random_weights(&arch, seed);
            let mut net = Denoiser::<f64>::new(&arch, &w).unwrap();
            let names: Vec<(String, usize)> =
                net.params().iter().map(|(n, v)| (n.clone(), v.len())).collect();
            let want: Vec<(String, usize)> =
                arch.expected_tensors().into_iter().map(|(n, s)| (n, s.iter().product())).collect();
            assert_eq!(names, want);
            assert_eq!(net.to_weights(), w);
            // in-place reload from other weights gives the same model as a fresh build
            let w2 = random_weights(&arch, seed + 10);
            net.load_from(&w2).unwrap();
            assert_eq!(net.to_weights(), w2);
            let mut g = Grads::new(&net);
            assert!(g.params().iter().all(|(_, v)| v.iter().all(|&x| x == 0.0)));
            // add, scale and norm
            for (i, (_, v)) in g.params_mut().into_iter().enumerate() {
                v.fill(if i % 2 == 0 { 1.0 } else { -2.0 });
            }
            let n1 = g.norm();
            let g2 = g.clone();
            g.add(&g2);
            g.scale(0.25);
            assert!((g.norm() - 0.5 * n1).abs() < 1e-12 * n1);
            assert_eq!(g.to_weights().len(), w.len());
            let mut bad = w2.clone();
            bad.get_mut("out_ln.bias").unwrap().shape = vec![1, 2];
            let e = net.load_from(&bad).unwrap_err().to_string();
            assert!(e.contains("out_ln.bias"), "{e}");
            assert_eq!(net.to_weights(), w2, "a failed load changes nothing");
        }
    }
}
