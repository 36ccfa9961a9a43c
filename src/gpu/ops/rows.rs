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
    /// Number of rows.
    pub rows: u32,
    /// Row width.
    pub width: u32,
    /// Nonzero: add the table row at `t_off`.
    pub use_table: u32,
    /// Offset of the table row.
    pub t_off: u32,
    /// Nonzero: add embedding row `idx[r]`.
    pub use_emb: u32,
    /// Offset of the embedding table.
    pub e_off: u32,
    /// Nonzero: add to out instead of overwriting it.
    pub accumulate: u32,
    /// Offset of out.
    pub out_off: u32,
    /// Output row r goes to row `r * out_stride + out_row_off`.
    pub out_stride: u32,
    /// See `out_stride`.
    pub out_row_off: u32,
    /// Row stride of out.
    pub ldo: u32,
    /// Padding to the WGSL struct's size.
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
