//! The interface the acting loop queries for actions, and the uniform-random policy.
//!
//! Call order, per [`crate::env::VectorEnv`] call: [`Policy::begin_episode`] for every env that
//! just reset, then one [`Policy::act`] for all envs. A policy that keeps per-episode state (a
//! transformer's key/value cache) feeds each env's newest observation once, so acting over an
//! episode costs one step's worth of compute per step, not the whole history again.

use crate::env::{EnvSpec, Observation};
use rand::Rng;
use rand_pcg::Pcg64;
use tap_proto::Weights;

/// Chooses actions (and predictions) for a batch of environments.
pub trait Policy: Send {
    /// Version of the weights in use (0: none, e.g. random actions).
    fn version(&self) -> u64;

    /// Values per prediction this policy outputs (0: it makes none).
    fn prediction_dim(&self) -> usize;

    /// Env `env` started a new episode.
    fn begin_episode(&mut self, env: usize);

    /// Writes one row of `action_dim` actions per env (each in [-1, 1]) and, if
    /// `prediction_dim() > 0`, one row of predictions per env.
    fn act(&mut self, obs: &[Observation], actions: &mut [f32], predictions: &mut [f32]);

    /// Switches to `weights`; refuses weights of another architecture.
    fn apply_weights(&mut self, weights: &Weights) -> Result<(), String>;

    /// The pre-squash samples `u` (`actions = tanh(u)`) of the last [`Policy::act`], one row per
    /// environment, when the policy is a stochastic tanh-Gaussian; on-policy learners need them.
    fn raw_actions(&self) -> Option<&[f32]> {
        None
    }
}

/// Uniform random actions in [-1, 1]^d; used until a learned policy exists (and by TAP-RND).
pub struct RandomPolicy {
    rng: Pcg64,
}

impl RandomPolicy {
    /// A random policy for `spec`, reproducible from `seed`.
    pub fn new(_spec: &EnvSpec, seed: u64) -> Self {
        Self::with_seed(seed)
    }

    /// A random policy reproducible from `seed`.
    pub fn with_seed(seed: u64) -> Self {
        Self {
            rng: Pcg64::new(0x5eed_0000_u128 ^ u128::from(seed), 0x0ac7),
        }
    }
}

impl Policy for RandomPolicy {
    fn version(&self) -> u64 {
        0
    }

    fn prediction_dim(&self) -> usize {
        0
    }

    fn begin_episode(&mut self, _env: usize) {}

    fn act(&mut self, _obs: &[Observation], actions: &mut [f32], _predictions: &mut [f32]) {
        for a in actions.iter_mut() {
            *a = self.rng.gen_range(-1.0..=1.0);
        }
    }

    fn apply_weights(&mut self, weights: &Weights) -> Result<(), String> {
        Err(format!(
            "the random policy has no parameters; weights v{} ({}) are not used",
            weights.version, weights.architecture
        ))
    }
}
