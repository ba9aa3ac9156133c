//! Toolbox (`docs/reference/official-implementation.md`; tactile-mnist 0.12.0 `Toolbox-v0`): find the pose of a wrench on a
//! 0.30 m plate by touch, in 64 steps. Target `[x / (cell/2), y / (cell/2), cos yaw, sin yaw]`
//! with the origin at the centre of the handle; loss = mean squared error. Evaluation reports
//! the position error (m) and the angle error (rad) of the decoded pose.
//!
//! The wrench (the reference ships a mesh, read with `task.objects`; the built-in one is a 19 mm
//! combination wrench, DIN 3113 form A, the size 24 cm long, from a 2-D outline, extruded):
//! ```text
//! 24 cm overall along x, handle centre at the origin
//! handle: 19 cm x 1.8 cm bar, 6 mm thick
//! +x end: open jaw  — a 2.2 cm-radius head (44 mm wide), 9 mm thick, with the 19 mm opening
//!                     cut 2.2 cm deep along +x at 15 degrees
//! -x end: ring      — a 1.5 cm-radius head (30 mm across), 11 mm thick, with a 10.5 mm-radius hole
//! ```
//! The head widths and thicknesses are that size's typical catalogue values (assumed; the
//! 24 cm length is the reference's). The two ends feel different (an open slot vs a closed
//! ring) and the heads stand 3 and 5 mm above the handle. Placement: yaw uniform in +-pi, position uniform with the rotated bounding
//! box 1 cm inside the plate; pose noise after every touch (see `tactile`). Evaluation episodes
//! come from their own random stream (there is no dataset to hold out: the split is a
//! disjoint, fixed set of start states).

use super::tactile::{
    check_split, episode_number, observation_fields, perturb, random_placement, random_start,
    SensorKind, SensorState,
};
use super::{
    EnvError, EnvSpec, Environment, Observation, PredictionSpec, Split, StepResult, Target,
};
use crate::sensor::touch::{HeightField, Pose2};
use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64;
use serde_json::{json, Value};
use std::f64::consts::PI;
use std::sync::{Arc, OnceLock};

/// Plate side (m).
pub const CELL_M: f64 = 0.30;
/// Steps per episode.
pub const STEP_LIMIT: u32 = 64;
/// Height-field sample spacing (m).
pub const SPACING_M: f64 = 0.000_3;
/// What a wrench mesh must be (`task.objects`): one object, fitting the plate within 1 cm
/// margins, baked on the procedural grid.
pub const OBJECT_LIMITS: crate::objects::Limits = crate::objects::Limits {
    classes: 1,
    cell: CELL_M,
    margin: 0.01,
    spacing: SPACING_M,
    at_origin: false,
};
/// Evaluation start states.
pub const EVAL_EPISODES: u64 = 10_000;

/// Wrench outline constants (m): a 19 mm combination wrench (DIN 3113 form A), the size whose
/// catalogue length is the reference's 24 cm, with that size's typical head widths and
/// thicknesses (assumed: the reference's mesh is not available here).
const HANDLE: (f64, f64) = (0.19, 0.018); // length, width
const JAW_HEAD: (f64, f64) = (0.096, 0.022); // centre x, radius (a 44 mm wide open end)
const JAW_SLOT: (f64, f64, f64) = (0.019, 0.022, 15.0 * PI / 180.0); // opening, depth, angle
const RING_HEAD: (f64, f64, f64) = (-0.107, 0.015, 0.0105); // centre x, radius, hole radius
const HANDLE_HEIGHT: f32 = 0.006;
const JAW_HEIGHT: f32 = 0.009;
const RING_HEIGHT: f32 = 0.011;

/// The spread a blind guess faces in each target value, as tactile-mnist 0.12.0's pose
/// estimation task sets its `MSELossFn(target_std)`
/// (`docs/reference/official-implementation.md`, "Loss scaling"): the targets are taken as
/// uniform over `[-b, b]` (standard deviation `2b / sqrt(12)`), where `b = 1 +` the translation
/// the pose noise reaches, relative to the half plate, in 99.99 % of episodes:
/// `POSE_NOISE.0 * sqrt(STEP_LIMIT) * Phi^-1(0.9999) / (CELL_M / 2)` = 0.198, so
/// `target_std` = 0.692 and the normalised loss is the MSE x 2.09.
pub fn target_std() -> f64 {
    /// `Phi^-1(0.9999)`, the standard normal's 99.99 % quantile (scipy's `norm.ppf(0.9999)`).
    const Z_9999: f64 = 3.719_016_485_455_709;
    let drift = super::tactile::POSE_NOISE.0 * f64::from(STEP_LIMIT).sqrt() * Z_9999;
    let b = 1.0 + drift / (CELL_M / 2.0);
    2.0 * b / 12f64.sqrt()
}

/// The wrench's height at `(x, y)` in its own frame (m).
pub fn wrench_height(x: f64, y: f64) -> f32 {
    let (jx, jr) = JAW_HEAD;
    let (sw, sd, sa) = JAW_SLOT;
    let (rx, rr, rh) = RING_HEAD;
    let in_jaw_head = (x - jx).hypot(y) <= jr;
    if in_jaw_head {
        // The slot: from the head's outer edge inwards by `sd`, along the head's axis turned
        // by `sa`.
        let (u, v) = (
            (x - jx) * sa.cos() + y * sa.sin(),
            -(x - jx) * sa.sin() + y * sa.cos(),
        );
        let in_slot = v.abs() <= sw / 2.0 && u >= jr - sd;
        return if in_slot { 0.0 } else { JAW_HEIGHT };
    }
    let d_ring = (x - rx).hypot(y);
    if d_ring <= rr {
        return if d_ring <= rh { 0.0 } else { RING_HEIGHT };
    }
    if x.abs() <= HANDLE.0 / 2.0 && y.abs() <= HANDLE.1 / 2.0 {
        return HANDLE_HEIGHT;
    }
    0.0
}

/// The wrench baked into a height field, shared by every environment of the process.
pub fn wrench_field() -> Arc<HeightField> {
    static FIELD: OnceLock<Arc<HeightField>> = OnceLock::new();
    FIELD
        .get_or_init(|| {
            let (x0, x1) = (RING_HEAD.0 - RING_HEAD.1, JAW_HEAD.0 + JAW_HEAD.1);
            // Centred grid: cover the larger of the two reaches.
            let half_x = x0.abs().max(x1.abs()) + 2.0 * SPACING_M;
            let half_y = JAW_HEAD.1 + 2.0 * SPACING_M;
            let nx = (2.0 * half_x / SPACING_M).ceil() as usize + 1;
            let ny = (2.0 * half_y / SPACING_M).ceil() as usize + 1;
            let (mx, my) = ((nx as f64 - 1.0) / 2.0, (ny as f64 - 1.0) / 2.0);
            let mut heights = Vec::with_capacity(nx * ny);
            for j in 0..ny {
                for i in 0..nx {
                    heights.push(wrench_height(
                        (i as f64 - mx) * SPACING_M,
                        (j as f64 - my) * SPACING_M,
                    ));
                }
            }
            Arc::new(HeightField {
                nx,
                ny,
                spacing: SPACING_M,
                heights,
            })
        })
        .clone()
}

/// The prediction target of a pose.
pub fn pose_target(pose: &Pose2) -> [f32; 4] {
    [
        (pose.x / (CELL_M / 2.0)) as f32,
        (pose.y / (CELL_M / 2.0)) as f32,
        pose.yaw.cos() as f32,
        pose.yaw.sin() as f32,
    ]
}

/// The pose a target (or prediction) decodes to.
pub fn decode_pose(target: &[f32]) -> Pose2 {
    Pose2::new(
        f64::from(target[0]) * CELL_M / 2.0,
        f64::from(target[1]) * CELL_M / 2.0,
        f64::from(target[3]).atan2(f64::from(target[2])),
    )
}

/// The Toolbox environment.
pub struct Toolbox {
    spec: EnvSpec,
    split: Split,
    state: SensorState,
    field: Arc<HeightField>,
    pose: Pose2,
    noise: Pcg64,
    start: Value,
}

impl Toolbox {
    /// An environment drawing start states of `split`, sensed by `kind`.
    pub fn new(split: Split, kind: SensorKind) -> Result<Self, EnvError> {
        Self::with_objects(split, kind, &crate::objects::ObjectsConfig::procedural())
    }

    /// An environment whose wrench is the first object of `objects` (the reference's
    /// `tactile-mnist-wrench` mesh, or a user's), the built-in one when it names no source.
    /// The mesh's origin is the pose's: the target is the pose of that point.
    pub fn with_objects(
        split: Split,
        kind: SensorKind,
        objects: &crate::objects::ObjectsConfig,
    ) -> Result<Self, EnvError> {
        let field = match &objects.source {
            None => wrench_field(),
            Some(_) => {
                // One wrench for training and evaluation alike (the reference evaluates on the
                // training env from other start states).
                let set = crate::objects::shared_set(objects, "train", OBJECT_LIMITS)
                    .map_err(|e| EnvError(e.to_string()))?;
                set.field(0)
            }
        };
        let task = match kind {
            SensorKind::Depth => "toolbox-depth",
            SensorKind::Taxim { .. } => "toolbox",
        };
        Ok(Self {
            spec: EnvSpec {
                task: task.into(),
                observation: observation_fields(kind.channels()),
                action_dim: 3,
                prediction: PredictionSpec::Regression {
                    dim: 4,
                    target_std: target_std(),
                },
                step_limit: STEP_LIMIT,
            },
            split,
            state: SensorState::new(kind, [CELL_M, CELL_M], STEP_LIMIT).map_err(EnvError)?,
            field,
            pose: Pose2::new(0.0, 0.0, 0.0),
            noise: Pcg64::seed_from_u64(0),
            start: Value::Null,
        })
    }

    /// The wrench's current (noisy) pose.
    pub fn pose(&self) -> Pose2 {
        self.pose
    }

    fn start_episode(&mut self, pose: Pose2, xy: [f64; 2], seed: u64, obs: &mut Observation) {
        self.pose = pose;
        self.state.start(xy);
        self.noise = Pcg64::seed_from_u64(seed);
        self.start = json!({
            "split": self.split.name(),
            "x": pose.x, "y": pose.y, "yaw": pose.yaw,
            "sensor_x": xy[0], "sensor_y": xy[1], "noise_seed": seed,
        });
        self.observe(obs);
    }

    fn observe(&mut self, obs: &mut Observation) {
        self.state.observe(&[(&self.field, self.pose)], obs);
        self.pose = perturb(&self.pose, &mut self.noise);
    }
}

impl Environment for Toolbox {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset(&mut self, rng: &mut Pcg64, obs: &mut Observation) {
        // Evaluation start states are a fixed set drawn from their own stream.
        let mut eval_rng;
        let rng = match self.split {
            Split::Train => rng,
            Split::Eval => {
                let index = rng.gen_range(0..EVAL_EPISODES);
                eval_rng = Pcg64::new(u128::from(index), 0x746f_6f6c_6576_616c);
                &mut eval_rng
            }
        };
        let yaw = rng.gen_range(-PI..PI);
        let pose = random_placement(rng, &self.field, yaw, [CELL_M, CELL_M], 0.01);
        let start = random_start(rng, &self.state.limits);
        let seed = rng.gen();
        self.start_episode(pose, [start[0], start[1]], seed, obs);
    }

    fn reset_to(&mut self, episode: &Value, obs: &mut Observation) -> Result<(), EnvError> {
        check_split("Toolbox", self.split, episode)?;
        let num = |k: &str| episode_number("Toolbox", episode, k);
        let seed = episode
            .get("noise_seed")
            .and_then(Value::as_u64)
            .ok_or_else(|| EnvError("Toolbox episode lacks `noise_seed`".into()))?;
        let pose = Pose2::new(num("x")?, num("y")?, num("yaw")?);
        let xy = [num("sensor_x")?, num("sensor_y")?];
        self.start_episode(pose, xy, seed, obs);
        Ok(())
    }

    fn episode(&self) -> Value {
        self.start.clone()
    }

    fn plate_view(&self, side: usize) -> Option<(crate::sensor::image::Image, f64)> {
        let view = super::tactile::plate_view(&[(&*self.field, self.pose)], CELL_M, side);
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
        // The reference scores the step's prediction against the pose at the start of the step
        // (the one this step's touch then sees, before the next noise).
        *target = Target::Values(pose_target(&self.pose).to_vec());
        let (base_reward, terminated) = self.state.advance(action);
        self.observe(obs);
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
    fn the_wrench_has_a_jaw_a_ring_and_a_handle() {
        assert_eq!(wrench_height(0.0, 0.0), HANDLE_HEIGHT);
        assert_eq!(wrench_height(0.0, 0.010), 0.0, "beside the handle");
        assert_eq!(wrench_height(RING_HEAD.0, 0.0), 0.0, "the ring's hole");
        assert_eq!(wrench_height(RING_HEAD.0, 0.012), RING_HEIGHT, "the ring");
        // The jaw's slot opens outwards: empty near the tip, solid at the head's back.
        let (jx, jr) = JAW_HEAD;
        let tip = (
            jx + (jr - 0.003) * JAW_SLOT.2.cos(),
            (jr - 0.003) * JAW_SLOT.2.sin(),
        );
        assert_eq!(wrench_height(tip.0, tip.1), 0.0);
        assert_eq!(wrench_height(jx - 0.015, 0.0), JAW_HEIGHT);
        let f = wrench_field();
        let [hx, _] = f.half_extent();
        assert!((0.12..0.125).contains(&hx), "24 cm long: {hx}");
        // 24 cm overall.
        assert!((JAW_HEAD.0 + JAW_HEAD.1 - (RING_HEAD.0 - RING_HEAD.1) - 0.24).abs() < 1e-9);
    }

    #[test]
    fn targets_decode_to_the_pose() {
        for &(x, y, yaw) in &[(0.05, -0.07, 2.5), (-0.1, 0.0, -3.0), (0.0, 0.12, 0.1)] {
            let pose = Pose2::new(x, y, yaw);
            let back = decode_pose(&pose_target(&pose));
            assert!((back.x - x).abs() < 1e-6 && (back.y - y).abs() < 1e-6);
            assert!((back.yaw - yaw).abs() < 1e-6);
        }
    }
}
