//! Random weights with PyTorch's default initialisation, deterministic from a seed.

use std::collections::HashMap;

use crate::rng::PhiloxStream;
use crate::tensor::{Tensor, Weights};

use super::config::ArchConfig;

/// Philox tag of tensor i in `expected_tensors()` order is `INIT_TAG_BASE + i`.
pub const INIT_TAG_BASE: u32 = 0x494e_0000;

/// Standard deviation of `pos_emb` at init.
pub const POS_EMB_STD: f64 = 0.02;

/// Exactly the tensors of `arch.expected_tensors()`, initialised as PyTorch does by default:
/// Linear and convolution weight and bias `U(-1/sqrt(fan_in), 1/sqrt(fan_in))` (a convolution's
/// fan-in its weight's dimension 1 times the kernel), LayerNorm and GroupNorm weight 1 and bias 0,
/// `label_emb.weight ~ N(0, 1)`, `pos_emb ~ N(0, 0.02^2)`. Tensor i draws from
/// `PhiloxStream::new(seed, INIT_TAG_BASE + i)`, so each tensor is independent of the others.
pub fn init_weights(arch: &ArchConfig, seed: u64) -> Weights {
    let names = arch.expected_tensors();
    let shapes: HashMap<&str, &[usize]> = names.iter().map(|(n, s)| (n.as_str(), s.as_slice())).collect();
    let mut w = Weights::new();
    for (i, (name, shape)) in names.iter().enumerate() {
        let mut r = PhiloxStream::new(seed, INIT_TAG_BASE + i as u32);
        let len: usize = shape.iter().product();
        let normal = |r: &mut PhiloxStream, std: f64| (0..len).map(|_| (r.normal() * std) as f32).collect();
        let uniform = |r: &mut PhiloxStream, fan_in: usize| {
            let b = 1.0 / (fan_in as f64).sqrt();
            (0..len).map(|_| (b * (2.0 * r.uniform() - 1.0)) as f32).collect()
        };
        let data: Vec<f32> = if name == "label_emb.weight" {
            normal(&mut r, 1.0)
        } else if name == "pos_emb" {
            normal(&mut r, POS_EMB_STD)
        } else if let Some(stem) = name.strip_suffix(".weight") {
            if shape.len() == 2 {
                uniform(&mut r, shape[1])
            } else if shape.len() == 3 {
                // Conv1d [out, in, k] and ConvTranspose1d [in, out, k]: PyTorch's fan-in is
                // dimension 1 times the kernel either way
                uniform(&mut r, shape[1] * shape[2])
            } else {
                debug_assert!(shapes.contains_key(format!("{stem}.bias").as_str()));
                vec![1.0; len]
            }
        } else if let Some(stem) = name.strip_suffix(".bias") {
            match shapes.get(format!("{stem}.weight").as_str()) {
                Some(ws) if ws.len() == 2 => uniform(&mut r, ws[1]),
                Some(ws) if ws.len() == 3 => uniform(&mut r, ws[1] * ws[2]),
                _ => vec![0.0; len],
            }
        } else {
            unreachable!("tensor `{name}` has no init rule")
        };
        w.insert(name.clone(), Tensor::new(shape.clone(), data));
    }
    w
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::config::{MlpConfig, TransformerConfig};

    fn tf() -> ArchConfig {
        ArchConfig::Transformer(TransformerConfig {
            dim: 12,
            tokens: 3,
            width: 8,
            heads: 2,
            layers: 2,
            ratio: 2,
            time_dim: 6,
            ctx_dim: Some(5),
            ctx_layers: 1,
            cond_dim: None,
            labels: Some(3),
        })
    }

    #[test]
    fn init_has_exactly_the_expected_tensors_within_bounds() {
        let arch = tf();
        let w = init_weights(&arch, 11);
        let want = arch.expected_tensors();
        assert_eq!(w.len(), want.len());
        for (name, shape) in &want {
            let t = &w[name];
            assert_eq!(&t.shape, shape, "{name}");
            let fan_in = |n: &str| want.iter().find(|(m, _)| m == n).map(|(_, s)| s.clone());
            if name == "label_emb.weight" || name == "pos_emb" {
                let var = t.data.iter().map(|&v| (v as f64).powi(2)).sum::<f64>() / t.len() as f64;
                let std = if name == "pos_emb" { POS_EMB_STD } else { 1.0 };
                assert!(var > 0.2 * std * std && var < 3.0 * std * std, "{name} variance {var}");
                continue;
            }
            let stem = name.rsplit_once('.').unwrap().0;
            match fan_in(&format!("{stem}.weight")) {
                Some(s) if s.len() == 2 => {
                    let b = 1.0 / (s[1] as f32).sqrt();
                    assert!(t.data.iter().all(|v| v.abs() <= b), "{name} outside +-{b}");
                    // spread over the interval, not a constant
                    let mx = t.data.iter().fold(0.0f32, |m, v| m.max(v.abs()));
                    assert!(t.len() < 4 || mx > 0.3 * b, "{name} max {mx} of bound {b}");
                }
                _ => {
                    let want = if name.ends_with(".weight") { 1.0 } else { 0.0 };
                    assert!(t.data.iter().all(|&v| v == want), "{name} LayerNorm init");
                }
            }
        }
    }

    #[test]
    fn init_is_deterministic_per_seed() {
        let arch = ArchConfig::Mlp(MlpConfig {
            dim: 3,
            hidden: 16,
            blocks: 2,
            ratio: 2,
            time_dim: 8,
            cond_dim: Some(2),
            labels: Some(4),
        });
        let a = init_weights(&arch, 5);
        let b = init_weights(&arch, 5);
        let c = init_weights(&arch, 6);
        for (name, t) in &a {
            let bits = |t: &Tensor| t.data.iter().map(|v| v.to_bits()).collect::<Vec<_>>();
            assert_eq!(bits(t), bits(&b[name]), "{name}");
            if !name.contains("ln") {
                assert_ne!(t.data, c[name].data, "{name} should change with the seed");
            }
        }
        // distinct tensors of equal shape draw different numbers
        assert_ne!(a["blocks.0.t.weight"].data, a["blocks.1.t.weight"].data);
    }
}
