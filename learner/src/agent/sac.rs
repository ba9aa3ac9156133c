//! TAP-SAC: a Polyak-averaged target network (tau 0.005) with Batch Renormalization in the
//! critics (the module doc of `agent`; `docs/reference/official-implementation.md`, "SAC
//! variant").

use super::load_var_store;
use super::soft_actor_critic::{Bootstrap, SoftActorCriticUpdate, Target};
use std::collections::HashMap;
use tch::Tensor;

/// TAP-SAC: the soft actor-critic bootstrapping from its target network.
pub(super) type Sac = SoftActorCriticUpdate<Target>;

impl Bootstrap for Target {
    fn target(&mut self) -> Option<&mut Target> {
        Some(self)
    }

    fn state(&self, out: &mut Vec<(String, Tensor)>) {
        out.extend(
            self.vs()
                .variables()
                .into_iter()
                .map(|(k, v)| (format!("target.{k}"), v)),
        );
    }

    fn load_state(&mut self, saved: &HashMap<String, Tensor>) -> Result<(), String> {
        load_var_store(self.vs(), "target", saved)
    }
}
