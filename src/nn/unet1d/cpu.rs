//! The unet1d on the CPU engine: its layers read by name from a safetensors file (exactly the
//! tensors of docs/formats.md's table, no more and no fewer), its parameters walked by name,
//! its step table, and the engine's calls of the walk.

use crate::error::{Error, Result};
use crate::tensor::Weights;

use super::super::call::{StepTable, Workspace};
use super::super::cpu_ops::{Cpu, CpuBuf, CpuIo, CpuOps};
use super::super::kernels::{mish, unet_time_embedding};
use super::super::layers::{load_tensor, Conv1d, LayerNorm, Linear, Time};
use super::super::ops::{Steps, Tensor};
use super::super::record::{call_tensors, grad_tensors, CallTape, TimeIn};
use super::super::scalar::Scalar;
use super::config::{At, Unet1dConfig};
use super::{ResBlock, Unet1d, UnetIn};

impl<F: Scalar> Unet1d<Cpu<F>> {
    /// Every tensor of `cfg` from `w`, which must hold exactly those: a missing, misshapen or
    /// extra tensor is an error naming it.
    pub fn load(cfg: &Unet1dConfig, w: &Weights) -> Result<Self> {
        let expected = cfg.expected_tensors();
        if let Some(extra) = w.keys().find(|k| !expected.iter().any(|(n, _)| n == *k)) {
            return Err(Error::model(format!("tensor `{extra}` is not a tensor of this unet1d")));
        }
        let (c0, n) = (cfg.c0(), cfg.levels());
        let c = &cfg.block_out_channels;
        let resnets = cfg
            .resnets()
            .into_iter()
            .map(|(at, i, o)| {
                let p = at.name();
                let q = |s: &str| format!("{p}.{s}");
                Ok(ResBlock {
                    conv_in: Conv1d::load(w, &q("conv_in.conv1d"), i, o, 5, false)?,
                    norm_in: LayerNorm::load(w, &q("conv_in.group_norm"), o)?,
                    conv_out: Conv1d::load(w, &q("conv_out.conv1d"), o, o, 5, false)?,
                    norm_out: LayerNorm::load(w, &q("conv_out.group_norm"), o)?,
                    time_emb: Linear::load(w, &q("time_emb"), o, c0)?,
                    residual: (i != o)
                        .then(|| Conv1d::load(w, &q("residual_conv"), i, o, 1, false))
                        .transpose()?,
                })
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(Self {
            cfg: cfg.clone(),
            time: Time {
                l1: Linear::load(w, "time_mlp.linear_1", 4 * c0, c0)?,
                l2: Linear::load(w, "time_mlp.linear_2", c0, 4 * c0)?,
            },
            cond_proj: cfg.cond_dim.map(|cd| Linear::load(w, "cond_proj", c0, cd)).transpose()?,
            label_emb: cfg.labels.map(|k| load_tensor(w, "label_emb.weight", &[k + 1, c0])).transpose()?,
            resnets,
            downsample: (0..n - 1)
                .map(|l| Conv1d::load(w, &format!("down_blocks.{l}.downsample.conv"), c[l], c[l], 3, false))
                .collect::<Result<_>>()?,
            upsample: (0..n - 1)
                .map(|j| {
                    let o = c[n - 2 - j];
                    Conv1d::load(w, &format!("up_blocks.{j}.upsample.conv"), o, o, 4, true)
                })
                .collect::<Result<_>>()?,
            out_conv1: Conv1d::load(w, "out_block.final_conv1d_1", c0, c0, 5, false)?,
            out_norm: LayerNorm::load(w, "out_block.final_conv1d_gn", c0)?,
            out_conv2: Conv1d::load(w, "out_block.final_conv1d_2", c0, cfg.channels, 1, false)?,
        })
    }

    /// `temb = time_mlp.linear_2(mish(time_mlp.linear_1(emb(t - 1))))` of step `t`; the table
    /// has nothing else.
    pub fn step_table(&self, t: usize) -> StepTable<F> {
        let mut e = vec![F::zero(); self.time.l1.inp];
        unet_time_embedding(t.saturating_sub(1), &mut e);
        let mut z = self.time.l1.apply(&e);
        z.iter_mut().for_each(|v| *v = mish(*v));
        let temb = self.time.l2.apply(&z);
        StepTable { t, temb, block_t: Vec::new(), h_bias: Vec::new(), block_shift: Vec::new() }
    }
}

/// One walker per borrow kind: every parameter `(name, tensor)` in
/// [`Unet1dConfig::expected_tensors`] order.
macro_rules! unet_walkers {
    ($walk:ident $(, $m:tt)?) => {
        impl<F: Scalar> Conv1d<F> {
            fn $walk<'a>(&'a $($m)? self, name: &str, out: &mut Vec<(String, &'a $($m)? Vec<F>)>) {
                out.push((format!("{name}.weight"), &$($m)? self.weight));
                out.push((format!("{name}.bias"), &$($m)? self.bias));
            }
        }
        impl<F: Scalar> Unet1d<Cpu<F>> {
            pub(crate) fn $walk<'a>(&'a $($m)? self, out: &mut Vec<(String, &'a $($m)? Vec<F>)>) {
                let cfg = self.cfg.clone();
                let (n, r) = (cfg.levels(), cfg.layers_per_block);
                self.time.l1.$walk("time_mlp.linear_1", out);
                self.time.l2.$walk("time_mlp.linear_2", out);
                if let Some(c) = &$($m)? self.cond_proj {
                    c.$walk("cond_proj", out);
                }
                if let Some(e) = &$($m)? self.label_emb {
                    out.push(("label_emb.weight".into(), e));
                }
                let mut resnets = (&$($m)? self.resnets).into_iter();
                let mut downs = (&$($m)? self.downsample).into_iter();
                let mut ups = (&$($m)? self.upsample).into_iter();
                let mut block = |at: At, out: &mut Vec<(String, &'a $($m)? Vec<F>)>| {
                    let ResBlock { conv_in, norm_in, conv_out, norm_out, time_emb, residual } =
                        resnets.next().expect("one block per place");
                    let p = at.name();
                    conv_in.$walk(&format!("{p}.conv_in.conv1d"), out);
                    norm_in.$walk(&format!("{p}.conv_in.group_norm"), out);
                    conv_out.$walk(&format!("{p}.conv_out.conv1d"), out);
                    norm_out.$walk(&format!("{p}.conv_out.group_norm"), out);
                    time_emb.$walk(&format!("{p}.time_emb"), out);
                    if let Some(rc) = residual {
                        rc.$walk(&format!("{p}.residual_conv"), out);
                    }
                };
                for l in 0..n {
                    for m in 0..=r {
                        block(At::Down(l, m), out);
                    }
                    if l + 1 < n {
                        downs.next().expect("a downsampling").$walk(&format!("down_blocks.{l}.downsample.conv"), out);
                    }
                }
                for m in 0..=r {
                    block(At::Mid(m), out);
                }
                for j in 0..n - 1 {
                    for m in 0..=r {
                        block(At::Up(j, m), out);
                    }
                    ups.next().expect("an upsampling").$walk(&format!("up_blocks.{j}.upsample.conv"), out);
                }
                self.out_conv1.$walk("out_block.final_conv1d_1", out);
                self.out_norm.$walk("out_block.final_conv1d_gn", out);
                self.out_conv2.$walk("out_block.final_conv1d_2", out);
            }
        }
    };
}

unet_walkers!(walk);
unet_walkers!(walk_mut, mut);

/// What the CPU engine keeps of a recorded call besides its slots (which hold the activations):
/// the inputs the backward reads again.
#[derive(Clone, Debug, Default)]
pub(crate) struct UnetTape<F> {
    call: CallTape<F>,
    /// The step table of a call at one step.
    table: Option<StepTable<F>>,
}

impl<F: Scalar> Unet1d<Cpu<F>> {
    /// The CPU engine's walk: `out [rows, D] = xhat_0` with the working buffers in `ws`; with a
    /// tape, also keeps what [`Unet1d::run_backward`] reads (the arithmetic is the same).
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn run(
        &self,
        x: &[F],
        rows: usize,
        time: TimeIn<F>,
        cond: Option<&[F]>,
        labels: Option<&[u32]>,
        ws: &mut Workspace<F>,
        tape: Option<&mut UnetTape<F>>,
        out: &mut [F],
    ) {
        let d = self.cfg.dim;
        if let Some(tp) = tape {
            tp.call.keep(&x[..rows * d], rows, time, cond.unwrap_or(&[]), labels);
            tp.table = match time {
                TimeIn::Rows(_) => None,
                TimeIn::Table(t) => Some(t.clone()),
            };
        }
        let (table, steps) = match time {
            TimeIn::Table(t) => (Some(t), Steps::Table),
            TimeIn::Rows(ts) => (None, Steps::Rows(ts)),
        };
        let io = CpuIo {
            x: &x[..rows * d],
            cond: cond.unwrap_or(&[]),
            out: Some(&mut out[..rows * d]),
            ..Default::default()
        };
        let mut o = CpuOps::new(&mut ws.slots, io, table, labels, self.cfg.labels.unwrap_or(0));
        let (xt, ct) = call_tensors(rows, d, self.cfg.cond_dim.filter(|_| cond.is_some()));
        let inp = UnetIn { x: &xt, cond: ct.as_ref() };
        self.forward(&mut o, steps, &inp, &Tensor::new(CpuBuf::Out, rows, d))
            .expect("the CPU's scratch does not fail");
    }

    /// Backward of the last recorded [`Unet1d::run`] for `d_out [rows, D]`: writes `d_x` when
    /// given, and with `grad` adds every weight gradient (the time MLP's only for per-row steps).
    pub(crate) fn run_backward(
        &self,
        tp: &UnetTape<F>,
        ws: &mut Workspace<F>,
        d_out: &[F],
        grad: Option<&mut Unet1d<Cpu<F>>>,
        d_x: Option<&mut [F]>,
    ) {
        let (call, d) = (&tp.call, self.cfg.dim);
        let io = call.backward_io(d, d_out, d_x);
        let has_dx = io.dx.is_some();
        let null = self.cfg.labels.unwrap_or(0);
        let mut o = CpuOps::new(&mut ws.slots, io, tp.table.as_ref(), call.labels(), null);
        let (xt, ct) = call_tensors(call.rows, d, self.cfg.cond_dim.filter(|_| !call.cond.is_empty()));
        let inp = UnetIn { x: &xt, cond: ct.as_ref() };
        let (dot, dx) = grad_tensors(call.rows, d, has_dx);
        self.backward(&mut o, call.steps(), &inp, &dot, dx.as_ref(), grad)
            .expect("the CPU's scratch does not fail");
    }
}
