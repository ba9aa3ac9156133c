//! TactileMNIST (`docs/reference/official-implementation.md`; tactile-mnist 0.12.0 `TactileMNIST-v0`): a 3-D digit on a 12 cm
//! plate, felt with a GelSight Mini for 16 steps; predict its class (10, cross-entropy).
//! Training episodes use the 60k MNIST training digits, evaluation episodes the 10k test digits.
//!
//! The digit solid (the reference ships ready-made meshes; these are built the same way from
//! the digit image, so the choices are ours and documented here):
//! ```text
//! image 28 x 28 in [0, 1] -> Gaussian smoothing (sigma 0.5 px) -> bicubic upsampling x12
//! (336 x 336) -> threshold 0.5 -> extruded DIGIT_HEIGHT_M = 5 mm, the 28-px frame spanning
//! DIGIT_FRAME_M = 10 cm (0.30 mm per sample, finer than the 0.295 mm sensor pixel)
//! ```
//! Why these numbers: 10 cm is the largest digit the issue allows and leaves the 1 cm placement
//! margin on the 12 cm plate for the strokes (which fill about 20 of the 28 pixels, ~7 cm), so
//! a stroke (2-3 MNIST pixels) is 7-11 mm wide, under the 18.9 x 14.2 mm footprint: one touch
//! shows an edge or a stroke, not the digit. 5 mm is more than the 2.125 mm the gel is pressed
//! in, so on a stroke the plate is never felt and the sensor's z says "on the digit".
//! Placement: yaw uniform in +-pi/8, position uniform with the rotated bounding box 1 cm inside
//! the plate; pose noise after every touch (see `tactile`).

use super::tactile::{
    check_split, episode_number, observation_fields, perturb, random_placement, random_start,
    SensorKind, SensorState, TactileSensor,
};
use super::{
    EnvError, EnvSpec, Environment, Observation, PredictionSpec, Split, StepResult, Target,
};
use crate::data::mnist::{Mnist, SIDE};
use crate::objects::{self, Limits, ObjectSet, ObjectsConfig};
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
/// Side of the square the 28 x 28 image spans (m).
pub const DIGIT_FRAME_M: f64 = 0.10;
/// Extrusion height (m).
pub const DIGIT_HEIGHT_M: f32 = 0.005;
/// Upsampling factor of the digit image.
pub const UPSAMPLE: usize = 12;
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

/// The solid of a 28 x 28 digit (see the module doc), cropped to its footprint plus one sample.
pub fn digit_height_field(pixels: &[u8]) -> HeightField {
    let img = Image::new(
        SIDE,
        SIDE,
        1,
        pixels.iter().map(|&p| f32::from(p) / 255.0).collect(),
    );
    let smooth = gaussian_blur(&img, (0.5, 0.5));
    let n = SIDE * UPSAMPLE;
    let big = resize(&smooth, n, n, ResizeKernel::Cubic);
    let inside: Vec<bool> = big.data.iter().map(|&v| v > 0.5).collect();
    let (mut r0, mut r1, mut c0, mut c1) = (n, 0, n, 0);
    for r in 0..n {
        for c in 0..n {
            if inside[r * n + c] {
                r0 = r0.min(r);
                r1 = r1.max(r);
                c0 = c0.min(c);
                c1 = c1.max(c);
            }
        }
    }
    let spacing = DIGIT_FRAME_M / n as f64;
    if r0 > r1 {
        // A blank image: a single zero sample (the plate alone).
        return HeightField {
            nx: 1,
            ny: 1,
            spacing,
            heights: vec![0.0],
        };
    }
    let (r0, r1) = (r0.saturating_sub(1), (r1 + 1).min(n - 1));
    let (c0, c1) = (c0.saturating_sub(1), (c1 + 1).min(n - 1));
    let (nx, ny) = (c1 - c0 + 1, r1 - r0 + 1);
    // Image rows run down (-y); the field's rows run up (+y), so the digit reads upright.
    let mut heights = Vec::with_capacity(nx * ny);
    for j in 0..ny {
        let r = r1 - j;
        for c in c0..=c1 {
            heights.push(if inside[r * n + c] {
                DIGIT_HEIGHT_M
            } else {
                0.0
            });
        }
    }
    HeightField {
        nx,
        ny,
        spacing,
        heights,
    }
}

/// Where the digits come from: MNIST images made solid (the default), or the meshes of
/// `task.objects` (the reference's mnist3d digits, or a user's).
enum Digits {
    Mnist(Arc<Mnist>),
    Meshes(Arc<ObjectSet>),
}

impl Digits {
    fn len(&self) -> usize {
        match self {
            Digits::Mnist(m) => m.len(),
            Digits::Meshes(m) => m.len(),
        }
    }

    fn label(&self, i: usize) -> u32 {
        match self {
            Digits::Mnist(m) => u32::from(m.labels[i]),
            Digits::Meshes(m) => m.objects[i].label,
        }
    }

    fn field(&self, i: usize) -> Arc<HeightField> {
        match self {
            Digits::Mnist(m) => Arc::new(digit_height_field(m.image(i))),
            Digits::Meshes(m) => m.field(i),
        }
    }
}

/// Grid spacing of baked digit meshes (m): as fine as the procedural digits' 0.298 mm and the
/// sensor's 0.295 mm pixel.
pub const MESH_SPACING_M: f64 = 0.000_3;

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
            None => Digits::Mnist(shared_digits(split)?),
            Some(_) => {
                let name = match split {
                    Split::Train => "train",
                    Split::Eval => {
                        objects::eval_split(objects).map_err(|e| EnvError(e.to_string()))?
                    }
                };
                let limits = Limits {
                    classes: 10,
                    cell: CELL_M,
                    margin: 0.01,
                    spacing: MESH_SPACING_M,
                };
                Digits::Meshes(
                    objects::shared_set(objects, name, limits)
                        .map_err(|e| EnvError(e.to_string()))?,
                )
            }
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
