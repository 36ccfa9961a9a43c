//! SPEC §2 `mlp`: `h = in_proj(x) + temb [+ cond_proj(c)] [+ label_emb[L]]`; per block
//! `u = ln(h) + t(silu(temb))`, `h = h + l2(silu(l1(u)))`; `xhat_0 = out_proj(out_ln(h))`.

use crate::error::Result;
use crate::tensor::Weights;

use super::config::MlpConfig;
use super::denoiser::{Extra, StepTable, Workspace};
use super::layers::{load_tensor, scratch, silu_inplace, LayerNorm, Linear, TimeEmbed};
use super::scalar::Scalar;

/// One residual block `blocks.i`.
#[derive(Clone, Debug)]
pub struct MlpBlock<F> {
    pub ln: LayerNorm<F>,
    /// Projection of `silu(temb)`, a per-step table entry.
    pub t: Linear<F>,
    pub l1: Linear<F>,
    pub l2: Linear<F>,
}

/// The mlp denoiser's layers.
#[derive(Clone, Debug)]
pub struct Mlp<F> {
    pub cfg: MlpConfig,
    pub time: TimeEmbed<F>,
    pub in_proj: Linear<F>,
    pub cond_proj: Option<Linear<F>>,
    /// `label_emb.weight [K+1, H]`, row K the null label.
    pub label_emb: Option<Vec<F>>,
    pub blocks: Vec<MlpBlock<F>>,
    pub out_ln: LayerNorm<F>,
    pub out_proj: Linear<F>,
}

impl<F: Scalar> Mlp<F> {
    /// Every tensor of `cfg` from `w`.
    pub fn load(cfg: &MlpConfig, w: &Weights) -> Result<Self> {
        let h = cfg.hidden;
        let rh = cfg.ratio * h;
        let blocks = (0..cfg.blocks)
            .map(|i| {
                let n = |s: &str| format!("blocks.{i}.{s}");
                Ok(MlpBlock {
                    ln: LayerNorm::load(w, &n("ln"), h)?,
                    t: Linear::load(w, &n("t"), h, h)?,
                    l1: Linear::load(w, &n("l1"), rh, h)?,
                    l2: Linear::load(w, &n("l2"), h, rh)?,
                })
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(Self {
            cfg: cfg.clone(),
            time: TimeEmbed::load(w, cfg.time_dim, h)?,
            in_proj: Linear::load(w, "in_proj", h, cfg.dim)?,
            cond_proj: cfg.cond_dim.map(|c| Linear::load(w, "cond_proj", h, c)).transpose()?,
            label_emb: cfg.labels.map(|k| load_tensor(w, "label_emb.weight", &[k + 1, h])).transpose()?,
            blocks,
            out_ln: LayerNorm::load(w, "out_ln", h)?,
            out_proj: Linear::load(w, "out_proj", cfg.dim, h)?,
        })
    }

    /// `temb`, every `blocks.i.t(silu(temb))`, and the biases they fold into.
    pub fn step_table(&self, t: usize) -> StepTable<F> {
        let temb = self.time.temb(t);
        let mut st = temb.clone();
        silu_inplace(&mut st);
        let block_t: Vec<Vec<F>> = self.blocks.iter().map(|b| b.t.apply(&st)).collect();
        let block_shift = self
            .blocks
            .iter()
            .zip(&block_t)
            .map(|(b, tv)| b.ln.bias.iter().zip(tv).map(|(&x, &y)| x + y).collect())
            .collect();
        let mut h_bias: Vec<F> = self.in_proj.bias.iter().zip(&temb).map(|(&b, &e)| b + e).collect();
        if let Some(cp) = &self.cond_proj {
            for (v, &b) in h_bias.iter_mut().zip(&cp.bias) {
                *v = *v + b;
            }
        }
        StepTable { t, temb, block_t, h_bias, block_shift }
    }

    /// `out [rows, D] = xhat_0`; row-wise passes for the elementwise work, GEMMs for the rest.
    pub fn forward(
        &self,
        x: &[F],
        rows: usize,
        table: &StepTable<F>,
        extra: &Extra<F>,
        ws: &mut Workspace<F>,
        out: &mut [F],
    ) {
        let h_dim = self.cfg.hidden;
        let h = scratch(&mut ws.a, rows * h_dim);
        let u = scratch(&mut ws.b, rows * h_dim);
        let a = scratch(&mut ws.hid, rows * self.cfg.ratio * h_dim);

        // h = bias + temb (+ cond bias) (+ label row), then the input GEMMs accumulate onto it
        for (r, hr) in h.chunks_exact_mut(h_dim).enumerate() {
            hr.copy_from_slice(&table.h_bias);
            if let Some(emb) = &self.label_emb {
                let l = extra.labels.map_or(self.cfg.labels.unwrap_or(0), |l| l[r] as usize);
                for (v, &e) in hr.iter_mut().zip(&emb[l * h_dim..(l + 1) * h_dim]) {
                    *v = *v + e;
                }
            }
        }
        self.in_proj.accumulate(x, rows, h);
        if let (Some(cp), Some(c)) = (&self.cond_proj, extra.cond) {
            cp.accumulate(c, rows, h);
        }

        for (blk, shift) in self.blocks.iter().zip(&table.block_shift) {
            // u = ln(h) + t(silu(temb)); the same pass adds l2's bias to the residual stream
            for (hr, ur) in h.chunks_exact_mut(h_dim).zip(u.chunks_exact_mut(h_dim)) {
                blk.ln.normalize_row(hr, shift, ur);
                for (v, &b) in hr.iter_mut().zip(&blk.l2.bias) {
                    *v = *v + b;
                }
            }
            blk.l1.forward(u, rows, a);
            silu_inplace(a);
            blk.l2.accumulate(a, rows, h);
        }
        self.out_ln.forward(h, rows, u);
        self.out_proj.forward(u, rows, out);
    }
}
