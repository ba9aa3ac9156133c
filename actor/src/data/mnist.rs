//! MNIST from the original IDX files (gzipped): the 60k training digits and the 10k test digits,
//! kept apart (TactileMNIST trains on the former and evaluates on the latter).

use flate2::read::GzDecoder;
use std::io::Read;
use std::path::Path;

/// Digits of one split: `images[i * 784..(i + 1) * 784]` (28 x 28, row-major, 0..=255) and
/// `labels[i]`.
#[derive(Clone, Debug, PartialEq)]
pub struct Mnist {
    /// Pixel bytes.
    pub images: Vec<u8>,
    /// Labels 0..=9.
    pub labels: Vec<u8>,
}

/// Side of an MNIST image.
pub const SIDE: usize = 28;

impl Mnist {
    /// The training (`train-*`, 60k) or test (`t10k-*`, 10k) split in `dir`.
    pub fn load(dir: &Path, train: bool) -> Result<Self, String> {
        let prefix = if train { "train" } else { "t10k" };
        let images = read_idx(&dir.join(format!("{prefix}-images.idx3-ubyte.gz")), 3)?;
        let labels = read_idx(&dir.join(format!("{prefix}-labels.idx1-ubyte.gz")), 1)?;
        if images.0[1..] != [SIDE, SIDE] {
            return Err(format!(
                "MNIST images are {:?}, not 28 x 28",
                &images.0[1..]
            ));
        }
        if images.0[0] != labels.0[0] {
            return Err(format!(
                "{} MNIST images but {} labels",
                images.0[0], labels.0[0]
            ));
        }
        if let Some(bad) = labels.1.iter().find(|&&l| l > 9) {
            return Err(format!("MNIST label {bad} out of range"));
        }
        Ok(Self {
            images: images.1,
            labels: labels.1,
        })
    }

    /// Number of digits.
    pub fn len(&self) -> usize {
        self.labels.len()
    }

    /// Whether there are none.
    pub fn is_empty(&self) -> bool {
        self.labels.is_empty()
    }

    /// Digit `i`'s pixels.
    pub fn image(&self, i: usize) -> &[u8] {
        &self.images[i * SIDE * SIDE..(i + 1) * SIDE * SIDE]
    }
}

/// An IDX file of unsigned bytes with `dims` dimensions: `(shape, values)`.
fn read_idx(path: &Path, dims: usize) -> Result<(Vec<usize>, Vec<u8>), String> {
    let file = std::fs::File::open(path).map_err(|e| {
        format!(
            "opening {}: {e} (MNIST: run scripts/setup.sh, or set TAP_DATA_DIR)",
            path.display()
        )
    })?;
    let mut bytes = Vec::new();
    GzDecoder::new(file)
        .read_to_end(&mut bytes)
        .map_err(|e| format!("reading {}: {e}", path.display()))?;
    let header = 4 + 4 * dims;
    if bytes.len() < header || bytes[0] != 0 || bytes[1] != 0 || bytes[2] != 0x08 {
        return Err(format!("{}: not an IDX file of bytes", path.display()));
    }
    if bytes[3] as usize != dims {
        return Err(format!(
            "{}: {} dimensions, expected {dims}",
            path.display(),
            bytes[3]
        ));
    }
    let shape: Vec<usize> = (0..dims)
        .map(|d| {
            let at = 4 + 4 * d;
            u32::from_be_bytes([bytes[at], bytes[at + 1], bytes[at + 2], bytes[at + 3]]) as usize
        })
        .collect();
    let count: usize = shape.iter().product();
    if bytes.len() != header + count {
        return Err(format!(
            "{}: {} value bytes for shape {shape:?}",
            path.display(),
            bytes.len() - header
        ));
    }
    Ok((shape, bytes[header..].to_vec()))
}
