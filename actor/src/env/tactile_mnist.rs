//! TactileMNIST (`docs/reference/official-implementation.md`; tactile-mnist 0.12.0
//! `TactileMNIST-v0`): a 3-D digit on a 12 cm plate, felt with a GelSight Mini for 16 steps;
//! predict its class (10, cross-entropy). By default, training episodes use the 60k MNIST
//! training digits and evaluation episodes the 10k test digits, each made into a pen-stroke
//! solid; with `task.objects` ([`crate::objects`]) the digits are meshes, the reference's mnist3d
//! ones or a user's.
//!
//! The procedural digit (the reference's are meshes of pen-like strokes with rounded tops,
//! narrower than the sensor, made from a high-resolution digit set):
//! ```text
//! image 28 x 28 in [0, 1] -> Gaussian smoothing (sigma 0.5 px) -> bicubic upsampling x4
//! (112 x 112) -> threshold 0.5 -> Zhang-Suen thinning to the skeleton -> a stroke of width
//! w = 10 mm and ridge height h = 5 mm with a half-ellipse profile h sqrt(1 - (2d / w)^2) laid
//! along the skeleton, the glyph (not its 28-px frame) scaled so that its larger side is 9 cm,
//! on a 0.3 mm grid (finer than the 0.295 mm sensor pixel)
//! ```
//! Measured from the reference: strokes narrower than the 18.9 mm footprint with rounded tops,
//! about 0.11 of the glyph's larger side wide (its render `docs/img/tactile_mnist_0.png`: a "3"
//! 160 pixels tall with strokes of 17-19), digits up to 10 cm (the paper). Assumed, for want of
//! the meshes: the 5 mm height (more than the 2.125 mm the gel is pressed in, so on a stroke's ridge
//! the plate is not felt) and the 9 cm glyph (the paper's "up to 10 cm", with room for the
//! strokes and the yaw inside the plate's 1 cm margins). All three are config fields
//! (`task.objects.digit_glyph_mm`, `digit_stroke_width_mm`, `digit_stroke_height_mm`).
//! Placement: yaw uniform in +-pi/8, position uniform with the rotated bounding box 1 cm inside
//! the plate; pose noise after every touch (see `tactile`).

use super::tactile::{
    check_split, episode_number, observation_fields, perturb, random_placement, random_start,
    split_objects, SensorKind, SensorState, TactileSensor,
};
use super::{
    EnvError, EnvSpec, Environment, Observation, PredictionSpec, Split, StepResult, Target,
};
use crate::data::mnist::{Mnist, SIDE};
use crate::objects::{Limits, ObjectSet, ObjectsConfig};
use crate::sensor::image::{gaussian_blur, resize, Image, ResizeKernel};
use crate::sensor::touch::{HeightField, Pose2};
use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64;
use serde_json::{json, Value};
use std::collections::HashMap;
use std::path::PathBuf;
use std::sync::{Arc, Mutex, OnceLock};

/// Plate side (m).
pub const CELL_M: f64 = 0.12;
/// The glyph's larger side by default (m).
pub const DIGIT_GLYPH_M: f64 = 0.09;
/// The stroke's width by default (m).
pub const DIGIT_STROKE_WIDTH_M: f64 = 0.010;
/// The stroke's height at its ridge by default (m).
pub const DIGIT_HEIGHT_M: f32 = 0.005;
/// Grid spacing of the digit solids, procedural or baked from meshes (m), about the sensor's
/// 0.295 mm pixel.
pub const DIGIT_SPACING_M: f64 = 0.000_3;
/// What a mesh digit must be (`task.objects`): a class 0-9 fitting the plate within 1 cm
/// margins, baked on the procedural digits' grid.
pub const OBJECT_LIMITS: Limits = Limits {
    classes: 10,
    cell: CELL_M,
    margin: 0.01,
    spacing: DIGIT_SPACING_M,
    at_origin: false,
};
/// Upsampling factor of the digit image before thinning.
pub const UPSAMPLE: usize = 4;
/// Steps per episode.
pub const STEP_LIMIT: u32 = 16;
/// Largest initial yaw (rad).
pub const MAX_YAW: f64 = std::f64::consts::PI / 8.0;

/// The digits of a split, loaded once per process.
fn shared_digits(split: Split) -> Result<Arc<Mnist>, EnvError> {
    type Cache = Mutex<HashMap<(PathBuf, bool), Arc<Mnist>>>;
    static CACHE: OnceLock<Cache> = OnceLock::new();
    let dir = crate::data::data_dir().join("mnist");
    let train = split == Split::Train;
    let mut cache = CACHE
        .get_or_init(Default::default)
        .lock()
        .map_err(|_| EnvError("the MNIST cache lock is poisoned".into()))?;
    if let Some(d) = cache.get(&(dir.clone(), train)) {
        return Ok(d.clone());
    }
    let digits = Arc::new(Mnist::load(&dir, train).map_err(EnvError)?);
    cache.insert((dir, train), digits.clone());
    Ok(digits)
}

/// The shape of a procedural digit (`[task.objects]`'s `digit_*` fields): a pen stroke of
/// `stroke_width` with a rounded (half-ellipse) profile `stroke_height` tall, drawn along the
/// skeleton of the MNIST glyph scaled so that its larger side is `glyph` (all in metres).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct DigitShape {
    /// The glyph's larger side (m).
    pub glyph: f64,
    /// The stroke's width (m).
    pub stroke_width: f64,
    /// The stroke's height at its ridge (m).
    pub stroke_height: f64,
}

impl Default for DigitShape {
    fn default() -> Self {
        Self {
            glyph: DIGIT_GLYPH_M,
            stroke_width: DIGIT_STROKE_WIDTH_M,
            stroke_height: f64::from(DIGIT_HEIGHT_M),
        }
    }
}

impl DigitShape {
    /// The shape `objects` asks for, checked: every size positive, and the glyph with its
    /// strokes inside the plate less its 1 cm margins.
    pub fn of(objects: &ObjectsConfig) -> Result<Self, EnvError> {
        let sizes = [
            ("digit_glyph_mm", objects.digit_glyph_mm),
            ("digit_stroke_width_mm", objects.digit_stroke_width_mm),
            ("digit_stroke_height_mm", objects.digit_stroke_height_mm),
        ];
        if let Some((name, v)) = sizes.iter().find(|(_, v)| !(v.is_finite() && *v > 0.0)) {
            return Err(EnvError(format!(
                "task.objects.{name}: {v} is not a positive size"
            )));
        }
        let room = (CELL_M - 0.02) * 1e3;
        if objects.digit_glyph_mm + objects.digit_stroke_width_mm > room + 1e-6 {
            return Err(EnvError(format!(
                "task.objects.digit_glyph_mm: {} mm of glyph and {} mm of stroke exceed the \
                 {room:.0} mm the plate leaves inside its margins",
                objects.digit_glyph_mm, objects.digit_stroke_width_mm
            )));
        }
        Ok(Self {
            glyph: objects.digit_glyph_mm * 1e-3,
            stroke_width: objects.digit_stroke_width_mm * 1e-3,
            stroke_height: objects.digit_stroke_height_mm * 1e-3,
        })
    }
}

/// The solid of a 28 x 28 digit with the default [`DigitShape`] (see the module doc).
pub fn digit_height_field(pixels: &[u8]) -> HeightField {
    digit_solid(pixels, &DigitShape::default())
}

/// The solid of a 28 x 28 digit of `shape`: the glyph (smoothed, upsampled x4, thresholded)
/// thinned to its skeleton, and a rounded stroke laid along it, on a grid centred on the
/// glyph's bounding box.
pub fn digit_solid(pixels: &[u8], shape: &DigitShape) -> HeightField {
    let img = Image::new(
        SIDE,
        SIDE,
        1,
        pixels.iter().map(|&p| f32::from(p) / 255.0).collect(),
    );
    let smooth = gaussian_blur(&img, (0.5, 0.5));
    let n = SIDE * UPSAMPLE;
    let big = resize(&smooth, n, n, ResizeKernel::Cubic);
    let mut inside: Vec<bool> = big.data.iter().map(|&v| v > 0.5).collect();
    let Some((c0, c1, r0, r1)) = bounding_box(&inside, n) else {
        // A blank image: a single zero sample (the plate alone).
        return HeightField {
            nx: 1,
            ny: 1,
            spacing: DIGIT_SPACING_M,
            heights: vec![0.0],
        };
    };
    thin(&mut inside, n, (c0, c1, r0, r1));
    // Glyph pixels to metres, centred on the bounding box; image rows run down (-y).
    let pixel = shape.glyph / ((c1 - c0).max(r1 - r0) + 1) as f64;
    let (mx, my) = ((c0 + c1) as f64 / 2.0, (r0 + r1) as f64 / 2.0);
    let radius = shape.stroke_width / 2.0;
    let half = [
        ((c1 - c0 + 1) as f64 * pixel) / 2.0 + radius,
        ((r1 - r0 + 1) as f64 * pixel) / 2.0 + radius,
    ];
    let spacing = DIGIT_SPACING_M;
    let count = |h: f64| 2 * ((h / spacing).ceil() as usize + 1) + 1;
    let (nx, ny) = (count(half[0]), count(half[1]));
    let (cx, cy) = ((nx as f64 - 1.0) / 2.0, (ny as f64 - 1.0) / 2.0);
    let mut heights = vec![0f32; nx * ny];
    // The stroke's cross-section as a disk of grid offsets, laid at the grid sample nearest
    // each skeleton pixel (within half a sample, 0.15 mm, of where it lies). The disk is kept
    // as one run of heights per row offset, so each stamp is a few slice-wide maxima (the
    // skeleton's ~200 stamps of ~900 cells each were a tenth of a TactileMNIST step).
    let reach = (radius / spacing).ceil() as i64;
    let disk_rows: Vec<(i64, i64, Vec<f32>)> = (-reach..=reach)
        .filter_map(|dj| {
            let run: Vec<(i64, f32)> = (-reach..=reach)
                .filter_map(|di| {
                    let d2 = ((di * di + dj * dj) as f64 * spacing * spacing) / (radius * radius);
                    (d2 < 1.0).then(|| (di, (shape.stroke_height * (1.0 - d2).sqrt()) as f32))
                })
                .collect();
            let first = run.first()?.0;
            Some((dj, first, run.into_iter().map(|(_, h)| h).collect()))
        })
        .collect();
    for r in r0..=r1 {
        for c in c0..=c1 {
            if !inside[r * n + c] {
                continue;
            }
            let (x, y) = ((c as f64 - mx) * pixel, (my - r as f64) * pixel);
            let (gi, gj) = (
                (x / spacing + cx).round() as i64,
                (y / spacing + cy).round() as i64,
            );
            for (dj, first, run) in &disk_rows {
                let j = gj + dj;
                if j < 0 || j as usize >= ny {
                    continue;
                }
                // The run's cells clipped to the grid's row.
                let start = gi + first;
                let skip = (-start).max(0);
                let end = (start + run.len() as i64).min(nx as i64);
                if start + skip >= end {
                    continue;
                }
                let row = &mut heights[j as usize * nx..(j as usize + 1) * nx];
                let cells = &mut row[(start + skip) as usize..end as usize];
                for (cell, h) in cells.iter_mut().zip(&run[skip as usize..]) {
                    *cell = cell.max(*h);
                }
            }
        }
    }
    HeightField {
        nx,
        ny,
        spacing,
        heights,
    }
}

/// Columns and rows `(c0, c1, r0, r1)` spanned by the set pixels of an `n x n` mask.
fn bounding_box(mask: &[bool], n: usize) -> Option<(usize, usize, usize, usize)> {
    let (mut c0, mut c1, mut r0, mut r1) = (n, 0, n, 0);
    for r in 0..n {
        for c in 0..n {
            if mask[r * n + c] {
                (c0, c1, r0, r1) = (c0.min(c), c1.max(c), r0.min(r), r1.max(r));
            }
        }
    }
    (c0 <= c1).then_some((c0, c1, r0, r1))
}

/// Zhang-Suen thinning of an `n x n` mask, set only within `bounds` (`c0, c1, r0, r1`), to its
/// one-pixel skeleton, in place.
fn thin(mask: &mut [bool], n: usize, bounds: (usize, usize, usize, usize)) {
    let (c0, c1, r0, r1) = bounds;
    // The mask inside a one-pixel border of zeros, so every pixel of `bounds` has its eight
    // neighbours at fixed offsets; whether a pixel goes depends on those eight only, looked
    // up per sub-iteration in a 256-entry table (the per-neighbour bounds tests were most of a
    // digit solid's cost).
    let stride = n + 2;
    let mut grid = vec![0u8; stride * stride];
    for r in r0..=r1 {
        for c in c0..=c1 {
            grid[(r + 1) * stride + c + 1] = u8::from(mask[r * n + c]);
        }
    }
    let s = stride as isize;
    // Neighbours P2..P9, clockwise from north.
    let offsets: [isize; 8] = [-s, -s + 1, 1, s + 1, s, s - 1, -1, -s - 1];
    let tables = [zhang_suen_table(0), zhang_suen_table(1)];
    let mut remove = Vec::new();
    loop {
        let mut changed = false;
        for table in &tables {
            remove.clear();
            for r in r0..=r1 {
                for c in c0..=c1 {
                    let i = (r + 1) * stride + c + 1;
                    if grid[i] == 0 {
                        continue;
                    }
                    let code = offsets.iter().enumerate().fold(0usize, |code, (k, o)| {
                        code | usize::from(grid[i.wrapping_add_signed(*o)]) << k
                    });
                    if table[code] {
                        remove.push(i);
                    }
                }
            }
            changed |= !remove.is_empty();
            for &i in &remove {
                grid[i] = 0;
            }
        }
        if !changed {
            break;
        }
    }
    for r in r0..=r1 {
        for c in c0..=c1 {
            mask[r * n + c] = grid[(r + 1) * stride + c + 1] != 0;
        }
    }
}

/// Zhang-Suen's test for sub-iteration `pass` (0 or 1) by neighbourhood: entry `code` says
/// whether a set pixel whose neighbours P2..P9 are the bits of `code` (P2 lowest) is removed.
fn zhang_suen_table(pass: usize) -> [bool; 256] {
    std::array::from_fn(|code| {
        let p: [u8; 8] = std::array::from_fn(|k| ((code >> k) & 1) as u8);
        let b: u8 = p.iter().sum();
        let a = (0..8).filter(|&k| p[k] == 0 && p[(k + 1) % 8] == 1).count();
        let (first, second) = if pass == 0 {
            (p[0] * p[2] * p[4], p[2] * p[4] * p[6])
        } else {
            (p[0] * p[2] * p[6], p[0] * p[4] * p[6])
        };
        (2..=6).contains(&b) && a == 1 && first == 0 && second == 0
    })
}

/// Where the digits come from: MNIST images made solid (the default), or the meshes of
/// `task.objects` (the reference's mnist3d digits, or a user's).
enum Digits {
    Mnist(Arc<Mnist>, DigitShape),
    Meshes(Arc<ObjectSet>),
}

impl Digits {
    fn len(&self) -> usize {
        match self {
            Digits::Mnist(m, _) => m.len(),
            Digits::Meshes(m) => m.len(),
        }
    }

    fn label(&self, i: usize) -> u32 {
        match self {
            Digits::Mnist(m, _) => u32::from(m.labels[i]),
            Digits::Meshes(m) => m.objects[i].label,
        }
    }

    fn field(&self, i: usize) -> Arc<HeightField> {
        match self {
            Digits::Mnist(m, shape) => Arc::new(digit_solid(m.image(i), shape)),
            Digits::Meshes(m) => m.field(i),
        }
    }
}

/// The TactileMNIST environment.
pub struct TactileMnist {
    spec: EnvSpec,
    split: Split,
    digits: Digits,
    state: SensorState,
    field: Arc<HeightField>,
    digit: usize,
    pose: Pose2,
    noise: Pcg64,
    start: Value,
}

impl TactileMnist {
    /// An environment drawing digits of `split`, sensed by `kind`.
    pub fn new(split: Split, kind: SensorKind) -> Result<Self, EnvError> {
        Self::with_objects(split, kind, &ObjectsConfig::procedural())
    }

    /// An environment drawing digits of `split` from `objects` (MNIST when it names no source;
    /// else training on the `train` meshes and evaluating on `objects.eval_split`).
    pub fn with_objects(
        split: Split,
        kind: SensorKind,
        objects: &ObjectsConfig,
    ) -> Result<Self, EnvError> {
        let digits = match &objects.source {
            None => Digits::Mnist(shared_digits(split)?, DigitShape::of(objects)?),
            Some(_) => Digits::Meshes(split_objects(objects, split, OBJECT_LIMITS)?),
        };
        let state = SensorState::new(kind, [CELL_M, CELL_M], STEP_LIMIT).map_err(EnvError)?;
        let task = match kind {
            SensorKind::Depth => "tactile-mnist-depth",
            SensorKind::Taxim { .. } => "tactile-mnist",
        };
        Ok(Self {
            spec: EnvSpec {
                task: task.into(),
                observation: observation_fields(kind.channels()),
                action_dim: 3,
                prediction: PredictionSpec::Classification { num_classes: 10 },
                step_limit: STEP_LIMIT,
            },
            split,
            digits,
            state,
            field: Arc::new(HeightField {
                nx: 1,
                ny: 1,
                spacing: 1.0,
                heights: vec![0.0],
            }),
            digit: 0,
            pose: Pose2::new(0.0, 0.0, 0.0),
            noise: Pcg64::seed_from_u64(0),
            start: Value::Null,
        })
    }

    /// The digit's current (noisy) pose.
    pub fn pose(&self) -> Pose2 {
        self.pose
    }

    /// The current digit's solid.
    pub fn field(&self) -> &HeightField {
        &self.field
    }

    /// The sensor's position (m).
    pub fn sensor_position(&self) -> [f64; 3] {
        self.state.position
    }

    /// The sensor.
    pub fn sensor(&self) -> &TactileSensor {
        &self.state.sensor
    }

    /// The label of the current digit.
    pub fn label(&self) -> u32 {
        self.digits.label(self.digit)
    }

    fn start_episode(
        &mut self,
        digit: usize,
        field: Arc<HeightField>,
        pose: Pose2,
        sensor_xy: [f64; 2],
        noise_seed: u64,
    ) {
        self.digit = digit;
        self.field = field;
        self.pose = pose;
        self.state.start(sensor_xy);
        self.noise = Pcg64::seed_from_u64(noise_seed);
        self.start = json!({
            "split": self.split.name(),
            "digit": digit,
            "label": self.label(),
            "x": pose.x, "y": pose.y, "yaw": pose.yaw,
            "sensor_x": sensor_xy[0], "sensor_y": sensor_xy[1],
            "noise_seed": noise_seed,
        });
        if let Digits::Meshes(set) = &self.digits {
            self.start["object"] = json!(set.objects[digit].name);
        }
    }

    /// Touches at the sensor's (x, y), writes the observation, then moves the digit by noise.
    fn observe(&mut self, obs: &mut Observation) {
        self.state.observe(&[(&self.field, self.pose)], obs);
        self.pose = perturb(&self.pose, &mut self.noise);
    }
}

impl Environment for TactileMnist {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset(&mut self, rng: &mut Pcg64, obs: &mut Observation) {
        let digit = rng.gen_range(0..self.digits.len());
        let field = self.digits.field(digit);
        let yaw = rng.gen_range(-MAX_YAW..MAX_YAW);
        let pose = random_placement(rng, &field, yaw, [CELL_M, CELL_M], 0.01);
        let start = random_start(rng, &self.state.limits);
        let seed = rng.gen();
        self.start_episode(digit, field, pose, [start[0], start[1]], seed);
        self.observe(obs);
    }

    fn reset_to(&mut self, episode: &Value, obs: &mut Observation) -> Result<(), EnvError> {
        let num = |k: &str| episode_number("TactileMNIST", episode, k);
        let digit = episode
            .get("digit")
            .and_then(Value::as_u64)
            .ok_or_else(|| EnvError("TactileMNIST episode lacks `digit`".into()))?
            as usize;
        if digit >= self.digits.len() {
            return Err(EnvError(format!(
                "digit {digit} out of range: this split has {}",
                self.digits.len()
            )));
        }
        let seed = episode
            .get("noise_seed")
            .and_then(Value::as_u64)
            .ok_or_else(|| EnvError("TactileMNIST episode lacks `noise_seed`".into()))?;
        check_split("TactileMNIST", self.split, episode)?;
        let pose = Pose2::new(num("x")?, num("y")?, num("yaw")?);
        let field = self.digits.field(digit);
        let sensor_xy = [num("sensor_x")?, num("sensor_y")?];
        self.start_episode(digit, field, pose, sensor_xy, seed);
        self.observe(obs);
        Ok(())
    }

    fn episode(&self) -> Value {
        self.start.clone()
    }

    fn plate_view(&self, side: usize) -> Option<(crate::sensor::image::Image, f64)> {
        let view = super::tactile::plate_view(&[(&self.field, self.pose)], CELL_M, side);
        Some((view, CELL_M))
    }

    fn sensor_xy(&self) -> Option<[f64; 2]> {
        Some(self.state.xy())
    }

    fn step(
        &mut self,
        _rng: &mut Pcg64,
        action: &[f32],
        obs: &mut Observation,
        target: &mut Target,
    ) -> StepResult {
        let (base_reward, terminated) = self.state.advance(action);
        self.observe(obs);
        *target = Target::Class(self.label());
        StepResult {
            base_reward,
            terminated,
        }
    }
}
