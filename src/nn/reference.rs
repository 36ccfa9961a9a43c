//! Test-only: an independent, naive f64 reading of docs/formats.md, "Model files" (plain loops over vectors,
//! no GEMM, no fused passes, no cached keys, masks as `-inf` scores), and fixtures shared by the nn tests.
//! Agreement of [`Denoiser<f64>`] with it is what ties the engine to the spec.

use crate::rng::PhiloxStream;
use crate::tensor::Weights;

use super::config::{ArchConfig, MlpConfig, TransformerConfig};
use super::init::init_weights;

type V = Vec<f64>;

/// `max|a-b| / max|b|` over the whole output; infinity on any non-finite value, a panic on a
/// length mismatch ([`crate::testing::rel_err`]).
pub fn rel_err(a: &[f64], b: &[f64]) -> f64 {
    crate::testing::rel_err(a, b)
}

/// `n` standard normals from `(seed, tag)`.
pub fn randn(seed: u64, tag: u32, n: usize) -> V {
    let mut r = PhiloxStream::new(seed, tag);
    (0..n).map(|_| r.normal()).collect()
}

/// The mlp test architecture: awkward D = 2, global condition and labels.
pub fn mlp_arch() -> ArchConfig {
    ArchConfig::Mlp(MlpConfig {
        dim: 2,
        hidden: 24,
        blocks: 3,
        ratio: 2,
        time_dim: 10,
        cond_dim: Some(3),
        labels: Some(4),
    })
}

/// The transformer test architecture: D = 12 in P = 3 tokens, 2 heads, labels and context.
pub fn tf_arch() -> ArchConfig {
    ArchConfig::Transformer(TransformerConfig {
        dim: 12,
        tokens: 3,
        width: 8,
        heads: 2,
        layers: 2,
        ratio: 2,
        time_dim: 6,
        ctx_dim: Some(5),
        ctx_layers: 2,
        cond_dim: None,
        labels: Some(3),
    })
}

/// [`tf_arch`] without context, with a global condition of 3 numbers and no labels (maze-like).
pub fn tf_cond_arch() -> ArchConfig {
    let ArchConfig::Transformer(mut c) = tf_arch() else { unreachable!() };
    (c.ctx_dim, c.ctx_layers, c.cond_dim, c.labels) = (None, 0, Some(3), None);
    ArchConfig::Transformer(c)
}

/// `init_weights` with every LayerNorm perturbed off its trivial (1, 0) init.
pub fn random_weights(arch: &ArchConfig, seed: u64) -> Weights {
    let mut w = init_weights(arch, seed);
    let mut r = PhiloxStream::new(seed, 0xabcd);
    let ln: Vec<String> = w
        .iter()
        .filter(|(n, t)| t.shape.len() == 1 && n.ends_with(".weight"))
        .map(|(n, _)| n.strip_suffix(".weight").unwrap().to_string())
        .collect();
    for stem in ln {
        for v in &mut w.get_mut(&format!("{stem}.weight")).unwrap().data {
            *v = (1.0 + 0.3 * r.normal()) as f32;
        }
        for v in &mut w.get_mut(&format!("{stem}.bias")).unwrap().data {
            *v = (0.3 * r.normal()) as f32;
        }
    }
    w
}

/// The naive model: weights looked up by name on every use.
pub struct Naive<'a> {
    pub w: &'a Weights,
}

impl Naive<'_> {
    fn get(&self, name: &str) -> (Vec<usize>, V) {
        let t = &self.w[name];
        (t.shape.clone(), t.data.iter().map(|&v| v as f64).collect())
    }

    fn linear(&self, name: &str, x: &[f64]) -> V {
        let (s, w) = self.get(&format!("{name}.weight"));
        let (_, b) = self.get(&format!("{name}.bias"));
        assert_eq!(s[1], x.len(), "{name}");
        (0..s[0]).map(|o| b[o] + (0..s[1]).map(|i| w[o * s[1] + i] * x[i]).sum::<f64>()).collect()
    }

    fn layer_norm(&self, name: &str, x: &[f64]) -> V {
        let (_, g) = self.get(&format!("{name}.weight"));
        let (_, b) = self.get(&format!("{name}.bias"));
        let n = x.len() as f64;
        let mean = x.iter().sum::<f64>() / n;
        let var = x.iter().map(|v| (v - mean) * (v - mean)).sum::<f64>() / n;
        x.iter().enumerate().map(|(i, v)| (v - mean) / (var + 1e-5).sqrt() * g[i] + b[i]).collect()
    }

    fn silu(x: &[f64]) -> V {
        x.iter().map(|v| v / (1.0 + (-v).exp())).collect()
    }

    fn gelu(x: &[f64]) -> V {
        let c = (2.0 / std::f64::consts::PI).sqrt();
        x.iter().map(|v| 0.5 * v * (1.0 + (c * (v + 0.044715 * v.powi(3))).tanh())).collect()
    }

    fn add(a: &[f64], b: &[f64]) -> V {
        a.iter().zip(b).map(|(x, y)| x + y).collect()
    }

    fn temb(&self, t: usize) -> V {
        let (s, _) = self.get("time.l1.weight");
        let half = s[1] / 2;
        let mut e = vec![0.0; 2 * half];
        for j in 0..half {
            let f = (-(10000f64).ln() * j as f64 / half as f64).exp();
            e[j] = (t as f64 * f).sin();
            e[half + j] = (t as f64 * f).cos();
        }
        self.linear("time.l2", &Self::silu(&self.linear("time.l1", &e)))
    }

    fn label_row(&self, l: usize) -> V {
        let (s, e) = self.get("label_emb.weight");
        e[l * s[1]..(l + 1) * s[1]].to_vec()
    }

    /// `o(softmax(q k^T / sqrt(dh) + mask) v)`; a query with every key masked attends to nothing.
    fn attention(&self, pre: &str, heads: usize, xq: &[V], xkv: &[V], mask: &[bool]) -> Vec<V> {
        let q: Vec<V> = xq.iter().map(|x| self.linear(&format!("{pre}.q"), x)).collect();
        let k: Vec<V> = xkv.iter().map(|x| self.linear(&format!("{pre}.k"), x)).collect();
        let v: Vec<V> = xkv.iter().map(|x| self.linear(&format!("{pre}.v"), x)).collect();
        let w = q.first().map_or(0, |r| r.len());
        let dh = w / heads;
        let scale = 1.0 / (dh as f64).sqrt();
        q.iter()
            .map(|qi| {
                let mut att = vec![0.0; w];
                for h in 0..heads {
                    let r = h * dh..(h + 1) * dh;
                    let s: V = k
                        .iter()
                        .zip(mask)
                        .map(|(kj, &m)| {
                            if m {
                                r.clone().map(|d| qi[d] * kj[d]).sum::<f64>() * scale
                            } else {
                                f64::NEG_INFINITY
                            }
                        })
                        .collect();
                    let mx = s.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
                    if mx == f64::NEG_INFINITY {
                        continue;
                    }
                    let e: V = s.iter().map(|x| (x - mx).exp()).collect();
                    let z: f64 = e.iter().sum();
                    for (j, vj) in v.iter().enumerate() {
                        for d in r.clone() {
                            att[d] += e[j] / z * vj[d];
                        }
                    }
                }
                self.linear(&format!("{pre}.o"), &att)
            })
            .collect()
    }

    /// One mlp row.
    pub fn mlp(&self, c: &MlpConfig, x: &[f64], t: usize, cond: Option<&[f64]>, label: Option<usize>) -> V {
        let temb = self.temb(t);
        let mut h = Self::add(&self.linear("in_proj", x), &temb);
        if let Some(cv) = cond {
            h = Self::add(&h, &self.linear("cond_proj", cv));
        }
        if let Some(k) = c.labels {
            h = Self::add(&h, &self.label_row(label.unwrap_or(k)));
        }
        let st = Self::silu(&temb);
        for i in 0..c.blocks {
            let u = Self::add(
                &self.layer_norm(&format!("blocks.{i}.ln"), &h),
                &self.linear(&format!("blocks.{i}.t"), &st),
            );
            let a = Self::silu(&self.linear(&format!("blocks.{i}.l1"), &u));
            h = Self::add(&h, &self.linear(&format!("blocks.{i}.l2"), &a));
        }
        self.linear("out_proj", &self.layer_norm("out_ln", &h))
    }

    fn ffn(&self, pre: &str, x: &[f64]) -> V {
        self.linear(&format!("{pre}.l2"), &Self::gelu(&self.linear(&format!("{pre}.l1"), x)))
    }

    /// The context encoder on one scene.
    pub fn encode(&self, c: &TransformerConfig, ctx: &[V], mask: &[bool]) -> Vec<V> {
        let mut e: Vec<V> = ctx.iter().map(|x| self.linear("ctx_in", x)).collect();
        for i in 0..c.ctx_layers {
            let p = |s: &str| format!("ctx_layers.{i}.{s}");
            let n: Vec<V> = e.iter().map(|x| self.layer_norm(&p("ln1"), x)).collect();
            let a = self.attention(&p("attn"), c.heads, &n, &n, mask);
            e = e.iter().zip(&a).map(|(x, y)| Self::add(x, y)).collect();
            e = e
                .iter()
                .map(|x| Self::add(x, &self.ffn(&p("mlp"), &self.layer_norm(&p("ln2"), x))))
                .collect();
        }
        e
    }

    /// One transformer row; `ctx` is the scene `(tokens, mask)` when the model has context.
    pub fn transformer(
        &self,
        c: &TransformerConfig,
        x: &[f64],
        t: usize,
        label: Option<usize>,
        cond: Option<&[f64]>,
        ctx: Option<(&[V], &[bool])>,
    ) -> V {
        let p = c.dim / c.tokens;
        let (_, pos) = self.get("pos_emb");
        let mut t0 = self.temb(t);
        if let Some(k) = c.labels {
            t0 = Self::add(&t0, &self.label_row(label.unwrap_or(k)));
        }
        if let Some(cv) = cond {
            t0 = Self::add(&t0, &self.linear("cond_proj", cv));
        }
        let mut s = vec![t0];
        for j in 0..c.tokens {
            s.push(Self::add(
                &self.linear("tok_in", &x[j * p..(j + 1) * p]),
                &pos[j * c.width..(j + 1) * c.width],
            ));
        }
        let enc = ctx.map(|(tokens, mask)| (self.encode(c, tokens, mask), mask));
        let all = vec![true; s.len()];
        for i in 0..c.layers {
            let pr = |n: &str| format!("layers.{i}.{n}");
            let n: Vec<V> = s.iter().map(|v| self.layer_norm(&pr("ln1"), v)).collect();
            let a = self.attention(&pr("self_attn"), c.heads, &n, &n, &all);
            s = s.iter().zip(&a).map(|(x, y)| Self::add(x, y)).collect();
            if let Some((e, mask)) = &enc {
                let n: Vec<V> = s.iter().map(|v| self.layer_norm(&pr("ln2"), v)).collect();
                let a = self.attention(&pr("cross_attn"), c.heads, &n, e, mask);
                s = s.iter().zip(&a).map(|(x, y)| Self::add(x, y)).collect();
            }
            s = s
                .iter()
                .map(|v| Self::add(v, &self.ffn(&pr("mlp"), &self.layer_norm(&pr("ln3"), v))))
                .collect();
        }
        s[1..].iter().flat_map(|v| self.linear("tok_out", &self.layer_norm("out_ln", v))).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::call::Extra;
    use crate::nn::denoiser::Denoiser;
    use crate::testing::tol::F64_NAIVE;

    #[test]
    fn engine_f64_matches_naive_mlp() {
        let arch = mlp_arch();
        let ArchConfig::Mlp(c) = &arch else { unreachable!() };
        let w = random_weights(&arch, 21);
        let net = Denoiser::<f64>::new(&arch, &w).unwrap();
        let naive = Naive { w: &w };
        let rows = 7;
        let x = randn(1, 1, rows * c.dim);
        let cond = randn(1, 2, rows * 3);
        let labels: Vec<u32> = (0..rows as u32).map(|r| r % 5).collect(); // 4 = null label
        for t in [1, 40, 1000] {
            let ex = Extra { cond: Some(&cond), labels: Some(&labels), ctx: None };
            let got = net.forward_batch(&x, rows, t, &ex);
            let want: Vec<f64> = (0..rows)
                .flat_map(|r| {
                    naive.mlp(
                        c,
                        &x[r * 2..r * 2 + 2],
                        t,
                        Some(&cond[r * 3..r * 3 + 3]),
                        Some(labels[r] as usize),
                    )
                })
                .collect();
            let e = rel_err(&got, &want);
            assert!(e <= F64_NAIVE, "t={t}: rel err {e}");
            // labels None = the null label for every row
            let ex = Extra { cond: Some(&cond), labels: None, ctx: None };
            let got = net.forward_batch(&x, rows, t, &ex);
            let want: Vec<f64> = (0..rows)
                .flat_map(|r| naive.mlp(c, &x[r * 2..r * 2 + 2], t, Some(&cond[r * 3..r * 3 + 3]), None))
                .collect();
            assert!(rel_err(&got, &want) <= F64_NAIVE);
        }
    }

    #[test]
    fn engine_f64_matches_naive_transformer() {
        let arch = tf_arch();
        let ArchConfig::Transformer(c) = &arch else { unreachable!() };
        let w = random_weights(&arch, 22);
        let net = Denoiser::<f64>::new(&arch, &w).unwrap();
        let naive = Naive { w: &w };
        let (rows, m) = (5, 6);
        let x = randn(2, 1, rows * c.dim);
        let ctx = randn(2, 2, m * 5);
        let mask = [true, false, true, true, false, true];
        let scene = net.encode_context(&ctx, &mask, m).unwrap();
        let ctx_rows: Vec<V> = ctx.chunks(5).map(|r| r.to_vec()).collect();
        let labels: Vec<u32> = (0..rows as u32).map(|r| r % 4).collect();
        for t in [1, 333] {
            let ex = Extra { cond: None, labels: Some(&labels), ctx: Some(&scene) };
            let got = net.forward_batch(&x, rows, t, &ex);
            let want: Vec<f64> = (0..rows)
                .flat_map(|r| {
                    naive.transformer(
                        c,
                        &x[r * 12..(r + 1) * 12],
                        t,
                        Some(labels[r] as usize),
                        None,
                        Some((&ctx_rows, &mask)),
                    )
                })
                .collect();
            let e = rel_err(&got, &want);
            assert!(e <= F64_NAIVE, "t={t}: rel err {e}");
        }
        // the encoder output of real tokens matches too
        let enc = naive.encode(c, &ctx_rows, &mask);
        for (i, row) in enc.iter().enumerate().filter(|(i, _)| mask[*i]) {
            assert!(rel_err(&scene.encoded[i * 8..(i + 1) * 8], row) <= F64_NAIVE, "encoded token {i}");
        }
        // a transformer without context or labels
        let ArchConfig::Transformer(mut c2) = arch.clone() else { unreachable!() };
        (c2.ctx_dim, c2.ctx_layers, c2.labels, c2.heads) = (None, 0, None, 4);
        let arch2 = ArchConfig::Transformer(c2.clone());
        let w2 = random_weights(&arch2, 23);
        let net2 = Denoiser::<f64>::new(&arch2, &w2).unwrap();
        let got = net2.forward_batch(&x, rows, 17, &Extra::default());
        let want: Vec<f64> = (0..rows)
            .flat_map(|r| Naive { w: &w2 }.transformer(&c2, &x[r * 12..(r + 1) * 12], 17, None, None, None))
            .collect();
        assert!(rel_err(&got, &want) <= F64_NAIVE);
    }

    #[test]
    fn engine_f64_matches_naive_conditioned_transformer() {
        let arch = tf_cond_arch();
        let ArchConfig::Transformer(c) = &arch else { unreachable!() };
        let w = random_weights(&arch, 23);
        let net = Denoiser::<f64>::new(&arch, &w).unwrap();
        let naive = Naive { w: &w };
        let rows = 4;
        let x = randn(3, 1, rows * c.dim);
        let cond = randn(3, 2, rows * 3);
        for t in [1, 500] {
            let ex = Extra { cond: Some(&cond), labels: None, ctx: None };
            let got = net.forward_batch(&x, rows, t, &ex);
            let want: Vec<f64> = (0..rows)
                .flat_map(|r| {
                    naive.transformer(
                        c,
                        &x[r * 12..(r + 1) * 12],
                        t,
                        None,
                        Some(&cond[r * 3..(r + 1) * 3]),
                        None,
                    )
                })
                .collect();
            let e = rel_err(&got, &want);
            assert!(e <= F64_NAIVE, "t={t}: rel err {e}");
            // the condition matters: another condition, another output
            let other: Vec<f64> = cond.iter().map(|v| v + 1.0).collect();
            let moved =
                net.forward_batch(&x, rows, t, &Extra { cond: Some(&other), labels: None, ctx: None });
            assert!(rel_err(&moved, &got) > 1e-3, "t={t}: the condition changed nothing");
        }
    }
}
