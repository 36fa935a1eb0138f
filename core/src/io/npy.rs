//! NumPy `.npy` arrays (format 1.0): little-endian `f4 f8 i4 i8 u1 b1`, C order, any shape.
//! Readers validate the magic, version, header dictionary, dtype and size, and say which is wrong.

use alloc::format;
use alloc::string::{String, ToString};
use alloc::vec::Vec;

use super::FormatError;

const FMT: &str = "NPY";
const MAGIC: &[u8; 6] = b"\x93NUMPY";

fn malformed(what: impl Into<String>) -> FormatError {
    FormatError::Malformed { format: FMT, what: what.into() }
}

/// Element type of an array.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Dtype {
    /// `<f4`
    F32,
    /// `<f8`
    F64,
    /// `<i4`
    I32,
    /// `<i8`
    I64,
    /// `|u1`
    U8,
    /// `|b1`
    Bool,
}

impl Dtype {
    /// NumPy's `descr` string.
    pub fn descr(self) -> &'static str {
        match self {
            Dtype::F32 => "<f4",
            Dtype::F64 => "<f8",
            Dtype::I32 => "<i4",
            Dtype::I64 => "<i8",
            Dtype::U8 => "|u1",
            Dtype::Bool => "|b1",
        }
    }

    /// Bytes per element.
    pub fn size(self) -> usize {
        match self {
            Dtype::F32 | Dtype::I32 => 4,
            Dtype::F64 | Dtype::I64 => 8,
            Dtype::U8 | Dtype::Bool => 1,
        }
    }

    fn from_descr(d: &str) -> Option<Dtype> {
        Some(match d {
            "<f4" => Dtype::F32,
            "<f8" => Dtype::F64,
            "<i4" => Dtype::I32,
            "<i8" => Dtype::I64,
            "|u1" | "<u1" | "u1" => Dtype::U8,
            "|b1" | "<b1" | "b1" => Dtype::Bool,
            _ => return None,
        })
    }
}

/// An n-dimensional array: dtype, shape and little-endian element bytes in C order.
#[derive(Clone, Debug, PartialEq)]
pub struct Array {
    /// Element type.
    pub dtype: Dtype,
    /// Shape (empty for a scalar).
    pub shape: Vec<usize>,
    /// Raw little-endian bytes, `shape.product() * dtype.size()` of them.
    pub data: Vec<u8>,
}

macro_rules! typed {
    ($from:ident, $to:ident, $t:ty, $dt:expr) => {
        /// An array of this element type from values in C order (`shape` must fit `values`).
        pub fn $from(shape: &[usize], values: &[$t]) -> Array {
            assert_eq!(
                shape.iter().product::<usize>(),
                values.len(),
                "shape {shape:?} does not fit {} values",
                values.len()
            );
            let mut data = Vec::with_capacity(values.len() * core::mem::size_of::<$t>());
            for v in values {
                data.extend_from_slice(&v.to_le_bytes());
            }
            Array { dtype: $dt, shape: shape.to_vec(), data }
        }

        /// The values, if the dtype is this one.
        pub fn $to(&self) -> Result<Vec<$t>, FormatError> {
            if self.dtype != $dt {
                return Err(malformed(format!("dtype is {}, expected {}", self.dtype.descr(), $dt.descr())));
            }
            const S: usize = core::mem::size_of::<$t>();
            Ok(self
                .data
                .chunks_exact(S)
                .map(|c| <$t>::from_le_bytes(c.try_into().expect("chunk size")))
                .collect())
        }
    };
}

impl Array {
    typed!(from_f32, to_f32, f32, Dtype::F32);
    typed!(from_f64, to_f64, f64, Dtype::F64);
    typed!(from_i32, to_i32, i32, Dtype::I32);
    typed!(from_i64, to_i64, i64, Dtype::I64);
    typed!(from_u8, to_u8, u8, Dtype::U8);

    /// Number of elements.
    pub fn len(&self) -> usize {
        self.shape.iter().product()
    }

    /// No elements.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// Encode an array as `.npy` bytes (format 1.0, header padded to 64 bytes as NumPy does).
pub fn write(a: &Array) -> Vec<u8> {
    let shape = match a.shape.len() {
        0 => String::from("()"),
        1 => format!("({},)", a.shape[0]),
        _ => format!("({})", a.shape.iter().map(|d| d.to_string()).collect::<Vec<_>>().join(", ")),
    };
    let mut header =
        format!("{{'descr': '{}', 'fortran_order': False, 'shape': {}, }}", a.dtype.descr(), shape);
    let total = MAGIC.len() + 2 + 2 + header.len() + 1;
    header.extend(core::iter::repeat_n(' ', (64 - total % 64) % 64));
    header.push('\n');
    let mut out = Vec::with_capacity(10 + header.len() + a.data.len());
    out.extend_from_slice(MAGIC);
    out.extend_from_slice(&[1, 0]);
    out.extend_from_slice(&(header.len() as u16).to_le_bytes());
    out.extend_from_slice(header.as_bytes());
    out.extend_from_slice(&a.data);
    out
}

/// Decode `.npy` bytes (format 1.0, 2.0 or 3.0; C order; the dtypes of [`Dtype`]).
pub fn read(bytes: &[u8]) -> Result<Array, FormatError> {
    if bytes.len() < 10 || &bytes[..6] != MAGIC {
        return Err(malformed("no NumPy magic string"));
    }
    let (major, header_start, header_len) = match bytes[6] {
        1 => (1, 10, usize::from(u16::from_le_bytes([bytes[8], bytes[9]]))),
        2 | 3 if bytes.len() >= 12 => {
            (bytes[6], 12, u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]) as usize)
        }
        v => return Err(malformed(format!("unsupported format version {v}"))),
    };
    let end = header_start + header_len;
    if bytes.len() < end {
        return Err(FormatError::Truncated { format: FMT, what: String::from("header") });
    }
    let header = core::str::from_utf8(&bytes[header_start..end])
        .map_err(|_| malformed(format!("header is not text (format {major})")))?;
    let descr = dict_value(header, "descr").ok_or_else(|| malformed("header has no 'descr'"))?;
    let descr = descr.trim_matches(|c| c == '\'' || c == '"');
    let dtype = Dtype::from_descr(descr).ok_or_else(|| malformed(format!("unsupported dtype '{descr}'")))?;
    let fortran =
        dict_value(header, "fortran_order").ok_or_else(|| malformed("header has no 'fortran_order'"))?;
    if fortran.trim() != "False" {
        return Err(malformed("Fortran-ordered arrays are not supported"));
    }
    let shape_s = dict_value(header, "shape").ok_or_else(|| malformed("header has no 'shape'"))?;
    let inner = shape_s.trim().trim_start_matches('(').trim_end_matches(')');
    let mut shape = Vec::new();
    for d in inner.split(',').map(str::trim).filter(|d| !d.is_empty()) {
        shape.push(d.parse::<usize>().map_err(|_| malformed(format!("bad shape entry '{d}'")))?);
    }
    // Checked: a shape whose product wraps would describe an array that the data does not hold.
    let need = shape
        .iter()
        .try_fold(dtype.size(), |n, &d| n.checked_mul(d))
        .ok_or_else(|| malformed(format!("shape {shape:?} is too large")))?;
    let data = &bytes[end..];
    if data.len() < need {
        return Err(FormatError::Truncated {
            format: FMT,
            what: format!("data: shape {shape:?} needs {need} bytes, file has {}", data.len()),
        });
    }
    Ok(Array { dtype, shape, data: data[..need].to_vec() })
}

/// The text of `key`'s value in a Python dict literal (up to the next top-level comma).
fn dict_value<'a>(header: &'a str, key: &str) -> Option<&'a str> {
    let pat1 = format!("'{key}'");
    let pat2 = format!("\"{key}\"");
    let at =
        header.find(&pat1).map(|i| i + pat1.len()).or_else(|| header.find(&pat2).map(|i| i + pat2.len()))?;
    let rest = header[at..].trim_start().strip_prefix(':')?.trim_start();
    let mut depth = 0i32;
    for (i, c) in rest.char_indices() {
        match c {
            '(' | '[' => depth += 1,
            ')' | ']' => depth -= 1,
            ',' | '}' if depth == 0 => return Some(&rest[..i]),
            _ => {}
        }
    }
    None
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trips_every_dtype_and_pads_like_numpy() {
        let arrays = [
            Array::from_f32(&[2, 3], &[1.0, 2.0, 3.0, 4.0, 5.0, f32::MIN_POSITIVE]),
            Array::from_f64(&[1], &[core::f64::consts::PI]),
            Array::from_i32(&[], &[-7]),
            Array::from_i64(&[2, 1, 1], &[i64::MAX, -1]),
            Array::from_u8(&[0], &[]),
        ];
        for a in &arrays {
            let b = write(a);
            assert_eq!(b.iter().position(|&c| c == b'\n').map(|i| (i + 1) % 64), Some(0), "header aligned");
            assert_eq!(&read(&b).unwrap(), a);
        }
    }

    #[test]
    fn reads_a_header_numpy_wrote() {
        // The header layout `np.save(f, np.arange(3, dtype="<i8"))` writes.
        let mut b = MAGIC.to_vec();
        let h = "{'descr': '<i8', 'fortran_order': False, 'shape': (3,), }";
        let mut header = String::from(h);
        header.extend(core::iter::repeat_n(' ', 128 - 10 - h.len() - 1));
        header.push('\n');
        b.extend_from_slice(&[1, 0]);
        b.extend_from_slice(&(header.len() as u16).to_le_bytes());
        b.extend_from_slice(header.as_bytes());
        for v in 0i64..3 {
            b.extend_from_slice(&v.to_le_bytes());
        }
        assert_eq!(read(&b).unwrap().to_i64().unwrap(), [0, 1, 2]);
    }

    #[test]
    fn errors_say_what_is_wrong() {
        let a = write(&Array::from_f32(&[4], &[0.0; 4]));
        assert!(read(&a[..a.len() - 1]).unwrap_err().to_string().contains("needs 16 bytes"));
        assert!(read(b"hello world").unwrap_err().to_string().contains("magic"));
        let mut bad = a.clone();
        let at = bad.windows(3).position(|w| w == b"<f4").unwrap();
        bad[at] = b'>';
        assert!(read(&bad).unwrap_err().to_string().contains("'>f4'"));
        assert!(read(&a).unwrap().to_f64().unwrap_err().to_string().contains("expected <f8"));
    }
}
