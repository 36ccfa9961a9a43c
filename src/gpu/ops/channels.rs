//! `channels.wgsl`: Mish and its input gradient, the per-channel add of a residual block's time
//! projection and the per-row transpose of the unet1d (docs/formats.md, "Model files").

use super::super::buffer::GBuf;
use super::super::recorder::{grid, Recorder};
use super::super::shaders::Kernel;
use super::{read, write, Interface};

/// The storage bindings of `channels.wgsl` (every entry point).
pub(crate) const INTERFACE: Interface =
    Interface { storage: &[read("x"), read("dy"), write("y")], params: ChannelParams::LAYOUT };

params! {
"ChannelParams"
/// `channels.wgsl` ChannelParams.
pub struct ChannelParams {
    /// Number of elements (`rows * channels * len` for the per-row ops).
    pub n: u32,
    /// Offset of x.
    pub x_off: u32,
    /// Row stride of x (`add_channels`: of the vector table; 0 shares one vector).
    pub ldx: u32,
    /// Offset of dy (`mish_bwd`).
    pub dy_off: u32,
    /// Offset of y.
    pub y_off: u32,
    /// Row stride of y.
    pub ldy: u32,
    /// Channels per row.
    pub channels: u32,
    /// Length per channel.
    pub len: u32,
    /// `mish_bwd`: nonzero adds into y.
    pub accumulate: u32,
    /// Workgroups in x of the dispatch grid (`grid.wgsl`).
    pub grid_x: u32,
    /// Padding to the WGSL struct's size.
    pub _pad: [u32; 2],
}
}

/// A strided copy of `rows` rows of `width` numbers: row `r` of x at `x_off + r ldx` to row `r`
/// of y at `y_off + r ldy` (`ldx = 0`: one row copied to every row of y).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct RowCopy {
    /// Rows.
    pub rows: usize,
    /// Numbers per row.
    pub width: usize,
    /// Offset of x.
    pub x_off: usize,
    /// Row stride of x.
    pub ldx: usize,
    /// Offset of y.
    pub y_off: usize,
    /// Row stride of y.
    pub ldy: usize,
}

impl Recorder {
    fn channels(&mut self, entry: &'static str, x: &GBuf, dy: &GBuf, y: &GBuf, mut p: ChannelParams) {
        if p.n == 0 {
            return;
        }
        let g = grid((p.n as usize).div_ceil(64));
        p.grid_x = g[0];
        self.push(Kernel::Channels, entry, (0, 0, 0), &[x, dy, y], &p, g);
    }

    /// `y[y_off + i] = mish(x[x_off + i])`, `i < n` (x and y distinct buffers).
    pub fn mish(&mut self, x: &GBuf, x_off: usize, y: &GBuf, y_off: usize, n: usize) {
        let p = ChannelParams { n: n as u32, x_off: x_off as u32, y_off: y_off as u32, ..Default::default() };
        self.channels("mish_fwd", x, x, y, p);
    }

    /// Mish input gradient: `dx[dx_off + i] (+)= dy[dy_off + i] mish'(x[x_off + i])`, `i < n`,
    /// x the recorded input (dx distinct from x and dy).
    #[allow(clippy::too_many_arguments)]
    pub fn mish_bwd(
        &mut self,
        x: &GBuf,
        x_off: usize,
        dy: &GBuf,
        dy_off: usize,
        dx: &GBuf,
        dx_off: usize,
        n: usize,
        accumulate: bool,
    ) {
        let p = ChannelParams {
            n: n as u32,
            x_off: x_off as u32,
            dy_off: dy_off as u32,
            y_off: dx_off as u32,
            accumulate: accumulate as u32,
            ..Default::default()
        };
        self.channels("mish_bwd", x, dy, dx, p);
    }

    /// `y[y_off + r ldy + c len + l] += v[v_off + r ldv + c]` over `rows x channels x len`
    /// (`ldv = 0`: one vector for every row); `v` and `y` distinct buffers.
    #[allow(clippy::too_many_arguments)]
    pub fn add_channels(
        &mut self,
        v: &GBuf,
        v_off: usize,
        ldv: usize,
        y: &GBuf,
        y_off: usize,
        ldy: usize,
        rows: usize,
        channels: usize,
        len: usize,
    ) {
        let p = ChannelParams {
            n: (rows * channels * len) as u32,
            x_off: v_off as u32,
            ldx: ldv as u32,
            y_off: y_off as u32,
            ldy: ldy as u32,
            channels: channels as u32,
            len: len as u32,
            ..Default::default()
        };
        self.channels("add_channels", v, v, y, p);
    }

    /// Per row, `x [a, b]` (contiguous rows at `x_off`) to `y [b, a]` (at `y_off`):
    /// `y[r, j, i] = x[r, i, j]`; `(a, b) = (L, C)` turns dmc's time-major sample channel-major.
    #[allow(clippy::too_many_arguments)]
    pub fn transpose(
        &mut self,
        x: &GBuf,
        x_off: usize,
        y: &GBuf,
        y_off: usize,
        rows: usize,
        a: usize,
        b: usize,
    ) {
        let p = ChannelParams {
            n: (rows * a * b) as u32,
            x_off: x_off as u32,
            ldx: (a * b) as u32,
            y_off: y_off as u32,
            ldy: (a * b) as u32,
            channels: a as u32,
            len: b as u32,
            ..Default::default()
        };
        self.channels("transpose", x, x, y, p);
    }

    /// The strided copy `c` from x into y (distinct buffers): `transpose` of one channel, so
    /// every number is moved as it is.
    pub fn copy_rows(&mut self, x: &GBuf, y: &GBuf, c: RowCopy) {
        let p = ChannelParams {
            n: (c.rows * c.width) as u32,
            x_off: c.x_off as u32,
            ldx: c.ldx as u32,
            y_off: c.y_off as u32,
            ldy: c.ldy as u32,
            channels: 1,
            len: c.width as u32,
            ..Default::default()
        };
        self.channels("transpose", x, x, y, p);
    }
}
