//! The image operations the sensor model needs, on row-major `f32` images of `h x w x c`
//! values: Gaussian blur with mirror padding (Taxim's `gaussian_blur`), antialiased resizing
//! with the linear and Keys-cubic kernels (`jax.image.resize`, which taxim and the TAP agent
//! use), and box dilation of masks.

/// A row-major image: `data[(y * w + x) * c + k]`.
#[derive(Clone, Debug, PartialEq)]
pub struct Image {
    /// Rows.
    pub h: usize,
    /// Columns.
    pub w: usize,
    /// Channels.
    pub c: usize,
    /// Values.
    pub data: Vec<f32>,
}

impl Image {
    /// An image of zeros.
    pub fn zeros(h: usize, w: usize, c: usize) -> Self {
        Self {
            h,
            w,
            c,
            data: vec![0.0; h * w * c],
        }
    }

    /// Wraps `data` (must hold `h * w * c` values).
    pub fn new(h: usize, w: usize, c: usize, data: Vec<f32>) -> Self {
        assert_eq!(data.len(), h * w * c, "image size");
        Self { h, w, c, data }
    }

    /// The value at row `y`, column `x`, channel `k`.
    pub fn at(&self, y: usize, x: usize, k: usize) -> f32 {
        self.data[(y * self.w + x) * self.c + k]
    }
}

/// Taxim's kernel size for `sigma`: odd, wide enough that the outermost weight is below 1e-5
/// (`round(sqrt(-2 ln(eps sqrt(2 pi) sigma)) sigma) // 2 * 2 + 1`, numpy's round-half-even).
pub fn gaussian_kernel_size(sigma: f64) -> usize {
    let eps = 1e-5;
    let arg = eps * (2.0 * std::f64::consts::PI).sqrt() * sigma;
    let half_width = ((-2.0 * arg.ln()).max(0.0).sqrt() * sigma).round_ties_even();
    (half_width.max(0.0) as usize) / 2 * 2 + 1
}

/// The normalised 1-D Gaussian of `size` taps.
pub fn gaussian_kernel(sigma: f64, size: usize) -> Vec<f32> {
    let half = (size as f64 - 1.0) * 0.5;
    let pdf: Vec<f64> = (0..size)
        .map(|i| {
            let x = i as f64 - half;
            (-0.5 * (x / sigma).powi(2)).exp()
        })
        .collect();
    let total: f64 = pdf.iter().sum();
    pdf.iter().map(|p| (p / total) as f32).collect()
}

/// numpy's `reflect` padding: index `i` of a padded axis of length `n` (mirror without
/// repeating the edge).
fn reflect(i: isize, n: usize) -> usize {
    if n == 1 {
        return 0;
    }
    let period = 2 * (n as isize - 1);
    let mut j = i.rem_euclid(period);
    if j >= n as isize {
        j = period - j;
    }
    j as usize
}

/// Gaussian blur with standard deviations `(sigma_x, sigma_y)` in pixels and mirror padding, as
/// Taxim's `gaussian_blur` (a separable version of its 2-D kernel: the kernel is an outer
/// product, so the results agree to rounding).
pub fn gaussian_blur(img: &Image, sigma: (f64, f64)) -> Image {
    gaussian_blur_owned(img.clone(), sigma)
}

/// [`gaussian_blur`] of an image the caller gives up (one-tap passes cost nothing).
pub fn gaussian_blur_owned(img: Image, sigma: (f64, f64)) -> Image {
    let kx = gaussian_kernel(sigma.0, gaussian_kernel_size(sigma.0));
    let ky = gaussian_kernel(sigma.1, gaussian_kernel_size(sigma.1));
    let rows = if kx.len() > 1 {
        convolve_axis(&img, &kx, Axis::Columns)
    } else {
        img
    };
    if ky.len() > 1 {
        convolve_axis(&rows, &ky, Axis::Rows)
    } else {
        rows
    }
}

#[derive(Clone, Copy, Debug)]
enum Axis {
    /// Along x (within a row).
    Columns,
    /// Along y.
    Rows,
}

/// One separable pass. On x86-64 CPUs with AVX2 the same code is compiled a second time with
/// 8-wide vectors and chosen at run time (the results are bit-identical: no fused
/// multiply-adds, the same operations in the same order).
fn convolve_axis(img: &Image, kernel: &[f32], axis: Axis) -> Image {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU was just checked to support AVX2.
            return unsafe { convolve_axis_avx2(img, kernel, axis) };
        }
    }
    convolve_axis_generic(img, kernel, axis)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn convolve_axis_avx2(img: &Image, kernel: &[f32], axis: Axis) -> Image {
    convolve_axis_generic(img, kernel, axis)
}

#[inline(always)]
fn convolve_axis_generic(img: &Image, kernel: &[f32], axis: Axis) -> Image {
    let (h, w, c) = (img.h, img.w, img.c);
    let half = kernel.len() / 2;
    let mut out = Image::zeros(h, w, c);
    match axis {
        Axis::Columns => {
            // Each row mirror-padded once, then its taps summed as contiguous rows (the
            // inner loops vectorise; indexing the mirror per tap and pixel did not). The row
            // itself is the padded row's middle; only the `half` pixels on each side are
            // mirrored, by index (a per-pixel `copy_from_slice` was a `memmove` call each).
            let border: Vec<(usize, usize)> = (0..half)
                .chain(half + w..w + 2 * half)
                .map(|i| (i, reflect(i as isize - half as isize, w)))
                .collect();
            let mut padded = vec![0f32; (w + 2 * half) * c];
            let taps: Vec<usize> = (0..kernel.len()).map(|t| t * c).collect();
            for y in 0..h {
                let row = &img.data[y * w * c..(y + 1) * w * c];
                padded[half * c..(half + w) * c].copy_from_slice(row);
                for &(i, sx) in &border {
                    for k in 0..c {
                        padded[i * c + k] = row[sx * c + k];
                    }
                }
                weighted_sum(
                    &mut out.data[y * w * c..(y + 1) * w * c],
                    &padded,
                    &taps,
                    kernel,
                );
            }
        }
        Axis::Rows => {
            let half = half as isize;
            let mut taps = Vec::with_capacity(kernel.len());
            for (y, dst) in out.data.chunks_exact_mut(w * c).enumerate() {
                taps.clear();
                taps.extend(
                    (0..kernel.len()).map(|t| reflect(y as isize + t as isize - half, h) * w * c),
                );
                weighted_sum(dst, &img.data, &taps, kernel);
            }
        }
    }
    out
}

/// `dst[x] = sum_t weights[t] * src[taps[t] + x]`: the inner loop of the blurs and resizes,
/// each tap a row of `src` as long as `dst` starting at `taps[t]`. Each block of 64 outputs (a
/// 64-pixel sensor row: eight AVX2 registers) is summed in registers over the taps and stored
/// once (per-tap passes over `dst` spent their time storing and reloading it), in tap order
/// from 0, as those passes did, so the results are the same bit for bit.
#[inline(always)]
fn weighted_sum(dst: &mut [f32], src: &[f32], taps: &[usize], weights: &[f32]) {
    const BLOCK: usize = 64;
    let n = dst.len();
    let full = n - n % BLOCK;
    for (b, out) in dst[..full].chunks_exact_mut(BLOCK).enumerate() {
        let start = b * BLOCK;
        let mut acc = [0f32; BLOCK];
        for (&at, w) in taps.iter().zip(weights) {
            let row = &src[at + start..at + start + BLOCK];
            for (a, s) in acc.iter_mut().zip(row) {
                *a += w * s;
            }
        }
        out.copy_from_slice(&acc);
    }
    for (x, out) in dst.iter_mut().enumerate().skip(full) {
        let mut acc = 0f32;
        for (&at, w) in taps.iter().zip(weights) {
            acc += w * src[at + x];
        }
        *out = acc;
    }
}

/// The interpolation kernel of a resize.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ResizeKernel {
    /// Triangle (`jax.image.resize(method="linear")`).
    Linear,
    /// Keys cubic with a = -0.5 (`method="bicubic"`).
    Cubic,
}

impl ResizeKernel {
    fn weight(self, x: f64) -> f64 {
        let x = x.abs();
        match self {
            ResizeKernel::Linear => (1.0 - x).max(0.0),
            ResizeKernel::Cubic => {
                if x >= 2.0 {
                    0.0
                } else if x >= 1.0 {
                    ((-0.5 * x + 2.5) * x - 4.0) * x + 2.0
                } else {
                    ((1.5 * x - 2.5) * x) * x + 1.0
                }
            }
        }
    }

    fn support(self) -> f64 {
        match self {
            ResizeKernel::Linear => 1.0,
            ResizeKernel::Cubic => 2.0,
        }
    }
}

/// Per output index, the first input index and the weights from there (jax's
/// `scale_and_translate` weight matrix, antialiased: when shrinking, the kernel widens by the
/// scale factor; weights are normalised to sum to one).
fn resize_weights(n_in: usize, n_out: usize, kernel: ResizeKernel) -> Vec<(usize, Vec<f32>)> {
    let scale = n_out as f64 / n_in as f64;
    let inv = 1.0 / scale;
    let kernel_scale = inv.max(1.0);
    (0..n_out)
        .map(|i| {
            let centre = (i as f64 + 0.5) * inv - 0.5;
            let reach = kernel.support() * kernel_scale;
            let first = (centre - reach).floor().max(0.0) as usize;
            let last = ((centre + reach).ceil() as usize).min(n_in - 1);
            let raw: Vec<f64> = (first..=last)
                .map(|j| kernel.weight((j as f64 - centre) / kernel_scale))
                .collect();
            let total: f64 = raw.iter().sum();
            let weights = if total.abs() > 1000.0 * f64::from(f32::EPSILON) {
                raw.iter().map(|r| (r / total) as f32).collect()
            } else {
                vec![0.0; raw.len()]
            };
            (first, weights)
        })
        .collect()
}

/// `img` resized to `out_h x out_w` with `kernel`, antialiased (`jax.image.resize`).
pub fn resize(img: &Image, out_h: usize, out_w: usize, kernel: ResizeKernel) -> Image {
    Resizer::new(img.h, img.w, out_h, out_w, kernel).apply(img)
}

/// A resize between fixed sizes with its weights computed once (the sensor resizes every
/// frame from 64 x 64 to 32 x 32).
#[derive(Clone, Debug)]
pub struct Resizer {
    in_h: usize,
    in_w: usize,
    out_h: usize,
    out_w: usize,
    wx: Vec<(usize, Vec<f32>)>,
    wy: Vec<(usize, Vec<f32>)>,
}

impl Resizer {
    /// A resize from `in_h x in_w` to `out_h x out_w`.
    pub fn new(in_h: usize, in_w: usize, out_h: usize, out_w: usize, kernel: ResizeKernel) -> Self {
        Self {
            in_h,
            in_w,
            out_h,
            out_w,
            wx: resize_weights(in_w, out_w, kernel),
            wy: resize_weights(in_h, out_h, kernel),
        }
    }

    /// `img` (of the input size) resized (AVX2 where the CPU has it, as [`gaussian_blur`]).
    pub fn apply(&self, img: &Image) -> Image {
        #[cfg(target_arch = "x86_64")]
        {
            if std::arch::is_x86_feature_detected!("avx2") {
                // SAFETY: the CPU was just checked to support AVX2.
                return unsafe { self.apply_avx2(img) };
            }
        }
        self.apply_generic(img)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    fn apply_avx2(&self, img: &Image) -> Image {
        self.apply_generic(img)
    }

    #[inline(always)]
    fn apply_generic(&self, img: &Image) -> Image {
        assert_eq!((img.h, img.w), (self.in_h, self.in_w), "resize input size");
        // The vertical pass is whole-row multiply-adds (vectorised); the horizontal one gathers
        // per pixel. Gather on the shorter image: after shrinking the rows, before growing them.
        if self.out_h <= self.in_h {
            let rows = self.vertical(img);
            self.horizontal(&rows)
        } else {
            let cols = self.horizontal(img);
            self.vertical(&cols)
        }
    }

    #[inline(always)]
    fn vertical(&self, img: &Image) -> Image {
        let (c, w) = (img.c, img.w);
        let mut out = Image::zeros(self.out_h, w, c);
        let mut taps = Vec::new();
        for ((first, weights), dst) in self.wy.iter().zip(out.data.chunks_exact_mut(w * c)) {
            taps.clear();
            taps.extend((0..weights.len()).map(|t| (first + t) * w * c));
            weighted_sum(dst, &img.data, &taps, weights);
        }
        out
    }

    #[inline(always)]
    fn horizontal(&self, img: &Image) -> Image {
        match img.c {
            1 => self.horizontal_channels::<1>(img),
            3 => self.horizontal_channels::<3>(img),
            _ => self.horizontal_any(img),
        }
    }

    /// The horizontal pass for `C` channels, each output pixel summed in registers (in the same
    /// order as [`Self::horizontal_any`], so the two agree bit for bit).
    #[inline(always)]
    fn horizontal_channels<const C: usize>(&self, img: &Image) -> Image {
        let (in_w, out_w) = (img.w, self.out_w);
        let mut out = Image::zeros(img.h, out_w, C);
        for (row, dst_row) in img
            .data
            .chunks_exact(in_w * C)
            .zip(out.data.chunks_exact_mut(out_w * C))
        {
            for ((first, weights), dst) in self.wx.iter().zip(dst_row.chunks_exact_mut(C)) {
                let src = &row[first * C..(first + weights.len()) * C];
                let mut acc = [0f32; C];
                for (wv, px) in weights.iter().zip(src.chunks_exact(C)) {
                    for (a, s) in acc.iter_mut().zip(px) {
                        *a += wv * s;
                    }
                }
                dst.copy_from_slice(&acc);
            }
        }
        out
    }

    #[inline(always)]
    fn horizontal_any(&self, img: &Image) -> Image {
        let (c, in_w, out_w) = (img.c, img.w, self.out_w);
        let mut out = Image::zeros(img.h, out_w, c);
        for y in 0..img.h {
            let row = &img.data[y * in_w * c..(y + 1) * in_w * c];
            let dst_row = &mut out.data[y * out_w * c..(y + 1) * out_w * c];
            for ((first, weights), dst) in self.wx.iter().zip(dst_row.chunks_exact_mut(c)) {
                let src = &row[first * c..(first + weights.len()) * c];
                for (wv, px) in weights.iter().zip(src.chunks_exact(c)) {
                    for (d, s) in dst.iter_mut().zip(px) {
                        *d += wv * s;
                    }
                }
            }
        }
        out
    }
}

/// `mask` dilated by a box of `kh x kw` pixels: `out[y][x]` is set when any `mask` pixel in rows
/// `y - kh/2 ..= y + (kh-1)/2` and columns likewise is (scipy's `convolve(mode="same")` window
/// of a box kernel, then `!= 0`).
pub fn dilate(mask: &[bool], h: usize, w: usize, kh: usize, kw: usize) -> Vec<bool> {
    let window = |i: usize, k: usize, n: usize| {
        let lo = i.saturating_sub(k / 2);
        let hi = (i + (k.max(1) - 1) / 2).min(n - 1);
        lo..=hi
    };
    let mut rows = vec![false; h * w];
    for y in 0..h {
        for x in 0..w {
            rows[y * w + x] = window(x, kw, w).any(|sx| mask[y * w + sx]);
        }
    }
    let mut out = vec![false; h * w];
    for y in 0..h {
        for x in 0..w {
            out[y * w + x] = window(y, kh, h).any(|sy| rows[sy * w + x]);
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn kernel_sizes_match_taxim() {
        // By hand from the formula: sigma 2 -> 8.9 -> 9; sigma 3.05 -> 13.3 -> 13; small -> 1.
        assert_eq!(gaussian_kernel_size(2.0), 9);
        assert_eq!(gaussian_kernel_size(3.05), 13);
        assert_eq!(gaussian_kernel_size(0.11), 1);
        let k = gaussian_kernel(1.0, 5);
        assert!((k.iter().sum::<f32>() - 1.0).abs() < 1e-6);
        assert!(k[2] > k[1] && k[1] > k[0] && (k[0] - k[4]).abs() < 1e-9);
    }

    /// The blur as per-tap passes over the output, in tap order from 0: what the blocked
    /// [`weighted_sum`] must give bit for bit.
    fn convolve_by_taps(img: &Image, kernel: &[f32], axis: Axis) -> Image {
        let (h, w, c) = (img.h as isize, img.w as isize, img.c);
        let half = (kernel.len() / 2) as isize;
        let mut out = Image::zeros(img.h, img.w, c);
        for (t, kv) in kernel.iter().enumerate() {
            for y in 0..h {
                for x in 0..w {
                    let (sy, sx) = match axis {
                        Axis::Rows => (reflect(y + t as isize - half, img.h), x as usize),
                        Axis::Columns => (y as usize, reflect(x + t as isize - half, img.w)),
                    };
                    for k in 0..c {
                        let d = &mut out.data[(y as usize * img.w + x as usize) * c + k];
                        *d += kv * img.data[(sy * img.w + sx) * c + k];
                    }
                }
            }
        }
        out
    }

    #[test]
    fn blocked_blurs_equal_per_tap_passes_bit_for_bit() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_pcg::Pcg64::seed_from_u64(3);
        // Rows shorter than, equal to and longer than a block, with a tail; 1 and 3 channels.
        for (h, w, c) in [
            (7, 5, 1),
            (64, 64, 1),
            (64, 64, 3),
            (20, 70, 3),
            (9, 131, 1),
        ] {
            let data = (0..h * w * c).map(|_| rng.gen_range(-1.0..1.0)).collect();
            let img = Image::new(h, w, c, data);
            for sigma in [0.8, 3.05] {
                let kernel = gaussian_kernel(sigma, gaussian_kernel_size(sigma));
                for axis in [Axis::Rows, Axis::Columns] {
                    let want = convolve_by_taps(&img, &kernel, axis);
                    let got = convolve_axis_generic(&img, &kernel, axis);
                    let bits = |i: &Image| i.data.iter().map(|v| v.to_bits()).collect::<Vec<_>>();
                    assert_eq!(
                        bits(&got),
                        bits(&want),
                        "{h}x{w}x{c} sigma {sigma} {axis:?}"
                    );
                    assert_eq!(bits(&convolve_axis(&img, &kernel, axis)), bits(&want));
                }
            }
        }
    }

    #[test]
    fn mirror_padding_indices() {
        // numpy.pad([0, 1, 2, 3], 2, mode="reflect") == [2, 1, 0, 1, 2, 3, 2, 1]
        let got: Vec<usize> = (-2..6).map(|i| reflect(i, 4)).collect();
        assert_eq!(got, [2, 1, 0, 1, 2, 3, 2, 1]);
    }

    #[test]
    fn blur_keeps_constants_and_mass() {
        let img = Image::new(8, 9, 1, vec![0.5; 72]);
        let b = gaussian_blur(&img, (1.5, 2.0));
        assert!(b.data.iter().all(|v| (v - 0.5).abs() < 1e-6));
        let mut spike = Image::zeros(21, 21, 2);
        spike.data[(10 * 21 + 10) * 2 + 1] = 1.0;
        let b = gaussian_blur(&spike, (1.0, 2.0));
        let total: f32 = b.data.iter().skip(1).step_by(2).sum();
        assert!((total - 1.0).abs() < 1e-5);
        assert_eq!(
            b.data.iter().step_by(2).sum::<f32>(),
            0.0,
            "channels stay apart"
        );
        // Wider in y than in x.
        assert!(b.at(13, 10, 1) > b.at(10, 13, 1));
    }

    #[test]
    fn resize_averages_when_shrinking_and_keeps_constants() {
        let img = Image::new(4, 4, 1, (0..16).map(|v| v as f32).collect());
        let half = resize(&img, 2, 2, ResizeKernel::Linear);
        // Output 0 samples input 0.5 with a triangle widened to 2 pixels: input weights
        // 0.75, 0.75, 0.25 (index 3 is out of reach), normalised: 3/7, 3/7, 1/7 per axis.
        let along = 3.0 / 7.0 * 0.0 + 3.0 / 7.0 * 1.0 + 1.0 / 7.0 * 2.0;
        assert!((half.at(0, 0, 0) - (4.0 * along + along)).abs() < 1e-5);
        let flat = Image::new(6, 5, 3, vec![0.25; 90]);
        for kernel in [ResizeKernel::Linear, ResizeKernel::Cubic] {
            let r = resize(&flat, 3, 2, kernel);
            assert!(r.data.iter().all(|v| (v - 0.25).abs() < 1e-6));
            let up = resize(&flat, 12, 10, kernel);
            assert!(up.data.iter().all(|v| (v - 0.25).abs() < 1e-6));
        }
        // Same size: the identity.
        let same = resize(&img, 4, 4, ResizeKernel::Cubic);
        for (a, b) in same.data.iter().zip(&img.data) {
            assert!((a - b).abs() < 1e-5);
        }
    }

    #[test]
    fn dilation_windows() {
        let mut mask = vec![false; 25];
        mask[2 * 5 + 2] = true;
        assert_eq!(dilate(&mask, 5, 5, 1, 1), mask);
        let d3 = dilate(&mask, 5, 5, 3, 3);
        assert_eq!(d3.iter().filter(|&&v| v).count(), 9);
        let d2 = dilate(&mask, 5, 5, 2, 2);
        // Window y - 1 ..= y: the set grows towards larger indices.
        let set: Vec<usize> = (0..25).filter(|&i| d2[i]).collect();
        assert_eq!(set, [12, 13, 17, 18]);
    }
}
