//! TAP-RND: random actions, and perception trained alone, as the official `random_act` settings
//! do (`disable_critic_update`, actor-loss coefficient `a_coef = 0`, no target networks): each
//! round of actor updates is
//! ```text
//! L_RND = w_pred mean_t l_t
//! ```
//! through the actor optimiser, on the actor updates' schedule. There is no critic, no policy
//! term and no temperature.

use super::backbone_halves::BackboneHalves;
use super::second_thread::SecondThread;
use super::{
    actor_schedule, insert_accuracies, masked_mean, prediction_loss, AgentConfig, Metrics, Model,
    Update,
};
use crate::batch::EpisodeBatch;
use crate::flat::FlatParams;
use crate::optim::AdamW;
use std::collections::HashMap;
use tch::Tensor;

/// TAP-RND's state: the actor optimiser over encoder, backbone, actor head and predictor.
pub(super) struct Rnd {
    actor_opt: AdamW,
    /// Where the backbone's passes run (`agent.parallel_backbone`).
    backbone: BackboneHalves,
    actor_updates: u64,
}

impl Rnd {
    /// The actor optimiser over the actor groups of `flat`.
    pub(super) fn new(flat: &FlatParams, config: &AgentConfig) -> Self {
        let (values, grads) = flat.span(1, 2);
        Self {
            actor_opt: AdamW::new(values, grads, config.optimiser()),
            backbone: BackboneHalves::new(
                SecondThread::new(config.parallel_backbone),
                config.parallel_backbone,
            )
            .by_hand(config.by_hand()),
            actor_updates: 0,
        }
    }

    /// TAP-RND's actor step: `L_RND = w_pred mean_t l_t` (the official actor loss with
    /// `a_coef = 0`: the policy and entropy terms, and so the critic and the temperature, drop
    /// out), through the actor optimiser, so the encoder, backbone and predictor learn from
    /// the prediction loss only.
    fn prediction_step(
        &mut self,
        model: &mut Model<'_>,
        batch: &EpisodeBatch,
        progress: f64,
    ) -> Metrics {
        let config = model.config;
        let features = self.backbone.features(model.net, &batch.fields, true);
        let h = features.joint();
        let pred = model.net.predict(&h.narrow(1, 0, batch.steps()));
        let divisor = config.loss_divisor();
        let pred_loss = prediction_loss(&pred, &batch.targets, divisor);
        let pred_term = masked_mean(&pred_loss, &batch.valid);
        let loss = &pred_term * config.prediction_loss_weight;
        model.flat.zero_grad();
        loss.backward();
        self.backbone.backward(model.net, features);
        let lr = config.lr(config.lr_actor, progress);
        self.actor_opt.step(lr);
        let mut m = Metrics::new();
        m.insert("losses/prediction", pred_term.double_value(&[]));
        m.insert("charts/lr_actor", lr);
        insert_accuracies(
            &mut m,
            &pred,
            &pred_loss,
            divisor,
            &batch.targets,
            &batch.valid,
        );
        m
    }
}

impl Update for Rnd {
    fn update(
        &mut self,
        mut model: Model<'_>,
        batch: &EpisodeBatch,
        progress: f64,
        updates: u64,
    ) -> Metrics {
        let mut metrics = Metrics::new();
        for _ in 0..actor_schedule(model.config, updates) {
            metrics.extend(self.prediction_step(&mut model, batch, progress));
            self.actor_updates += 1;
        }
        metrics
    }

    fn actor_updates(&self) -> u64 {
        self.actor_updates
    }

    fn set_actor_updates(&mut self, count: u64) {
        self.actor_updates = count;
    }

    fn state(&self, out: &mut Vec<(String, Tensor)>) {
        out.extend(self.actor_opt.state("opt.actor"));
    }

    fn load_state(&mut self, saved: &HashMap<String, Tensor>) -> Result<(), String> {
        self.actor_opt.load_state("opt.actor", saved)
    }
}
