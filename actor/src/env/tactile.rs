//! What every tactile task shares (`docs/reference/official-implementation.md`, "Tactile environments"; tactile-mnist 0.12.0's
//! `TactilePerceptionVectorEnv`): the sensor on its plate, its motion, its observation and the
//! object-pose noise.
//!
//! ```text
//! a in [-1, 1]^3:  base_reward = -1e-3 * mean(a^2)
//! target = clip(p + 0.015 m * a / max(|a|, 1), limits)     (x, y within the cell minus padding,
//!                                                          z in [0, 0.02] m)
//! touch at target (x, y): z = tallest point under the footprint + 2.125 mm   (z of a only
//!                                                          spends norm budget)
//! obs: sensor_img  32x32xC u8   (64x64 render, antialiased bicubic resize, the agent's input)
//!      sensor_pos  3            (p - lo) / (hi - lo) * 2 - 1
//!      time_step   1            t / step_limit * 2 - 1
//! after each touch (reset included) the object pose moves by N(0, 1 mm) in x, y and
//! N(0, 0.05 rad) in yaw, in its own frame (the noise accumulates over the episode)
//! ```
//! Keys are in gymnasium's sorted order, which the network concatenates them in.

use crate::objects::{Limits, ObjectSet, ObjectsConfig};
use crate::sensor::image::{Image, ResizeKernel, Resizer};
use crate::sensor::taxim::{default_calibration_dir, Calibration, Taxim};
use crate::sensor::touch::{Footprint, HeightField, Pose2, Touch, OUTER_SIZE_M};
use rand::Rng;
use rand_pcg::Pcg64;
use std::collections::HashMap;
use std::path::PathBuf;
use std::sync::{Arc, Mutex, OnceLock};

use super::{EnvError, FieldKind, FieldSpec, Split};
use serde_json::Value;

/// Side of the rendered tactile image.
pub const RENDER_SIDE: usize = 64;
/// Side of the image the agent sees.
pub const OBS_SIDE: usize = 32;
/// Largest move per step (m): 0.2 s at 0.2 m/s with 4 m/s^2 ramps (tactile-mnist's formula).
pub const MAX_STEP_M: f64 = 0.015;
/// Highest sensor position (m).
pub const MAX_Z_M: f64 = 0.02;
/// Weight of the motion penalty.
pub const ACTION_REGULARIZATION: f64 = 1e-3;
/// Pose noise per touch: translation (m) and yaw (rad) standard deviations.
pub const POSE_NOISE: (f64, f64) = (1e-3, 5e-2);
/// tactile-mnist's Taxim override of the calibration's contact scale.
pub const CONTACT_SCALE: f64 = 0.6;

/// How the gel's deformation becomes an image.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SensorKind {
    /// Taxim's RGB image, with or without shadows.
    Taxim {
        /// Whether to cast shadows.
        shadow: bool,
    },
    /// One channel of normalised depth.
    Depth,
}

impl SensorKind {
    /// Image channels.
    pub fn channels(self) -> usize {
        match self {
            SensorKind::Taxim { .. } => 3,
            SensorKind::Depth => 1,
        }
    }
}

/// The shared, prepared optical model (building one blurs the calibration frames, so every env
/// of a process shares it).
pub fn shared_taxim() -> Result<Arc<Taxim>, String> {
    static CACHE: OnceLock<Mutex<HashMap<PathBuf, Arc<Taxim>>>> = OnceLock::new();
    let dir = default_calibration_dir();
    let mut cache = CACHE
        .get_or_init(Default::default)
        .lock()
        .map_err(|_| "the Taxim cache lock is poisoned".to_string())?;
    if let Some(t) = cache.get(&dir) {
        return Ok(t.clone());
    }
    let calib = Calibration::load(&dir)?;
    let taxim = Arc::new(Taxim::new(
        &calib,
        RENDER_SIDE,
        RENDER_SIDE,
        Some(CONTACT_SCALE),
    ));
    cache.insert(dir, taxim.clone());
    Ok(taxim)
}

/// The GelSight Mini over a plate: footprint, optical model, output conversion.
#[derive(Clone)]
pub struct TactileSensor {
    kind: SensorKind,
    footprint: Footprint,
    taxim: Option<Arc<Taxim>>,
    to_obs: Resizer,
    /// The observation of a flat press (the whole footprint on one surface, e.g. the bare
    /// plate): the same image every time, and the commonest touch of every task.
    flat: Vec<u8>,
}

impl TactileSensor {
    /// A sensor of `kind` (the Taxim kinds load the calibration, see [`shared_taxim`]).
    pub fn new(kind: SensorKind) -> Result<Self, String> {
        let taxim = match kind {
            SensorKind::Taxim { .. } => Some(shared_taxim()?),
            SensorKind::Depth => None,
        };
        let mut sensor = Self {
            kind,
            footprint: Footprint::new(RENDER_SIDE, RENDER_SIDE),
            taxim,
            to_obs: Resizer::new(
                RENDER_SIDE,
                RENDER_SIDE,
                OBS_SIDE,
                OBS_SIDE,
                ResizeKernel::Cubic,
            ),
            flat: Vec::new(),
        };
        // Rendered once: a flat press always looks the same wherever it happens.
        let flat_touch = sensor.footprint.touch([0.0, 0.0], &[]);
        let mut flat = vec![0u8; OBS_SIDE * OBS_SIDE * kind.channels()];
        sensor.observe_rendered(&flat_touch, &mut flat);
        sensor.flat = flat;
        Ok(sensor)
    }

    /// The sensor kind.
    pub fn kind(&self) -> SensorKind {
        self.kind
    }

    /// Lowers the sensor at `(x, y)` onto `objects`.
    pub fn touch(&self, xy: [f64; 2], objects: &[(&HeightField, Pose2)]) -> Touch {
        self.footprint.touch(xy, objects)
    }

    /// The full-resolution sensor image of `touch` (64 x 64 x C, [0, 1]).
    pub fn render(&self, touch: &Touch) -> Image {
        match (&self.taxim, self.kind) {
            (Some(t), SensorKind::Taxim { shadow }) => t.render(&touch.taxim_height_map(), shadow),
            _ => Image::new(RENDER_SIDE, RENDER_SIDE, 1, touch.depth_image()),
        }
    }

    /// The agent's view of `touch`: resized to 32 x 32 (antialiased bicubic), as bytes.
    pub fn observe(&self, touch: &Touch, out: &mut [u8]) {
        let first = touch.depth.first().copied().unwrap_or(0.0);
        if !self.flat.is_empty() && touch.depth.iter().all(|&d| d == first) {
            out.copy_from_slice(&self.flat);
            return;
        }
        self.observe_rendered(touch, out);
    }

    fn observe_rendered(&self, touch: &Touch, out: &mut [u8]) {
        let small = self.to_obs.apply(&self.render(touch));
        for (o, v) in out.iter_mut().zip(&small.data) {
            *o = (v.clamp(0.0, 1.0) * 255.0).round() as u8;
        }
    }
}

/// The sensor's side of a tactile episode: where it is, how far the episode has gone, and
/// the observation it writes (shared by every tactile task).
#[derive(Clone)]
pub struct SensorState {
    /// The sensor.
    pub sensor: TactileSensor,
    /// Where its centre may go.
    pub limits: ([f64; 3], [f64; 3]),
    /// Its position (m; z after the last touch).
    pub position: [f64; 3],
    /// Steps taken this episode.
    pub step: u32,
    /// Steps per episode.
    pub step_limit: u32,
}

impl SensorState {
    /// A sensor of `kind` over a plate of side `cell`, for episodes of `step_limit` steps.
    pub fn new(kind: SensorKind, cell: [f64; 2], step_limit: u32) -> Result<Self, String> {
        Ok(Self {
            sensor: TactileSensor::new(kind)?,
            limits: sensor_limits(cell),
            position: [0.0; 3],
            step: 0,
            step_limit,
        })
    }

    /// The sensor centre on the plate (m).
    pub fn xy(&self) -> [f64; 2] {
        [self.position[0], self.position[1]]
    }

    /// Starts an episode with the sensor at `(x, y)`.
    pub fn start(&mut self, xy: [f64; 2]) {
        self.position = [xy[0], xy[1], 0.0];
        self.step = 0;
    }

    /// Applies action `a`: returns the base reward and whether the episode ends with this step.
    pub fn advance(&mut self, a: &[f32]) -> (f32, bool) {
        let (reward, to) = move_sensor(self.position, a, &self.limits);
        self.position = to;
        self.step += 1;
        (reward, self.step >= self.step_limit)
    }

    /// Touches `objects` where the sensor is and writes the observation (image, position,
    /// time step).
    pub fn observe(&mut self, objects: &[(&HeightField, Pose2)], obs: &mut super::Observation) {
        let touch = self.sensor.touch(self.xy(), objects);
        self.position[2] = touch.sensor_z;
        self.sensor.observe(&touch, obs.u8_mut(0));
        obs.f32_mut(1)
            .copy_from_slice(&normalised_position(self.position, &self.limits));
        obs.f32_mut(2)[0] = self.step as f32 / self.step_limit as f32 * 2.0 - 1.0;
    }
}

/// The surface heights (m) of `objects` over a plate of side `cell` on `side x side` pixels,
/// row 0 at +y (a drawing of the scene from above).
pub fn plate_view(objects: &[(&HeightField, Pose2)], cell: f64, side: usize) -> Image {
    let mut img = Image::zeros(side, side, 1);
    for r in 0..side {
        for c in 0..side {
            let x = -cell / 2.0 + (c as f64 + 0.5) * cell / side as f64;
            let y = cell / 2.0 - (r as f64 + 0.5) * cell / side as f64;
            img.data[r * side + c] = objects
                .iter()
                .map(|(f, pose)| {
                    let [ox, oy] = pose.inverse_apply(x, y);
                    f.sample(ox, oy)
                })
                .fold(0.0, f32::max);
        }
    }
    img
}

/// The objects of `split` from `objects.source` under `limits`: the `train` split for
/// training, `objects.eval_split` (`test` unless asked) for evaluation.
pub fn split_objects(
    objects: &ObjectsConfig,
    split: Split,
    limits: Limits,
) -> Result<Arc<ObjectSet>, EnvError> {
    let error = |e: crate::objects::ObjectError| EnvError(e.to_string());
    let name = match split {
        Split::Train => "train",
        Split::Eval => crate::objects::eval_split(objects).map_err(error)?,
    };
    crate::objects::shared_set(objects, name, limits).map_err(error)
}

/// Refuses an episode description of another split (an evaluation episode must never be
/// replayed into training, nor the other way round).
pub fn check_split(task: &str, split: Split, episode: &Value) -> Result<(), EnvError> {
    match episode.get("split").and_then(Value::as_str) {
        Some(other) if other != split.name() => Err(EnvError(format!(
            "a {task} `{other}` episode given to a `{}` environment",
            split.name()
        ))),
        _ => Ok(()),
    }
}

/// The number `key` of an episode description.
pub fn episode_number(task: &str, episode: &Value, key: &str) -> Result<f64, EnvError> {
    episode
        .get(key)
        .and_then(Value::as_f64)
        .ok_or_else(|| EnvError(format!("{task} episode lacks a number `{key}`")))
}

/// The observation fields of a tactile task with `channels`-channel images.
pub fn observation_fields(channels: usize) -> Vec<FieldSpec> {
    vec![
        FieldSpec {
            name: "sensor_img".into(),
            shape: vec![OBS_SIDE, OBS_SIDE, channels],
            kind: FieldKind::U8,
        },
        FieldSpec {
            name: "sensor_pos".into(),
            shape: vec![3],
            kind: FieldKind::F32,
        },
        FieldSpec {
            name: "time_step".into(),
            shape: vec![1],
            kind: FieldKind::F32,
        },
    ]
}

/// Where the sensor centre may go on a plate of side `cell` (m): `(lo, hi)` per axis.
pub fn sensor_limits(cell: [f64; 2]) -> ([f64; 3], [f64; 3]) {
    // Padding: 3 mm + half the sensor case + half the 5 mm grid border.
    let pad = [0, 1].map(|i| 0.003 + OUTER_SIZE_M[i] / 2.0 + 0.0025);
    (
        [-cell[0] / 2.0 + pad[0], -cell[1] / 2.0 + pad[1], 0.0],
        [cell[0] / 2.0 - pad[0], cell[1] / 2.0 - pad[1], MAX_Z_M],
    )
}

/// `(base reward, target position)` of action `a` from position `p`.
pub fn move_sensor(p: [f64; 3], a: &[f32], limits: &([f64; 3], [f64; 3])) -> (f32, [f64; 3]) {
    let a = [0, 1, 2].map(|i| f64::from(a[i]));
    let reward = -ACTION_REGULARIZATION * a.iter().map(|v| v * v).sum::<f64>() / 3.0;
    let norm = a.iter().map(|v| v * v).sum::<f64>().sqrt();
    let scale = MAX_STEP_M / norm.max(1.0);
    let target = [0, 1, 2].map(|i| (p[i] + a[i] * scale).clamp(limits.0[i], limits.1[i]));
    (reward as f32, target)
}

/// A uniform start position of the sensor (z = 0: the touch sets it).
pub fn random_start(rng: &mut Pcg64, limits: &([f64; 3], [f64; 3])) -> [f64; 3] {
    [
        rng.gen_range(limits.0[0]..limits.1[0]),
        rng.gen_range(limits.0[1]..limits.1[1]),
        0.0,
    ]
}

/// The observed position: each axis mapped from its limits to [-1, 1].
pub fn normalised_position(p: [f64; 3], limits: &([f64; 3], [f64; 3])) -> [f32; 3] {
    [0, 1, 2].map(|i| ((p[i] - limits.0[i]) / (limits.1[i] - limits.0[i]) * 2.0 - 1.0) as f32)
}

/// A standard normal draw (Box-Muller).
pub fn standard_normal(rng: &mut Pcg64) -> f64 {
    let u1: f64 = 1.0 - rng.gen::<f64>();
    let u2: f64 = rng.gen();
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

/// One step of pose noise, in the object's frame.
pub fn perturb(pose: &Pose2, rng: &mut Pcg64) -> Pose2 {
    let delta = Pose2::new(
        POSE_NOISE.0 * standard_normal(rng),
        POSE_NOISE.0 * standard_normal(rng),
        POSE_NOISE.1 * standard_normal(rng),
    );
    pose.compose(&delta)
}

/// A uniform placement of `field` at `yaw` with its bounding box at least `margin` inside the
/// plate (tactile-mnist: where no room is left, the centre of the feasible interval).
pub fn random_placement(
    rng: &mut Pcg64,
    field: &HeightField,
    yaw: f64,
    cell: [f64; 2],
    margin: f64,
) -> Pose2 {
    let corners = field.corners(&Pose2::new(0.0, 0.0, yaw));
    let mut xy = [0.0; 2];
    for (axis, v) in xy.iter_mut().enumerate() {
        let lo_extent = corners.iter().map(|c| c[axis]).fold(f64::MAX, f64::min);
        let hi_extent = corners.iter().map(|c| c[axis]).fold(f64::MIN, f64::max);
        let low = -cell[axis] / 2.0 + margin - lo_extent;
        let high = cell[axis] / 2.0 - margin - hi_extent;
        *v = if low < high {
            rng.gen_range(low..high)
        } else {
            (low + high) / 2.0
        };
    }
    Pose2::new(xy[0], xy[1], yaw)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn motion_projection_limits_and_reward() {
        let limits = sensor_limits([0.12, 0.12]);
        assert!((limits.1[0] - 0.0385).abs() < 1e-12 && (limits.1[1] - 0.0405).abs() < 1e-12);
        // Inside the ball: moved as given; outside: projected onto it.
        let (r, t) = move_sensor([0.0, 0.0, 0.01], &[0.5, 0.0, 0.0], &limits);
        assert!((t[0] - 0.0075).abs() < 1e-12 && t[1] == 0.0);
        assert!((r - (-1e-3 * 0.25 / 3.0) as f32).abs() < 1e-9);
        let (_, t) = move_sensor([0.0, 0.0, 0.01], &[1.0, 1.0, 0.0], &limits);
        let step = (t[0].powi(2) + t[1].powi(2)).sqrt();
        assert!((step - 0.015).abs() < 1e-12, "{step}");
        let (_, t) = move_sensor([0.038, 0.0, 0.0], &[1.0, 0.0, -1.0], &limits);
        assert_eq!(t[0], limits.1[0]);
        assert_eq!(t[2], 0.0);
        let n = normalised_position([limits.0[0], 0.0, 0.02], &limits);
        assert_eq!(n, [-1.0, 0.0, 1.0]);
    }

    #[test]
    fn a_flat_press_reuses_its_image_exactly() {
        for kind in [SensorKind::Depth, SensorKind::Taxim { shadow: true }] {
            let sensor = TactileSensor::new(kind).expect("the calibration");
            let n = OBS_SIDE * OBS_SIDE * kind.channels();
            let plate = sensor.touch([0.01, 0.02], &[]);
            let (mut cached, mut rendered) = (vec![0u8; n], vec![0u8; n]);
            sensor.observe(&plate, &mut cached);
            sensor.observe_rendered(&plate, &mut rendered);
            assert_eq!(cached, rendered, "{kind:?}");
        }
    }

    #[test]
    fn placement_keeps_the_margin() {
        let mut rng = Pcg64::seed_from_u64(3);
        let field = HeightField {
            nx: 81,
            ny: 41,
            spacing: 0.001,
            heights: vec![0.005; 81 * 41],
        };
        for _ in 0..200 {
            let yaw = rng.gen_range(-0.4..0.4);
            let pose = random_placement(&mut rng, &field, yaw, [0.12, 0.12], 0.01);
            for c in field.corners(&pose) {
                assert!(
                    c[0].abs() <= 0.05 + 1e-9 && c[1].abs() <= 0.05 + 1e-9,
                    "{c:?}"
                );
            }
        }
        // Noise has the documented spread.
        let mut sum = 0.0;
        let mut sq = 0.0;
        for _ in 0..20_000 {
            let z = standard_normal(&mut rng);
            sum += z;
            sq += z * z;
        }
        assert!((sum / 20_000.0).abs() < 0.03 && (sq / 20_000.0 - 1.0).abs() < 0.05);
    }
}
