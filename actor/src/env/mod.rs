//! The environment interface and batched stepping.
//!
//! Semantics follow ap-gym 0.5.0 (see `docs/reference/official-implementation.md`, "Active-perception API"): every episode
//! *terminates* at its step limit (no truncation); each observation carries `time_step`
//! (`t / step_limit * 2 - 1`); the reward an environment returns is its *base* reward only (the
//! motion penalty): the prediction loss is added by the learner at replay time with its current
//! predictor. [`VectorEnv`] auto-resets on the call *after* the terminating step, like gymnasium's
//! next-step auto-reset; that call's action is ignored and it yields no transition.

pub mod circle_square;
pub mod registry;
pub mod starstruck;
pub mod tactile;
pub mod tactile_mnist;
pub mod toolbox;

use rand_pcg::Pcg64;
use serde_json::Value;
use std::fmt;

/// The element type of one observation field.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum FieldKind {
    /// Real values.
    F32,
    /// 8-bit image values (0..=255 stands for 0..=1).
    U8,
}

/// One observation field: name, per-step shape, element type.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct FieldSpec {
    /// Name, e.g. `glimpse`.
    pub name: String,
    /// Per-step shape, e.g. `[5, 5, 1]`.
    pub shape: Vec<usize>,
    /// Element type.
    pub kind: FieldKind,
}

impl FieldSpec {
    /// Values per step.
    pub fn len(&self) -> usize {
        self.shape.iter().product()
    }

    /// Whether the field holds no value (never true for a real task).
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// What the agent must predict, and which loss scores it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum PredictionSpec {
    /// Logits over `num_classes` classes; cross-entropy.
    Classification {
        /// Number of classes.
        num_classes: usize,
    },
    /// `dim` real values; mean squared error.
    Regression {
        /// Number of values.
        dim: usize,
        /// The standard deviation a blind guess faces in every value (the spread of the
        /// targets over the task's start states), which scales the normalised loss.
        target_std: f64,
    },
}

impl PredictionSpec {
    /// Values the predictor outputs.
    pub fn dim(&self) -> usize {
        match *self {
            PredictionSpec::Classification { num_classes } => num_classes,
            PredictionSpec::Regression { dim, .. } => dim,
        }
    }

    /// The expected loss of a blind guess, which the normalised loss divides by
    /// (`docs/reference/official-implementation.md`, "Loss scaling"; ap-gym's
    /// `LossFn.normalized`, lower bound 0): `ln K` for the cross-entropy over K classes,
    /// `mean(target_std^2)` for the mean squared error.
    pub fn blind_guess_loss(&self) -> f64 {
        match *self {
            PredictionSpec::Classification { num_classes } => (num_classes as f64).ln(),
            PredictionSpec::Regression { target_std, .. } => target_std * target_std,
        }
    }
}

/// Which data an environment draws episodes from.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Split {
    /// Training data.
    Train,
    /// Held-out evaluation data (never mixed with training data where the task has a split).
    Eval,
}

impl Split {
    /// `train` or `eval`, as episode descriptions name it.
    pub fn name(self) -> &'static str {
        match self {
            Split::Train => "train",
            Split::Eval => "eval",
        }
    }
}

/// Everything a learner or actor needs to know about a task.
#[derive(Clone, Debug, PartialEq)]
pub struct EnvSpec {
    /// Task id, e.g. `circle-square`.
    pub task: String,
    /// Observation fields, in the fixed key order the network concatenates them in.
    pub observation: Vec<FieldSpec>,
    /// Control action values, each in [-1, 1].
    pub action_dim: usize,
    /// The prediction and its loss.
    pub prediction: PredictionSpec,
    /// Steps per episode (every episode terminates there).
    pub step_limit: u32,
}

/// One field's values for one step.
#[derive(Clone, Debug, PartialEq)]
pub enum FieldData {
    /// Real values.
    F32(Vec<f32>),
    /// 8-bit values.
    U8(Vec<u8>),
}

/// One observation: a buffer per field, in the spec's order, written in place by the env.
#[derive(Clone, Debug, PartialEq)]
pub struct Observation {
    /// Field buffers.
    pub fields: Vec<FieldData>,
}

impl Observation {
    /// A zeroed observation shaped by `spec`.
    pub fn zeros(spec: &EnvSpec) -> Self {
        let fields = spec
            .observation
            .iter()
            .map(|f| match f.kind {
                FieldKind::F32 => FieldData::F32(vec![0.0; f.len()]),
                FieldKind::U8 => FieldData::U8(vec![0; f.len()]),
            })
            .collect();
        Self { fields }
    }

    /// The f32 buffer of field `i` (panics if it is a u8 field: an env bug, not input).
    pub fn f32_mut(&mut self, i: usize) -> &mut [f32] {
        match &mut self.fields[i] {
            FieldData::F32(v) => v,
            FieldData::U8(_) => panic!("field {i} is not f32"),
        }
    }

    /// The u8 buffer of field `i` (panics if it is an f32 field: an env bug, not input).
    pub fn u8_mut(&mut self, i: usize) -> &mut [u8] {
        match &mut self.fields[i] {
            FieldData::U8(v) => v,
            FieldData::F32(_) => panic!("field {i} is not u8"),
        }
    }
}

/// The prediction target a step's prediction is scored against.
#[derive(Clone, Debug, PartialEq)]
pub enum Target {
    /// A class label.
    Class(u32),
    /// Regression values.
    Values(Vec<f32>),
}

/// What one step returned.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StepResult {
    /// The base reward (motion penalty).
    pub base_reward: f32,
    /// Whether the episode ended with this step.
    pub terminated: bool,
}

/// Why an environment refused a request.
#[derive(Debug, Clone, PartialEq)]
pub struct EnvError(pub String);

impl fmt::Display for EnvError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::error::Error for EnvError {}

/// One environment instance: one episode at a time.
pub trait Environment: Send {
    /// The task's spec (constant for the instance's lifetime).
    fn spec(&self) -> &EnvSpec;

    /// Starts a random episode of this instance's split and writes `o_0`.
    fn reset(&mut self, rng: &mut Pcg64, obs: &mut Observation);

    /// Starts the episode that `episode` describes (the task's own JSON form, as printed by
    /// [`Environment::episode`]) and writes `o_0`; this is how runs are reproduced.
    fn reset_to(&mut self, episode: &Value, obs: &mut Observation) -> Result<(), EnvError>;

    /// The current episode's description, accepted back by [`Environment::reset_to`].
    fn episode(&self) -> Value;

    /// The scene from above, for drawings (`tap render`): surface heights (m) over the whole
    /// plate on `side x side` pixels (row 0 at +y), and the plate's side (m). `None` for tasks
    /// without a plate.
    fn plate_view(&self, _side: usize) -> Option<(crate::sensor::image::Image, f64)> {
        None
    }

    /// Where the sensor is on the plate (m), for drawings; `None` for tasks without a sensor.
    fn sensor_xy(&self) -> Option<[f64; 2]> {
        None
    }

    /// Applies control action `action` (`action_dim` values), writes `o_{t+1}` and the target
    /// the step's prediction is scored against.
    fn step(
        &mut self,
        rng: &mut Pcg64,
        action: &[f32],
        obs: &mut Observation,
        target: &mut Target,
    ) -> StepResult;
}

/// What happened to one environment of a [`VectorEnv`] in one call.
#[derive(Clone, Debug, PartialEq)]
pub enum EnvEvent {
    /// The environment started a new episode; its observation is `o_0`, no transition happened.
    Reset,
    /// A transition happened; the observation is `o_{t+1}`.
    Transition {
        /// The step's result.
        result: StepResult,
        /// The target of this step's prediction.
        target: Target,
    },
}

/// N environments of one task stepped together, with next-step auto-reset.
pub struct VectorEnv {
    envs: Vec<Box<dyn Environment>>,
    rngs: Vec<Pcg64>,
    obs: Vec<Observation>,
    events: Vec<EnvEvent>,
    needs_reset: Vec<bool>,
    spec: EnvSpec,
}

impl VectorEnv {
    /// Wraps `envs` (at least one, all of the same task); env `i` draws from its own random
    /// stream `(seed, i)`, so a run is reproducible from its seed.
    pub fn new(envs: Vec<Box<dyn Environment>>, seed: u64) -> Result<Self, EnvError> {
        let spec = envs
            .first()
            .ok_or_else(|| EnvError("a VectorEnv needs at least one environment".into()))?
            .spec()
            .clone();
        if envs.iter().any(|e| *e.spec() != spec) {
            return Err(EnvError(
                "all environments of a VectorEnv must share a spec".into(),
            ));
        }
        let n = envs.len();
        let rngs = (0..n)
            .map(|i| Pcg64::new(0xcafe_f00d_d15e_a5e5_u128 ^ u128::from(seed), i as u128))
            .collect();
        let obs = (0..n).map(|_| Observation::zeros(&spec)).collect();
        Ok(Self {
            envs,
            rngs,
            obs,
            events: vec![EnvEvent::Reset; n],
            needs_reset: vec![true; n],
            spec,
        })
    }

    /// The task's spec.
    pub fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    /// Number of environments.
    pub fn len(&self) -> usize {
        self.envs.len()
    }

    /// Whether there are none (never: construction requires one).
    pub fn is_empty(&self) -> bool {
        self.envs.is_empty()
    }

    /// Current observations, one per environment.
    pub fn observations(&self) -> &[Observation] {
        &self.obs
    }

    /// The episode description of environment `i` (see [`Environment::episode`]).
    pub fn episode(&self, i: usize) -> Value {
        self.envs[i].episode()
    }

    /// Environment `i`'s scene from above (see [`Environment::plate_view`]).
    pub fn plate_view(&self, i: usize, side: usize) -> Option<(crate::sensor::image::Image, f64)> {
        self.envs[i].plate_view(side)
    }

    /// Environment `i`'s sensor position (see [`Environment::sensor_xy`]).
    pub fn sensor_xy(&self, i: usize) -> Option<[f64; 2]> {
        self.envs[i].sensor_xy()
    }

    /// Resets every environment; all events become [`EnvEvent::Reset`].
    pub fn reset(&mut self) -> &[EnvEvent] {
        for i in 0..self.envs.len() {
            self.envs[i].reset(&mut self.rngs[i], &mut self.obs[i]);
            self.events[i] = EnvEvent::Reset;
            self.needs_reset[i] = false;
        }
        &self.events
    }

    /// Steps every environment with its row of `actions` (`len() * action_dim` values).
    /// An environment whose episode ended in the previous call resets instead and ignores its row.
    pub fn step(&mut self, actions: &[f32]) -> &[EnvEvent] {
        let a = self.spec.action_dim;
        assert_eq!(actions.len(), self.envs.len() * a, "one action row per env");
        for i in 0..self.envs.len() {
            if self.needs_reset[i] {
                self.envs[i].reset(&mut self.rngs[i], &mut self.obs[i]);
                self.events[i] = EnvEvent::Reset;
                self.needs_reset[i] = false;
                continue;
            }
            let mut target = match std::mem::replace(&mut self.events[i], EnvEvent::Reset) {
                EnvEvent::Transition { target, .. } => target,
                EnvEvent::Reset => Target::Class(0),
            };
            let result = self.envs[i].step(
                &mut self.rngs[i],
                &actions[i * a..(i + 1) * a],
                &mut self.obs[i],
                &mut target,
            );
            self.needs_reset[i] = result.terminated;
            self.events[i] = EnvEvent::Transition { result, target };
        }
        &self.events
    }
}
