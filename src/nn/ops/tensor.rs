//! The tensors of the op interface ([`Tensor`]).

/// A row-major `[rows, cols]` matrix at element `off` of an engine's buffer `buf`, its rows `ld`
/// elements apart: dense (`ld == cols`) unless it is a column view of a wider tensor
/// ([`Tensor::columns`]), which only the attention ops take (every other op asserts dense).
#[derive(Clone, Debug, PartialEq)]
pub struct Tensor<B> {
    /// The engine's buffer.
    pub buf: B,
    /// Element offset of row 0.
    pub off: usize,
    /// Rows.
    pub rows: usize,
    /// Columns.
    pub cols: usize,
    /// The row stride (`cols` for a dense tensor).
    pub ld: usize,
}

impl<B: Clone> Tensor<B> {
    /// A dense `[rows, cols]` tensor at the start of `buf`.
    pub fn new(buf: B, rows: usize, cols: usize) -> Self {
        Self::at(buf, 0, rows, cols)
    }

    /// A dense `[rows, cols]` tensor at element `off` of `buf`.
    pub fn at(buf: B, off: usize, rows: usize, cols: usize) -> Self {
        Self { buf, off, rows, cols, ld: cols }
    }

    /// Elements.
    pub fn len(&self) -> usize {
        self.rows * self.cols
    }

    /// Whether it has no element.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Whether its rows lie one after another.
    pub fn is_dense(&self) -> bool {
        self.ld == self.cols || self.rows <= 1
    }

    /// The elements from its first to its last, gaps included.
    pub fn extent(&self) -> usize {
        match self.rows {
            0 => 0,
            r => (r - 1) * self.ld + self.cols,
        }
    }

    /// The same elements of a dense tensor as `[rows, cols]` (`rows cols` must be its length).
    pub fn reshaped(&self, rows: usize, cols: usize) -> Self {
        assert!(self.is_dense() && rows * cols == self.len(), "reshape: a dense tensor of the same length");
        Self::at(self.buf.clone(), self.off, rows, cols)
    }

    /// Its first `rows` rows (the leading part of a dense tensor).
    pub fn first_rows(&self, rows: usize) -> Self {
        assert!(self.is_dense() && rows <= self.rows, "first_rows: a dense tensor of at least {rows} rows");
        Self::at(self.buf.clone(), self.off, rows, self.cols)
    }

    /// Columns `c0..c0 + cols` of every row: a view whose rows keep this tensor's stride (the
    /// queries, keys and values of a fused q|k|v projection).
    pub fn columns(&self, c0: usize, cols: usize) -> Self {
        assert!(c0 + cols <= self.cols, "columns {c0}..{} of a tensor of {}", c0 + cols, self.cols);
        Self { off: self.off + c0, cols, ..self.clone() }
    }

    /// The `i`-th tensor of this shape stored after this dense one in the same buffer (a tape's
    /// slot per layer).
    pub fn nth(&self, i: usize) -> Self {
        assert!(self.is_dense(), "nth of a column view");
        Self { off: self.off + i * self.len(), ..self.clone() }
    }
}

#[cfg(test)]
mod tests {
    use super::Tensor;

    #[test]
    fn column_views_keep_the_row_stride_and_dense_ops_refuse_them() {
        let t = Tensor::at((), 7, 4, 9);
        assert!(t.is_dense() && t.extent() == 36 && t.nth(1).off == 43);
        let k = t.columns(3, 3);
        assert_eq!((k.off, k.rows, k.cols, k.ld), (10, 4, 3, 9));
        assert!(!k.is_dense() && k.extent() == 3 * 9 + 3 && k.len() == 12);
        // a view of a view keeps the stride
        assert_eq!(k.columns(1, 2).off, 11);
        for f in [
            |k: &Tensor<()>| {
                let _ = k.nth(1);
            },
            |k: &Tensor<()>| {
                let _ = k.reshaped(3, 4);
            },
            |k: &Tensor<()>| {
                let _ = k.first_rows(1);
            },
        ] {
            let k = k.clone();
            assert!(std::panic::catch_unwind(move || f(&k)).is_err(), "a dense-only method took a view");
        }
        assert!(std::panic::catch_unwind(|| Tensor::at((), 0, 2, 4).columns(3, 2)).is_err());
    }
}
