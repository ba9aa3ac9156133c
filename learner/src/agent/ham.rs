//! HAM, the Haptic Attention Model (Fleer et al. 2020; `docs/reference/official-implementation.md` "HAM baseline"; the official
//! code's `ham.py` and `config/algorithm/ham.yaml`): one gradient step per batch of fresh whole
//! episodes.
//!
//! With `h_t` the LSTM's features over the glimpse network, `p_t` the classifier's output after
//! `o_t`, `u_t` the location policy's recorded sample and `b_t` the learned baseline on `sg(h_t)`:
//! ```text
//! r_t = base_reward_t + [t = T - 1] 1[argmax p_{T-1} = y]        (reward 1 for a right final prediction)
//! G_t = sum_{k >= t} gamma^(k - t) r_k
//! L   = mean_t -log p_t(y) + beta mean_t -sg(G_t - b_t) log pi(u_t | h_t) + c_v mean_t (G_t - b_t)^2
//! ```
//! beta 0.4 (the "hybrid loss" weight), `c_v` 1, SGD with Nesterov momentum 0.9 and a learning
//! rate decaying exponentially from 8e-4 to 3.7358e-4 (`agent.lr_schedule`). As in the official
//! code the baseline regresses the reward-to-go, not the immediate reward, and classifier,
//! policy and baseline share one LSTM (its `lstm` agent config: `model_config: [l1, l1, l1]`);
//! here the baseline sees stop-gradient features, as in RAM, so its regression does not shape
//! them.
//! The final prediction is the one the actor made in the environment when the batch carries the
//! actors' predictions (always, from `tap actor`), else the current classifier's.

use super::{
    insert_accuracies, masked_mean, prediction_loss, raw_actions, AgentConfig, Metrics, Model,
    Update,
};
use crate::batch::{BatchTargets, EpisodeBatch};
use crate::flat::FlatParams;
use crate::on_policy::{reinforce_with_baseline, reward_to_go};
use crate::optim::Sgd;
use std::collections::HashMap;
use tch::{nn, Kind, Tensor};

/// HAM's hyperparameters; the defaults are the official `config/algorithm/ham.yaml` and
/// `config/optimizer/ham.yaml`.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct HamConfig {
    /// Weight of the REINFORCE term against the classifier's loss.
    pub beta: f64,
    /// Weight of the baseline's regression loss.
    pub value_coef: f64,
    /// SGD momentum.
    pub momentum: f64,
    /// Nesterov momentum.
    pub nesterov: bool,
}

impl Default for HamConfig {
    fn default() -> Self {
        Self {
            beta: 0.4,
            value_coef: 1.0,
            momentum: 0.9,
            nesterov: true,
        }
    }
}

/// `r_t`: the base rewards plus 1 at each episode's last valid step where `final_predictions`
/// (`[B, T, K]` logits) name the label there.
pub fn final_correct_rewards(
    base_rewards: &Tensor,
    final_predictions: &Tensor,
    labels: &Tensor,
    valid: &Tensor,
) -> (Tensor, Tensor) {
    let _guard = tch::no_grad_guard();
    let last = (valid.sum_dim_intlist(1, false, Kind::Int64) - 1).clamp_min(0);
    let at_last = |x: &Tensor| x.gather(1, &last.unsqueeze(1), false).squeeze_dim(1);
    let predicted = final_predictions.argmax(-1, false);
    let correct = at_last(&predicted)
        .eq_tensor(&at_last(labels))
        .to_kind(Kind::Float);
    let bonus = base_rewards
        .zeros_like()
        .scatter(1, &last.unsqueeze(1), &correct.unsqueeze(1));
    (base_rewards + bonus * valid, correct)
}

/// HAM's state: the baseline on the shared LSTM and one SGD optimiser over every parameter.
pub(super) struct Ham {
    value_head: nn::Linear,
    opt: Sgd,
}

impl Ham {
    /// The optimiser over all of `flat`, which holds `value_head` among the critic group.
    pub(super) fn new(value_head: nn::Linear, flat: &FlatParams, config: &AgentConfig) -> Self {
        let (values, grads) = flat.span(0, 2);
        Self {
            value_head,
            opt: Sgd::new(values, grads, config.ham.momentum, config.ham.nesterov),
        }
    }
}

impl Update for Ham {
    /// One HAM step on a batch of fresh episodes.
    fn update(
        &mut self,
        model: Model<'_>,
        batch: &EpisodeBatch,
        progress: f64,
        _updates: u64,
    ) -> Metrics {
        let config = model.config;
        let cfg = config.ham;
        let t = batch.steps();
        let valid = &batch.valid;
        let BatchTargets::Class(labels) = &batch.targets else {
            panic!("HAM rewards right classifications; the configuration refuses other tasks");
        };
        let u = raw_actions(model.net, batch);
        let h = model.net.features(&batch.fields, true).narrow(1, 0, t);
        let pred = model.net.predict(&h);
        let acted = match &batch.actor_predictions {
            Some(p) => p.shallow_clone(),
            None => pred.detach(),
        };
        let (rewards, correct) = final_correct_rewards(&batch.base_rewards, &acted, labels, valid);
        let returns = reward_to_go(&rewards, valid, config.gamma);
        let (mean, log_std) = model.net.policy(&h);
        let log_prob = model.net.policy_kind().log_prob(&mean, &log_std, &u);
        let baseline = h.detach().apply(&self.value_head).squeeze_dim(-1);
        let (policy_loss, baseline_loss) =
            reinforce_with_baseline(&log_prob, &returns, &baseline, valid);
        let divisor = config.loss_divisor();
        let step_loss = prediction_loss(&pred, &batch.targets, divisor);
        let pred_loss = masked_mean(&step_loss, valid);
        let loss = config.prediction_loss_weight * &pred_loss
            + cfg.beta * &policy_loss
            + cfg.value_coef * &baseline_loss;
        model.flat.zero_grad();
        loss.backward();
        let lr = config.lr(config.lr_actor, progress);
        self.opt.step(lr);
        let mut m = Metrics::new();
        m.insert("losses/actor", policy_loss.double_value(&[]));
        m.insert("losses/value", baseline_loss.double_value(&[]));
        m.insert("losses/prediction", pred_loss.double_value(&[]));
        m.insert(
            "charts/entropy",
            (-masked_mean(&log_prob.detach(), valid)).double_value(&[]),
        );
        m.insert("charts/lr_actor", lr);
        m.insert("values/v", masked_mean(&returns, valid).double_value(&[]));
        m.insert(
            "train/final_correct",
            correct.mean(Kind::Float).double_value(&[]),
        );
        insert_accuracies(&mut m, &pred, &step_loss, divisor, &batch.targets, valid);
        m
    }

    fn state(&self, out: &mut Vec<(String, Tensor)>) {
        out.extend(self.opt.state("opt.ham"));
    }

    fn load_state(&mut self, saved: &HashMap<String, Tensor>) -> Result<(), String> {
        self.opt.load_state("opt.ham", saved)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_a_right_final_prediction_is_rewarded() {
        // Two episodes, three steps; the second is two steps long.
        let base = Tensor::from_slice(&[-0.1f32, -0.1, -0.1, -0.2, -0.2, 0.0]).view([2, 3]);
        let valid = Tensor::from_slice(&[1f32, 1., 1., 1., 1., 0.]).view([2, 3]);
        let labels = Tensor::from_slice(&[1i64, 1, 1, 0, 0, 0]).view([2, 3]);
        // Episode 0 predicts class 1 at its last step (right), class 0 before (wrong, no
        // matter); episode 1 predicts class 1 at its last valid step (wrong).
        let logits = Tensor::from_slice(&[
            1f32, 0., 1., 0., 0., 1., //
            1., 0., 0., 1., 1., 0.,
        ])
        .view([2, 3, 2]);
        let (r, correct) = final_correct_rewards(&base, &logits, &labels, &valid);
        let r = Vec::<f32>::try_from(r.flatten(0, -1)).unwrap();
        let want = [-0.1f32, -0.1, 0.9, -0.2, -0.2, 0.0];
        for (g, w) in r.iter().zip(want) {
            assert!((g - w).abs() < 1e-6, "{r:?}");
        }
        assert_eq!(Vec::<f32>::try_from(correct).unwrap(), [1.0, 0.0]);
    }
}
