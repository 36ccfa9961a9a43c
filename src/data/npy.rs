//! A small reader and writer for NumPy `.npy` arrays (format versions 1–3, C order), enough
//! for user data sets (docs/formats.md, "Data files (`dmc data`, `dmc train --data`)"): `<f4`, `<f8`, `<i8`,
//! `<i4`, `<i2`, `|i1`, `|u1`, `|b1` (and their `=` native-order spellings on this little-endian platform).

use std::path::Path;

use crate::error::{Error, Result};

const MAGIC: &[u8; 6] = b"\x93NUMPY";

/// The element types dmc reads.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum NpyDtype {
    /// `<f4`: little-endian f32.
    F4,
    /// `<f8`: little-endian f64.
    F8,
    /// `<i8`: little-endian i64.
    I8,
    /// `<i4`: little-endian i32.
    I4,
    /// `<i2`: little-endian i16.
    I2,
    /// `|i1`: i8.
    I1,
    /// `|u1`: u8.
    U1,
    /// `|b1`: bool, one byte each.
    Bool,
}

impl NpyDtype {
    fn parse(descr: &str) -> Option<Self> {
        let d = descr.strip_prefix(['<', '|', '=']).unwrap_or(descr);
        Some(match d {
            "f4" => Self::F4,
            "f8" => Self::F8,
            "i8" => Self::I8,
            "i4" => Self::I4,
            "i2" => Self::I2,
            "i1" => Self::I1,
            "u1" => Self::U1,
            "b1" => Self::Bool,
            _ => return None,
        })
    }

    /// Bytes per element.
    pub fn size(self) -> usize {
        match self {
            Self::F8 | Self::I8 => 8,
            Self::F4 | Self::I4 => 4,
            Self::I2 => 2,
            Self::I1 | Self::U1 | Self::Bool => 1,
        }
    }

    /// True for the floating-point types.
    pub fn is_float(self) -> bool {
        matches!(self, Self::F4 | Self::F8)
    }
}

/// A parsed array: its shape, element type and raw little-endian bytes.
#[derive(Clone, Debug, PartialEq)]
pub struct NpyArray {
    /// The array shape (C order).
    pub shape: Vec<usize>,
    /// The element type.
    pub dtype: NpyDtype,
    /// The elements as little-endian bytes, in C order.
    pub data: Vec<u8>,
}

impl NpyArray {
    /// Number of elements (the product of the shape; 1 for a 0-d array).
    pub fn len(&self) -> usize {
        self.shape.iter().product()
    }

    /// True when the array has no elements.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// An array held in memory (the Python package's numpy arrays): `descr` is the element
    /// type as numpy spells it (`<f4`, `|b1`, ...), `data` its little-endian C-order bytes.
    /// An unsupported type or a length that does not fit the shape is an error naming `what`.
    pub fn new(what: &str, descr: &str, shape: Vec<usize>, data: Vec<u8>) -> Result<NpyArray> {
        let bad = |m: String| Error::data(format!("{what}: {m}"));
        let dtype = NpyDtype::parse(descr).ok_or_else(|| bad(unsupported(descr)))?;
        let n = shape.iter().try_fold(1usize, |a, &s| a.checked_mul(s));
        let want = n.and_then(|n| n.checked_mul(dtype.size()));
        if want != Some(data.len()) {
            return Err(bad(format!("shape {shape:?} does not fit {} bytes of {descr}", data.len())));
        }
        Ok(NpyArray { shape, dtype, data })
    }

    /// The elements as f64 (integers and booleans converted exactly).
    pub fn to_f64(&self) -> Vec<f64> {
        let b = &self.data;
        match self.dtype {
            NpyDtype::F4 => {
                b.chunks_exact(4).map(|c| f32::from_le_bytes(c.try_into().unwrap()) as f64).collect()
            }
            NpyDtype::F8 => b.chunks_exact(8).map(|c| f64::from_le_bytes(c.try_into().unwrap())).collect(),
            _ => self.to_i64().into_iter().map(|v| v as f64).collect(),
        }
    }

    /// The elements as i64; floats are truncated (callers check `dtype` first).
    pub fn to_i64(&self) -> Vec<i64> {
        let b = &self.data;
        match self.dtype {
            NpyDtype::I8 => b.chunks_exact(8).map(|c| i64::from_le_bytes(c.try_into().unwrap())).collect(),
            NpyDtype::I4 => {
                b.chunks_exact(4).map(|c| i32::from_le_bytes(c.try_into().unwrap()) as i64).collect()
            }
            NpyDtype::I2 => b.chunks_exact(2).map(|c| i16::from_le_bytes([c[0], c[1]]) as i64).collect(),
            NpyDtype::I1 => b.iter().map(|&x| x as i8 as i64).collect(),
            NpyDtype::U1 | NpyDtype::Bool => b.iter().map(|&x| x as i64).collect(),
            NpyDtype::F4 | NpyDtype::F8 => self.to_f64().into_iter().map(|v| v as i64).collect(),
        }
    }
}

/// The header of an `.npy` file: shape, element type, and where the data starts.
#[derive(Clone, Debug, PartialEq)]
pub struct NpyHeader {
    /// The array shape (C order).
    pub shape: Vec<usize>,
    /// The element type.
    pub dtype: NpyDtype,
    /// Byte offset of the data.
    pub data_start: usize,
    /// Bytes of data the shape and type need.
    pub data_len: usize,
}

/// Parse the header at the start of `bytes` (the data need not follow); `what` names the array
/// in errors.
pub fn parse_header(bytes: &[u8], what: &str) -> Result<NpyHeader> {
    let bad = |m: String| Error::data(format!("{what}: {m}"));
    if bytes.len() < 10 || &bytes[..6] != MAGIC {
        return Err(bad("not a .npy file (bad magic)".into()));
    }
    let (hlen, start) = match bytes[6] {
        1 => (u16::from_le_bytes([bytes[8], bytes[9]]) as usize, 10),
        2 | 3 if bytes.len() >= 12 => {
            (u32::from_le_bytes(bytes[8..12].try_into().unwrap()) as usize, 12usize)
        }
        v => return Err(bad(format!("unsupported .npy format version {v}"))),
    };
    let end = start
        .checked_add(hlen)
        .filter(|&e| e <= bytes.len())
        .ok_or_else(|| bad("truncated header".into()))?;
    let header = std::str::from_utf8(&bytes[start..end]).map_err(|_| bad("header is not text".into()))?;
    let descr = dict_value(header, "descr").ok_or_else(|| bad(format!("no 'descr' in header {header:?}")))?;
    let descr = descr.trim_matches(|c| c == '\'' || c == '"');
    let dtype = NpyDtype::parse(descr).ok_or_else(|| bad(unsupported(descr)))?;
    let fortran =
        dict_value(header, "fortran_order").ok_or_else(|| bad("no 'fortran_order' in header".into()))?;
    if fortran.trim() != "False" {
        return Err(bad("Fortran-order arrays are not supported; save with C order".into()));
    }
    let shape_s = dict_value(header, "shape").ok_or_else(|| bad("no 'shape' in header".into()))?;
    let shape = parse_shape(shape_s).ok_or_else(|| bad(format!("bad shape {shape_s:?}")))?;
    let n = shape
        .iter()
        .try_fold(1usize, |a, &s| a.checked_mul(s))
        .ok_or_else(|| bad("shape overflows".into()))?;
    let data_len = n.checked_mul(dtype.size()).ok_or_else(|| bad(format!("shape {shape:?} overflows")))?;
    Ok(NpyHeader { shape, dtype, data_start: end, data_len })
}

/// The error of an element type dmc does not read.
fn unsupported(descr: &str) -> String {
    format!("dtype {descr:?} not supported (use <f4, <f8, <i8, <i4, <i2, |i1, |u1 or |b1)")
}

/// Parse `.npy` bytes; `what` names the array in errors.
pub fn parse(bytes: &[u8], what: &str) -> Result<NpyArray> {
    let h = parse_header(bytes, what)?;
    let data = &bytes[h.data_start..];
    if data.len() != h.data_len {
        return Err(Error::data(format!(
            "{what}: shape {:?} needs {} data bytes, the file has {}",
            h.shape,
            h.data_len,
            data.len()
        )));
    }
    Ok(NpyArray { shape: h.shape, dtype: h.dtype, data: data.to_vec() })
}

/// Read and parse the `.npy` file at `path`.
pub fn read(path: &Path) -> Result<NpyArray> {
    let bytes = crate::limits::read_file(path)?;
    parse(&bytes, &path.display().to_string())
}

/// The text of `key`'s value in a Python dict literal (up to the next top-level comma).
fn dict_value<'a>(header: &'a str, key: &str) -> Option<&'a str> {
    let at = header.find(&format!("'{key}'")).or_else(|| header.find(&format!("\"{key}\"")))?;
    let rest = &header[at + key.len() + 2..];
    let rest = rest.trim_start().strip_prefix(':')?.trim_start();
    let mut depth = 0i32;
    for (i, ch) in rest.char_indices() {
        match ch {
            '(' | '[' => depth += 1,
            ')' | ']' => depth -= 1,
            ',' | '}' if depth == 0 => return Some(rest[..i].trim()),
            _ => {}
        }
    }
    Some(rest.trim())
}

fn parse_shape(s: &str) -> Option<Vec<usize>> {
    let inner = s.trim().strip_prefix('(')?.strip_suffix(')')?;
    inner
        .split(',')
        .map(str::trim)
        .filter(|p| !p.is_empty())
        .map(|p| p.trim_end_matches('L').parse().ok())
        .collect()
}

/// `.npy` (version 1) bytes of an array with the given shape, dtype and raw little-endian data.
pub fn encode(shape: &[usize], dtype: NpyDtype, data: &[u8]) -> Vec<u8> {
    let descr = match dtype {
        NpyDtype::F4 => "<f4",
        NpyDtype::F8 => "<f8",
        NpyDtype::I8 => "<i8",
        NpyDtype::I4 => "<i4",
        NpyDtype::I2 => "<i2",
        NpyDtype::I1 => "|i1",
        NpyDtype::U1 => "|u1",
        NpyDtype::Bool => "|b1",
    };
    let dims: Vec<String> = shape.iter().map(|s| s.to_string()).collect();
    let shape_s = if dims.len() == 1 { format!("({},)", dims[0]) } else { format!("({})", dims.join(", ")) };
    let mut header = format!("{{'descr': '{descr}', 'fortran_order': False, 'shape': {shape_s}, }}");
    // Pad with spaces so that the data starts on a 64-byte boundary, then a newline.
    let unpadded = 10 + header.len() + 1;
    header.push_str(&" ".repeat((64 - unpadded % 64) % 64));
    header.push('\n');
    let mut out = Vec::with_capacity(10 + header.len() + data.len());
    out.extend_from_slice(MAGIC);
    out.extend_from_slice(&[1, 0]);
    out.extend_from_slice(&(header.len() as u16).to_le_bytes());
    out.extend_from_slice(header.as_bytes());
    out.extend_from_slice(data);
    out
}

/// `.npy` bytes of an f32 array.
pub fn encode_f32(shape: &[usize], v: &[f32]) -> Vec<u8> {
    encode(shape, NpyDtype::F4, &v.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>())
}

/// `.npy` bytes of an i64 array.
pub fn encode_i64(shape: &[usize], v: &[i64]) -> Vec<u8> {
    encode(shape, NpyDtype::I8, &v.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>())
}

/// `.npy` bytes of a bool array.
pub fn encode_bool(shape: &[usize], v: &[bool]) -> Vec<u8> {
    encode(shape, NpyDtype::Bool, &v.iter().map(|&b| b as u8).collect::<Vec<u8>>())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_and_alignment() {
        let b = encode_f32(&[2, 3], &[1.0, 2.0, 3.0, 4.0, 5.0, 6.5]);
        let hlen = u16::from_le_bytes([b[8], b[9]]) as usize;
        assert_eq!((10 + hlen) % 64, 0);
        let a = parse(&b, "x").unwrap();
        assert_eq!(a.shape, vec![2, 3]);
        assert_eq!(a.to_f64(), vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.5]);
        let l = parse(&encode_i64(&[3], &[0, -1, 7]), "l").unwrap();
        assert_eq!((l.shape.clone(), l.to_i64()), (vec![3], vec![0, -1, 7]));
    }

    #[test]
    fn numpy_written_headers() {
        // Headers as numpy writes them, v1 and v2, with 1-tuple shapes and |u1 / |b1.
        for (ver, descr, shape, data, want) in [
            (1u8, "'|u1'", "(3,)", vec![0u8, 2, 255], vec![0i64, 2, 255]),
            (2u8, "'|b1'", "(1, 2)", vec![1u8, 0], vec![1, 0]),
            (1u8, "'<i4'", "(2,)", vec![5, 0, 0, 0, 0xff, 0xff, 0xff, 0xff], vec![5, -1]),
        ] {
            let h = format!("{{'descr': {descr}, 'fortran_order': False, 'shape': {shape}, }}\n");
            let mut b = MAGIC.to_vec();
            b.extend_from_slice(&[ver, 0]);
            if ver == 1 {
                b.extend_from_slice(&(h.len() as u16).to_le_bytes());
            } else {
                b.extend_from_slice(&(h.len() as u32).to_le_bytes());
            }
            b.extend_from_slice(h.as_bytes());
            b.extend_from_slice(&data);
            assert_eq!(parse(&b, "a").unwrap().to_i64(), want);
        }
    }

    #[test]
    fn rejects_bad_files() {
        assert!(parse(b"hello world", "a").unwrap_err().to_string().contains("magic"));
        let mut b = encode_f32(&[2], &[1.0, 2.0]);
        b.pop();
        assert!(parse(&b, "a").unwrap_err().to_string().contains("data bytes"));
        let edit = |from: &str, to: &str| {
            let h = encode(&[1], NpyDtype::F4, &[0; 4]);
            let text = std::str::from_utf8(&h[10..]).unwrap().replace(from, to);
            [&h[..10], text.as_bytes()].concat()
        };
        assert!(parse(&edit("False", "True "), "a").unwrap_err().to_string().contains("Fortran"));
        assert!(parse(&edit("<f4", "<c8"), "a").unwrap_err().to_string().contains("not supported"));
    }
}
