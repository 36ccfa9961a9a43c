//! The unet1d's sizes (docs/formats.md, "unet1d") and the tensors they imply, in the order the
//! network's parameters are walked.

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};

fn default_layers_per_block() -> usize {
    1
}
fn default_norm_num_groups() -> usize {
    8
}

/// GroupNorm groups of every residual block (diffusers' `ResidualTemporalBlock1D` fixes them,
/// whatever `norm_num_groups` says).
pub const RESNET_GROUPS: usize = 8;

/// The unet1d (docs/formats.md, "unet1d"): horizon H, C numbers per step (`dim = H C`), level
/// widths `block_out_channels`, `layers_per_block` L_b, `norm_num_groups` G of the output
/// block's GroupNorm; a dmc global condition and labels, both added to `temb`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Unet1dConfig {
    /// Data dimension D = H C.
    pub dim: usize,
    /// Horizon H (steps per sample).
    pub horizon: usize,
    /// Numbers per step C.
    pub channels: usize,
    /// Level widths `c_0, ..., c_{n-1}`.
    pub block_out_channels: Vec<usize>,
    /// Residual blocks per block beyond the first, L_b.
    #[serde(default = "default_layers_per_block")]
    pub layers_per_block: usize,
    /// Groups G of the output block's GroupNorm.
    #[serde(default = "default_norm_num_groups")]
    pub norm_num_groups: usize,
    /// Width of a global condition per row (`cond_proj [c_0, C']`, added to `temb`); `None`: none.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub cond_dim: Option<usize>,
    /// Number K of labels (`label_emb.weight [K+1, c_0]`, added to `temb`); `None`: no labels.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub labels: Option<usize>,
}

/// Sizes by name.
pub(crate) type Named = Vec<(&'static str, usize)>;

/// Where a residual block sits: down block `l`, the mid block or up block `j`, and its index
/// `m` in the block.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum At {
    /// `down_blocks.l.resnets.m`.
    Down(usize, usize),
    /// `mid_block.resnets.m`.
    Mid(usize),
    /// `up_blocks.j.resnets.m`.
    Up(usize, usize),
}

impl At {
    /// The residual block's name prefix.
    pub fn name(self) -> String {
        match self {
            At::Down(l, m) => format!("down_blocks.{l}.resnets.{m}"),
            At::Mid(m) => format!("mid_block.resnets.{m}"),
            At::Up(j, m) => format!("up_blocks.{j}.resnets.{m}"),
        }
    }
}

impl Unet1dConfig {
    /// Number of levels n.
    pub fn levels(&self) -> usize {
        self.block_out_channels.len()
    }

    /// `c_0`, the time embedding's width.
    pub fn c0(&self) -> usize {
        self.block_out_channels[0]
    }

    /// Every residual block `(where, in, out)`, in the order of the forward.
    pub fn resnets(&self) -> Vec<(At, usize, usize)> {
        let (c, n, r) = (&self.block_out_channels, self.levels(), self.layers_per_block);
        let mut v = Vec::new();
        for l in 0..n {
            let cin = if l == 0 { self.channels } else { c[l - 1] };
            for m in 0..=r {
                v.push((At::Down(l, m), if m == 0 { cin } else { c[l] }, c[l]));
            }
        }
        for m in 0..=r {
            v.push((At::Mid(m), c[n - 1], c[n - 1]));
        }
        for j in 0..n.saturating_sub(1) {
            let (i, o) = (2 * c[n - 1 - j], c[n - 2 - j]);
            for m in 0..=r {
                v.push((At::Up(j, m), if m == 0 { i } else { o }, o));
            }
        }
        v
    }

    /// Check the sizes: D = H C, at least one level, every width a positive multiple of 8,
    /// `c_0` a multiple of G, and H a multiple of `2^(n-1)`.
    pub fn validate(&self) -> Result<()> {
        let n = self.levels();
        if n == 0 {
            return Err(Error::invalid("arch.block_out_channels must name at least one level"));
        }
        if n > 24 {
            return Err(Error::invalid(format!("arch.block_out_channels has {n} levels, at most 24")));
        }
        if self.horizon == 0 || self.channels == 0 {
            return Err(Error::invalid("arch.horizon and arch.channels must be at least 1"));
        }
        if self.horizon.checked_mul(self.channels) != Some(self.dim) {
            return Err(Error::invalid(format!(
                "arch.dim = {} is not arch.horizon x arch.channels = {} x {}",
                self.dim, self.horizon, self.channels
            )));
        }
        if let Some(&c) = self.block_out_channels.iter().find(|&&c| c == 0 || c % RESNET_GROUPS != 0) {
            return Err(Error::invalid(format!(
                "arch.block_out_channels: {c} is not a positive multiple of {RESNET_GROUPS}"
            )));
        }
        let g = self.norm_num_groups;
        if g == 0 || self.c0() % g != 0 {
            return Err(Error::invalid(format!(
                "arch.norm_num_groups = {g} must divide block_out_channels[0] = {}",
                self.c0()
            )));
        }
        let m = 1usize << (n - 1);
        if self.horizon % m != 0 {
            return Err(Error::invalid(format!(
                "the unet1d's horizon {} must be a multiple of 2^(levels - 1) = {m} ({n} levels)",
                self.horizon
            )));
        }
        if let Some(0) = self.cond_dim {
            return Err(Error::invalid("arch.cond_dim must be at least 1"));
        }
        if let Some(0) = self.labels {
            return Err(Error::invalid("arch.labels must be at least 1"));
        }
        Ok(())
    }

    /// The sizes [`super::super::config::ArchConfig::validate`] bounds, by name, and the depths.
    pub(crate) fn sizes(&self) -> (Named, Named) {
        let widest = self.block_out_channels.iter().copied().max().unwrap_or(0);
        (
            vec![
                ("dim", self.dim),
                ("horizon", self.horizon),
                ("channels", self.channels),
                ("block_out_channels", widest),
                ("norm_num_groups", self.norm_num_groups),
                ("cond_dim", self.cond_dim.unwrap_or(0)),
                ("labels", self.labels.unwrap_or(0)),
            ],
            vec![("layers_per_block", self.layers_per_block)],
        )
    }

    /// Every tensor with its shape, in the order the network's parameters are walked.
    pub fn expected_tensors(&self) -> Vec<(String, Vec<usize>)> {
        let mut v: Vec<(String, Vec<usize>)> = Vec::new();
        let pair = |v: &mut Vec<(String, Vec<usize>)>, name: &str, w: Vec<usize>| {
            let out = w[0];
            v.push((format!("{name}.weight"), w));
            v.push((format!("{name}.bias"), vec![out]));
        };
        let c0 = self.c0();
        pair(&mut v, "time_mlp.linear_1", vec![4 * c0, c0]);
        pair(&mut v, "time_mlp.linear_2", vec![c0, 4 * c0]);
        if let Some(cd) = self.cond_dim {
            pair(&mut v, "cond_proj", vec![c0, cd]);
        }
        if let Some(k) = self.labels {
            v.push(("label_emb.weight".into(), vec![k + 1, c0]));
        }
        let c = &self.block_out_channels;
        let n = self.levels();
        let resnets = self.resnets();
        let block = |v: &mut Vec<(String, Vec<usize>)>, at: At| {
            let &(_, i, o) = resnets.iter().find(|r| r.0 == at).expect("a residual block");
            let p = at.name();
            pair(v, &format!("{p}.conv_in.conv1d"), vec![o, i, 5]);
            pair(v, &format!("{p}.conv_in.group_norm"), vec![o]);
            pair(v, &format!("{p}.conv_out.conv1d"), vec![o, o, 5]);
            pair(v, &format!("{p}.conv_out.group_norm"), vec![o]);
            pair(v, &format!("{p}.time_emb"), vec![o, c0]);
            if i != o {
                pair(v, &format!("{p}.residual_conv"), vec![o, i, 1]);
            }
        };
        for (l, &cl) in c.iter().enumerate() {
            for m in 0..=self.layers_per_block {
                block(&mut v, At::Down(l, m));
            }
            if l + 1 < n {
                pair(&mut v, &format!("down_blocks.{l}.downsample.conv"), vec![cl, cl, 3]);
            }
        }
        for m in 0..=self.layers_per_block {
            block(&mut v, At::Mid(m));
        }
        for j in 0..n - 1 {
            for m in 0..=self.layers_per_block {
                block(&mut v, At::Up(j, m));
            }
            let o = c[n - 2 - j];
            // ConvTranspose1d: [in, out, k], bias [out] (in = out here)
            pair(&mut v, &format!("up_blocks.{j}.upsample.conv"), vec![o, o, 4]);
        }
        pair(&mut v, "out_block.final_conv1d_1", vec![c0, c0, 5]);
        pair(&mut v, "out_block.final_conv1d_gn", vec![c0]);
        pair(&mut v, "out_block.final_conv1d_2", vec![self.channels, c0, 1]);
        v
    }
}
