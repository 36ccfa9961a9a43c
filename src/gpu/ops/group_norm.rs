//! `group_norm.wgsl` and `group_norm_backward.wgsl`: GroupNorm over channel-major rows (the
//! unet1d of docs/formats.md, "Model files"), optionally followed by Mish, and its input gradient.

use super::super::buffer::GBuf;
use super::super::recorder::{grid, Recorder};
use super::super::shaders::Kernel;
use super::{read, write, Interface};

/// The storage bindings of `group_norm.wgsl`.
pub(crate) const INTERFACE: Interface = Interface {
    storage: &[read("x"), read("gamma"), read("beta"), write("y")],
    params: GroupNormParams::LAYOUT,
};

/// The storage bindings of `group_norm_backward.wgsl`.
pub(crate) const BWD_INTERFACE: Interface =
    Interface { storage: &[read("x"), read("gamma"), read("dy"), write("dx")], params: GnBwdParams::LAYOUT };

params! {
"GroupNormParams"
/// `group_norm.wgsl` GroupNormParams.
pub struct GroupNormParams {
    /// Number of rows.
    pub rows: u32,
    /// Channels C.
    pub channels: u32,
    /// Length L.
    pub len: u32,
    /// Groups G (dividing C).
    pub groups: u32,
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
    /// Offset of the shift beta.
    pub beta_off: u32,
    /// 1: Mish after the norm; 0: none.
    pub act: u32,
    /// Workgroups in x of the dispatch grid (`grid.wgsl`).
    pub grid_x: u32,
}
}

impl GroupNormParams {
    /// The shape of `s` (its row strides kept), x and y at offset 0, `mish` after the norm.
    pub fn new(s: &crate::nn::kernels::NormShape, gamma_off: u32, beta_off: u32, mish: bool) -> Self {
        Self {
            rows: s.rows as u32,
            channels: s.channels as u32,
            len: s.len as u32,
            groups: s.groups as u32,
            ldx: s.ldx as u32,
            ldy: s.ldy as u32,
            gamma_off,
            beta_off,
            act: mish as u32,
            ..Default::default()
        }
    }
}

params! {
"GnBwdParams"
/// `group_norm_backward.wgsl` GnBwdParams.
pub struct GnBwdParams {
    /// Number of rows.
    pub rows: u32,
    /// Channels C.
    pub channels: u32,
    /// Length L.
    pub len: u32,
    /// Groups G.
    pub groups: u32,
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
    pub _pad: [u32; 3],
}
}

impl GnBwdParams {
    /// The shape of `s`: x and dx at row stride `s.ldx`, dy at `s.ldy`, all at offset 0.
    pub fn new(s: &crate::nn::kernels::NormShape, gamma_off: u32, accumulate: bool) -> Self {
        Self {
            rows: s.rows as u32,
            channels: s.channels as u32,
            len: s.len as u32,
            groups: s.groups as u32,
            ldx: s.ldx as u32,
            ldy: s.ldy as u32,
            lddx: s.ldx as u32,
            gamma_off,
            accumulate: accumulate as u32,
            ..Default::default()
        }
    }
}

impl Recorder {
    /// GroupNorm (and Mish when `p.act` is 1) of `p.rows` rows.
    pub fn group_norm(&mut self, x: &GBuf, gamma: &GBuf, beta: &GBuf, y: &GBuf, mut p: GroupNormParams) {
        let n = p.rows as usize * p.groups as usize;
        if n == 0 {
            return;
        }
        let g = grid(n);
        p.grid_x = g[0];
        self.push(Kernel::GroupNorm, "group_norm", (0, 0, 0), &[x, gamma, beta, y], &p, g);
    }

    /// GroupNorm input gradient: `dx (+)= GN'(x)^T dy`.
    pub fn group_norm_bwd(&mut self, x: &GBuf, gamma: &GBuf, dy: &GBuf, dx: &GBuf, mut p: GnBwdParams) {
        let n = p.rows as usize * p.groups as usize;
        if n == 0 {
            return;
        }
        let g = grid(n);
        p.grid_x = g[0];
        self.push(Kernel::GroupNormBwd, "group_norm_bwd", (0, 0, 0), &[x, gamma, dy, dx], &p, g);
    }
}
