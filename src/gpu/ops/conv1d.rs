//! `conv1d.wgsl`: Conv1d and ConvTranspose1d over channel-major rows (the unet1d of
//! docs/formats.md, "Model files"), and each one's input gradient through the other entry point.

use super::super::buffer::GBuf;
use super::super::recorder::{grid, Recorder};
use super::super::shaders::Kernel;
use super::{read, write, Interface};

/// The storage bindings of `conv1d.wgsl` (both entry points).
pub(crate) const INTERFACE: Interface =
    Interface { storage: &[read("x"), read("w"), read("b"), write("y")], params: ConvParams::LAYOUT };

/// [`ConvParams::flags`]: add the bias.
const BIAS: u32 = 1;
/// [`ConvParams::flags`]: add into y.
const ACCUMULATE: u32 = 2;

params! {
"ConvParams"
/// `conv1d.wgsl` ConvParams: a Conv1d (weight `[cout, cin, kernel]`) or ConvTranspose1d (weight
/// `[cin, cout, kernel]`) from x `[rows, cin, lin]` to y `[rows, cout, lout]`, rows `ldx` and
/// `ldy` apart. The launchers of the input gradients take the forward's parameters: x then
/// names the input's gradient and y the output's.
pub struct ConvParams {
    /// Number of rows.
    pub rows: u32,
    /// Input channels.
    pub cin: u32,
    /// Output channels.
    pub cout: u32,
    /// Input length.
    pub lin: u32,
    /// Output length.
    pub lout: u32,
    /// Kernel size.
    pub kernel: u32,
    /// Stride.
    pub stride: u32,
    /// Zero padding on each side.
    pub pad: u32,
    /// Offset of x.
    pub x_off: u32,
    /// Row stride of x.
    pub ldx: u32,
    /// Offset of the weight.
    pub w_off: u32,
    /// Offset of the bias.
    pub b_off: u32,
    /// Offset of y.
    pub y_off: u32,
    /// Row stride of y.
    pub ldy: u32,
    /// Bit 0: add the bias; bit 1: add into y.
    pub flags: u32,
    /// Workgroups in x of the dispatch grid (`grid.wgsl`).
    pub grid_x: u32,
}
}

impl ConvParams {
    /// The shape of `s` (contiguous or not: its row strides are kept), weight and bias at
    /// `w_off` and `b_off`, x and y at offset 0, no bias, not accumulating.
    pub fn new(s: &crate::nn::kernels::ConvShape, w_off: u32, b_off: u32) -> Self {
        Self {
            rows: s.rows as u32,
            cin: s.cin as u32,
            cout: s.cout as u32,
            lin: s.lin as u32,
            lout: s.lout() as u32,
            kernel: s.kernel as u32,
            stride: s.stride as u32,
            pad: s.pad as u32,
            ldx: s.ldx as u32,
            ldy: s.ldy as u32,
            w_off,
            b_off,
            ..Default::default()
        }
    }

    /// With the bias added (`flags` bit 0).
    pub fn with_bias(self) -> Self {
        Self { flags: self.flags | BIAS, ..self }
    }

    /// Adding into the output (`flags` bit 1): y for a forward, dx for an input gradient.
    pub fn accumulating(self) -> Self {
        Self { flags: self.flags | ACCUMULATE, ..self }
    }

    /// The same convolution read from y to x (the roles the input gradient's kernel sees),
    /// without the bias.
    fn swapped(&self) -> Self {
        Self {
            flags: self.flags & ACCUMULATE,
            cin: self.cout,
            cout: self.cin,
            lin: self.lout,
            lout: self.lin,
            x_off: self.y_off,
            ldx: self.ldy,
            y_off: self.x_off,
            ldy: self.ldx,
            ..*self
        }
    }
}

impl Recorder {
    fn conv(&mut self, entry: &'static str, x: &GBuf, w: &GBuf, b: &GBuf, y: &GBuf, mut p: ConvParams) {
        let n = p.rows as usize * p.cout as usize * p.lout as usize;
        if n == 0 {
            return;
        }
        let g = grid(n.div_ceil(64));
        p.grid_x = g[0];
        self.push(Kernel::Conv1d, entry, (0, 0, 0), &[x, w, b, y], &p, g);
    }

    /// Conv1d: `y (+)= conv(x, w) (+ b)`, the bias and the accumulation as `p.flags` says
    /// ([`ConvParams::with_bias`], [`ConvParams::accumulating`]).
    pub fn conv1d(&mut self, x: &GBuf, w: &GBuf, b: &GBuf, y: &GBuf, p: ConvParams) {
        self.conv("conv1d", x, w, b, y, p);
    }

    /// Conv1d input gradient of the convolution `p`: `dx (+)= conv'(dy)` with dx at
    /// (`p.x_off`, `p.ldx`), dy at (`p.y_off`, `p.ldy`), added into dx when `p` is
    /// [`ConvParams::accumulating`] (its bias flag is ignored). Runs ConvTranspose1d's kernel.
    pub fn conv1d_bwd(&mut self, w: &GBuf, dy: &GBuf, dx: &GBuf, p: ConvParams) {
        self.conv("conv_transpose1d", dy, w, w, dx, p.swapped());
    }

    /// ConvTranspose1d: `y (+)= convT(x, w) (+ b)`, flags as for [`Recorder::conv1d`].
    pub fn conv_transpose1d(&mut self, x: &GBuf, w: &GBuf, b: &GBuf, y: &GBuf, p: ConvParams) {
        self.conv("conv_transpose1d", x, w, b, y, p);
    }

    /// ConvTranspose1d input gradient of `p`: `dx (+)= convT'(dy)`, dx and dy as in
    /// [`Recorder::conv1d_bwd`]. Runs Conv1d's kernel.
    pub fn conv_transpose1d_bwd(&mut self, w: &GBuf, dy: &GBuf, dx: &GBuf, p: ConvParams) {
        self.conv("conv1d", dy, w, w, dx, p.swapped());
    }
}
