//! The unet1d packed for the device: its layers as offsets into the packed buffers (the network
//! itself is `nn::unet1d`, written once) and the host copy its per-step `temb` table is computed
//! from.

use crate::error::Result;
use crate::nn::cpu_ops::Cpu;
use crate::nn::layers::Time;
use crate::nn::unet1d::{ResBlock, Unet1d};
use crate::nn::Unet1dConfig;
use crate::tensor::Weights;

use super::{Cnv, Gpu, Packer};

/// The unet1d on the device.
pub(in crate::gpu) struct UnetNet {
    pub(in crate::gpu) net: Unet1d<Gpu>,
    /// The CPU's layers: the step tables' `temb` (and the file's exact tensor set, checked).
    pub(in crate::gpu) host: Unet1d<Cpu<f32>>,
}

impl Packer<'_> {
    /// A Conv1d (`[out, inp, k]`) or ConvTranspose1d (`[inp, out, k]`) in the f32 buffer.
    fn conv(&mut self, name: &str, inp: usize, out: usize, kernel: usize, transposed: bool) -> Result<Cnv> {
        let shape = if transposed { [inp, out, kernel] } else { [out, inp, kernel] };
        let w = self.tensor(&format!("{name}.weight"), &shape)?;
        let b = self.tensor(&format!("{name}.bias"), &[out])?;
        Ok(Cnv { w, b, inp, out, kernel })
    }
}

/// Pack the unet1d of `c` from `weights` (exactly its tensors).
pub(super) fn pack(pk: &mut Packer, c: &Unet1dConfig, weights: &Weights) -> Result<UnetNet> {
    let host = Unet1d::<Cpu<f32>>::load(c, weights)?;
    let (c0, n) = (c.c0(), c.levels());
    let w = &c.block_out_channels;
    let mut resnets = Vec::new();
    for (at, i, o) in c.resnets() {
        let p = at.name();
        let q = |s: &str| format!("{p}.{s}");
        resnets.push(ResBlock {
            conv_in: pk.conv(&q("conv_in.conv1d"), i, o, 5, false)?,
            norm_in: pk.ln(&q("conv_in.group_norm"), o)?,
            conv_out: pk.conv(&q("conv_out.conv1d"), o, o, 5, false)?,
            norm_out: pk.ln(&q("conv_out.group_norm"), o)?,
            time_emb: pk.lin(&q("time_emb"), o, c0)?,
            residual: if i != o { Some(pk.conv(&q("residual_conv"), i, o, 1, false)?) } else { None },
        });
    }
    let mut downsample = Vec::new();
    for (l, &cl) in w.iter().enumerate().take(n - 1) {
        downsample.push(pk.conv(&format!("down_blocks.{l}.downsample.conv"), cl, cl, 3, false)?);
    }
    let mut upsample = Vec::new();
    for j in 0..n - 1 {
        let o = w[n - 2 - j];
        upsample.push(pk.conv(&format!("up_blocks.{j}.upsample.conv"), o, o, 4, true)?);
    }
    let net = Unet1d {
        cfg: c.clone(),
        time: Time {
            l1: pk.lin("time_mlp.linear_1", 4 * c0, c0)?,
            l2: pk.lin("time_mlp.linear_2", c0, 4 * c0)?,
        },
        cond_proj: c.cond_dim.map(|cd| pk.lin("cond_proj", c0, cd)).transpose()?,
        label_emb: c.labels.map(|k| pk.tensor("label_emb.weight", &[k + 1, c0])).transpose()?,
        resnets,
        downsample,
        upsample,
        out_conv1: pk.conv("out_block.final_conv1d_1", c0, c0, 5, false)?,
        out_norm: pk.ln("out_block.final_conv1d_gn", c0)?,
        out_conv2: pk.conv("out_block.final_conv1d_2", c0, c.channels, 1, false)?,
    };
    Ok(UnetNet { net, host })
}
