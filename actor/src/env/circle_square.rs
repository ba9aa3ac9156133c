//! CircleSquare, exactly as ap-gym 0.5.0 defines it (`docs/reference/official-implementation.md`, "CircleSquare").
//!
//! A 28x28 grayscale image holds a 9x9 square (label 0) or a radius-4 disk (label 1) of value 1
//! on a background gradient `1 - |p - c| / sqrt(28^2 + 28^2)` that points to the object's centre
//! `c`. The agent sees a 5x5 bilinear glimpse around its position and must tell the two apart.
//!
//! Geometry, with x the column axis and y the row axis: position `(x, y)` in [-1, 1]^2 maps to
//! pixel `(13.5 + 11.5 y, 13.5 + 11.5 x)` (row, column; pixel centres at integers), and glimpse
//! pixel `(a, b)`, a, b in 0..5, samples the image at offset `(a - 2, b - 2)` from there, so every
//! sample falls inside [0, 27]. An action is projected into the unit disk, scaled by 0.2, added
//! to the position and the result clipped to [-1, 1], in double precision as ap-gym does.

use super::*;
use rand::Rng;
use serde::{Deserialize, Serialize};

/// Image side.
pub const SIZE: usize = 28;
/// Episode length.
pub const STEP_LIMIT: u32 = 16;
/// Glimpse side.
pub const GLIMPSE: usize = 5;
/// Position change per unit action.
pub const STEP_SIZE: f64 = 0.2;
/// Half-extent of the position range in pixels.
const POS_SCALE: f64 = 11.5;
/// Image centre in pixel coordinates.
const CENTRE: f64 = 13.5;
/// Data points: one per (label, centre pixel).
pub const DATASET_SIZE: usize = 2 * SIZE * SIZE;
/// Base-reward weight on the action norm.
const ACTION_PENALTY: f64 = 1e-3;

/// One CircleSquare episode: which object where, and where the glimpse starts.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CircleSquareEpisode {
    /// 0: square, 1: circle.
    pub label: u32,
    /// Object centre row, 0..28.
    pub row: u32,
    /// Object centre column, 0..28.
    pub col: u32,
    /// Start position `[x, y]` in [-1, 1]^2.
    pub start: [f64; 2],
}

impl CircleSquareEpisode {
    /// The data point of dataset index `i` (label = i % 2, column = (i / 2) % 28, row = i / 56).
    pub fn from_index(i: usize, start: [f64; 2]) -> Self {
        Self {
            label: (i % 2) as u32,
            col: ((i / 2) % SIZE) as u32,
            row: (i / (2 * SIZE)) as u32,
            start,
        }
    }

    fn check(&self) -> Result<(), EnvError> {
        if self.label > 1 {
            return Err(EnvError(format!("label {} is not 0 or 1", self.label)));
        }
        if self.row as usize >= SIZE || self.col as usize >= SIZE {
            return Err(EnvError(format!(
                "centre ({}, {}) outside the 28x28 image",
                self.row, self.col
            )));
        }
        if !self
            .start
            .iter()
            .all(|v| v.is_finite() && (-1.0..=1.0).contains(v))
        {
            return Err(EnvError(format!(
                "start {:?} outside [-1, 1]^2",
                self.start
            )));
        }
        Ok(())
    }
}

/// The image of one data point, row-major.
pub fn render_image(label: u32, row: u32, col: u32) -> [f32; SIZE * SIZE] {
    let mut image = [0f32; SIZE * SIZE];
    let diagonal = ((SIZE * SIZE * 2) as f64).sqrt();
    for r in 0..SIZE {
        for c in 0..SIZE {
            let dr = r as f64 - f64::from(row);
            let dc = c as f64 - f64::from(col);
            let inside = if label == 0 {
                dr.abs() <= 4.0 && dc.abs() <= 4.0
            } else {
                dr * dr + dc * dc <= 16.0
            };
            image[r * SIZE + c] = if inside {
                1.0
            } else {
                (1.0 - (dr * dr + dc * dc).sqrt() / diagonal) as f32
            };
        }
    }
    image
}

/// Bilinear sample of `image` at fractional pixel `(r, c)`, both in [0, 27].
fn bilinear(image: &[f32; SIZE * SIZE], r: f64, c: f64) -> f32 {
    let r0 = (r.floor() as usize).min(SIZE - 1);
    let c0 = (c.floor() as usize).min(SIZE - 1);
    let r1 = (r0 + 1).min(SIZE - 1);
    let c1 = (c0 + 1).min(SIZE - 1);
    let fr = (r - r0 as f64) as f32;
    let fc = (c - c0 as f64) as f32;
    let top = image[r0 * SIZE + c0] * (1.0 - fc) + image[r0 * SIZE + c1] * fc;
    let bottom = image[r1 * SIZE + c0] * (1.0 - fc) + image[r1 * SIZE + c1] * fc;
    top * (1.0 - fr) + bottom * fr
}

/// The CircleSquare environment.
pub struct CircleSquare {
    spec: EnvSpec,
    start_on_corner: bool,
    episode: CircleSquareEpisode,
    image: [f32; SIZE * SIZE],
    pos: [f64; 2],
    t: u32,
}

impl Default for CircleSquare {
    fn default() -> Self {
        Self::new()
    }
}

impl CircleSquare {
    /// Field indices in the observation.
    pub const GLIMPSE_FIELD: usize = 0;
    /// Position field index.
    pub const POS_FIELD: usize = 1;
    /// Time-step field index.
    pub const TIME_FIELD: usize = 2;

    /// A new environment (reset before stepping). CircleSquare is synthetic: both splits draw
    /// from the same 1568 data points, as in ap-gym; evaluation differs by its random stream.
    pub fn new() -> Self {
        let spec = EnvSpec {
            task: "circle-square".into(),
            observation: vec![
                FieldSpec {
                    name: "glimpse".into(),
                    shape: vec![GLIMPSE, GLIMPSE, 1],
                    kind: FieldKind::F32,
                },
                FieldSpec {
                    name: "glimpse_pos".into(),
                    shape: vec![2],
                    kind: FieldKind::F32,
                },
                FieldSpec {
                    name: "time_step".into(),
                    shape: vec![1],
                    kind: FieldKind::F32,
                },
            ],
            action_dim: 2,
            prediction: PredictionSpec::Classification { num_classes: 2 },
            step_limit: STEP_LIMIT,
        };
        let episode = CircleSquareEpisode::from_index(0, [0.0, 0.0]);
        Self {
            spec,
            start_on_corner: false,
            image: render_image(episode.label, episode.row, episode.col),
            episode,
            pos: episode.start,
            t: 0,
        }
    }

    /// `circle-square-easy`, a pipeline check that is not a paper task: every episode starts
    /// with the glimpse on the object's (+3, +3) px corner, where a square is filled and a disk
    /// is not, so the first observation already tells the class (supervised training reaches
    /// 0.9 held-out accuracy in ~500 updates, `tap bench perception`). A short training run
    /// must beat chance on it; on the real task that takes far longer.
    pub fn easy() -> Self {
        let mut env = Self::new();
        env.spec.task = "circle-square-easy".into();
        env.start_on_corner = true;
        env
    }

    /// The current image (row-major 28x28).
    pub fn image(&self) -> &[f32; SIZE * SIZE] {
        &self.image
    }

    /// The current position `[x, y]`.
    pub fn position(&self) -> [f64; 2] {
        self.pos
    }

    fn start(&mut self, episode: CircleSquareEpisode, obs: &mut Observation) {
        if (episode.label, episode.row, episode.col)
            != (self.episode.label, self.episode.row, self.episode.col)
        {
            self.image = render_image(episode.label, episode.row, episode.col);
        }
        self.episode = episode;
        self.pos = episode.start;
        self.t = 0;
        self.observe(obs);
    }

    fn observe(&self, obs: &mut Observation) {
        let [x, y] = self.pos;
        let row0 = CENTRE + POS_SCALE * y - 2.0;
        let col0 = CENTRE + POS_SCALE * x - 2.0;
        let glimpse = obs.f32_mut(Self::GLIMPSE_FIELD);
        for a in 0..GLIMPSE {
            for b in 0..GLIMPSE {
                let v = bilinear(&self.image, row0 + a as f64, col0 + b as f64);
                glimpse[a * GLIMPSE + b] = v.clamp(0.0, 1.0);
            }
        }
        obs.f32_mut(Self::POS_FIELD)
            .copy_from_slice(&[x as f32, y as f32]);
        obs.f32_mut(Self::TIME_FIELD)[0] = self.t as f32 / STEP_LIMIT as f32 * 2.0 - 1.0;
    }
}

impl Environment for CircleSquare {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset(&mut self, rng: &mut Pcg64, obs: &mut Observation) {
        let i = rng.gen_range(0..DATASET_SIZE);
        let mut start = [rng.gen_range(-1.0..=1.0), rng.gen_range(-1.0..=1.0)];
        if self.start_on_corner {
            let probe = CircleSquareEpisode::from_index(i, start);
            let corner = |c: u32| ((f64::from(c) + 3.0 - CENTRE) / POS_SCALE).clamp(-1.0, 1.0);
            start = [corner(probe.col), corner(probe.row)];
        }
        self.start(CircleSquareEpisode::from_index(i, start), obs);
    }

    fn reset_to(&mut self, episode: &Value, obs: &mut Observation) -> Result<(), EnvError> {
        let episode: CircleSquareEpisode = serde_json::from_value(episode.clone())
            .map_err(|e| EnvError(format!("circle-square episode: {e}")))?;
        episode.check()?;
        self.start(episode, obs);
        Ok(())
    }

    fn episode(&self) -> Value {
        serde_json::to_value(self.episode).unwrap_or(Value::Null)
    }

    fn step(
        &mut self,
        _rng: &mut Pcg64,
        action: &[f32],
        obs: &mut Observation,
        target: &mut Target,
    ) -> StepResult {
        let a = [f64::from(action[0]), f64::from(action[1])];
        let norm = (a[0] * a[0] + a[1] * a[1]).sqrt();
        // The penalty uses the action as given; the movement uses its projection into the disk.
        let base_reward = -(ACTION_PENALTY * norm) as f32;
        let scale = if norm > 1.0 { 1.0 / norm } else { 1.0 };
        for (p, a) in self.pos.iter_mut().zip(a) {
            *p = (*p + STEP_SIZE * a * scale).clamp(-1.0, 1.0);
        }
        self.t += 1;
        self.observe(obs);
        *target = Target::Class(self.episode.label);
        StepResult {
            base_reward,
            terminated: self.t >= STEP_LIMIT,
        }
    }
}
