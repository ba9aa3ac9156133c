//! NumPy `.npy` files: reading the plain (non-pickled) arrays the calibration ships as, and
//! writing f32 arrays (`tap sensor render --out x.npy`).
//!
//! Format 1.0-3.0: magic `\x93NUMPY`, version, header length (u16 or u32, little endian), a
//! Python-literal dict `{'descr': '<f8', 'fortran_order': False, 'shape': (480, 640), }`, then
//! the raw values in C order.

use std::fmt;
use std::path::Path;

/// An array read from a `.npy` file, converted to f64 (every calibration value fits).
#[derive(Clone, Debug, PartialEq)]
pub struct NpyArray {
    /// Dimensions, outermost first.
    pub shape: Vec<usize>,
    /// Values in C order.
    pub values: Vec<f64>,
}

/// Why a `.npy` file could not be read.
#[derive(Debug, Clone, PartialEq)]
pub struct NpyError(pub String);

impl fmt::Display for NpyError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::error::Error for NpyError {}

impl NpyArray {
    /// Number of values.
    pub fn len(&self) -> usize {
        self.values.len()
    }

    /// Whether the array holds no value.
    pub fn is_empty(&self) -> bool {
        self.values.is_empty()
    }

    /// Reads `path`.
    pub fn read(path: &Path) -> Result<Self, NpyError> {
        let bytes = std::fs::read(path)
            .map_err(|e| NpyError(format!("reading {}: {e}", path.display())))?;
        Self::parse(&bytes).map_err(|NpyError(e)| NpyError(format!("{}: {e}", path.display())))
    }

    /// Parses the bytes of a `.npy` file.
    pub fn parse(bytes: &[u8]) -> Result<Self, NpyError> {
        let err = |m: &str| NpyError(m.to_string());
        if bytes.len() < 10 || &bytes[..6] != b"\x93NUMPY" {
            return Err(err("not a .npy file (bad magic)"));
        }
        let (header_len, start) = match bytes[6] {
            1 => (u16::from_le_bytes([bytes[8], bytes[9]]) as usize, 10),
            2 | 3 => {
                if bytes.len() < 12 {
                    return Err(err("truncated header"));
                }
                (
                    u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]) as usize,
                    12,
                )
            }
            v => return Err(NpyError(format!("unsupported .npy version {v}"))),
        };
        let header = bytes
            .get(start..start + header_len)
            .ok_or_else(|| err("truncated header"))?;
        let header = std::str::from_utf8(header).map_err(|_| err("header is not text"))?;
        let descr = dict_value(header, "descr")
            .and_then(|v| v.strip_prefix('\'')?.split('\'').next())
            .ok_or_else(|| err("header lacks 'descr'"))?;
        if dict_value(header, "fortran_order").is_some_and(|v| v.starts_with("True")) {
            return Err(err("Fortran-ordered arrays are not supported"));
        }
        let shape_text = dict_value(header, "shape")
            .and_then(|v| v.strip_prefix('(')?.split(')').next())
            .ok_or_else(|| err("header lacks 'shape'"))?;
        let shape = shape_text
            .split(',')
            .map(str::trim)
            .filter(|s| !s.is_empty())
            .map(|s| s.parse::<usize>().map_err(|_| err("bad shape")))
            .collect::<Result<Vec<_>, _>>()?;
        let count: usize = shape.iter().product();
        let data = &bytes[start + header_len..];
        let (width, convert): (usize, fn(&[u8]) -> f64) = match descr {
            "<f8" => (8, |b| f64::from_le_bytes(b.try_into().unwrap_or([0; 8]))),
            "<f4" => (4, |b| {
                f64::from(f32::from_le_bytes(b.try_into().unwrap_or([0; 4])))
            }),
            "<i8" => (8, |b| {
                i64::from_le_bytes(b.try_into().unwrap_or([0; 8])) as f64
            }),
            "<i4" => (4, |b| {
                f64::from(i32::from_le_bytes(b.try_into().unwrap_or([0; 4])))
            }),
            "|u1" | "<u1" => (1, |b| f64::from(b[0])),
            other => return Err(NpyError(format!("unsupported dtype {other}"))),
        };
        if data.len() != count * width {
            return Err(NpyError(format!(
                "{} data bytes for shape {shape:?} of {descr} (expected {})",
                data.len(),
                count * width
            )));
        }
        let values = data.chunks_exact(width).map(convert).collect();
        Ok(Self { shape, values })
    }

    /// The array, checked to have `shape`.
    pub fn expect_shape(self, shape: &[usize], what: &str) -> Result<Self, NpyError> {
        if self.shape != shape {
            return Err(NpyError(format!(
                "{what}: shape {:?}, expected {shape:?}",
                self.shape
            )));
        }
        Ok(self)
    }
}

/// The text after `'key':` in a header dict.
fn dict_value<'a>(header: &'a str, key: &str) -> Option<&'a str> {
    let at = header.find(&format!("'{key}'"))?;
    let rest = &header[at + key.len() + 2..];
    Some(rest.trim_start().strip_prefix(':')?.trim_start())
}

/// The bytes of a `.npy` file (version 1.0) holding `values` (f32, C order) shaped `shape`.
pub fn encode_f32(shape: &[usize], values: &[f32]) -> Vec<u8> {
    let dims: Vec<String> = shape.iter().map(|d| d.to_string()).collect();
    let shape_text = if dims.len() == 1 {
        format!("({},)", dims[0])
    } else {
        format!("({})", dims.join(", "))
    };
    let mut header = format!("{{'descr': '<f4', 'fortran_order': False, 'shape': {shape_text}, }}");
    // Pad so the data starts on a multiple of 64 bytes, ending the header with a newline.
    let unpadded = 10 + header.len() + 1;
    header.push_str(&" ".repeat((64 - unpadded % 64) % 64));
    header.push('\n');
    let mut out = b"\x93NUMPY\x01\x00".to_vec();
    out.extend_from_slice(&(header.len() as u16).to_le_bytes());
    out.extend_from_slice(header.as_bytes());
    for v in values {
        out.extend_from_slice(&v.to_le_bytes());
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn f32_round_trip() {
        let values = [1.5f32, -2.0, 0.25, 8.0, 0.0, 3.0];
        let bytes = encode_f32(&[2, 3], &values);
        assert_eq!((bytes.len() - 24) % 64, 0, "header padded to 64 bytes");
        let a = NpyArray::parse(&bytes).unwrap();
        assert_eq!(a.shape, [2, 3]);
        assert_eq!(a.values, values.map(f64::from));
    }

    #[test]
    fn reads_numpy_written_headers() {
        // What numpy 1.x writes for np.arange(3, dtype=np.int64).
        let mut bytes = b"\x93NUMPY\x01\x00v\x00".to_vec();
        let mut header = "{'descr': '<i8', 'fortran_order': False, 'shape': (3,), }".to_string();
        header.push_str(&" ".repeat(118 - header.len() - 1));
        header.push('\n');
        bytes.extend_from_slice(header.as_bytes());
        for v in 0i64..3 {
            bytes.extend_from_slice(&v.to_le_bytes());
        }
        let a = NpyArray::parse(&bytes).unwrap();
        assert_eq!(a.shape, [3]);
        assert_eq!(a.values, [0.0, 1.0, 2.0]);
    }

    #[test]
    fn refuses_what_it_cannot_read() {
        assert!(NpyArray::parse(b"hello").is_err());
        let mut bytes = encode_f32(&[4], &[0.0; 4]);
        bytes.truncate(bytes.len() - 1);
        let e = NpyArray::parse(&bytes).unwrap_err();
        assert!(e.0.contains("data bytes"), "{e}");
    }
}
