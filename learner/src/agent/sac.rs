//! TAP-SAC: a Polyak-averaged target network (tau 0.005) with Batch Renormalization in the
//! critics (the module doc of `agent`; `docs/reference/official-implementation.md`, "SAC
//! variant").

use super::soft_actor_critic::{SoftActorCritic, Target};
use super::{load_var_store, AgentConfig, Metrics, Model, Update};
use crate::batch::EpisodeBatch;
use crate::flat::FlatParams;
use std::collections::HashMap;
use tap_net::nn::network::NetworkSpec;
use tch::{nn, Tensor};

/// TAP-SAC's state: the soft actor-critic's and the target network.
pub(super) struct Sac {
    target: Target,
    sac: SoftActorCritic,
}

impl Sac {
    /// The target network, a copy of the online network `vs`, and the optimisers.
    pub(super) fn new(
        vs: &nn::VarStore,
        flat: &FlatParams,
        spec: &NetworkSpec,
        config: &AgentConfig,
    ) -> Self {
        // The target is made before anything else draws from libtorch's generator, so a seed
        // gives the same network and target as it always did.
        let target = Target::new(vs, spec);
        Self {
            target,
            sac: SoftActorCritic::new(vs, flat, spec, config),
        }
    }
}

impl Update for Sac {
    fn update(
        &mut self,
        mut model: Model<'_>,
        batch: &EpisodeBatch,
        progress: f64,
        updates: u64,
    ) -> Metrics {
        let mut metrics = self
            .sac
            .critic_step(&mut model, batch, progress, Some(&mut self.target));
        self.sac
            .actor_steps(&mut model, batch, progress, updates, &mut metrics);
        metrics
    }

    fn actor_updates(&self) -> u64 {
        self.sac.actor_updates
    }

    fn set_actor_updates(&mut self, count: u64) {
        self.sac.actor_updates = count;
    }

    fn alpha(&self) -> Option<f64> {
        Some(self.sac.alpha())
    }

    fn state(&self, out: &mut Vec<(String, Tensor)>) {
        out.extend(
            self.target
                .vs
                .variables()
                .into_iter()
                .map(|(k, v)| (format!("target.{k}"), v)),
        );
        self.sac.state(out);
    }

    fn load_state(&mut self, saved: &HashMap<String, Tensor>) -> Result<(), String> {
        load_var_store(&self.target.vs, "target", saved)?;
        self.sac.load_state(saved)
    }
}
