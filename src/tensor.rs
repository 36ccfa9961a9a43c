//! A plain named-tensor store: the weights of a model as f32 arrays with shapes; and the one
//! encoding of a tensor for a safetensors file (`Raw`), which model files, data sets and
//! training checkpoints write through.

use std::borrow::Cow;
use std::collections::BTreeMap;

use safetensors::tensor::{Dtype, View};

/// A dense row-major f32 tensor.
#[derive(Clone, Debug, PartialEq)]
pub struct Tensor {
    /// The shape.
    pub shape: Vec<usize>,
    /// The elements, row-major.
    pub data: Vec<f32>,
}

impl Tensor {
    /// A tensor from a shape and its row-major data (`data.len()` must equal the shape's product).
    pub fn new(shape: Vec<usize>, data: Vec<f32>) -> Self {
        assert_eq!(shape.iter().product::<usize>(), data.len(), "tensor data does not match shape {shape:?}");
        Self { shape, data }
    }
    /// A tensor of zeros.
    pub fn zeros(shape: Vec<usize>) -> Self {
        let n = shape.iter().product();
        Self { shape, data: vec![0.0; n] }
    }
    /// Number of elements.
    pub fn len(&self) -> usize {
        self.data.len()
    }
    /// True when the tensor has no elements.
    pub fn is_empty(&self) -> bool {
        self.data.is_empty()
    }
}

/// Weights by PyTorch-style name (`blocks.0.l1.weight`, ...), docs/formats.md, "Model files".
pub type Weights = BTreeMap<String, Tensor>;

/// One tensor encoded for writing to a safetensors file: dtype, shape and its little-endian bytes
/// (borrowed from the values where they already are those bytes).
pub(crate) struct Raw<'a> {
    dtype: Dtype,
    shape: Vec<usize>,
    data: Cow<'a, [u8]>,
}

impl<'a> Raw<'a> {
    /// F32 values.
    pub(crate) fn f32(shape: Vec<usize>, v: &'a [f32]) -> Self {
        #[cfg(target_endian = "little")]
        let data = Cow::Borrowed(bytemuck::cast_slice(v));
        #[cfg(not(target_endian = "little"))]
        let data = Cow::Owned(v.iter().flat_map(|x| x.to_le_bytes()).collect());
        Self { dtype: Dtype::F32, shape, data }
    }

    /// I64 values.
    pub(crate) fn i64(shape: Vec<usize>, v: &[i64]) -> Self {
        Self { dtype: Dtype::I64, shape, data: Cow::Owned(v.iter().flat_map(|x| x.to_le_bytes()).collect()) }
    }

    /// BOOL values (one byte each, 0 or 1).
    pub(crate) fn bool(shape: Vec<usize>, v: &[bool]) -> Self {
        Self { dtype: Dtype::BOOL, shape, data: Cow::Owned(v.iter().map(|&b| b as u8).collect()) }
    }

    /// F16 values rounded from f32; `Err(i)`: value `i` is outside the f16 range (the first such).
    pub(crate) fn f16(shape: Vec<usize>, v: &[f32]) -> std::result::Result<Self, usize> {
        let mut data = Vec::with_capacity(v.len() * 2);
        for (i, &x) in v.iter().enumerate() {
            let h = half::f16::from_f32(x);
            if !h.is_finite() {
                return Err(i);
            }
            data.extend(h.to_le_bytes());
        }
        Ok(Self { dtype: Dtype::F16, shape, data: Cow::Owned(data) })
    }
}

impl View for Raw<'_> {
    fn dtype(&self) -> Dtype {
        self.dtype
    }
    fn shape(&self) -> &[usize] {
        &self.shape
    }
    fn data(&self) -> Cow<'_, [u8]> {
        Cow::Borrowed(&self.data)
    }
    fn data_len(&self) -> usize {
        self.data.len()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn raw_holds_the_little_endian_bytes_of_each_dtype() {
        let v = [1.5f32, -0.0, f32::NAN, 3e38];
        let r = Raw::f32(vec![2, 2], &v);
        assert_eq!((r.dtype(), r.shape(), r.data_len()), (Dtype::F32, &[2usize, 2][..], 16));
        assert_eq!(r.data().as_ref(), v.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<_>>());
        let r = Raw::i64(vec![2], &[-1, 7]);
        assert_eq!((r.dtype(), r.data_len()), (Dtype::I64, 16));
        assert_eq!(r.data().as_ref(), [(-1i64).to_le_bytes(), 7i64.to_le_bytes()].concat());
        let r = Raw::bool(vec![3], &[true, false, true]);
        assert_eq!((r.dtype(), r.data().as_ref()), (Dtype::BOOL, &[1u8, 0, 1][..]));
        let r = Raw::f16(vec![2], &[1.0, -2.5]).unwrap();
        let want = [half::f16::from_f32(1.0).to_le_bytes(), half::f16::from_f32(-2.5).to_le_bytes()].concat();
        assert_eq!((r.dtype(), r.data().as_ref()), (Dtype::F16, &want[..]));
        // the first value outside the f16 range is named
        assert_eq!(Raw::f16(vec![3], &[1.0, 7e4, f32::INFINITY]).err(), Some(1));
    }
}
