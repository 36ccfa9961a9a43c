//! AdamW with global-norm gradient clipping, a warm-up + cosine learning rate, and EMA weights
//! (docs/method.md, "Training"). Parameters are named tensors, walked in name order so results never depend
//! on map iteration or thread count.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use crate::tensor::Weights;

/// Optimiser settings.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct OptimConfig {
    /// Peak learning rate.
    pub lr: f64,
    /// Final learning rate of the cosine decay, as a fraction of `lr`.
    pub min_lr_ratio: f64,
    /// Linear warm-up steps.
    pub warmup: usize,
    /// Decay of the first moment.
    pub beta1: f64,
    /// Decay of the second moment.
    pub beta2: f64,
    /// Added to the root of the second moment.
    pub eps: f64,
    /// Decoupled weight decay (AdamW), applied to matrices only (not biases, norms, embeddings).
    pub weight_decay: f64,
    /// Clip the global gradient norm to this value (0: off).
    pub clip: f64,
    /// EMA decay of the weights the model file stores.
    pub ema: f64,
}

impl Default for OptimConfig {
    fn default() -> Self {
        Self {
            lr: 2e-3,
            min_lr_ratio: 0.05,
            warmup: 200,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            weight_decay: 1e-4,
            clip: 1.0,
            ema: 0.999,
        }
    }
}

impl OptimConfig {
    /// Check every hyperparameter is finite and in range (docs/reliability.md, "Training values and
    /// checkpoints"); errors name the flag.
    pub fn validate(&self) -> crate::error::Result<()> {
        let bad = |m: String| Err(crate::error::Error::invalid(m));
        if !(self.lr > 0.0 && self.lr.is_finite()) {
            return bad(format!("--lr must be a positive finite number, got {}", self.lr));
        }
        if !(0.0..1.0).contains(&self.ema) {
            return bad(format!("--ema must be in [0, 1), got {}", self.ema));
        }
        if !(self.clip >= 0.0 && self.clip.is_finite()) {
            return bad(format!("--clip must be finite and >= 0 (0: off), got {}", self.clip));
        }
        if !(self.weight_decay >= 0.0 && self.weight_decay.is_finite()) {
            return bad(format!("--weight-decay must be finite and >= 0, got {}", self.weight_decay));
        }
        let rest_ok = (0.0..=1.0).contains(&self.min_lr_ratio)
            && (0.0..1.0).contains(&self.beta1)
            && (0.0..1.0).contains(&self.beta2)
            && self.eps > 0.0
            && self.eps.is_finite();
        if !rest_ok {
            return bad("optimiser settings: need min_lr_ratio in [0, 1], betas in [0, 1), eps > 0".into());
        }
        Ok(())
    }
}

/// The learning rate at step `s` (0-based) of `total`: linear warm-up, then cosine to `min_lr_ratio lr`.
pub fn learning_rate(c: &OptimConfig, s: usize, total: usize) -> f64 {
    if s < c.warmup {
        return c.lr * (s + 1) as f64 / c.warmup as f64;
    }
    let span = total.saturating_sub(c.warmup).max(1);
    let p = ((s - c.warmup) as f64 / span as f64).min(1.0);
    let lo = c.lr * c.min_lr_ratio;
    lo + 0.5 * (c.lr - lo) * (1.0 + (std::f64::consts::PI * p).cos())
}

/// Whether weight decay applies to a tensor: Linear weights only.
fn decays(name: &str) -> bool {
    name.ends_with(".weight") && !name.contains("ln") && !name.starts_with("label_emb")
}

/// AdamW state: first and second moments per parameter, and the step count.
#[derive(Clone, Debug, PartialEq)]
pub struct AdamW {
    /// The hyperparameters.
    pub config: OptimConfig,
    /// Steps taken.
    pub step: usize,
    /// First moment per parameter.
    pub m: BTreeMap<String, Vec<f32>>,
    /// Second moment per parameter.
    pub v: BTreeMap<String, Vec<f32>>,
}

impl AdamW {
    /// Fresh state for `params`.
    pub fn new(config: OptimConfig, params: &Weights) -> Self {
        let zeros: BTreeMap<String, Vec<f32>> =
            params.iter().map(|(k, t)| (k.clone(), vec![0.0; t.len()])).collect();
        Self { config, step: 0, m: zeros.clone(), v: zeros }
    }

    /// The global L2 norm of `grads`.
    pub fn grad_norm(grads: &BTreeMap<String, Vec<f32>>) -> f64 {
        grads.values().flat_map(|g| g.iter()).map(|&x| (x as f64) * (x as f64)).sum::<f64>().sqrt()
    }

    /// One update of `params` with `grads` at learning rate `lr`; returns the gradient norm
    /// before clipping.
    pub fn update(&mut self, params: &mut Weights, grads: &BTreeMap<String, Vec<f32>>, lr: f64) -> f64 {
        let c = &self.config;
        let norm = Self::grad_norm(grads);
        let scale = if c.clip > 0.0 && norm > c.clip { c.clip / norm } else { 1.0 };
        self.step += 1;
        let (b1, b2) = (c.beta1, c.beta2);
        let bc1 = 1.0 - b1.powi(self.step as i32);
        let bc2 = 1.0 - b2.powi(self.step as i32);
        for (name, p) in params.iter_mut() {
            let Some(g) = grads.get(name) else { continue };
            let m = self.m.get_mut(name).expect("moment for every parameter");
            let v = self.v.get_mut(name).expect("moment for every parameter");
            let wd = if decays(name) { c.weight_decay } else { 0.0 };
            for i in 0..p.data.len() {
                let gi = g[i] as f64 * scale;
                let mi = b1 * m[i] as f64 + (1.0 - b1) * gi;
                let vi = b2 * v[i] as f64 + (1.0 - b2) * gi * gi;
                m[i] = mi as f32;
                v[i] = vi as f32;
                let w = p.data[i] as f64;
                let upd = (mi / bc1) / ((vi / bc2).sqrt() + c.eps) + wd * w;
                p.data[i] = (w - lr * upd) as f32;
            }
        }
        norm
    }
}

/// `ema = decay ema + (1 - decay) w`, with the decay warmed up as `min(decay, (1+s)/(10+s))` so early
/// EMA weights are not dominated by the random initialisation.
pub fn ema_update(ema: &mut Weights, params: &Weights, decay: f64, step: usize) {
    let d = decay.min((1.0 + step as f64) / (10.0 + step as f64));
    for (name, e) in ema.iter_mut() {
        let p = &params[name];
        for (ei, &pi) in e.data.iter_mut().zip(&p.data) {
            *ei = (d * *ei as f64 + (1.0 - d) * pi as f64) as f32;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::tensor::Tensor;

    #[test]
    fn lr_warmup_then_cosine() {
        let c = OptimConfig { warmup: 10, ..Default::default() };
        assert!((learning_rate(&c, 0, 100) - c.lr / 10.0).abs() < 1e-15);
        assert!((learning_rate(&c, 9, 100) - c.lr).abs() < 1e-15);
        assert!((learning_rate(&c, 10, 100) - c.lr).abs() < 1e-15);
        assert!((learning_rate(&c, 100, 100) - c.lr * c.min_lr_ratio).abs() < 1e-12);
        assert!(learning_rate(&c, 55, 100) < c.lr && learning_rate(&c, 55, 100) > c.lr * c.min_lr_ratio);
    }

    #[test]
    fn adamw_minimises_a_quadratic_and_clips() {
        // minimise sum (w - 3)^2
        let mut p: Weights = BTreeMap::new();
        p.insert("a.bias".into(), Tensor::new(vec![3], vec![0.0, 10.0, -5.0]));
        let c = OptimConfig { lr: 0.1, warmup: 1, weight_decay: 0.0, clip: 0.0, ..Default::default() };
        let mut opt = AdamW::new(c.clone(), &p);
        for s in 0..2000 {
            let g: BTreeMap<String, Vec<f32>> =
                [("a.bias".to_string(), p["a.bias"].data.iter().map(|w| 2.0 * (w - 3.0)).collect())].into();
            opt.update(&mut p, &g, learning_rate(&c, s, 2000));
        }
        assert!(p["a.bias"].data.iter().all(|w| (w - 3.0).abs() < 1e-3), "{:?}", p["a.bias"].data);
        // the first Adam step moves each weight by about lr whatever the gradient scale
        let mut q: Weights = BTreeMap::new();
        q.insert("b.weight".into(), Tensor::new(vec![2], vec![0.0, 0.0]));
        let mut opt = AdamW::new(OptimConfig { weight_decay: 0.0, clip: 1.0, ..Default::default() }, &q);
        let g: BTreeMap<String, Vec<f32>> = [("b.weight".to_string(), vec![300.0, -400.0])].into();
        assert!((opt.update(&mut q, &g, 0.01) - 500.0).abs() < 1e-9);
        assert!((q["b.weight"].data[0] + 0.01).abs() < 1e-6 && (q["b.weight"].data[1] - 0.01).abs() < 1e-6);
    }

    /// Two tensors, so clipping has to use the global norm.
    fn two(a: f32, b: f32) -> BTreeMap<String, Vec<f32>> {
        [("a.weight".to_string(), vec![a]), ("b.bias".to_string(), vec![b])].into()
    }

    fn zero_params() -> Weights {
        [
            ("a.weight".to_string(), Tensor::new(vec![1], vec![0.0])),
            ("b.bias".to_string(), Tensor::new(vec![1], vec![0.0])),
        ]
        .into()
    }

    #[test]
    fn clipping_scales_the_global_gradient_norm() {
        // Adam's first step is +-lr whatever the gradient, so clipping only shows from the second
        // step on, through the moments: a clipped (300, -400) (global norm 500 over two tensors)
        // must act as the unclipped (0.6, -0.8) it scales to, and unlike the raw (300, -400)
        let steps = [two(300.0, -400.0), two(0.6, 0.8)];
        let run = |clip: f64, grads: &[BTreeMap<String, Vec<f32>>]| {
            let mut p = zero_params();
            let c = OptimConfig { weight_decay: 0.0, clip, ..Default::default() };
            let mut opt = AdamW::new(c, &p);
            let norms: Vec<f64> = grads.iter().map(|g| opt.update(&mut p, g, 0.01)).collect();
            (vec![p["a.weight"].data[0], p["b.bias"].data[0]], norms)
        };
        let (clipped, norms) = run(1.0, &steps);
        // the reported norm is the one before clipping
        assert!((norms[0] - 500.0).abs() < 1e-9 && (norms[1] - 1.0).abs() < 1e-6, "{norms:?}");
        let (prescaled, _) = run(0.0, &[two(0.6, -0.8), two(0.6, 0.8)]);
        let (raw, _) = run(0.0, &steps);
        for i in 0..2 {
            assert!((clipped[i] - prescaled[i]).abs() < 1e-7, "{clipped:?} vs {prescaled:?}");
        }
        // the raw first gradient dominates the second step's moments; the clipped one does not:
        // tensor b moves +0.01, then back by about 0.0005 clipped but on by about 0.007 raw
        assert!((raw[1] - clipped[1]).abs() > 5e-3, "clipping changed nothing: {raw:?} vs {clipped:?}");
    }

    #[test]
    fn weight_decay_shrinks_matrices_only() {
        // with a zero gradient the Adam term is 0 / (0 + eps) = 0, leaving the decoupled decay:
        // w <- w (1 - lr wd) for Linear weights; biases, norms and embeddings keep their values
        let (lr, wd) = (0.05, 0.1);
        let mut p: Weights = [
            ("blocks.0.l1.weight".to_string(), Tensor::new(vec![2], vec![2.0, -4.0])),
            ("blocks.0.l1.bias".to_string(), Tensor::new(vec![1], vec![3.0])),
            ("blocks.0.ln.weight".to_string(), Tensor::new(vec![1], vec![1.5])),
            ("label_emb.weight".to_string(), Tensor::new(vec![1], vec![-1.0])),
        ]
        .into();
        let zero: BTreeMap<String, Vec<f32>> =
            p.iter().map(|(k, t)| (k.clone(), vec![0.0; t.len()])).collect();
        let mut opt = AdamW::new(OptimConfig { weight_decay: wd, clip: 1.0, ..Default::default() }, &p);
        for _ in 0..3 {
            opt.update(&mut p, &zero, lr);
        }
        let f = (1.0 - lr * wd).powi(3);
        let w = &p["blocks.0.l1.weight"].data;
        assert!((w[0] as f64 - 2.0 * f).abs() < 1e-6 && (w[1] as f64 + 4.0 * f).abs() < 1e-6, "{w:?}");
        assert_eq!(p["blocks.0.l1.bias"].data, [3.0]);
        assert_eq!(p["blocks.0.ln.weight"].data, [1.5]);
        assert_eq!(p["label_emb.weight"].data, [-1.0]);
    }

    #[test]
    fn ema_moves_toward_params() {
        let mut e: Weights = BTreeMap::new();
        e.insert("x".into(), Tensor::new(vec![1], vec![0.0]));
        let p: Weights = [("x".to_string(), Tensor::new(vec![1], vec![1.0]))].into();
        ema_update(&mut e, &p, 0.5, 1000);
        assert!((e["x"].data[0] - 0.5).abs() < 1e-7);
        assert!(decays("blocks.0.l1.weight") && !decays("blocks.0.ln.weight") && !decays("label_emb.weight"));
    }
}
