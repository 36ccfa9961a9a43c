//! `layer_norm.wgsl` and `layer_norm_backward.wgsl`: LayerNorm (docs/formats.md, "Model files") and its input
//! gradient.

use super::super::buffer::GBuf;
use super::super::recorder::{grid, Recorder};
use super::super::shaders::Kernel;
use super::{read, write, Interface};

/// The storage bindings of `layer_norm.wgsl`.
pub(crate) const INTERFACE: Interface = Interface {
    storage: &[read("x"), read("gamma"), read("shift"), write("y")],
    params: LayerNormParams::LAYOUT,
};

/// The storage bindings of `layer_norm_backward.wgsl`.
pub(crate) const BWD_INTERFACE: Interface =
    Interface { storage: &[read("x"), read("gamma"), read("dy"), write("dx")], params: LnBwdParams::LAYOUT };

params! {
"LayerNormParams"
/// `layer_norm.wgsl` LayerNormParams.
pub struct LayerNormParams {
    /// Number of rows.
    pub rows: u32,
    /// Row width.
    pub width: u32,
    /// Offset of x.
    pub x_off: u32,
    /// Row stride of x.
    pub ldx: u32,
    /// Offset of y.
    pub y_off: u32,
    /// Row stride of y.
    pub ldy: u32,
    /// Offset of the scale gamma.
    pub gamma_off: u32,
    /// Offset of the shift (the bias, or the per-step table).
    pub shift_off: u32,
    /// Workgroups in x of the dispatch grid (`grid.wgsl`).
    pub grid_x: u32,
    /// Padding to the WGSL struct's size.
    pub _pad: [u32; 3],
}
}

impl LayerNormParams {
    /// Contiguous `[rows, width]` in and out.
    pub fn new(rows: usize, width: usize, gamma_off: u32, shift_off: u32) -> Self {
        let w = width as u32;
        Self { rows: rows as u32, width: w, ldx: w, ldy: w, gamma_off, shift_off, ..Default::default() }
    }
}

params! {
"LnBwdParams"
/// `layer_norm_backward.wgsl` LnBwdParams.
pub struct LnBwdParams {
    /// Number of rows.
    pub rows: u32,
    /// Row width.
    pub width: u32,
    /// Offset of the recorded input x.
    pub x_off: u32,
    /// Row stride of x.
    pub ldx: u32,
    /// Offset of the output gradient dy.
    pub dy_off: u32,
    /// Row stride of dy.
    pub ldy: u32,
    /// Offset of the input gradient dx.
    pub dx_off: u32,
    /// Row stride of dx.
    pub lddx: u32,
    /// Offset of the scale gamma.
    pub gamma_off: u32,
    /// Nonzero: `dx += ...`.
    pub accumulate: u32,
    /// Workgroups in x of the dispatch grid (`grid.wgsl`).
    pub grid_x: u32,
    /// Padding to the WGSL struct's size.
    pub _pad: u32,
}
}

impl LnBwdParams {
    /// Contiguous `[rows, width]` x, dy and dx; `accumulate` adds into dx.
    pub fn new(rows: usize, width: usize, gamma_off: u32, accumulate: bool) -> Self {
        let w = width as u32;
        Self {
            rows: rows as u32,
            width: w,
            ldx: w,
            ldy: w,
            lddx: w,
            gamma_off,
            accumulate: accumulate as u32,
            ..Default::default()
        }
    }
}

impl Recorder {
    /// LayerNorm of `p.rows` rows.
    pub fn layer_norm(&mut self, x: &GBuf, gamma: &GBuf, shift: &GBuf, y: &GBuf, mut p: LayerNormParams) {
        if p.rows == 0 {
            return;
        }
        let g = grid(p.rows as usize);
        p.grid_x = g[0];
        self.push(Kernel::LayerNorm, "layer_norm", (0, 0, 0), &[x, gamma, shift, y], &p, g);
    }

    /// LayerNorm input gradient of `p.rows` rows: `dx (+)= LN'(x)^T dy`.
    pub fn layer_norm_bwd(&mut self, x: &GBuf, gamma: &GBuf, dy: &GBuf, dx: &GBuf, mut p: LnBwdParams) {
        if p.rows == 0 {
            return;
        }
        let g = grid(p.rows as usize);
        p.grid_x = g[0];
        self.push(Kernel::LayerNormBwd, "layer_norm_bwd", (0, 0, 0), &[x, gamma, dy, dx], &p, g);
    }
}
