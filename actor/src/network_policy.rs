//! Acting with the TAP network (`tap-net`, the learner's own definition): incremental inference
//! over each environment's episode with a key/value cache, stochastic actions for training and
//! the distribution's mode for evaluation (TAP: the tanh of the mean), and the predictor's
//! output at every step.
//!
//! Until the first weights arrive (version 0) actions are uniformly random, which is how the
//! run's first `learning_starts` env steps are spent: the learner broadcasts no weights before.
//! New weights apply at once; an environment mid-episode keeps the keys and values its earlier
//! steps were given under the previous weights (its episode reports the older version).

use crate::env::{FieldData, Observation};
use crate::policy::{Policy, RandomPolicy};
use tap_net::nn::network::{BackboneCache, NetworkSpec, TapNetwork};
use tap_proto::Weights;
use tch::{nn, Device, Kind, Tensor};

/// How actions are chosen from the policy distribution (also the config's `eval.policy`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ActionMode {
    /// Sample (training; the official code's evaluation too).
    Stochastic,
    /// The mode, `tanh(mean)` for TAP (evaluation by default).
    #[default]
    Deterministic,
}

/// The network as a [`Policy`].
pub struct NetworkPolicy {
    vs: nn::VarStore,
    net: TapNetwork,
    cache: BackboneCache,
    mode: ActionMode,
    version: u64,
    random: RandomPolicy,
    device: Device,
    /// The last stochastic act's pre-squash samples.
    raw: Vec<f32>,
}

impl NetworkPolicy {
    /// A policy for `envs` environments; random actions until weights are applied.
    pub fn new(
        spec: NetworkSpec,
        envs: usize,
        mode: ActionMode,
        device: Device,
        seed: u64,
    ) -> Self {
        let vs = nn::VarStore::new(device);
        let net = TapNetwork::new(&vs, spec);
        let cache = net.cache(envs as i64, device);
        Self {
            vs,
            net,
            cache,
            mode,
            version: 0,
            random: RandomPolicy::with_seed(seed),
            device,
            raw: Vec::new(),
        }
    }

    fn field_tensors(&self, obs: &[Observation]) -> Vec<Tensor> {
        let n = obs.len() as i64;
        self.net
            .spec()
            .fields
            .iter()
            .enumerate()
            .map(|(k, field)| {
                let mut shape = vec![n];
                shape.extend_from_slice(&field.shape);
                // One copy of each env's row into a batch buffer (this runs every env step).
                let t = match &obs[0].fields[k] {
                    FieldData::F32(_) => {
                        let mut all = Vec::with_capacity(obs.len() * field.len() as usize);
                        for o in obs {
                            if let FieldData::F32(v) = &o.fields[k] {
                                all.extend_from_slice(v);
                            }
                        }
                        Tensor::from_slice(&all)
                    }
                    FieldData::U8(_) => {
                        let mut all = Vec::with_capacity(obs.len() * field.len() as usize);
                        for o in obs {
                            if let FieldData::U8(v) = &o.fields[k] {
                                all.extend_from_slice(v);
                            }
                        }
                        Tensor::from_slice(&all)
                    }
                };
                t.view(shape.as_slice()).to_device(self.device)
            })
            .collect()
    }
}

fn write_rows(t: &Tensor, out: &mut [f32]) {
    let values = Vec::<f32>::try_from(t.to_device(Device::Cpu).to_kind(Kind::Float).flatten(0, -1))
        .unwrap_or_default();
    out.copy_from_slice(&values[..out.len()]);
}

impl Policy for NetworkPolicy {
    fn version(&self) -> u64 {
        self.version
    }

    fn prediction_dim(&self) -> usize {
        self.net.spec().prediction_dim as usize
    }

    fn begin_episode(&mut self, env: usize) {
        self.cache.reset(env);
    }

    fn act(&mut self, obs: &[Observation], actions: &mut [f32], predictions: &mut [f32]) {
        let fields = self.field_tensors(obs);
        let h = self.net.step(&fields, &mut self.cache);
        let _guard = tch::no_grad_guard();
        write_rows(&self.net.predict(&h), predictions);
        if self.version == 0 {
            return self.random.act(obs, actions, &mut []);
        }
        let (mean, log_std) = self.net.policy(&h);
        let a = match self.mode {
            ActionMode::Stochastic => {
                let (u, a, _) = self.net.policy_kind().sample_raw(&mean, &log_std);
                self.raw.resize(actions.len(), 0.0);
                write_rows(&u, &mut self.raw);
                a
            }
            ActionMode::Deterministic => self.net.policy_kind().mode(&mean),
        };
        write_rows(&a, actions);
    }

    fn raw_actions(&self) -> Option<&[f32]> {
        (self.version > 0 && self.mode == ActionMode::Stochastic && !self.raw.is_empty())
            .then_some(self.raw.as_slice())
    }

    fn apply_weights(&mut self, weights: &Weights) -> Result<(), String> {
        TapNetwork::import_weights(&self.vs, self.net.spec(), weights)?;
        self.version = weights.version;
        Ok(())
    }
}
