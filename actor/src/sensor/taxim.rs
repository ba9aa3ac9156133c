//! Taxim, the example-based optical model of a GelSight sensor (Si & Yuan 2022), as the `taxim`
//! 1.4.1 package computes it (its JAX backend, which tactile-mnist uses), with the GelSight Mini
//! calibration that package ships (`docs/reference/official-implementation.md`, "Optical model").
//!
//! A render takes the height map of the object under the gel, in mm relative to the gel's
//! furthest point (negative = pressed into the gel), and returns RGB in [0, 1]:
//! ```text
//! contact   = hm < 0;   joined = min(hm, gel);   p = -min(hm)
//! mask      = contact & (joined - gel < -p * contact_scale)
//! deformed  = blur_final( pyramid: d <- blur_s(d); d[mask] = joined[mask], s = 6 sigmas )
//! (mag, dir) of grad(-deformed / pixmm): central differences scaled to calibration pixels,
//!            mag = atan(|g|), dir = atan2(gx / |g|, gy / |g|), edges replicated
//! raw_c     = [x^2, y^2, xy, x, y, 1] . poly_c[bin(mag), bin(dir)]   (x, y in calibration px)
//! no shadow: clip(raw + background, 0, 1)
//! shadow:    raw <- min(raw, cast shadows); clip(blur_final(blur_shadow(raw) + background), 0, 1)
//! ```
//! One difference from the reference, on purpose: where the gel is not deformed at all its
//! gradient is exactly zero here, so its direction is 0; the reference blurs by FFT, whose
//! rounding leaves gradients of 1e-10..1e-7 there with arbitrary directions, and the
//! polynomial table's zero-magnitude row differs by direction (up to ~0.05 of intensity). So
//! untouched gel renders a clean, fixed pattern here and a rounding-noise pattern there; where
//! anything presses the gel the two agree (`tests/taxim_reference.rs`).
//!
//! Quirks of the reference kept on purpose (the published numbers were made with them): the
//! calibration's red and blue polynomial tables are swapped back (`grad_b` drives red); shadow
//! rays step along x by the *height*-relative step and along y by the *width*-relative one; all
//! sizes ending in `_rel` scale with the rendered image's width (x) and height (y).

use super::image::{dilate, gaussian_blur, gaussian_blur_owned, resize, Image, ResizeKernel};
use super::npy::NpyArray;
use serde::Deserialize;
use std::f64::consts::PI;
use std::path::{Path, PathBuf};

/// The simulator constants of `params.json` (relative sizes are `[x, y]` fractions of the image
/// width and height).
#[derive(Clone, Debug, Deserialize, PartialEq)]
pub struct SimulatorParams {
    /// Background-frame blur.
    pub initial_frame_sigma_rel: [f64; 2],
    /// Mixing threshold of the background frame.
    pub diff_threshold: f64,
    /// Share of the blurred background mixed in.
    pub frame_mixing_percentage: f64,
    /// Shadow ray step.
    pub shadow_step_rel: [f64; 2],
    /// Direction bin width of the shadow table (rad).
    pub discretize_precision: f64,
    /// Height bin width of the shadow table (mm).
    pub height_precision: f64,
    /// Half-angle of the shadow ray fan (rad).
    pub fan_angle: f64,
    /// Angle between fan rays (rad).
    pub fan_precision: f64,
    /// Share of the press depth below which contact is imposed exactly.
    pub contact_scale: f64,
    /// The deformation pyramid's blurs: `[x sigmas, y sigmas]`.
    pub deform_pyramid_sigma_rel: [Vec<f64>; 2],
    /// The last deformation blur.
    pub deform_final_sigma_rel: [f64; 2],
    /// The shadow blur.
    pub shadow_blur_sigma_rel: [f64; 2],
    /// Dilation of the contact mask where shadows attach.
    pub shadow_attachment_kernel_size_rel: [f64; 2],
}

/// The sensor constants of `params.json`.
#[derive(Clone, Debug, Deserialize, PartialEq)]
pub struct SensorParams {
    /// mm per calibration pixel.
    pub pixmm: f64,
    /// Bins of the polynomial table per axis.
    pub num_bins: usize,
    /// Calibration frame height.
    pub h: usize,
    /// Calibration frame width.
    pub w: usize,
}

#[derive(Clone, Debug, Deserialize)]
struct ParamsFile {
    simulator: SimulatorParams,
    sensor: SensorParams,
}

/// A calibration, as the files of `.deps/data/taxim/gelsight_mini/` (what `scripts/setup.sh`
/// converts from the PyPI package) hold it.
#[derive(Clone, Debug)]
pub struct Calibration {
    /// Simulator constants.
    pub simulator: SimulatorParams,
    /// Sensor constants.
    pub sensor: SensorParams,
    /// Per output channel (R, G, B) `[bins, bins, 6]` polynomial coefficients (already /255).
    poly: [Vec<f32>; 3],
    /// The gel surface (calibration pixels, `h x w`).
    gel_map: Image,
    /// The no-contact frame, RGB in [0, 1], `h x w x 3`.
    f0: Image,
    /// Shadow directions (rad).
    shadow_directions: Vec<f64>,
    /// Per (RGB channel, direction, height bin) the shadow intensities along a ray (/255).
    shadow_table: Vec<Vec<Vec<Vec<f32>>>>,
}

/// Where the calibration is looked for when no path is given: `TAP_TAXIM_CALIB`, else
/// `taxim/gelsight_mini` in the data directory ([`crate::data::data_dir`]).
pub fn default_calibration_dir() -> PathBuf {
    if let Ok(dir) = std::env::var("TAP_TAXIM_CALIB") {
        return PathBuf::from(dir);
    }
    crate::data::data_dir().join("taxim/gelsight_mini")
}

impl Calibration {
    /// Loads the calibration in `dir`.
    pub fn load(dir: &Path) -> Result<Self, String> {
        let read = |name: &str| {
            NpyArray::read(&dir.join(name)).map_err(|e| {
                format!("{e} (the Taxim calibration: run scripts/setup.sh, or set TAP_TAXIM_CALIB)")
            })
        };
        let params_path = dir.join("params.json");
        let params: ParamsFile = serde_json::from_slice(
            &std::fs::read(&params_path)
                .map_err(|e| format!("reading {}: {e}", params_path.display()))?,
        )
        .map_err(|e| format!("{}: {e}", params_path.display()))?;
        let (h, w, bins) = (params.sensor.h, params.sensor.w, params.sensor.num_bins);
        let poly_of = |name: &str| -> Result<Vec<f32>, String> {
            let a = read(name)?
                .expect_shape(&[bins, bins, 6], name)
                .map_err(|e| e.0)?;
            Ok(a.values.iter().map(|v| (v / 255.0) as f32).collect())
        };
        // The reference swaps the tables back: red is driven by `grad_b` (see module doc).
        let poly = [
            poly_of("poly_grad_b.npy")?,
            poly_of("poly_grad_g.npy")?,
            poly_of("poly_grad_r.npy")?,
        ];
        let gel = read("gelmap.npy")?
            .expect_shape(&[h, w], "gelmap.npy")
            .map_err(|e| e.0)?;
        let gel_map = Image::new(h, w, 1, gel.values.iter().map(|&v| v as f32).collect());
        let f0 = read("f0.npy")?
            .expect_shape(&[h, w, 3], "f0.npy")
            .map_err(|e| e.0)?;
        // Stored BGR; the reference flips to RGB.
        let mut rgb = vec![0f32; h * w * 3];
        for (px, bgr) in rgb.chunks_exact_mut(3).zip(f0.values.chunks_exact(3)) {
            px[0] = (bgr[2] / 255.0) as f32;
            px[1] = (bgr[1] / 255.0) as f32;
            px[2] = (bgr[0] / 255.0) as f32;
        }
        let shadow_directions = read("shadow_directions.npy")?.values;
        let lengths = read("shadow_table_lengths.npy")?;
        let values = read("shadow_table_values.npy")?.values;
        if lengths.shape.len() != 3 || lengths.shape[0] != 3 {
            return Err(format!(
                "shadow_table_lengths.npy: shape {:?}, expected (3, directions, heights)",
                lengths.shape
            ));
        }
        if lengths.shape[1] != shadow_directions.len() {
            return Err("the shadow table and its directions disagree".into());
        }
        let (dirs, heights) = (lengths.shape[1], lengths.shape[2]);
        let total: f64 = lengths.values.iter().sum();
        if total as usize != values.len() {
            return Err(format!(
                "shadow table: lengths sum to {total}, {} values stored",
                values.len()
            ));
        }
        // Stored in C order over (BGR channel, direction, height); flip the channel axis to RGB.
        let mut bgr: Vec<Vec<Vec<Vec<f32>>>> = vec![vec![Vec::new(); dirs]; 3];
        let mut at = 0usize;
        for (i, len) in lengths.values.iter().enumerate() {
            let (ch, rest) = (i / (dirs * heights), i % (dirs * heights));
            let (d, _hgt) = (rest / heights, rest % heights);
            let n = *len as usize;
            bgr[ch][d].push(
                values[at..at + n]
                    .iter()
                    .map(|v| (v / 255.0) as f32)
                    .collect(),
            );
            at += n;
        }
        bgr.reverse();
        Ok(Self {
            simulator: params.simulator,
            sensor: params.sensor,
            poly,
            gel_map,
            f0: Image::new(h, w, 3, rgb),
            shadow_directions,
            shadow_table: bgr,
        })
    }
}

/// A `_rel` size scaled to an image of `h x w`: `(x, y)`.
fn scaled(rel: [f64; 2], h: usize, w: usize) -> (f64, f64) {
    (rel[0] * w as f64, rel[1] * h as f64)
}

/// How many pixels ahead the shading asks for its table entry.
const SHADE_PREFETCH: usize = 16;

/// Asks the CPU to bring `value`'s cache lines in (a hint: no effect on results).
#[inline(always)]
fn prefetch<T>(value: &T) {
    #[cfg(target_arch = "x86_64")]
    {
        let at = (value as *const T).cast::<i8>();
        // SAFETY: a prefetch reads nothing architecturally; `at` points into a live value,
        // and an entry of 72 bytes spans at most two lines.
        unsafe {
            use std::arch::x86_64::{_mm_prefetch, _MM_HINT_T0};
            _mm_prefetch::<_MM_HINT_T0>(at);
            _mm_prefetch::<_MM_HINT_T0>(at.wrapping_add(std::mem::size_of::<T>() - 1));
        }
    }
}

/// The optical model prepared for one output size.
#[derive(Clone, Debug)]
pub struct Taxim {
    h: usize,
    w: usize,
    sim: SimulatorParams,
    pixmm: f32,
    bins: usize,
    /// The three channels' polynomial coefficients side by side per `[mag, dir]` bin (R's six,
    /// G's, B's): one shading lookup touches one place, not three tables 375 kB apart.
    poly: Vec<[[f32; 6]; 3]>,
    /// The gel surface at the output size, mm, maximum 0.
    gel: Vec<f32>,
    /// The background frame at the output size.
    background: Image,
    /// `[x^2, y^2, xy, x, y, 1]` per pixel, in calibration pixels.
    features: Vec<[f32; 6]>,
    calib_h: f64,
    calib_w: f64,
    shadow_fan: Vec<Vec<f64>>,
    shadow_table: Vec<Vec<Vec<Vec<f32>>>>,
    shadow_steps: usize,
}

/// The reference's shadow depth origin (mm).
const SHADOW_DEPTH_0: f64 = 0.4;

impl Taxim {
    /// The model for `h x w` renders; `contact_scale` overrides the calibration's (tactile-mnist
    /// uses 0.6).
    pub fn new(calib: &Calibration, h: usize, w: usize, contact_scale: Option<f64>) -> Self {
        let mut sim = calib.simulator.clone();
        if let Some(c) = contact_scale {
            sim.contact_scale = c;
        }
        let (ch, cw) = (calib.gel_map.h, calib.gel_map.w);
        let pixmm = calib.sensor.pixmm;
        // Gel map: final blur at calibration resolution, to mm, shifted to a maximum of 0.
        let mut gel_full =
            gaussian_blur(&calib.gel_map, scaled(sim.deform_final_sigma_rel, ch, cw));
        for v in &mut gel_full.data {
            *v *= pixmm as f32;
        }
        let shift = gel_full.data.iter().cloned().fold(f32::MIN, f32::max);
        for v in &mut gel_full.data {
            *v -= shift;
        }
        let gel = resize(&gel_full, h, w, ResizeKernel::Linear).data;
        // Background: blurred and mixed where the blur changed little (always, for [0, 1] frames).
        let f0 = &calib.f0;
        let blurred = gaussian_blur(f0, scaled(sim.initial_frame_sigma_rel, ch, cw));
        let fmp = sim.frame_mixing_percentage as f32;
        let mut mixed = f0.clone();
        // The reference tests the channel mean of the change against the threshold.
        for (px, soft) in mixed
            .data
            .chunks_exact_mut(3)
            .zip(blurred.data.chunks_exact(3))
        {
            let diff: f32 = soft.iter().zip(px.iter()).map(|(b, o)| b - o).sum::<f32>() / 3.0;
            if f64::from(diff) < sim.diff_threshold {
                for (o, b) in px.iter_mut().zip(soft) {
                    *o = fmp * b + (1.0 - fmp) * *o;
                }
            }
        }
        let background = resize(&mixed, h, w, ResizeKernel::Linear);
        let (calib_h, calib_w) = (calib.sensor.h as f64, calib.sensor.w as f64);
        let mut features = Vec::with_capacity(h * w);
        for y in 0..h {
            for x in 0..w {
                let xf = (x as f64 * calib_w / w as f64) as f32;
                let yf = (y as f64 * calib_h / h as f64) as f32;
                features.push([xf * xf, yf * yf, xf * yf, xf, yf, 1.0]);
            }
        }
        let rays = (sim.fan_angle * 2.0 / sim.fan_precision) as usize;
        let shadow_fan = calib
            .shadow_directions
            .iter()
            .map(|d| {
                (0..rays)
                    .map(|r| {
                        let t = if rays > 1 {
                            r as f64 / (rays - 1) as f64
                        } else {
                            0.5
                        };
                        d - sim.fan_angle + 2.0 * sim.fan_angle * t
                    })
                    .collect()
            })
            .collect();
        let shadow_steps = calib
            .shadow_table
            .iter()
            .flatten()
            .flatten()
            .map(Vec::len)
            .max()
            .unwrap_or(0);
        Self {
            h,
            w,
            sim,
            pixmm: pixmm as f32,
            bins: calib.sensor.num_bins,
            poly: (0..calib.poly[0].len() / 6)
                .map(|b| std::array::from_fn(|k| std::array::from_fn(|i| calib.poly[k][b * 6 + i])))
                .collect(),
            gel,
            background,
            features,
            calib_h,
            calib_w,
            shadow_fan,
            shadow_table: calib.shadow_table.clone(),
            shadow_steps,
        }
    }

    /// Output rows.
    pub fn height(&self) -> usize {
        self.h
    }

    /// Output columns.
    pub fn width(&self) -> usize {
        self.w
    }

    /// The gel surface at the output size (mm, maximum 0).
    pub fn gel_map(&self) -> &[f32] {
        &self.gel
    }

    /// The frame with nothing touching the gel.
    pub fn background(&self) -> &Image {
        &self.background
    }

    /// The tactile image of `height_map` (`h x w`, mm, see the module doc), RGB in [0, 1].
    pub fn render(&self, height_map: &[f32], shadow: bool) -> Image {
        let (h, w) = (self.h, self.w);
        assert_eq!(height_map.len(), h * w, "height map size");
        let (deformed, contact) = self.deform(height_map);
        let px: Vec<f32> = deformed.iter().map(|d| -d / self.pixmm).collect();
        let (mag, dir) = self.normals(&px);
        let mut raw = self.shade(&mag, &dir);
        if !shadow {
            for (r, b) in raw.data.iter_mut().zip(&self.background.data) {
                *r = (*r + b).clamp(0.0, 1.0);
            }
            return raw;
        }
        let neg_px: Vec<f32> = px.iter().map(|v| -v).collect();
        self.cast_shadows(&mut raw, &contact, &deformed, &neg_px, &dir);
        let mut img = gaussian_blur_owned(raw, scaled(self.sim.shadow_blur_sigma_rel, h, w));
        for (r, b) in img.data.iter_mut().zip(&self.background.data) {
            *r += b;
        }
        let mut img = gaussian_blur_owned(img, scaled(self.sim.deform_final_sigma_rel, h, w));
        for v in &mut img.data {
            *v = v.clamp(0.0, 1.0);
        }
        img
    }

    /// Gradient magnitude and direction (rad) of the gel that `height_map` deforms, per pixel.
    pub fn gradients(&self, height_map: &[f32]) -> (Vec<f32>, Vec<f32>) {
        let (deformed, _) = self.deform(height_map);
        let px: Vec<f32> = deformed.iter().map(|d| -d / self.pixmm).collect();
        self.normals(&px)
    }

    /// The deformed gel (mm) and the exact-contact mask.
    fn deform(&self, hm: &[f32]) -> (Vec<f32>, Vec<bool>) {
        let (h, w) = (self.h, self.w);
        let pressing = -hm.iter().cloned().fold(f32::MAX, f32::min);
        let joined: Vec<f32> = hm.iter().zip(&self.gel).map(|(a, g)| a.min(*g)).collect();
        let threshold = -pressing * self.sim.contact_scale as f32;
        let mask: Vec<bool> = hm
            .iter()
            .zip(&joined)
            .zip(&self.gel)
            .map(|((a, j), g)| *a < 0.0 && j - g < threshold)
            .collect();
        let mut blurred = Image::new(h, w, 1, joined.clone());
        let [xs, ys] = &self.sim.deform_pyramid_sigma_rel;
        for (sx, sy) in xs.iter().zip(ys) {
            blurred = gaussian_blur_owned(blurred, (sx * w as f64, sy * h as f64));
            for ((b, j), m) in blurred.data.iter_mut().zip(&joined).zip(&mask) {
                if *m {
                    *b = *j;
                }
            }
        }
        let out = gaussian_blur_owned(blurred, scaled(self.sim.deform_final_sigma_rel, h, w));
        (out.data, mask)
    }

    /// Gradient magnitude and direction of the surface `z` (calibration pixels), edges
    /// replicated from the interior.
    fn normals(&self, z: &[f32]) -> (Vec<f32>, Vec<f32>) {
        let (h, w) = (self.h, self.w);
        let mut mag = vec![0f32; h * w];
        let mut dir = vec![0f32; h * w];
        if h < 3 || w < 3 {
            return (mag, dir);
        }
        let sx = (h as f64 / self.calib_h) as f32;
        let sy = (w as f64 / self.calib_w) as f32;
        angles(z, h, w, sx, sy, &mut mag, &mut dir);
        for plane in [&mut mag, &mut dir] {
            for y in 0..h {
                let sy = y.clamp(1, h - 2);
                for x in 0..w {
                    let sx = x.clamp(1, w - 2);
                    if sy != y || sx != x {
                        plane[y * w + x] = plane[sy * w + sx];
                    }
                }
            }
        }
        (mag, dir)
    }

    /// The polynomial shading without background.
    fn shade(&self, mag: &[f32], dir: &[f32]) -> Image {
        let bins = self.bins;
        let per_mag_bin = (bins - 1) as f64 / (0.5 * PI);
        let per_dir_bin = (bins - 1) as f64 / (2.0 * PI);
        let mut img = Image::zeros(self.h, self.w, 3);
        // Every pixel's bin first: the table (1.1 MB) is larger than a core's L2, so a
        // contact pixel's lookup waits on memory unless it was asked for ahead of time.
        let table: Vec<usize> = mag
            .iter()
            .zip(dir)
            .map(|(&m, &d)| {
                // Both products are >= 0, where truncation (`as`) is the reference's floor.
                let im = ((f64::from(m) * per_mag_bin) as usize).min(bins - 1);
                let id = ((f64::from(d) + PI) * per_dir_bin).max(0.0) as usize;
                im * bins + id.min(bins - 1)
            })
            .collect();
        for (i, (f, px)) in self
            .features
            .iter()
            .zip(img.data.chunks_exact_mut(3))
            .enumerate()
        {
            if let Some(&ahead) = table.get(i + SHADE_PREFETCH) {
                prefetch(&self.poly[ahead]);
            }
            for (out, c) in px.iter_mut().zip(&self.poly[table[i]]) {
                *out = f.iter().zip(c).map(|(a, b)| a * b).sum();
            }
        }
        img
    }

    /// Darkens `raw` along rays cast outward from the ring around the contact (the shadow
    /// table's intensities by direction and contact height).
    fn cast_shadows(
        &self,
        raw: &mut Image,
        contact: &[bool],
        deformed: &[f32],
        deformed_px: &[f32],
        dir: &[f32],
    ) {
        let (h, w) = (self.h, self.w);
        let (kx, ky) = scaled(self.sim.shadow_attachment_kernel_size_rel, h, w);
        let total = [
            (kx * 2.0).round_ties_even() as usize,
            (ky * 2.0).round_ties_even() as usize,
        ];
        let first = [total[0] / 2, total[1] / 2];
        let rounds = [first, [total[0] - first[0], total[1] - first[1]]];
        if rounds.iter().flatten().all(|&k| k <= 1) {
            // One-pixel kernels: no ring around the contact, nothing to cast (64 x 64 renders).
            return;
        }
        let mut enlarged = contact.to_vec();
        for [rx, ry] in rounds {
            enlarged = dilate(&enlarged, h, w, ry.max(1), rx.max(1));
        }
        let heights = self.shadow_table[0][0].len();
        // The reference's step quirk: x advances by the height-relative step, y by the width one.
        let (step_w, step_h) = scaled(self.sim.shadow_step_rel, h, w);
        let dirs = self.shadow_fan.len();
        for y in 0..h {
            for x in 0..w {
                let i = y * w + x;
                if !enlarged[i] || contact[i] {
                    continue;
                }
                let norm_idx = ((f64::from(dir[i]) + PI) / self.sim.discretize_precision).floor();
                let norm_idx = (norm_idx.max(0.0) as usize).min(dirs - 1);
                let contact_height = f64::from(self.gel[i] - deformed[i]);
                let height_idx = ((contact_height - SHADOW_DEPTH_0) / self.sim.height_precision)
                    .floor() as i64
                    + 6;
                if height_idx < 0 || height_idx as usize >= heights {
                    continue; // the reference's extra empty entry: nothing to cast
                }
                let origin = deformed_px[i];
                for theta in &self.shadow_fan[norm_idx] {
                    let (c, s) = (theta.cos(), theta.sin());
                    for step in 0..self.shadow_steps {
                        let sx = (x as f64 + step_h * (step + 1) as f64 * c) as i64;
                        let sy = (y as f64 + step_w * (step + 1) as f64 * s) as i64;
                        if sx < 0 || sy < 0 || sx >= w as i64 || sy >= h as i64 {
                            continue;
                        }
                        let j = sy as usize * w + sx as usize;
                        if origin >= deformed_px[j] {
                            continue;
                        }
                        for k in 0..3 {
                            if let Some(v) =
                                self.shadow_table[k][norm_idx][height_idx as usize].get(step)
                            {
                                let px = &mut raw.data[j * 3 + k];
                                *px = px.min(*v);
                            }
                        }
                    }
                }
            }
        }
    }
}
/// `mag = atan(|g|)` and `dir = atan2(gx, gy)` of the central differences of `z` at the
/// interior pixels (the reference's `atan2(gx / |g|, gy / |g|)`, the same angle), AVX2 where
/// the CPU has it and bit-identical to the portable path.
fn angles(z: &[f32], h: usize, w: usize, sx: f32, sy: f32, mag: &mut [f32], dir: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU was just checked to support AVX2.
            return unsafe { angles_avx2(z, h, w, sx, sy, mag, dir) };
        }
    }
    angles_generic(z, h, w, sx, sy, mag, dir)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn angles_avx2(z: &[f32], h: usize, w: usize, sx: f32, sy: f32, mag: &mut [f32], dir: &mut [f32]) {
    angles_generic(z, h, w, sx, sy, mag, dir)
}

#[inline(always)]
fn angles_generic(
    z: &[f32],
    h: usize,
    w: usize,
    sx: f32,
    sy: f32,
    mag: &mut [f32],
    dir: &mut [f32],
) {
    for y in 1..h - 1 {
        let (up, row, down) = (
            &z[(y - 1) * w..y * w],
            &z[y * w..(y + 1) * w],
            &z[(y + 1) * w..],
        );
        let mag = &mut mag[y * w + 1..(y + 1) * w - 1];
        let dir = &mut dir[y * w + 1..(y + 1) * w - 1];
        for x in 0..w - 2 {
            // The reference's "x" runs down the rows and its "y" along them.
            let dzdx = (down[x + 1] - up[x + 1]) / 2.0 * sx;
            let dzdy = (row[x + 2] - row[x]) / 2.0 * sy;
            let tan = (dzdx * dzdx + dzdy * dzdy).sqrt();
            mag[x] = atan_unit(tan.min(1.0 / tan), tan > 1.0);
            dir[x] = if tan != 0.0 { atan2(dzdx, dzdy) } else { 0.0 };
        }
    }
}

/// `atan(s)` for `s` in [0, 1], or `pi / 2 - atan(s)` (= `atan(1 / s)`) when `reciprocal`:
/// SLEEF's single-precision minimax polynomial (`xatanf`), within 2.5e-7 rad of the exact
/// angle, against table bins 0.0127 rad wide. Branch-free so that the per-pixel loop
/// vectorises; libm's `atanf` alone was a tenth of a TactileMNIST step in `perf`.
#[inline(always)]
fn atan_unit(s: f32, reciprocal: bool) -> f32 {
    let t = s * s;
    let mut u = 0.002_823_639_f32;
    for c in [
        -0.015_956_903_f32,
        0.042_504_99,
        -0.074_890_09,
        0.106_347_93,
        -0.142_027_36,
        0.199_926_96,
        -0.333_331_02,
    ] {
        u = u * t + c;
    }
    let a = s + s * (t * u);
    if reciprocal {
        std::f32::consts::FRAC_PI_2 - a
    } else {
        a
    }
}

/// `atan2(y, x)` in [-pi, pi] from [`atan_unit`]; 0 at the origin.
#[inline(always)]
fn atan2(y: f32, x: f32) -> f32 {
    let (ay, ax) = (y.abs(), x.abs());
    let (lo, hi) = (ay.min(ax), ay.max(ax));
    let s = if hi > 0.0 { lo / hi } else { 0.0 };
    let a = atan_unit(s, ay > ax);
    let a = if x < 0.0 { std::f32::consts::PI - a } else { a };
    // By the sign bit, as libm's: atan2(-0, x < 0) is -pi.
    if y.is_sign_negative() {
        -a
    } else {
        a
    }
}

#[cfg(test)]
mod tests {
    use super::{atan2, atan_unit};

    #[test]
    fn the_polynomial_angles_are_within_a_quarter_micro_radian() {
        let mut worst = 0f64;
        for k in 0..=200_000 {
            let s = k as f32 / 200_000.0;
            for (got, want) in [
                (atan_unit(s, false), f64::from(s).atan()),
                (
                    atan_unit(s, true),
                    std::f64::consts::FRAC_PI_2 - f64::from(s).atan(),
                ),
            ] {
                worst = worst.max((f64::from(got) - want).abs());
            }
        }
        assert!(worst < 2.5e-7, "atan off by {worst}");
        let mut worst = 0f64;
        for k in 0..20_000 {
            let t = k as f64 / 20_000.0 * std::f64::consts::TAU;
            for r in [1e-6f64, 0.3, 7.0, 1e4] {
                let (y, x) = ((r * t.sin()) as f32, (r * t.cos()) as f32);
                let want = f64::from(y).atan2(f64::from(x));
                worst = worst.max((f64::from(atan2(y, x)) - want).abs());
            }
        }
        assert!(worst < 5e-7, "atan2 off by {worst}");
        for (y, x) in [
            (0.0f32, 1.0f32),
            (-0.0, -1.0),
            (0.0, -1.0),
            (1.0, 0.0),
            (-1.0, -0.0),
        ] {
            assert_eq!(atan2(y, x), y.atan2(x), "atan2({y}, {x})");
        }
    }
}
