//! The touch model: what the GelSight Mini's gel meets when it is lowered onto the plate
//! (`docs/reference/official-implementation.md`, "Touch model"; tactile-mnist 0.12.0's `touch`).
//!
//! Every object of these tasks is a solid standing on the plate whose top surface is a function
//! of (x, y): a digit extruded from its image, stars and boxes, a wrench. So each object is
//! baked once into a [`HeightField`] in its own frame, and the orthographic depth map under the
//! sensor is one bilinear lookup per pixel per object (no ray casting at all):
//! ```text
//! s(p)     = max(plate = 0, max_k height_k(T_k^-1 p))      surface height under pixel p (m)
//! depth(p) = max_p' s(p') - s(p) + 2.125 mm                 the sensor lowered until its deepest
//!                                                           point is 2.125 mm into the gel
//! z        = max_p' s(p') + 2.125 mm                        the sensor height after contact
//! Taxim's height map (mm) = 1000 depth - 4.25                (negative = pressed into the gel)
//! ```
//! The footprint is 18.88 x 14.16 mm over `h x w` pixels (not square at 64 x 64); row 0 is the
//! sensor's +y edge and column 0 its -x edge, as the reference's downward-looking camera sees it.

/// GelSight Mini sensing surface, x (width) and y (height), metres.
pub const SURFACE_SIZE_M: [f64; 2] = [0.018_88, 0.014_16];
/// The sensor's outer case, metres (bounds where its centre may go).
pub const OUTER_SIZE_M: [f64; 2] = [0.032, 0.028];
/// Gel thickness (mm).
pub const GEL_THICKNESS_MM: f64 = 4.25;
/// How deep the deepest point is pressed into the gel (mm): half its thickness.
pub const PENETRATION_MM: f64 = GEL_THICKNESS_MM / 2.0;

/// An object's top surface on a regular grid in its own frame: `heights[j * nx + i]` at
/// `x = (i - (nx - 1) / 2) * spacing`, `y = (j - (ny - 1) / 2) * spacing` (metres), 0 outside.
#[derive(Clone, Debug, PartialEq)]
pub struct HeightField {
    /// Samples along x.
    pub nx: usize,
    /// Samples along y.
    pub ny: usize,
    /// Distance between samples (m).
    pub spacing: f64,
    /// Heights (m), row `j` (y) after row.
    pub heights: Vec<f32>,
}

impl HeightField {
    /// Half the extent along x and y (m).
    pub fn half_extent(&self) -> [f64; 2] {
        [
            (self.nx as f64 - 1.0) * 0.5 * self.spacing,
            (self.ny as f64 - 1.0) * 0.5 * self.spacing,
        ]
    }

    /// The tallest point (m).
    pub fn max_height(&self) -> f32 {
        self.heights.iter().cloned().fold(0.0, f32::max)
    }

    /// The height at `(x, y)` in the object frame, bilinear between samples, 0 off the grid.
    pub fn sample(&self, x: f64, y: f64) -> f32 {
        let fx = x / self.spacing + (self.nx as f64 - 1.0) * 0.5;
        let fy = y / self.spacing + (self.ny as f64 - 1.0) * 0.5;
        self.sample_grid(fx, fy)
    }

    /// The height at grid coordinates `(fx, fy)` (sample `(i, j)` at `(i, j)`), bilinear,
    /// 0 off the grid.
    #[inline(always)]
    fn sample_grid(&self, fx: f64, fy: f64) -> f32 {
        // Most samples of a touch on an object have all four neighbours on the grid: four
        // comparisons, then the floor of a non-negative value is its truncation, through i32
        // (one instruction; f64 -> usize is a dozen; exact for grids under 2^31 a side).
        if self.interior(fx, fy) {
            let (i0, j0) = (fx as i32, fy as i32);
            let (tx, ty) = ((fx - f64::from(i0)) as f32, (fy - f64::from(j0)) as f32);
            return self.bilinear(i0 as usize, j0 as usize, tx, ty);
        }
        self.sample_edge(fx, fy)
    }

    /// Raises `row[c]` to the height at grid coordinates `start + c * step` where that is
    /// higher: one footprint row over this field. On x86-64 CPUs with AVX2, four pixels at a
    /// time whose neighbours are all on the grid take a gathered path (bit-identical to
    /// [`Self::sample_grid`]: the same operations in the same order, no fused multiply-adds);
    /// the rest, and other CPUs, go pixel by pixel.
    fn raise_row(&self, row: &mut [f32], start: [f64; 2], step: [f64; 2]) {
        #[cfg(target_arch = "x86_64")]
        {
            if std::arch::is_x86_feature_detected!("avx2") {
                // SAFETY: the CPU was just checked to support AVX2.
                return unsafe { self.raise_row_avx2(row, start, step) };
            }
        }
        self.raise_pixels(row, start, step, 0..row.len());
    }

    /// [`Self::raise_row`] pixel by pixel over the columns `columns`.
    #[inline(always)]
    fn raise_pixels(
        &self,
        row: &mut [f32],
        start: [f64; 2],
        step: [f64; 2],
        columns: std::ops::Range<usize>,
    ) {
        for c in columns {
            let v = self.sample_grid(start[0] + c as f64 * step[0], start[1] + c as f64 * step[1]);
            if v > row[c] {
                row[c] = v;
            }
        }
    }

    /// [`Self::raise_row`] four pixels at a time: their coordinates in f64 lanes, the four
    /// bilinear neighbours gathered, the interpolation and the maximum in f32 lanes.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    fn raise_row_avx2(&self, row: &mut [f32], start: [f64; 2], step: [f64; 2]) {
        use std::arch::x86_64::*;
        // Gathers index with i32 lanes: fall back where the grid is too large for them.
        if self.heights.len() >= i32::MAX as usize {
            return self.raise_pixels(row, start, step, 0..row.len());
        }
        let lanes = _mm256_set_pd(3.0, 2.0, 1.0, 0.0);
        let (x0, y0) = (_mm256_set1_pd(start[0]), _mm256_set1_pd(start[1]));
        let (dx, dy) = (_mm256_set1_pd(step[0]), _mm256_set1_pd(step[1]));
        let zero = _mm256_setzero_pd();
        let last_x = _mm256_set1_pd((self.nx - 1) as f64);
        let last_y = _mm256_set1_pd((self.ny - 1) as f64);
        let nx = _mm_set1_epi32(self.nx as i32);
        let one = _mm_set1_ps(1.0);
        let heights = self.heights.as_ptr();
        let mut c = 0;
        while c + 4 <= row.len() {
            let columns = _mm256_add_pd(_mm256_set1_pd(c as f64), lanes);
            let fx = _mm256_add_pd(x0, _mm256_mul_pd(columns, dx));
            let fy = _mm256_add_pd(y0, _mm256_mul_pd(columns, dy));
            // `interior` in every lane (ordered comparisons: NaN is not interior).
            let inside = _mm256_and_pd(
                _mm256_and_pd(
                    _mm256_cmp_pd::<_CMP_GE_OQ>(fx, zero),
                    _mm256_cmp_pd::<_CMP_GE_OQ>(fy, zero),
                ),
                _mm256_and_pd(
                    _mm256_cmp_pd::<_CMP_LT_OQ>(fx, last_x),
                    _mm256_cmp_pd::<_CMP_LT_OQ>(fy, last_y),
                ),
            );
            if _mm256_movemask_pd(inside) != 0b1111 {
                self.raise_pixels(row, start, step, c..c + 4);
                c += 4;
                continue;
            }
            let (i0, j0) = (_mm256_cvttpd_epi32(fx), _mm256_cvttpd_epi32(fy));
            let tx = _mm256_cvtpd_ps(_mm256_sub_pd(fx, _mm256_cvtepi32_pd(i0)));
            let ty = _mm256_cvtpd_ps(_mm256_sub_pd(fy, _mm256_cvtepi32_pd(j0)));
            let at = _mm_add_epi32(_mm_mullo_epi32(j0, nx), i0);
            // SAFETY: every lane is interior, so `at`, `at + 1`, `at + nx` and `at + nx + 1`
            // index samples of the grid.
            let (a, b, lower, d) = unsafe {
                (
                    _mm_i32gather_ps::<4>(heights, at),
                    _mm_i32gather_ps::<4>(heights.add(1), at),
                    _mm_i32gather_ps::<4>(heights.add(self.nx), at),
                    _mm_i32gather_ps::<4>(heights.add(self.nx + 1), at),
                )
            };
            let (rest_x, rest_y) = (_mm_sub_ps(one, tx), _mm_sub_ps(one, ty));
            let top = _mm_add_ps(_mm_mul_ps(a, rest_x), _mm_mul_ps(b, tx));
            let bottom = _mm_add_ps(_mm_mul_ps(lower, rest_x), _mm_mul_ps(d, tx));
            let v = _mm_add_ps(_mm_mul_ps(top, rest_y), _mm_mul_ps(bottom, ty));
            let out = row[c..c + 4].as_mut_ptr();
            // SAFETY: `c + 4 <= row.len()`. `max(v, p)` is `p` unless `v > p`, as the
            // pixel-by-pixel path keeps it.
            unsafe { _mm_storeu_ps(out, _mm_max_ps(v, _mm_loadu_ps(out))) };
            c += 4;
        }
        self.raise_pixels(row, start, step, c..row.len());
    }

    /// [`Self::sample_grid`] anywhere, each neighbour tested against the grid's bounds (0 off
    /// it): the grid's last row and column, its border and beyond.
    fn sample_edge(&self, fx: f64, fy: f64) -> f32 {
        if !(fx > -1.0 && fy > -1.0 && fx < self.nx as f64 && fy < self.ny as f64) {
            return 0.0;
        }
        // fx, fy > -1: truncation toward zero is floor except on (-1, 0), and this avoids
        // a libm `floor` call per sample.
        let floor = |v: f64| -> i64 {
            let t = v as i64;
            if (t as f64) > v {
                t - 1
            } else {
                t
            }
        };
        let (i0, j0) = (floor(fx), floor(fy));
        let (tx, ty) = ((fx - i0 as f64) as f32, (fy - j0 as f64) as f32);
        let at = |i: i64, j: i64| -> f32 {
            if i < 0 || j < 0 || i >= self.nx as i64 || j >= self.ny as i64 {
                0.0
            } else {
                self.heights[j as usize * self.nx + i as usize]
            }
        };
        let top = at(i0, j0) * (1.0 - tx) + at(i0 + 1, j0) * tx;
        let bottom = at(i0, j0 + 1) * (1.0 - tx) + at(i0 + 1, j0 + 1) * tx;
        top * (1.0 - ty) + bottom * ty
    }

    /// Whether grid coordinates `(fx, fy)` have all four bilinear neighbours on the grid.
    #[inline(always)]
    fn interior(&self, fx: f64, fy: f64) -> bool {
        fx >= 0.0 && fy >= 0.0 && fx < (self.nx - 1) as f64 && fy < (self.ny - 1) as f64
    }

    #[inline(always)]
    fn bilinear(&self, i0: usize, j0: usize, tx: f32, ty: f32) -> f32 {
        let at = j0 * self.nx + i0;
        let (a, b) = (self.heights[at], self.heights[at + 1]);
        let (c, d) = (self.heights[at + self.nx], self.heights[at + self.nx + 1]);
        let top = a * (1.0 - tx) + b * tx;
        let bottom = c * (1.0 - tx) + d * tx;
        top * (1.0 - ty) + bottom * ty
    }

    /// The corners of the field's bounding box in the plate frame under `pose`.
    pub fn corners(&self, pose: &Pose2) -> [[f64; 2]; 4] {
        let [hx, hy] = self.half_extent();
        [[-hx, -hy], [hx, -hy], [hx, hy], [-hx, hy]].map(|[x, y]| pose.apply(x, y))
    }
}

/// A planar pose on the plate: position (m) and yaw (rad), object frame to plate frame.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Pose2 {
    /// x (m).
    pub x: f64,
    /// y (m).
    pub y: f64,
    /// Yaw (rad).
    pub yaw: f64,
}

impl Pose2 {
    /// The pose at `(x, y)` with `yaw`.
    pub fn new(x: f64, y: f64, yaw: f64) -> Self {
        Self { x, y, yaw }
    }

    /// A point of the object frame in the plate frame.
    pub fn apply(&self, x: f64, y: f64) -> [f64; 2] {
        let (s, c) = self.yaw.sin_cos();
        [self.x + c * x - s * y, self.y + s * x + c * y]
    }

    /// A point of the plate frame in the object frame.
    pub fn inverse_apply(&self, x: f64, y: f64) -> [f64; 2] {
        let (s, c) = self.yaw.sin_cos();
        let (dx, dy) = (x - self.x, y - self.y);
        [c * dx + s * dy, -s * dx + c * dy]
    }

    /// This pose followed by `delta` expressed in this pose's own frame (`self * delta`).
    pub fn compose(&self, delta: &Pose2) -> Pose2 {
        let [x, y] = self.apply(delta.x, delta.y);
        Pose2::new(x, y, self.yaw + delta.yaw)
    }
}

/// One touch: the gel's depth map and where the sensor ended up.
#[derive(Clone, Debug, PartialEq)]
pub struct Touch {
    /// Depth below the sensor surface per pixel (m), minimum [`PENETRATION_MM`] / 1000.
    pub depth: Vec<f32>,
    /// The sensor surface's height above the plate after contact (m).
    pub sensor_z: f64,
}

impl Touch {
    /// Taxim's height map (mm; negative where the object is pressed into the gel).
    pub fn taxim_height_map(&self) -> Vec<f32> {
        self.depth
            .iter()
            .map(|d| d * 1000.0 - GEL_THICKNESS_MM as f32)
            .collect()
    }

    /// The depth-only sensor image: `(clip(depth, 2.125, 4.25) mm - 2.125) / 2.125`, 0 where
    /// pressed deepest, 1 where the gel is not touched.
    pub fn depth_image(&self) -> Vec<f32> {
        let (lo, hi) = (
            PENETRATION_MM as f32 / 1000.0,
            GEL_THICKNESS_MM as f32 / 1000.0,
        );
        self.depth
            .iter()
            .map(|d| (d.clamp(lo, hi) - lo) / (hi - lo))
            .collect()
    }
}

/// The sensor footprint sampled on `h x w` pixels.
#[derive(Clone, Debug)]
pub struct Footprint {
    h: usize,
    w: usize,
    /// Per pixel, its offset from the sensor centre (m).
    offsets: Vec<[f64; 2]>,
}

impl Footprint {
    /// The GelSight Mini footprint at `h x w`.
    pub fn new(h: usize, w: usize) -> Self {
        let [sx, sy] = SURFACE_SIZE_M;
        let mut offsets = Vec::with_capacity(h * w);
        for r in 0..h {
            for c in 0..w {
                let x = -sx / 2.0 + (c as f64 + 0.5) * sx / w as f64;
                let y = sy / 2.0 - (r as f64 + 0.5) * sy / h as f64;
                offsets.push([x, y]);
            }
        }
        Self { h, w, offsets }
    }

    /// Rows.
    pub fn height(&self) -> usize {
        self.h
    }

    /// Columns.
    pub fn width(&self) -> usize {
        self.w
    }

    /// The plate-frame surface height under each pixel with the sensor centred at `centre`.
    pub fn surface(&self, centre: [f64; 2], objects: &[(&HeightField, Pose2)]) -> Vec<f32> {
        let mut s = vec![0f32; self.offsets.len()];
        for (field, pose) in objects {
            // Skip objects whose bounding circle misses the footprint entirely.
            let [hx, hy] = field.half_extent();
            let reach = (hx * hx + hy * hy).sqrt()
                + 0.5 * (SURFACE_SIZE_M[0].powi(2) + SURFACE_SIZE_M[1].powi(2)).sqrt();
            if (pose.x - centre[0]).hypot(pose.y - centre[1]) > reach {
                continue;
            }
            // Pixel -> field grid coordinates is affine: each row starts from its first
            // pixel's coordinates and steps by a constant per column.
            let (sn, cs) = pose.yaw.sin_cos();
            let inv = 1.0 / field.spacing;
            let (mid_x, mid_y) = ((field.nx as f64 - 1.0) * 0.5, (field.ny as f64 - 1.0) * 0.5);
            let step_x = SURFACE_SIZE_M[0] / self.w as f64;
            let (col_fx, col_fy) = (cs * step_x * inv, -sn * step_x * inv);
            for (r, row) in s.chunks_exact_mut(self.w).enumerate() {
                let [ox, oy] = self.offsets[r * self.w];
                let (dx, dy) = (centre[0] + ox - pose.x, centre[1] + oy - pose.y);
                let fx0 = (cs * dx + sn * dy) * inv + mid_x;
                let fy0 = (-sn * dx + cs * dy) * inv + mid_y;
                field.raise_row(row, [fx0, fy0], [col_fx, col_fy]);
            }
        }
        s
    }

    /// Lowers the sensor centred at `centre` onto `objects` (see the module doc).
    pub fn touch(&self, centre: [f64; 2], objects: &[(&HeightField, Pose2)]) -> Touch {
        let s = self.surface(centre, objects);
        let top = s.iter().cloned().fold(0.0, f32::max);
        let press = (PENETRATION_MM / 1000.0) as f32;
        Touch {
            depth: s.iter().map(|v| top - v + press).collect(),
            sensor_z: f64::from(top) + PENETRATION_MM / 1000.0,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn block(half: f64, height: f32, spacing: f64) -> HeightField {
        let n = (2.0 * half / spacing).round() as usize + 1;
        HeightField {
            nx: n,
            ny: n,
            spacing,
            heights: vec![height; n * n],
        }
    }

    /// An `nx x ny` field of heights uniform in 0-5 mm on a 0.3 mm grid.
    fn random_field(rng: &mut impl rand::Rng, nx: usize, ny: usize) -> HeightField {
        HeightField {
            nx,
            ny,
            spacing: 0.000_3,
            heights: (0..nx * ny).map(|_| rng.gen_range(0.0..0.005)).collect(),
        }
    }

    #[test]
    fn the_interior_path_samples_as_the_bounds_tested_lookup_does() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_pcg::Pcg64::seed_from_u64(11);
        let field = random_field(&mut rng, 90, 70);
        let fp = Footprint::new(64, 64);
        let mut interior = 0;
        for _ in 0..200 {
            let pose = Pose2::new(
                rng.gen_range(-0.01..0.01),
                rng.gen_range(-0.01..0.01),
                rng.gen_range(-3.2..3.2),
            );
            // Axis-aligned too, where one coordinate is constant along a row.
            let pose = if rng.gen_bool(0.2) {
                Pose2 { yaw: 0.0, ..pose }
            } else {
                pose
            };
            let centre = [rng.gen_range(-0.02..0.02), rng.gen_range(-0.02..0.02)];
            let got = fp.surface(centre, &[(&field, pose)]);
            for (i, [ox, oy]) in fp.offsets.iter().enumerate() {
                let [x, y] = pose.inverse_apply(centre[0] + ox, centre[1] + oy);
                let want = field.sample(x, y).max(0.0);
                assert!(
                    (got[i] - want).abs() <= 1e-9,
                    "pixel {i}: {} vs {want}",
                    got[i]
                );
                let (fx, fy) = (x / field.spacing + 44.5, y / field.spacing + 34.5);
                if field.interior(fx, fy) {
                    interior += 1;
                    assert_eq!(
                        field.sample_grid(fx, fy).to_bits(),
                        field.sample_edge(fx, fy).to_bits()
                    );
                }
            }
        }
        assert!(
            interior > 20_000,
            "the fast path was taken {interior} times"
        );
    }

    /// The gathered rows equal the pixel-by-pixel ones bit for bit, at rows that run onto the
    /// grid, across it and off it, in every direction.
    #[test]
    fn a_row_at_a_time_equals_pixel_by_pixel() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_pcg::Pcg64::seed_from_u64(12);
        let field = random_field(&mut rng, 61, 47);
        for _ in 0..2_000 {
            let start = [rng.gen_range(-20.0..80.0), rng.gen_range(-20.0..70.0)];
            let step = [rng.gen_range(-1.5..1.5), rng.gen_range(-1.5..1.5)];
            let width = rng.gen_range(1..70);
            let under: Vec<f32> = (0..width).map(|_| rng.gen_range(0.0..0.004)).collect();
            let (mut rowwise, mut pixelwise) = (under.clone(), under);
            field.raise_row(&mut rowwise, start, step);
            field.raise_pixels(&mut pixelwise, start, step, 0..width);
            let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            assert_eq!(bits(&rowwise), bits(&pixelwise), "{start:?} {step:?}");
        }
    }

    #[test]
    fn flat_plate() {
        let fp = Footprint::new(64, 64);
        let t = fp.touch([0.01, -0.02], &[]);
        assert!((t.sensor_z - 0.002_125).abs() < 1e-12);
        assert!(t.depth.iter().all(|d| (d - 0.002_125).abs() < 1e-9));
        // Everything pressed equally: Taxim sees -2.125 mm everywhere; depth image all zeros.
        assert!(t
            .taxim_height_map()
            .iter()
            .all(|v| (v + 2.125).abs() < 1e-4));
        assert!(t.depth_image().iter().all(|v| v.abs() < 1e-6));
    }

    #[test]
    fn box_of_known_height_and_the_footprint() {
        // A 5 mm tall box 10 mm wide, its +x edge under the sensor centre.
        let b = block(0.005, 0.005, 0.000_1);
        let fp = Footprint::new(64, 64);
        let t = fp.touch([0.005, 0.0], &[(&b, Pose2::new(0.0, 0.0, 0.0))]);
        assert!((t.sensor_z - 0.007_125).abs() < 1e-7, "{}", t.sensor_z);
        // Left half (-x) is on the box: pressed 2.125 mm; right half over the plate 5 mm lower:
        // the gel does not reach it (depth 7.125 mm, clipped to 1 in the depth image).
        let (row, w) = (32, 64);
        assert!((t.depth[row * w + 5] - 0.002_125).abs() < 1e-6);
        assert!((t.depth[row * w + 60] - 0.007_125).abs() < 1e-6);
        let img = t.depth_image();
        assert_eq!(img[row * w + 5], 0.0);
        assert_eq!(img[row * w + 60], 1.0);
        // The edge sits in the middle column: 18.88 mm / 64 px, pixel 31 centre at -0.1475 mm.
        assert!(t.depth[row * w + 31] < 0.003 && t.depth[row * w + 32] > 0.003);
        // The footprint is 14.16 mm tall: a box of 10 mm does not cover the top rows once the
        // sensor sits 10 mm above the box centre.
        let t = fp.touch([0.0, 0.010], &[(&b, Pose2::new(0.0, 0.0, 0.0))]);
        assert!(
            t.depth[5 * w + 32] > 0.005,
            "top rows are +y, beyond the box"
        );
        assert!(
            t.depth[60 * w + 32] < 0.003,
            "bottom rows reach back over the box"
        );
    }

    #[test]
    fn tilted_pose_rotates_the_object() {
        // A long thin bar along the object's x axis, yawed 90 degrees: it now runs along y.
        let bar = HeightField {
            nx: 201,
            ny: 11,
            spacing: 0.000_1,
            heights: vec![0.003; 201 * 11],
        };
        let fp = Footprint::new(64, 64);
        let along_x = fp.touch([0.0, 0.0], &[(&bar, Pose2::new(0.0, 0.0, 0.0))]);
        let along_y = fp.touch(
            [0.0, 0.0],
            &[(&bar, Pose2::new(0.0, 0.0, std::f64::consts::FRAC_PI_2))],
        );
        let w = 64;
        let pressed = |t: &Touch, r: usize, c: usize| t.depth[r * w + c] < 0.0025;
        assert!(pressed(&along_x, 32, 2) && pressed(&along_x, 32, 61));
        assert!(!pressed(&along_x, 2, 32));
        assert!(pressed(&along_y, 2, 32) && pressed(&along_y, 61, 32));
        assert!(!pressed(&along_y, 32, 2));
        // Pose algebra: inverse undoes apply; compose adds in the first pose's frame.
        let p = Pose2::new(0.01, -0.02, 0.7);
        let [x, y] = p.apply(0.003, 0.004);
        let back = p.inverse_apply(x, y);
        assert!((back[0] - 0.003).abs() < 1e-12 && (back[1] - 0.004).abs() < 1e-12);
        let q = p.compose(&Pose2::new(0.001, 0.0, 0.1));
        let [ex, ey] = p.apply(0.001, 0.0);
        assert!(
            (q.x - ex).abs() < 1e-12 && (q.y - ey).abs() < 1e-12 && (q.yaw - 0.8).abs() < 1e-12
        );
    }

    #[test]
    fn bilinear_sampling() {
        let f = HeightField {
            nx: 2,
            ny: 1,
            spacing: 1.0,
            heights: vec![0.0, 1.0],
        };
        assert!((f.sample(0.0, 0.0) - 0.5).abs() < 1e-6);
        assert!((f.sample(0.25, 0.0) - 0.75).abs() < 1e-6);
        assert_eq!(f.sample(5.0, 0.0), 0.0);
    }

    #[test]
    fn the_row_stepped_surface_equals_sampling_each_pixel() {
        // A bumpy field (no two neighbours alike), rotated and off-centre, partly under the
        // footprint: the fast surface must match the plain per-pixel lookup.
        let (nx, ny) = (57, 41);
        let heights = (0..nx * ny)
            .map(|i| ((i * 7919) % 113) as f32 * 1e-5)
            .collect();
        let field = HeightField {
            nx,
            ny,
            spacing: 3e-4,
            heights,
        };
        let fp = Footprint::new(64, 64);
        let pose = Pose2::new(0.004, -0.003, 0.7);
        let centre = [0.009, 0.001];
        let fast = fp.surface(centre, &[(&field, pose)]);
        let (sn, cs) = pose.yaw.sin_cos();
        let mut touched = 0;
        for (v, [ox, oy]) in fast.iter().zip(&fp.offsets) {
            let (dx, dy) = (centre[0] + ox - pose.x, centre[1] + oy - pose.y);
            let plain = field.sample(cs * dx + sn * dy, -sn * dx + cs * dy).max(0.0);
            assert!((v - plain).abs() < 1e-9, "{v} vs {plain}");
            touched += usize::from(plain > 0.0);
        }
        assert!(touched > 500 && touched < 4000, "partly covered: {touched}");
    }
}
