//! `rows.wgsl`: row gathers (label embeddings) and the transformer's time token.

use super::super::buffer::GBuf;
use super::super::recorder::{grid, Recorder};
use super::super::shaders::Kernel;
use super::{read, write, Interface};

/// The storage bindings of `rows.wgsl`.
pub(crate) const INTERFACE: Interface = Interface {
    storage: &[read("table"), read("emb"), read("idx"), write("out")],
    params: RowsParams::LAYOUT,
};

params! {
"RowsParams"
/// `rows.wgsl` RowsParams.
pub struct RowsParams {
    pub rows: u32,
    pub width: u32,
    pub use_table: u32,
    pub t_off: u32,
    pub use_emb: u32,
    pub e_off: u32,
    pub accumulate: u32,
    pub out_off: u32,
    pub out_stride: u32,
    pub out_row_off: u32,
    pub ldo: u32,
    pub _pad: u32,
}
}

impl Recorder {
    /// Row gathers / the time token.
    pub fn rows(&mut self, table: &GBuf, emb: &GBuf, idx: &GBuf, out: &GBuf, p: RowsParams) {
        let n = (p.rows * p.width) as usize;
        if n == 0 {
            return;
        }
        self.push(Kernel::Rows, "rows", (0, 0, 0), &[table, emb, idx, out], &p, grid(n.div_ceil(64)));
    }
}
