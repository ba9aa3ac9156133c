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
        let images_path = dir.join(format!("{prefix}-images.idx3-ubyte.gz"));
        let labels_path = dir.join(format!("{prefix}-labels.idx1-ubyte.gz"));
        let images = read_idx(&images_path, 3)?;
        let labels = read_idx(&labels_path, 1)?;
        if images.0[1..] != [SIDE, SIDE] {
            return Err(format!(
                "{}: images of {:?}, not 28 x 28",
                images_path.display(),
                &images.0[1..]
            ));
        }
        if images.0[0] != labels.0[0] {
            return Err(format!(
                "{} images in {} but {} labels in {}",
                images.0[0],
                images_path.display(),
                labels.0[0],
                labels_path.display()
            ));
        }
        if let Some((i, bad)) = labels.1.iter().enumerate().find(|(_, &l)| l > 9) {
            return Err(format!(
                "{}: label {bad} of digit {i} is outside 0-9",
                labels_path.display()
            ));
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
    // Checked: a damaged header's dimensions can overflow any product.
    let count = shape.iter().try_fold(1usize, |n, &d| n.checked_mul(d));
    if count.and_then(|c| c.checked_add(header)) != Some(bytes.len()) {
        return Err(format!(
            "{}: {} value bytes for shape {shape:?}",
            path.display(),
            bytes.len() - header
        ));
    }
    Ok((shape, bytes[header..].to_vec()))
}

#[cfg(test)]
mod tests {
    use super::{Mnist, SIDE};
    use flate2::write::GzEncoder;
    use std::io::Write;
    use std::path::Path;

    /// Writes a gzipped IDX file of bytes: the magic, `dims`, then `values`.
    fn write_idx(path: &Path, dims: &[u32], values: &[u8]) {
        let mut bytes = vec![0, 0, 0x08, dims.len() as u8];
        for d in dims {
            bytes.extend_from_slice(&d.to_be_bytes());
        }
        bytes.extend_from_slice(values);
        let mut gz = GzEncoder::new(Vec::new(), flate2::Compression::fast());
        gz.write_all(&bytes).unwrap();
        std::fs::write(path, gz.finish().unwrap()).unwrap();
    }

    /// A test split: its image file of dimensions `dims` (pixels capped at 1 MiB) and `labels`.
    fn split(dir: &Path, dims: &[u32], labels: &[u8]) {
        let pixels = dims
            .iter()
            .try_fold(1usize, |n, &d| n.checked_mul(d as usize))
            .map_or(1 << 20, |n| n.min(1 << 20));
        write_idx(
            &dir.join("t10k-images.idx3-ubyte.gz"),
            dims,
            &vec![7; pixels],
        );
        write_idx(
            &dir.join("t10k-labels.idx1-ubyte.gz"),
            &[labels.len() as u32],
            labels,
        );
    }

    fn refused(dir: &Path) -> String {
        Mnist::load(dir, false).unwrap_err()
    }

    #[test]
    fn loads_a_split_and_refuses_bad_files_naming_them() {
        let dir = tempfile::tempdir().unwrap();
        let side = SIDE as u32;
        split(dir.path(), &[2, side, side], &[3, 9]);
        let m = Mnist::load(dir.path(), false).unwrap();
        assert_eq!((m.len(), m.labels.as_slice()), (2, [3u8, 9].as_slice()));
        assert_eq!(m.image(1).len(), SIDE * SIDE);

        split(dir.path(), &[2, side, side], &[3, 12]);
        let e = refused(dir.path());
        assert!(
            e.contains("t10k-labels") && e.contains("label 12 of digit 1"),
            "{e}"
        );
        split(dir.path(), &[2, 14, 14], &[3, 9]);
        let e = refused(dir.path());
        assert!(
            e.contains("t10k-images") && e.contains("not 28 x 28"),
            "{e}"
        );
        split(dir.path(), &[3, side, side], &[3, 9]);
        let e = refused(dir.path());
        assert!(
            e.contains("3 images in") && e.contains("2 labels in"),
            "{e}"
        );
        // Dimensions whose product overflows, and a file that holds fewer bytes than they say.
        split(dir.path(), &[u32::MAX, u32::MAX, u32::MAX], &[3]);
        let e = refused(dir.path());
        assert!(
            e.contains("t10k-images") && e.contains("value bytes"),
            "{e}"
        );
        split(dir.path(), &[2, side, side], &[3, 9]);
        let images = dir.path().join("t10k-images.idx3-ubyte.gz");
        let gz = std::fs::read(&images).unwrap();
        std::fs::write(&images, &gz[..gz.len() / 2]).unwrap();
        let e = refused(dir.path());
        assert!(e.contains("t10k-images"), "{e}");
    }
}
