//! Starstruck (`docs/reference/official-implementation.md`; tactile-mnist 0.12.0 `Starstruck-v0`): count the stars among the
//! objects on a 12 cm plate by touch, in 32 steps; 3 classes (1, 2 or 3 stars).
//!
//! A scene: 1-3 five-pointed stars (outer radius 10 mm, inner 5 mm) and 0-5 distractors, each a
//! box of side sqrt(2) * 10 mm or a cylinder of radius 10 mm, all 5 mm tall, uniform yaw,
//! centres uniform within +-(cell - padding - 20 mm) / 2 per axis (padding: the sensor's, 21.5 x
//! 19.5 mm) and more than 20 mm apart (100 tries per object, then a new layout). No pose noise.
//!
//! The reference ships its scenes as a dataset with a test split (`tactile-mnist-starstruck`,
//! 3,300 scenes, one mesh each, label = stars - 1). With `task.objects` ([`crate::objects`])
//! those meshes are the scenes: training draws from `train`, evaluation from `test`, and each
//! scene stands where its mesh's coordinates put it, unturned, at the plate's centre, lowest
//! point on the plate (tactile-mnist 0.12.0 registers Starstruck with
//! `randomize_initial_object_pose=False` and `perturb_object_pose=False`). Without it a scene
//! is a pure function of `(split, index)` (its own random stream): training scenes are indices
//! `0..TRAIN_SCENES` of the training stream and evaluation scenes `0..EVAL_SCENES` of another,
//! so the evaluation scenes are a fixed held-out set. Either way an episode names its scene.

use super::tactile::{
    check_split, episode_number, observation_fields, random_start, split_objects, SensorKind,
    SensorState,
};
use super::{
    EnvError, EnvSpec, Environment, Observation, PredictionSpec, Split, StepResult, Target,
};
use crate::objects::{Limits, ObjectSet, ObjectsConfig};
use crate::sensor::touch::{HeightField, Pose2, OUTER_SIZE_M};
use rand::Rng;
use rand_pcg::Pcg64;
use serde_json::{json, Value};
use std::f64::consts::PI;
use std::sync::Arc;

/// Plate side (m).
pub const CELL_M: f64 = 0.12;
/// Steps per episode.
pub const STEP_LIMIT: u32 = 32;
/// Object height (m).
pub const OBJECT_HEIGHT_M: f32 = 0.005;
/// Star radii (m).
pub const STAR_RADII_M: (f64, f64) = (0.010, 0.005);
/// Box side (m).
pub const BOX_SIDE_M: f64 = std::f64::consts::SQRT_2 * 0.010;
/// Cylinder radius (m).
pub const CYLINDER_RADIUS_M: f64 = 0.010;
/// Least distance between object centres (m).
pub const MIN_SPACING_M: f64 = 0.020;
/// Height-field sample spacing (m): finer than the 0.295 mm sensor pixel.
pub const SPACING_M: f64 = 0.000_25;
/// What a mesh scene must be (`task.objects`): a class 0-2, baked on the procedural grid, and,
/// since a scene stands at its own coordinates, lying on the plate (margin 0: the reference's
/// scenes reach up to 50.25 mm from the centre, a star's tip at the padded cell's edge).
pub const OBJECT_LIMITS: Limits = Limits {
    classes: 3,
    cell: CELL_M,
    margin: 0.0,
    spacing: SPACING_M,
    at_origin: true,
};
/// Scenes of the training split.
pub const TRAIN_SCENES: u64 = 1_000_000;
/// Scenes of the evaluation split.
pub const EVAL_SCENES: u64 = 10_000;

/// An object of a scene.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Shape {
    /// A five-pointed star.
    Star,
    /// A square box.
    Box,
    /// A cylinder.
    Cylinder,
}

impl Shape {
    /// Whether a point of the object frame lies inside the shape's outline.
    pub fn contains(self, x: f64, y: f64) -> bool {
        match self {
            Shape::Box => x.abs() <= BOX_SIDE_M / 2.0 && y.abs() <= BOX_SIDE_M / 2.0,
            Shape::Cylinder => x * x + y * y <= CYLINDER_RADIUS_M * CYLINDER_RADIUS_M,
            Shape::Star => in_polygon(&star_outline(), x, y),
        }
    }

    /// The shape baked into a height field (see [`crate::sensor::touch`]).
    pub fn height_field(self) -> HeightField {
        let half = match self {
            Shape::Star => STAR_RADII_M.0,
            Shape::Box => BOX_SIDE_M / 2.0 * std::f64::consts::SQRT_2,
            Shape::Cylinder => CYLINDER_RADIUS_M,
        } + 2.0 * SPACING_M;
        let n = (2.0 * half / SPACING_M).ceil() as usize + 1;
        let mid = (n as f64 - 1.0) / 2.0;
        let mut heights = Vec::with_capacity(n * n);
        for j in 0..n {
            for i in 0..n {
                let (x, y) = ((i as f64 - mid) * SPACING_M, (j as f64 - mid) * SPACING_M);
                heights.push(if self.contains(x, y) {
                    OBJECT_HEIGHT_M
                } else {
                    0.0
                });
            }
        }
        HeightField {
            nx: n,
            ny: n,
            spacing: SPACING_M,
            heights,
        }
    }
}

/// The star's ten vertices, a point up.
fn star_outline() -> [[f64; 2]; 10] {
    let mut v = [[0.0; 2]; 10];
    for (k, p) in v.iter_mut().enumerate() {
        let r = if k % 2 == 0 {
            STAR_RADII_M.0
        } else {
            STAR_RADII_M.1
        };
        let a = PI / 2.0 + k as f64 * PI / 5.0;
        *p = [r * a.cos(), r * a.sin()];
    }
    v
}

/// Even-odd point-in-polygon test.
fn in_polygon(poly: &[[f64; 2]], x: f64, y: f64) -> bool {
    let mut inside = false;
    let mut j = poly.len() - 1;
    for i in 0..poly.len() {
        let ([xi, yi], [xj, yj]) = (poly[i], poly[j]);
        if (yi > y) != (yj > y) && x < (xj - xi) * (y - yi) / (yj - yi) + xi {
            inside = !inside;
        }
        j = i;
    }
    inside
}

/// One scene: its objects and their poses.
#[derive(Clone, Debug, PartialEq)]
pub struct Scene {
    /// Objects and poses on the plate.
    pub objects: Vec<(Shape, Pose2)>,
}

impl Scene {
    /// Stars in the scene.
    pub fn stars(&self) -> usize {
        self.objects
            .iter()
            .filter(|(s, _)| *s == Shape::Star)
            .count()
    }

    /// The class: stars - 1.
    pub fn label(&self) -> u32 {
        self.stars() as u32 - 1
    }

    /// Scene `index` of `split` (a pure function: its own random stream).
    pub fn generate(split: Split, index: u64) -> Scene {
        let stream = match split {
            Split::Train => 0x5747_5253_7472_6e00,
            Split::Eval => 0x5747_5253_6576_6c00,
        };
        let mut rng = Pcg64::new(u128::from(index) << 64 | 0x9e37_79b9, stream);
        let pad = [0, 1].map(|i| 0.003 + OUTER_SIZE_M[i] / 2.0 + 0.0025);
        let bound = [0, 1].map(|i| (CELL_M - pad[i] - MIN_SPACING_M) / 2.0);
        'layout: loop {
            let stars = rng.gen_range(1..=3);
            let distractors = rng.gen_range(0..=5);
            let mut objects: Vec<(Shape, Pose2)> = Vec::new();
            for k in 0..stars + distractors {
                let shape = if k < stars {
                    Shape::Star
                } else if rng.gen_bool(0.5) {
                    Shape::Box
                } else {
                    Shape::Cylinder
                };
                let mut placed = None;
                for _ in 0..100 {
                    let x = rng.gen_range(-bound[0]..bound[0]);
                    let y = rng.gen_range(-bound[1]..bound[1]);
                    let clear = objects
                        .iter()
                        .all(|(_, p)| (p.x - x).hypot(p.y - y) > MIN_SPACING_M);
                    if clear {
                        placed = Some(Pose2::new(x, y, rng.gen_range(-PI..PI)));
                        break;
                    }
                }
                match placed {
                    Some(pose) => objects.push((shape, pose)),
                    None => continue 'layout,
                }
            }
            return Scene { objects };
        }
    }
}

/// Where the scenes come from: laid out here (each shape baked once), or the meshes of
/// `task.objects` (the reference's `tactile-mnist-starstruck` scenes, or a user's).
enum Scenes {
    Procedural([HeightField; 3]),
    Meshes(Arc<ObjectSet>),
}

/// The Starstruck environment.
pub struct Starstruck {
    spec: EnvSpec,
    split: Split,
    state: SensorState,
    scenes: Scenes,
    /// The procedural scene of this episode (empty with meshes).
    scene: Scene,
    /// The mesh scene of this episode, baked (none with procedural scenes).
    mesh: Option<Arc<HeightField>>,
    index: u64,
    start: Value,
}

impl Starstruck {
    /// An environment drawing procedural scenes of `split`, sensed by `kind`.
    pub fn new(split: Split, kind: SensorKind) -> Result<Self, EnvError> {
        Self::with_objects(split, kind, &ObjectsConfig::procedural())
    }

    /// An environment drawing scenes of `split` from `objects` (procedural when it names no
    /// source; else the `train` meshes for training and `objects.eval_split` for evaluation).
    pub fn with_objects(
        split: Split,
        kind: SensorKind,
        objects: &ObjectsConfig,
    ) -> Result<Self, EnvError> {
        let scenes = match &objects.source {
            None => Scenes::Procedural(
                [Shape::Star, Shape::Box, Shape::Cylinder].map(Shape::height_field),
            ),
            Some(_) => Scenes::Meshes(split_objects(objects, split, OBJECT_LIMITS)?),
        };
        let task = match kind {
            SensorKind::Depth => "starstruck-depth",
            SensorKind::Taxim { .. } => "starstruck",
        };
        Ok(Self {
            spec: EnvSpec {
                task: task.into(),
                observation: observation_fields(kind.channels()),
                action_dim: 3,
                prediction: PredictionSpec::Classification { num_classes: 3 },
                step_limit: STEP_LIMIT,
            },
            split,
            state: SensorState::new(kind, [CELL_M, CELL_M], STEP_LIMIT).map_err(EnvError)?,
            scenes,
            scene: Scene {
                objects: Vec::new(),
            },
            mesh: None,
            index: 0,
            start: Value::Null,
        })
    }

    /// The current procedural scene (no objects when the scenes are meshes).
    pub fn scene(&self) -> &Scene {
        &self.scene
    }

    /// The class of the current scene: stars - 1.
    pub fn label(&self) -> u32 {
        match &self.scenes {
            Scenes::Procedural(_) => self.scene.label(),
            Scenes::Meshes(set) => set.objects[self.index as usize].label,
        }
    }

    /// The sensor's position (m).
    pub fn sensor_position(&self) -> [f64; 3] {
        self.state.position
    }

    fn scenes(&self) -> u64 {
        match (&self.scenes, self.split) {
            (Scenes::Meshes(set), _) => set.len() as u64,
            (Scenes::Procedural(_), Split::Train) => TRAIN_SCENES,
            (Scenes::Procedural(_), Split::Eval) => EVAL_SCENES,
        }
    }

    fn start_episode(&mut self, index: u64, sensor_xy: [f64; 2], obs: &mut Observation) {
        self.index = index;
        match &self.scenes {
            Scenes::Procedural(_) => self.scene = Scene::generate(self.split, index),
            Scenes::Meshes(set) => self.mesh = Some(set.field(index as usize)),
        }
        self.state.start(sensor_xy);
        self.start = json!({
            "split": self.split.name(),
            "scene": index,
            "label": self.label(),
            "sensor_x": sensor_xy[0], "sensor_y": sensor_xy[1],
        });
        if let Scenes::Meshes(set) = &self.scenes {
            self.start["object"] = json!(set.objects[index as usize].name);
        }
        self.observe(obs);
    }

    fn observe(&mut self, obs: &mut Observation) {
        let objects = scene_objects(&self.scenes, &self.scene, self.mesh.as_deref());
        self.state.observe(&objects, obs);
    }
}

/// A scene's objects as the sensor meets them: each baked field and its pose (a mesh scene at
/// the plate's centre, unturned).
fn scene_objects<'a>(
    scenes: &'a Scenes,
    scene: &Scene,
    mesh: Option<&'a HeightField>,
) -> Vec<(&'a HeightField, Pose2)> {
    match scenes {
        Scenes::Meshes(_) => mesh
            .map(|field| (field, Pose2::new(0.0, 0.0, 0.0)))
            .into_iter()
            .collect(),
        Scenes::Procedural(fields) => scene
            .objects
            .iter()
            .map(|(shape, pose)| {
                let field = match shape {
                    Shape::Star => &fields[0],
                    Shape::Box => &fields[1],
                    Shape::Cylinder => &fields[2],
                };
                (field, *pose)
            })
            .collect(),
    }
}

impl Environment for Starstruck {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset(&mut self, rng: &mut Pcg64, obs: &mut Observation) {
        let index = rng.gen_range(0..self.scenes());
        let start = random_start(rng, &self.state.limits);
        self.start_episode(index, [start[0], start[1]], obs);
    }

    fn reset_to(&mut self, episode: &Value, obs: &mut Observation) -> Result<(), EnvError> {
        check_split("Starstruck", self.split, episode)?;
        let index = episode
            .get("scene")
            .and_then(Value::as_u64)
            .ok_or_else(|| EnvError("Starstruck episode lacks `scene`".into()))?;
        if index >= self.scenes() {
            return Err(EnvError(format!(
                "scene {index} out of range: this split has {}",
                self.scenes()
            )));
        }
        let num = |k: &str| episode_number("Starstruck", episode, k);
        let xy = [num("sensor_x")?, num("sensor_y")?];
        self.start_episode(index, xy, obs);
        Ok(())
    }

    fn episode(&self) -> Value {
        self.start.clone()
    }

    fn plate_view(&self, side: usize) -> Option<(crate::sensor::image::Image, f64)> {
        let objects = scene_objects(&self.scenes, &self.scene, self.mesh.as_deref());
        Some((super::tactile::plate_view(&objects, CELL_M, side), CELL_M))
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scenes_follow_the_rules() {
        let mut counts = [0usize; 3];
        for index in 0..300 {
            let scene = Scene::generate(Split::Train, index);
            let stars = scene.stars();
            assert!((1..=3).contains(&stars));
            assert_eq!(
                scene.label() as usize,
                stars - 1,
                "the label counts the stars"
            );
            counts[stars - 1] += 1;
            let distractors = scene.objects.len() - stars;
            assert!(distractors <= 5);
            for (i, (_, a)) in scene.objects.iter().enumerate() {
                assert!(a.x.abs() <= (CELL_M - 0.0215 - 0.02) / 2.0);
                assert!(a.y.abs() <= (CELL_M - 0.0195 - 0.02) / 2.0);
                for (_, b) in &scene.objects[i + 1..] {
                    assert!((a.x - b.x).hypot(a.y - b.y) > MIN_SPACING_M, "spacing");
                }
            }
        }
        assert!(counts.iter().all(|&c| c > 60), "star counts {counts:?}");
        // A pure function of (split, index); the splits differ.
        assert_eq!(
            Scene::generate(Split::Eval, 5),
            Scene::generate(Split::Eval, 5)
        );
        assert_ne!(
            Scene::generate(Split::Eval, 5),
            Scene::generate(Split::Train, 5)
        );
    }

    #[test]
    fn shapes_have_their_sizes() {
        // Star: tips at 10 mm, notches at 5 mm.
        assert!(Shape::Star.contains(0.0, 0.0099));
        assert!(!Shape::Star.contains(0.0, 0.0101));
        let notch = PI / 2.0 + PI / 5.0;
        assert!(Shape::Star.contains(0.0049 * notch.cos(), 0.0049 * notch.sin()));
        assert!(!Shape::Star.contains(0.0052 * notch.cos(), 0.0052 * notch.sin()));
        assert!(Shape::Box.contains(0.0070, 0.0070) && !Shape::Box.contains(0.0072, 0.0));
        assert!(Shape::Cylinder.contains(0.0099, 0.0) && !Shape::Cylinder.contains(0.0071, 0.0071));
        let f = Shape::Cylinder.height_field();
        assert_eq!(f.max_height(), OBJECT_HEIGHT_M);
        assert_eq!(f.sample(0.0, 0.0), OBJECT_HEIGHT_M);
        assert_eq!(f.sample(0.012, 0.0), 0.0);
    }
}
