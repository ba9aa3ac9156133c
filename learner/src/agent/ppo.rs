//! PPO-TAP (and PPO-LSTM): one iteration of the clipped objective on a batch of fresh whole
//! episodes, the prediction loss trained jointly (the paper's Appendix A.1 comparison system).

use super::{
    insert_accuracies, masked_mean, prediction_loss, raw_actions, recompute_rewards, AgentConfig,
    Metrics, Model, Update,
};
use crate::batch::EpisodeBatch;
use crate::flat::FlatParams;
use crate::optim::AdamW;
use std::collections::HashMap;
use tap_net::nn::tanh_gaussian::base_entropy;
use tch::{nn, Device, Kind, Tensor};

/// PPO's hyperparameters; the defaults are the official code's `config/algorithm/ppo.yaml`
/// (clip 0.2, lambda 0.95, policy 1, value 0.5, entropy 0.01, clipped value loss, gradient norm
/// 0.5). Its CircleSquare experiments override most of them with tuned values
/// (`configs/circle_square_ppo.toml`).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PpoConfig {
    /// The surrogate's clip range epsilon.
    pub clip: f64,
    /// GAE's lambda.
    pub gae_lambda: f64,
    /// Passes over each batch of fresh episodes.
    pub epochs: u64,
    /// Episodes per minibatch (0: the whole batch); each pass shuffles the episodes.
    pub minibatch_episodes: u32,
    /// Clip the value loss around the old values as PPO's paper does (the reference's
    /// `clip_vloss`).
    pub clip_value_loss: bool,
    /// Weight of the clipped surrogate (the reference's `pg_coef`).
    pub policy_coef: f64,
    /// Weight of the value loss.
    pub value_coef: f64,
    /// Weight of the entropy bonus (the pre-squash Gaussian's entropy).
    pub entropy_coef: f64,
    /// Global gradient-norm clip.
    pub max_grad_norm: f64,
}

impl Default for PpoConfig {
    fn default() -> Self {
        Self {
            clip: 0.2,
            gae_lambda: 0.95,
            epochs: 4,
            minibatch_episodes: 0,
            clip_value_loss: true,
            policy_coef: 1.0,
            value_coef: 0.5,
            entropy_coef: 0.01,
            max_grad_norm: 0.5,
        }
    }
}

/// PPO's state: the value head on the shared backbone and one optimiser over every parameter.
pub(super) struct Ppo {
    value_head: nn::Linear,
    opt: AdamW,
}

impl Ppo {
    /// The optimiser over all of `flat`, which holds `value_head` among the critic group.
    pub(super) fn new(value_head: nn::Linear, flat: &FlatParams, config: &AgentConfig) -> Self {
        let (values, grads) = flat.span(0, 2);
        Self {
            value_head,
            opt: AdamW::new(values, grads, config.adamw),
        }
    }

    /// One PPO-TAP iteration on a batch of fresh whole episodes (acted with the current
    /// parameters; the replay's fifo mode guarantees it). With `h` the backbone features,
    /// `r_t = base_reward_t - sg(l_t)` as in TAP, advantages by GAE on the value head
    /// (`crate::on_policy`), then `epochs` passes over shuffled minibatches of episodes, each
    /// step on
    /// ```text
    /// L = c_pg L_clip(pi / pi_old, A) + c_v L_value - c_e H(N(mean, std)) + w_pred mean_t l_t
    /// ```
    /// where `pi_old` and `V_old` are this batch's values under the parameters before the first
    /// step (evaluation mode, as the actors act), on the actors' pre-squash samples.
    fn iteration(&mut self, model: &mut Model<'_>, batch: &EpisodeBatch, progress: f64) -> Metrics {
        let config = model.config;
        let cfg = config.ppo;
        let t = batch.steps();
        let valid = &batch.valid;
        let u = raw_actions(model.net, batch);
        let value_head = &self.value_head;
        let (old_log_prob, old_values, advantages, returns) = tch::no_grad(|| {
            let h = model.net.features(&batch.fields, false);
            let h_now = h.narrow(1, 0, t);
            let (mean, log_std) = model.net.policy(&h_now);
            let old_log_prob = model.net.policy_kind().log_prob(&mean, &log_std, &u);
            let v = h.apply(value_head).squeeze_dim(-1);
            let pred_loss = prediction_loss(
                &model.net.predict(&h_now),
                &batch.targets,
                config.loss_divisor(),
            );
            let rewards = recompute_rewards(&batch.base_rewards, &pred_loss);
            // The value after the last step: 0 if the episode terminated, else V(o_T).
            let last = (valid.sum_dim_intlist(1, false, Kind::Int64) - 1).clamp_min(0);
            let done = batch
                .terminated
                .gather(1, &last.unsqueeze(1), false)
                .squeeze_dim(1);
            let v_end = v.gather(1, &(last + 1).unsqueeze(1), false).squeeze_dim(1);
            let bootstrap = v_end * (1.0 - done);
            let (adv, ret) = crate::on_policy::gae(
                &rewards,
                &v.narrow(1, 0, t),
                valid,
                &bootstrap,
                config.gamma,
                cfg.gae_lambda,
            );
            let adv = crate::on_policy::normalize_advantages(&adv, valid);
            (old_log_prob, v.narrow(1, 0, t), adv, ret)
        });
        let lr = config.lr(config.lr_actor, progress);
        let b = batch.len();
        let per = match cfg.minibatch_episodes {
            0 => b,
            n => i64::from(n).min(b),
        };
        let mut m = Metrics::new();
        for _ in 0..cfg.epochs.max(1) {
            let order = Tensor::randperm(b, (Kind::Int64, Device::Cpu));
            let mut start = 0;
            while start < b {
                let index = order.narrow(0, start, per.min(b - start));
                start += per;
                let pick = |x: &Tensor| x.index_select(0, &index.to_device(x.device()));
                let mb = batch.select(&index);
                m = self.step(
                    model,
                    &mb,
                    (&pick(&u), &pick(&old_log_prob), &pick(&old_values)),
                    (&pick(&advantages), &pick(&returns)),
                    lr,
                );
            }
        }
        m.insert("charts/lr_actor", lr);
        m.insert("values/v", masked_mean(&returns, valid).double_value(&[]));
        m
    }

    /// One gradient step of [`Ppo::iteration`] on a minibatch of its episodes, with their
    /// pre-squash actions, old log-probabilities and values, advantages and returns.
    fn step(
        &mut self,
        model: &mut Model<'_>,
        batch: &EpisodeBatch,
        (u, old_log_prob, old_values): (&Tensor, &Tensor, &Tensor),
        (advantages, returns): (&Tensor, &Tensor),
        lr: f64,
    ) -> Metrics {
        let config = model.config;
        let cfg = config.ppo;
        let t = batch.steps();
        let valid = &batch.valid;
        let h = model.net.features(&batch.fields, true);
        let h_now = h.narrow(1, 0, t);
        let (mean, log_std) = model.net.policy(&h_now);
        let log_prob = model.net.policy_kind().log_prob(&mean, &log_std, u);
        let policy_loss = crate::on_policy::clipped_surrogate_loss(
            &log_prob,
            old_log_prob,
            advantages,
            cfg.clip,
            valid,
        );
        let v = h_now.apply(&self.value_head).squeeze_dim(-1);
        let value_loss = if cfg.clip_value_loss {
            crate::on_policy::clipped_value_loss(&v, old_values, returns, cfg.clip, valid)
        } else {
            crate::on_policy::value_loss(&v, returns, valid)
        };
        // The bonus is the pre-squash Gaussian's entropy: the estimate -log pi(a) of the taken
        // actions would push density away from them without bound.
        let gaussian_entropy = masked_mean(&base_entropy(&log_std), valid);
        let entropy = -masked_mean(&log_prob, valid).detach();
        let pred = model.net.predict(&h_now);
        let divisor = config.loss_divisor();
        let step_loss = prediction_loss(&pred, &batch.targets, divisor);
        let pred_loss = masked_mean(&step_loss, valid);
        let loss = cfg.policy_coef * &policy_loss + cfg.value_coef * &value_loss
            - cfg.entropy_coef * &gaussian_entropy
            + config.prediction_loss_weight * &pred_loss;
        model.flat.zero_grad();
        loss.backward();
        let grad_norm = model.flat.clip_grad_norm(cfg.max_grad_norm);
        self.opt.step(lr);
        let _guard = tch::no_grad_guard();
        let log_ratio = (&log_prob - old_log_prob).clamp(-20.0, 20.0);
        let approx_kl = masked_mean(&((log_ratio.exp() - 1.0) - &log_ratio), valid);
        let clipped = (log_ratio.exp() - 1.0)
            .abs()
            .gt(cfg.clip)
            .to_kind(Kind::Float);
        let mut m = Metrics::new();
        m.insert("losses/actor", policy_loss.double_value(&[]));
        m.insert("losses/value", value_loss.double_value(&[]));
        m.insert("losses/prediction", pred_loss.double_value(&[]));
        m.insert("charts/entropy", entropy.double_value(&[]));
        m.insert("charts/approx_kl", approx_kl.double_value(&[]));
        m.insert(
            "charts/clip_fraction",
            masked_mean(&clipped, valid).double_value(&[]),
        );
        m.insert("charts/grad_norm", grad_norm);
        insert_accuracies(&mut m, &pred, &step_loss, divisor, &batch.targets, valid);
        m
    }
}

impl Update for Ppo {
    fn update(
        &mut self,
        mut model: Model<'_>,
        batch: &EpisodeBatch,
        progress: f64,
        _updates: u64,
    ) -> Metrics {
        self.iteration(&mut model, batch, progress)
    }

    fn state(&self, out: &mut Vec<(String, Tensor)>) {
        out.extend(self.opt.state("opt.ppo"));
    }

    fn load_state(&mut self, saved: &HashMap<String, Tensor>) -> Result<(), String> {
        self.opt.load_state("opt.ppo", saved)
    }
}
