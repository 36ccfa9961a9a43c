//! `elementwise.wgsl`: activation, fill, guidance mix, in-buffer copy, scaled add and
//! inpainting pins over flat f32 ranges.

use super::super::buffer::GBuf;
use super::super::recorder::{grid, Recorder};
use super::super::shaders::Kernel;
use super::Act;
use super::{read, write, Interface};

/// The storage bindings of `elementwise.wgsl` (every entry point).
pub(crate) const INTERFACE: Interface =
    Interface { storage: &[read("x"), write("y")], params: EwParams::LAYOUT };

params! {
"EwParams"
/// `elementwise.wgsl` EwParams.
pub struct EwParams {
    /// Number of elements.
    pub n: u32,
    /// Offset of the input x.
    pub x_off: u32,
    /// Offset of the output y.
    pub y_off: u32,
    /// `act_fwd`: the activation, [`Act`] as u32.
    pub act: u32,
    /// The scalar of `fill`, `mix` (lambda) and `add_scaled`.
    pub value: f32,
    /// Workgroups in x of the dispatch grid (`grid.wgsl`).
    pub grid_x: u32,
    /// `pin`: pinned coordinates per row.
    pub width: u32,
    /// `pin`: the row stride of y.
    pub ld: u32,
}
}

impl Recorder {
    fn ew(&mut self, entry: &'static str, x: &GBuf, y: &GBuf, mut p: EwParams) {
        if p.n == 0 {
            return;
        }
        let g = grid((p.n as usize).div_ceil(64));
        p.grid_x = g[0];
        self.push(Kernel::Elementwise, entry, (0, 0, 0), &[x, y], &p, g);
    }

    /// `y[y_off + i] = act(x[x_off + i])`, `i < n` (x and y distinct buffers).
    pub fn act_fwd(&mut self, x: &GBuf, x_off: usize, y: &GBuf, y_off: usize, n: usize, act: Act) {
        let p = EwParams {
            n: n as u32,
            x_off: x_off as u32,
            y_off: y_off as u32,
            act: act.code(),
            ..Default::default()
        };
        self.ew("act_fwd", x, y, p);
    }

    /// `y[off .. off + n] = value`; `other` is any buffer but `y` (an unused binding).
    pub fn fill(&mut self, other: &GBuf, y: &GBuf, off: usize, n: usize, value: f32) {
        let p = EwParams { n: n as u32, y_off: off as u32, value, ..Default::default() };
        self.ew("fill", other, y, p);
    }

    /// Classifier-free guidance in place: `y[c_off + i] = (1 - lambda) y[u_off + i] + lambda
    /// y[c_off + i]`, `i < n`; `other` is any buffer but `y`.
    pub fn mix(&mut self, other: &GBuf, y: &GBuf, c_off: usize, u_off: usize, n: usize, lambda: f32) {
        let p = EwParams {
            n: n as u32,
            x_off: u_off as u32,
            y_off: c_off as u32,
            value: lambda,
            ..Default::default()
        };
        self.ew("mix", other, y, p);
    }

    /// `y[to + i] = y[from + i]`, `i < n` (non-overlapping); `other` is any buffer but `y`.
    pub fn copy_within(&mut self, other: &GBuf, y: &GBuf, from: usize, to: usize, n: usize) {
        let p = EwParams { n: n as u32, x_off: from as u32, y_off: to as u32, ..Default::default() };
        self.ew("copy_within", other, y, p);
    }

    /// `y[y_off + i] += value x[x_off + i]`, `i < n` (x and y distinct buffers).
    pub fn add_scaled(&mut self, x: &GBuf, x_off: usize, y: &GBuf, y_off: usize, n: usize, value: f32) {
        let p =
            EwParams { n: n as u32, x_off: x_off as u32, y_off: y_off as u32, value, ..Default::default() };
        self.ew("add_scaled", x, y, p);
    }

    /// Inpainting: `y[r ld + j_q] = table[width + r width + q]` for rows `r < rows` and `q <
    /// width`, where `table` starts with the `width` coordinates `j_q` (distinct, as exact f32
    /// integers) and then holds the pinned values `[rows, width]`.
    pub fn pin(&mut self, table: &GBuf, y: &GBuf, rows: usize, width: usize, ld: usize) {
        if width == 0 {
            return;
        }
        let p = EwParams {
            n: (rows * width) as u32,
            x_off: width as u32,
            width: width as u32,
            ld: ld as u32,
            ..Default::default()
        };
        self.ew("pin", table, y, p);
    }
}
