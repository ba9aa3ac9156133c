//! TAP-CrossQ: no target networks; the critic runs once, in train mode, on the concatenation of
//! the current and the next state-action pairs, so batch normalisation sees both (the module doc
//! of `agent`; `docs/reference/official-implementation.md`, "CrossQ variant").

use super::soft_actor_critic::{Bootstrap, SoftActorCriticUpdate, Target};
use std::collections::HashMap;
use tch::Tensor;

/// TAP-CrossQ: the soft actor-critic bootstrapping from its own critic.
pub(super) type CrossQ = SoftActorCriticUpdate<NoTarget>;

/// CrossQ has no target network: its critic step's joint pass bootstraps from the online critic.
pub(super) struct NoTarget;

impl Bootstrap for NoTarget {
    fn target(&mut self) -> Option<&mut Target> {
        None
    }

    fn state(&self, _out: &mut Vec<(String, Tensor)>) {}

    fn load_state(&mut self, _saved: &HashMap<String, Tensor>) -> Result<(), String> {
        Ok(())
    }
}
