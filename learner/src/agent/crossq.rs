//! TAP-CrossQ: no target networks; the critic runs once, in train mode, on the concatenation of
//! the current and the next state-action pairs, so batch normalisation sees both (the module doc
//! of `agent`; `docs/reference/official-implementation.md`, "CrossQ variant").

use super::soft_actor_critic::SoftActorCritic;
use super::{AgentConfig, Metrics, Model, Update};
use crate::batch::EpisodeBatch;
use crate::flat::FlatParams;
use std::collections::HashMap;
use tap_net::nn::network::NetworkSpec;
use tch::{nn, Tensor};

/// TAP-CrossQ's state.
pub(super) struct CrossQ {
    sac: SoftActorCritic,
}

impl CrossQ {
    /// The optimisers over the online network `vs`.
    pub(super) fn new(
        vs: &nn::VarStore,
        flat: &FlatParams,
        spec: &NetworkSpec,
        config: &AgentConfig,
    ) -> Self {
        Self {
            sac: SoftActorCritic::new(vs, flat, spec, config),
        }
    }
}

impl Update for CrossQ {
    fn update(
        &mut self,
        mut model: Model<'_>,
        batch: &EpisodeBatch,
        progress: f64,
        updates: u64,
    ) -> Metrics {
        let mut metrics = self.sac.critic_step(&mut model, batch, progress, None);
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
        self.sac.state(out);
    }

    fn load_state(&mut self, saved: &HashMap<String, Tensor>) -> Result<(), String> {
        self.sac.load_state(saved)
    }
}
