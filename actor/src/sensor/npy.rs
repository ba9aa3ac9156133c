//! NumPy `.npy` files through the `npyz` crate: reading the plain (non-pickled) arrays the
//! calibration ships as, converted to f64, and writing f32 arrays (`tap sensor render --out
//! x.npy`).

use npyz::WriterBuilder;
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

    /// Parses the bytes of a `.npy` file: little-endian f8, f4, i8, i4 or u1 values in C order.
    pub fn parse(bytes: &[u8]) -> Result<Self, NpyError> {
        // npyz multiplies a header's dimensions unchecked, a panic on a damaged header.
        crate::decoder_panic::refuse_panics(
            || Self::parse_unguarded(bytes),
            |reason| NpyError(format!("not a readable .npy array: {reason}")),
        )
    }

    fn parse_unguarded(bytes: &[u8]) -> Result<Self, NpyError> {
        let err = |e: &dyn fmt::Display| NpyError(format!("not a readable .npy array: {e}"));
        let file = npyz::NpyFile::new(bytes).map_err(|e| err(&e))?;
        if file.order() != npyz::Order::C {
            return Err(NpyError("Fortran-ordered arrays are not supported".into()));
        }
        let shape = file
            .shape()
            .iter()
            .map(|&d| usize::try_from(d).map_err(|_| NpyError(format!("dimension {d}"))))
            .collect::<Result<Vec<_>, _>>()?;
        let descr = file.dtype().descr();
        // A damaged header can promise more values than any file holds: checked, and against
        // the bytes there are, before anything is allocated for them.
        let count = shape
            .iter()
            .try_fold(1usize, |n, &d| n.checked_mul(d))
            .filter(|&n| n <= bytes.len())
            .ok_or_else(|| NpyError(format!("shape {shape:?} is larger than the file")))?;
        fn widen<T: npyz::Deserialize>(
            file: npyz::NpyFile<&[u8]>,
            f: fn(T) -> f64,
        ) -> std::io::Result<Vec<f64>> {
            Ok(file.into_vec::<T>()?.into_iter().map(f).collect())
        }
        let values = match descr.as_str() {
            "'<f8'" => widen::<f64>(file, |v| v),
            "'<f4'" => widen::<f32>(file, f64::from),
            "'<i8'" => widen::<i64>(file, |v| v as f64),
            "'<i4'" => widen::<i32>(file, f64::from),
            "'|u1'" | "'<u1'" => widen::<u8>(file, f64::from),
            other => return Err(NpyError(format!("unsupported dtype {other}"))),
        }
        .map_err(|e| err(&e))?;
        if values.len() != count {
            return Err(NpyError(format!(
                "{} values for shape {shape:?} (expected {count})",
                values.len()
            )));
        }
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

/// The bytes of a `.npy` file holding `values` (f32, C order) shaped `shape`.
pub fn encode_f32(shape: &[usize], values: &[f32]) -> Vec<u8> {
    let mut out = Vec::new();
    let shape: Vec<u64> = shape.iter().map(|&d| d as u64).collect();
    // Writing into a Vec fails only if `values` does not fill the shape, a caller's bug.
    let written = npyz::WriteOptions::new()
        .default_dtype()
        .shape(&shape)
        .writer(&mut out)
        .begin_nd()
        .and_then(|mut w| {
            w.extend(values.iter().copied())?;
            w.finish()
        });
    assert!(
        written.is_ok(),
        "{} values for shape {shape:?}",
        values.len()
    );
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn f32_round_trip() {
        let values = [1.5f32, -2.0, 0.25, 8.0, 0.0, 3.0];
        let bytes = encode_f32(&[2, 3], &values);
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
    fn a_damaged_file_is_an_error_not_a_crash() {
        let good = encode_f32(&[3, 4], &[0.5; 12]);
        let mut copies: Vec<Vec<u8>> = (0..good.len()).map(|n| good[..n].to_vec()).collect();
        for at in 0..good.len() {
            for value in [0u8, b'9', b'(', b',', 0xff] {
                let mut bytes = good.clone();
                bytes[at] = value;
                copies.push(bytes);
            }
        }
        for bytes in &copies {
            let _ = std::panic::catch_unwind(|| NpyArray::parse(bytes))
                .unwrap_or_else(|_| panic!("panicked on {:?}", String::from_utf8_lossy(bytes)));
        }
        // A header that promises far more values than the file holds, and a shape whose
        // product overflows.
        for shape in ["(1000000000000,)", "(4294967296, 4294967296, 4294967296)"] {
            let header = format!("{{'descr': '<f8', 'fortran_order': False, 'shape': {shape}, }}");
            let mut bytes = b"\x93NUMPY\x01\x00".to_vec();
            let padded = format!("{header:<117}\n");
            bytes.extend_from_slice(&(padded.len() as u16).to_le_bytes());
            bytes.extend_from_slice(padded.as_bytes());
            bytes.extend_from_slice(&[0u8; 64]);
            let parsed = std::panic::catch_unwind(|| NpyArray::parse(&bytes));
            assert!(matches!(parsed, Ok(Err(_))), "shape {shape}");
        }
    }

    #[test]
    fn refuses_what_it_cannot_read() {
        assert!(NpyArray::parse(b"hello").is_err());
        let mut bytes = encode_f32(&[4], &[0.0; 4]);
        bytes.truncate(bytes.len() - 1);
        assert!(NpyArray::parse(&bytes).is_err());
    }
}
