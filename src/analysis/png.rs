//! PNG files through the `png` crate: 8-bit grayscale or RGB images of tactile readings, plates
//! and plots.

/// The PNG bytes of a `height x width` image with `channels` (1 or 3) bytes per pixel.
pub fn encode(width: usize, height: usize, channels: usize, pixels: &[u8]) -> Vec<u8> {
    assert!(channels == 1 || channels == 3, "grayscale or RGB");
    assert_eq!(pixels.len(), width * height * channels, "image size");
    let mut out = Vec::new();
    let mut encoder = png::Encoder::new(&mut out, width as u32, height as u32);
    encoder.set_color(if channels == 3 {
        png::ColorType::Rgb
    } else {
        png::ColorType::Grayscale
    });
    encoder.set_depth(png::BitDepth::Eight);
    // Encoding into a Vec fails only on a size mismatch, checked above.
    let written = encoder
        .write_header()
        .and_then(|mut w| w.write_image_data(pixels));
    assert!(written.is_ok(), "encoding a {width}x{height} PNG");
    out
}

/// `[0, 1]` values as bytes.
pub fn to_bytes(values: &[f32]) -> Vec<u8> {
    values
        .iter()
        .map(|v| (v.clamp(0.0, 1.0) * 255.0).round() as u8)
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_png_that_decodes_back() {
        let pixels: Vec<u8> = (0..2 * 3 * 3).map(|v| v as u8 * 10).collect();
        let png = encode(3, 2, 3, &pixels);
        let mut reader = png::Decoder::new(std::io::Cursor::new(png))
            .read_info()
            .unwrap();
        let mut back = vec![0; reader.output_buffer_size().unwrap()];
        let info = reader.next_frame(&mut back).unwrap();
        assert_eq!((info.width, info.height), (3, 2));
        assert_eq!(info.color_type, png::ColorType::Rgb);
        assert_eq!(&back[..info.buffer_size()], &pixels[..]);
    }
}
