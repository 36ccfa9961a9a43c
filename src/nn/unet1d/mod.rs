//! The `unet1d` of docs/formats.md (Diffuser's temporal U-Net with diffusers' `UNet1DModel`
//! tensor names), written once over the op interface ([`super::ops::Ops`]) for every engine:
//! the sample turned channel-major, down blocks of residual blocks and stride-2 convolutions,
//! the mid block, up blocks joining each level's skip and upsampling by a transposed
//! convolution, the output block, and back to time-major. Every residual block adds
//! `time_emb(mish(temb))` per channel, `temb` the time path's output (plus the optional
//! `cond_proj(c) + label_emb[l]` of dmc's conditional models). The backward (the input VJP of
//! guidance, and the weight gradients of training on engines that train) is the same walk in
//! reverse.
//!
//! Every activation of a call has its own place, laid out once per call (`Places`) in the
//! slots of its role (`Slot::Unet*`), so the forward is its own tape and no op reads and writes
//! one buffer: the stream between layers alternates between two slots.

mod backward;
pub mod config;
mod cpu;
#[cfg(test)]
mod tests;

pub(crate) use cpu::UnetTape;

use crate::error::Result;

use super::layers::Time;
use super::ops::{Act, Bias, Conv as _, ConvOp, EmbRows, Ops, Params, Resid, Slot, StepVec, Steps, Tensor};
use config::{At, Unet1dConfig, RESNET_GROUPS};

/// Multiply-adds x 2 of one row's forward (the convolutions), for GFLOP/s reports.
pub(crate) fn flops_per_row(c: &Unet1dConfig) -> f64 {
    let (n, hz, c0) = (c.levels(), c.horizon, c.c0());
    let mut macs = 0usize;
    for (at, i, o) in c.resnets() {
        let len = match at {
            At::Down(l, _) => hz >> l,
            At::Mid(_) => hz >> (n - 1),
            At::Up(j, _) => hz >> (n - 1 - j),
        };
        macs += (o * i * 5 + o * o * 5 + if i != o { o * i } else { 0 }) * len;
    }
    for l in 0..n - 1 {
        let w = c.block_out_channels[l];
        macs += w * w * 3 * (hz >> (l + 1)) + w * w * 4 * (hz >> (l + 1));
    }
    macs += (c0 * c0 * 5 + c.channels * c0) * hz;
    2.0 * macs as f64
}

/// A residual block (diffusers' `ResidualTemporalBlock1D`, docs/formats.md, "unet1d").
pub struct ResBlock<P: Params> {
    /// `conv_in.conv1d [o, i, 5]`.
    pub conv_in: P::Conv,
    /// `conv_in.group_norm` (8 groups).
    pub norm_in: P::Norm,
    /// `conv_out.conv1d [o, o, 5]`.
    pub conv_out: P::Conv,
    /// `conv_out.group_norm` (8 groups).
    pub norm_out: P::Norm,
    /// `time_emb [o, c_0]`.
    pub time_emb: P::Lin,
    /// `residual_conv [o, i, 1]` when `i != o`.
    pub residual: Option<P::Conv>,
}

super::ops::params_struct_impls!(ResBlock { conv_in, norm_in, conv_out, norm_out, time_emb, residual });

/// The unet1d's layers on one engine (`P`: its parameter types).
pub struct Unet1d<P: Params> {
    /// The sizes.
    pub cfg: Unet1dConfig,
    /// `time_mlp.linear_1 [4 c_0, c_0]`, `time_mlp.linear_2 [c_0, 4 c_0]`.
    pub time: Time<P>,
    /// `cond_proj [c_0, C']`: a global condition added to `temb`.
    pub cond_proj: Option<P::Lin>,
    /// `label_emb.weight [K+1, c_0]`, added to `temb`, row K the null label.
    pub label_emb: Option<P::Emb>,
    /// Every residual block in the order of the forward ([`Unet1dConfig::resnets`]).
    pub resnets: Vec<ResBlock<P>>,
    /// `down_blocks.l.downsample.conv [c_l, c_l, 3]`, l < n - 1.
    pub downsample: Vec<P::Conv>,
    /// `up_blocks.j.upsample.conv` (ConvTranspose1d `[c, c, 4]`), j < n - 1.
    pub upsample: Vec<P::Conv>,
    /// `out_block.final_conv1d_1 [c_0, c_0, 5]`.
    pub out_conv1: P::Conv,
    /// `out_block.final_conv1d_gn` (G groups).
    pub out_norm: P::Norm,
    /// `out_block.final_conv1d_2 [C, c_0, 1]`.
    pub out_conv2: P::Conv,
}

super::ops::params_struct_impls!(Unet1d {
    cfg,
    time,
    cond_proj,
    label_emb,
    resnets,
    downsample,
    upsample,
    out_conv1,
    out_norm,
    out_conv2
});

/// The residual blocks' and output block's convolutions (kernel 5, padding 2; kernel 1).
const K5: ConvOp = ConvOp { stride: 1, pad: 2, transposed: false };
const K1: ConvOp = ConvOp { stride: 1, pad: 0, transposed: false };
/// The down blocks' downsampling (kernel 3, stride 2, padding 1: length / 2).
const DOWN: ConvOp = ConvOp { stride: 2, pad: 1, transposed: false };
/// The up blocks' upsampling (ConvTranspose1d kernel 4, stride 2, padding 1: length x 2).
const UP: ConvOp = ConvOp { stride: 2, pad: 1, transposed: true };

/// The inputs of one walk: `x [rows, D]` (time-major) and the global condition `[rows, C']`
/// when the model has one.
#[derive(Clone, Debug)]
pub struct UnetIn<'a, B> {
    /// The noisy sample.
    pub x: &'a Tensor<B>,
    /// The global condition.
    pub cond: Option<&'a Tensor<B>>,
}

/// The time vector's Mish and its gradient, in a residual block's backward that takes it.
type TimeGrad<'a, B> = Option<(&'a Tensor<B>, &'a Tensor<B>)>;

/// A place in a slot: a tensor whose buffer is the slot itself, made an engine's tensor by
/// [`Bufs::at`].
type Place = Tensor<Slot>;

/// One residual block's activations.
#[derive(Clone, Debug)]
struct ResActs {
    c1: Place,
    g1: Place,
    u: Place,
    c2: Place,
    g2: Place,
    tp: Place,
}

/// One op of the forward between stream tensors.
#[derive(Clone, Debug)]
enum Step {
    /// Residual block `k` of [`Unet1d::resnets`].
    Res { k: usize, inp: Place, out: Place, acts: Box<ResActs> },
    /// Down block `l`'s downsampling.
    Down { l: usize, inp: Place, out: Place },
    /// An up block's `cat(a, b)`.
    Cat { a: Place, b: Place, out: Place },
    /// Up block `j`'s upsampling.
    Up { j: usize, inp: Place, out: Place },
}

/// Every place of one call's activations.
#[derive(Clone, Debug)]
struct Places {
    steps: Vec<Step>,
    /// The channel-major input.
    x: Place,
    /// The output block's input, first convolution, GroupNorm and Mish.
    h: Place,
    c1: Place,
    g: Place,
    m: Place,
    /// The channel-major output.
    y: Place,
    /// Per-row steps: the sinusoid, `linear_1`'s output and its Mish, `temb`.
    time_rows: Option<[Place; 4]>,
    /// `temb + base` (models with a condition or labels).
    tb: Option<Place>,
    /// `mish` of the time vector (`temb` or `temb + base`).
    mt: Place,
    /// Elements used in each slot.
    used: [usize; Slot::COUNT],
}

impl Places {
    fn take(&mut self, slot: Slot, rows: usize, cols: usize) -> Place {
        let off = self.used[slot.index()];
        self.used[slot.index()] += rows * cols;
        Tensor::at(slot, off, rows, cols)
    }

    /// The next stream tensor, in the other stream slot than the previous one.
    fn stream(&mut self, parity: &mut bool, rows: usize, cols: usize) -> Place {
        *parity = !*parity;
        self.take(if *parity { Slot::UnetStreamB } else { Slot::UnetStreamA }, rows, cols)
    }

    /// The layout of a call of `rows` rows whose time vectors have `trows` rows (1: the step
    /// table's, shared).
    fn new<P: Params>(net: &Unet1d<P>, rows: usize, per_row: bool, has_base: bool) -> Self {
        let cfg = &net.cfg;
        let (c0, cc, hz, n) = (cfg.c0(), cfg.channels, cfg.horizon, cfg.levels());
        let trows = if per_row || has_base { rows } else { 1 };
        let none = Tensor::new(Slot::UnetStreamA, 0, 0);
        let mut lay = Places {
            steps: Vec::new(),
            x: none.clone(),
            h: none.clone(),
            c1: none.clone(),
            g: none.clone(),
            m: none.clone(),
            y: none.clone(),
            time_rows: None,
            tb: None,
            mt: none,
            used: [0; Slot::COUNT],
        };
        if per_row {
            lay.time_rows = Some([
                lay.take(Slot::UnetEmb, rows, c0),
                lay.take(Slot::UnetTimeZ, rows, 4 * c0),
                lay.take(Slot::UnetTimeS, rows, 4 * c0),
                lay.take(Slot::UnetTemb, rows, c0),
            ]);
        }
        if has_base {
            lay.tb = Some(lay.take(Slot::UnetTembBase, rows, c0));
        }
        lay.mt = lay.take(Slot::UnetTembMish, trows, c0);

        let mut parity = true; // the input goes to stream A
        lay.x = lay.stream(&mut parity, rows, cc * hz);
        let (mut h, mut len) = (lay.x.clone(), hz);
        let mut skips = Vec::new();
        let mut k = 0;
        let mut res = |lay: &mut Places, parity: &mut bool, inp: Place, len: usize| {
            let o = net.resnets[k].channels();
            let acts = Box::new(ResActs {
                c1: lay.take(Slot::UnetConvIn, rows, o * len),
                g1: lay.take(Slot::UnetNormIn, rows, o * len),
                u: lay.take(Slot::UnetMid, rows, o * len),
                c2: lay.take(Slot::UnetConvOut, rows, o * len),
                g2: lay.take(Slot::UnetNormOut, rows, o * len),
                tp: lay.take(Slot::UnetTproj, trows, o),
            });
            let out = lay.stream(parity, rows, o * len);
            lay.steps.push(Step::Res { k, inp, out: out.clone(), acts });
            k += 1;
            out
        };
        let c = &cfg.block_out_channels;
        for (l, &cl) in c.iter().enumerate() {
            for _ in 0..=cfg.layers_per_block {
                h = res(&mut lay, &mut parity, h, len);
            }
            skips.push(h.clone());
            if l + 1 < n {
                len = DOWN.lout(&net.downsample[l], len);
                let out = lay.stream(&mut parity, rows, cl * len);
                lay.steps.push(Step::Down { l, inp: h, out: out.clone() });
                h = out;
            }
        }
        for _ in 0..=cfg.layers_per_block {
            h = res(&mut lay, &mut parity, h, len);
        }
        for j in 0..n - 1 {
            let skip = skips[n - 1 - j].clone();
            let out = lay.take(Slot::UnetCat, rows, h.cols + skip.cols);
            lay.steps.push(Step::Cat { a: h, b: skip, out: out.clone() });
            h = out;
            for _ in 0..=cfg.layers_per_block {
                h = res(&mut lay, &mut parity, h, len);
            }
            len = UP.lout(&net.upsample[j], len);
            let out = lay.stream(&mut parity, rows, c[n - 2 - j] * len);
            lay.steps.push(Step::Up { j, inp: h, out: out.clone() });
            h = out;
        }
        assert_eq!(len, hz, "unet1d: the up blocks bring the length back");
        lay.c1 = lay.take(Slot::UnetConvIn, rows, c0 * hz);
        lay.g = lay.take(Slot::UnetNormIn, rows, c0 * hz);
        lay.m = lay.take(Slot::UnetMid, rows, c0 * hz);
        lay.h = h;
        lay.y = lay.stream(&mut parity, rows, cc * hz);
        lay
    }
}

/// The gradient's place of a stream tensor.
fn grad_of(p: &Place) -> Place {
    let buf = match p.buf {
        Slot::UnetStreamA => Slot::UnetGradA,
        Slot::UnetStreamB => Slot::UnetGradB,
        Slot::UnetCat => Slot::UnetGradCat,
        s => panic!("{s:?} is not a stream slot"),
    };
    Tensor { buf, ..p.clone() }
}

/// The engine's buffer of each slot a walk uses.
struct Bufs<B>(Vec<Option<B>>);

impl<B: Clone> Bufs<B> {
    /// One buffer per slot of `used` elements (those with any).
    fn get<O: Ops<Buf = B>>(o: &mut O, used: &[usize; Slot::COUNT], slots: &[Slot]) -> Result<Self> {
        let mut v = vec![None; Slot::COUNT];
        for &s in slots {
            let n = used[s.index()];
            if n > 0 {
                v[s.index()] = Some(o.scratch(s, 1, n, 1)?.buf);
            }
        }
        Ok(Self(v))
    }

    fn at(&self, p: &Place) -> Tensor<B> {
        let buf = self.0[p.buf.index()].clone().unwrap_or_else(|| panic!("{:?} has a buffer", p.buf));
        Tensor { buf, off: p.off, rows: p.rows, cols: p.cols, ld: p.ld }
    }
}

/// The forward's slots.
const FORWARD_SLOTS: [Slot; 15] = [
    Slot::UnetStreamA,
    Slot::UnetStreamB,
    Slot::UnetCat,
    Slot::UnetConvIn,
    Slot::UnetNormIn,
    Slot::UnetMid,
    Slot::UnetConvOut,
    Slot::UnetNormOut,
    Slot::UnetTproj,
    Slot::UnetEmb,
    Slot::UnetTimeZ,
    Slot::UnetTimeS,
    Slot::UnetTemb,
    Slot::UnetTembBase,
    Slot::UnetTembMish,
];

impl<P: Params> Unet1d<P> {
    /// The elements one row takes in the largest slot of a forward and backward at the step
    /// table (an engine's bound on the rows of one call).
    pub fn largest_slot_per_row(&self) -> usize {
        Places::new(self, 1, false, self.has_base()).used.iter().copied().max().unwrap_or(0)
    }

    fn has_base(&self) -> bool {
        self.cond_proj.is_some() || self.label_emb.is_some()
    }

    /// The forward, `out [rows, D] = xhat_0`, at the engine's step table or with one step per
    /// row (the time path then runs per row and gets gradients in the backward). Every
    /// activation is kept in the engine's `Unet*` slots for [`Unet1d::backward`].
    pub fn forward<O: Ops<P = P>>(
        &self,
        o: &mut O,
        time: Steps<O::RowSteps>,
        inp: &UnetIn<O::Buf>,
        out: &Tensor<O::Buf>,
    ) -> Result<()> {
        let cfg = &self.cfg;
        let (rows, c0) = (inp.x.rows, cfg.c0());
        assert_eq!(inp.x.cols, cfg.dim, "unet1d: x is [rows, D]");
        let lay = Places::new(self, rows, matches!(time, Steps::Rows(_)), self.has_base());
        let b = Bufs::get(o, &lay.used, &FORWARD_SLOTS)?;

        // the time vector: temb (the table's, or each row's), plus the base
        let temb = match (time, &lay.time_rows) {
            (Steps::Table, _) => o.step_tensor(StepVec::Temb, c0),
            (Steps::Rows(ts), Some([e, z1, s1, t])) => {
                let (e, z1, s1, t) = (b.at(e), b.at(z1), b.at(s1), b.at(t));
                o.unet_sinusoid(ts, &e);
                o.linear(&e, &self.time.l1, &z1, Bias::Layer, Resid::None, Act::None);
                o.act(&z1, &s1, Act::Mish);
                o.linear(&s1, &self.time.l2, &t, Bias::Layer, Resid::None, Act::None);
                t
            }
            (Steps::Rows(_), None) => unreachable!("per-row steps are laid out"),
        };
        let tvec = match &lay.tb {
            Some(tb) => {
                let tb = b.at(tb);
                let mut written = false;
                if let (Some(cp), Some(c)) = (&self.cond_proj, inp.cond) {
                    o.linear(c, cp, &tb, Bias::Layer, Resid::None, Act::None);
                    written = true;
                }
                if let Some(e) = &self.label_emb {
                    o.emb_rows(e, EmbRows::Labels, &tb, written);
                }
                o.add_channels(&temb, &tb);
                tb
            }
            None => temb,
        };
        let mt = b.at(&lay.mt);
        o.act(&tvec, &mt, Act::Mish);

        o.transpose(inp.x, &b.at(&lay.x), cfg.horizon, cfg.channels);
        for st in &lay.steps {
            match st {
                Step::Res { k, inp, out, acts } => self.res_forward(o, &b, *k, inp, out, acts, &mt),
                Step::Down { l, inp, out } => {
                    o.conv(&b.at(inp), &self.downsample[*l], DOWN, &b.at(out), false)
                }
                Step::Cat { a, b: s, out } => o.cat(&b.at(a), &b.at(s), &b.at(out)),
                Step::Up { j, inp, out } => o.conv(&b.at(inp), &self.upsample[*j], UP, &b.at(out), false),
            }
        }
        let (c1, g, m, y) = (b.at(&lay.c1), b.at(&lay.g), b.at(&lay.m), b.at(&lay.y));
        o.conv(&b.at(&lay.h), &self.out_conv1, K5, &c1, false);
        o.group_norm(&c1, &self.out_norm, c0, cfg.norm_num_groups, &g);
        o.act(&g, &m, Act::Mish);
        o.conv(&m, &self.out_conv2, K1, &y, false);
        o.transpose(&y, out, cfg.channels, cfg.horizon);
        Ok(())
    }

    #[allow(clippy::too_many_arguments)]
    fn res_forward<O: Ops<P = P>>(
        &self,
        o: &mut O,
        b: &Bufs<O::Buf>,
        k: usize,
        inp: &Place,
        out: &Place,
        a: &ResActs,
        mt: &Tensor<O::Buf>,
    ) {
        let p = &self.resnets[k];
        let ch = p.channels();
        let (x, y) = (b.at(inp), b.at(out));
        let (c1, g1, u, c2, g2, tp) =
            (b.at(&a.c1), b.at(&a.g1), b.at(&a.u), b.at(&a.c2), b.at(&a.g2), b.at(&a.tp));
        o.conv(&x, &p.conv_in, K5, &c1, false);
        o.group_norm(&c1, &p.norm_in, ch, RESNET_GROUPS, &g1);
        o.act(&g1, &u, Act::Mish);
        o.linear(mt, &p.time_emb, &tp, Bias::Layer, Resid::None, Act::None);
        o.add_channels(&tp, &u);
        o.conv(&u, &p.conv_out, K5, &c2, false);
        o.group_norm(&c2, &p.norm_out, ch, RESNET_GROUPS, &g2);
        o.act(&g2, &y, Act::Mish);
        match &p.residual {
            Some(r) => o.conv(&x, r, K1, &y, true),
            // out += h (an accumulating identity: dy act'(z) with act' = 1)
            None => o.act_dx(&x, &x, &y, Act::None, true),
        }
    }
}

impl<P: Params> ResBlock<P> {
    /// The block's output channels (its GroupNorms').
    fn channels(&self) -> usize {
        self.conv_in.out()
    }
}
