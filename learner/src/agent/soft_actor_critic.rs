//! The soft actor-critic core that TAP-CrossQ and TAP-SAC share: the temperature, the critic
//! and actor optimisers, and the two losses of the module doc of `agent`, written once.
//! `crossq` runs the critic step without a target network, `sac` with one.

use super::backbone_halves::BackboneHalves;
use super::critic_pair::{CriticPair, CriticPass};
use super::second_thread::SecondThread;
use super::{
    actor_schedule, insert_accuracies, masked_mean, prediction_loss, recompute_rewards,
    AgentConfig, Metrics, Model, Update,
};
use crate::batch::EpisodeBatch;
use crate::flat::FlatParams;
use crate::optim::{AdamW, AdamWConfig};
use std::collections::HashMap;
use tap_net::nn::critic::TwinCritic;
use tap_net::nn::network::{NetworkSpec, TapNetwork};
use tch::{nn, Kind, Tensor};

/// SAC's target network: its own parameters in the same flat layout, so Polyak averaging is one
/// op over the trainable values, plus the running statistics.
pub(super) struct Target {
    vs: nn::VarStore,
    net: TapNetwork,
    flat: FlatParams,
}

impl Target {
    /// Its parameters.
    pub(super) fn vs(&self) -> &nn::VarStore {
        &self.vs
    }

    /// A copy of the online network `vs` of `spec`, kept out of autograd.
    pub(super) fn new(vs: &nn::VarStore, spec: &NetworkSpec) -> Self {
        let mut tvs = nn::VarStore::new(vs.device());
        let mut tnet = TapNetwork::new(&tvs, spec.clone());
        // The official target pass runs in train mode and discards its statistics; the
        // target's running statistics follow the online ones by Polyak averaging.
        tnet.critic.freeze_statistics();
        let tflat = FlatParams::new(&tvs, &super::GROUPS, false).expect("the same layout");
        tvs.copy(vs)
            .expect("a target network of the same architecture");
        tvs.freeze();
        Self {
            vs: tvs,
            net: tnet,
            flat: tflat,
        }
    }
}

/// What the critic step bootstraps from: nothing apart from the online critic (CrossQ) or a
/// target network (SAC).
pub(super) trait Bootstrap: Send {
    /// The target network, if there is one.
    fn target(&mut self) -> Option<&mut Target>;
    /// Its tensors for a checkpoint.
    fn state(&self, out: &mut Vec<(String, Tensor)>);
    /// Restores them.
    fn load_state(&mut self, saved: &HashMap<String, Tensor>) -> Result<(), String>;
}

/// A soft actor-critic algorithm: one critic step per update bootstrapping from `B`, and on the
/// actor schedule actor and temperature steps.
pub(super) struct SoftActorCriticUpdate<B: Bootstrap> {
    bootstrap: B,
    sac: SoftActorCritic,
}

impl<B: Bootstrap> SoftActorCriticUpdate<B> {
    /// `bootstrap` with the optimisers over the online network `vs`.
    pub(super) fn new(
        bootstrap: B,
        vs: &nn::VarStore,
        flat: &FlatParams,
        spec: &NetworkSpec,
        config: &AgentConfig,
    ) -> Self {
        Self {
            bootstrap,
            sac: SoftActorCritic::new(vs, flat, spec, config),
        }
    }
}

impl<B: Bootstrap> Update for SoftActorCriticUpdate<B> {
    fn update(
        &mut self,
        mut model: Model<'_>,
        batch: &EpisodeBatch,
        progress: f64,
        updates: u64,
    ) -> Metrics {
        let target = self.bootstrap.target();
        let mut metrics = self.sac.critic_step(&mut model, batch, progress, target);
        for _ in 0..actor_schedule(model.config, updates) {
            metrics.extend(self.sac.actor_step(&mut model, batch, progress));
            self.sac.actor_updates += 1;
        }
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
        self.bootstrap.state(out);
        self.sac.state(out);
    }

    fn load_state(&mut self, saved: &HashMap<String, Tensor>) -> Result<(), String> {
        self.bootstrap.load_state(saved)?;
        self.sac.load_state(saved)
    }
}

/// The temperature, the three optimisers and the actor-update count.
pub(super) struct SoftActorCritic {
    log_alpha: Tensor,
    actor_opt: AdamW,
    critic_opt: AdamW,
    alpha_opt: AdamW,
    /// The critics' trainable parameters, taken out of autograd for the actor loss's critic
    /// pass (see [`SoftActorCritic::actor_step`]).
    critic_params: Vec<Tensor>,
    /// Where the two critics' passes run (`agent.parallel_critics`).
    critics: CriticPair,
    /// Where the backbone's passes run (`agent.parallel_backbone`).
    backbone: BackboneHalves,
    target_entropy: f64,
    actor_updates: u64,
}

impl SoftActorCritic {
    /// The optimisers over the flat layout of `vs`, the temperature at its initial value.
    fn new(vs: &nn::VarStore, flat: &FlatParams, spec: &NetworkSpec, config: &AgentConfig) -> Self {
        let log_alpha = Tensor::from_slice(&[config.initial_log_alpha as f32])
            .to_device(vs.device())
            .set_requires_grad(true);
        (log_alpha.shallow_clone() * 0.0).backward(); // defines its gradient tensor
        let (critic_values, critic_grads) = flat.span(0, 1);
        let critic_opt = AdamW::new(critic_values, critic_grads, config.optimiser());
        let (actor_values, actor_grads) = flat.span(1, 2);
        let actor_opt = AdamW::new(actor_values, actor_grads, config.optimiser());
        let alpha_opt = AdamW::new(
            log_alpha.shallow_clone(),
            log_alpha.grad(),
            AdamWConfig {
                weight_decay: 0.0,
                ..config.optimiser()
            },
        );
        let thread = SecondThread::new(config.second_thread());
        let critic_params = vs
            .variables()
            .into_iter()
            .filter(|(name, t)| name.starts_with("critic.") && t.requires_grad())
            .map(|(_, t)| t)
            .collect();
        Self {
            log_alpha,
            actor_opt,
            critic_opt,
            alpha_opt,
            critic_params,
            critics: CriticPair::on(if config.parallel_critics {
                thread.clone()
            } else {
                SecondThread::new(false)
            }),
            backbone: BackboneHalves::new(thread, config.parallel_backbone)
                .by_hand(config.by_hand()),
            target_entropy: -(spec.action_dim as f64),
            actor_updates: 0,
        }
    }

    /// The temperature.
    fn alpha(&self) -> f64 {
        self.log_alpha.exp().double_value(&[0])
    }

    fn zero_all_grads(&mut self, flat: &FlatParams) {
        flat.zero_grad();
        self.zero_alpha_grad();
    }

    fn zero_alpha_grad(&mut self) {
        let _ = self.log_alpha.grad().zero_();
    }

    /// One critic step: CrossQ's joint pass without a target network (`target` None), SAC's
    /// with one (then Polyak-averaged after the step).
    fn critic_step(
        &mut self,
        model: &mut Model<'_>,
        batch: &EpisodeBatch,
        progress: f64,
        target: Option<&mut Target>,
    ) -> Metrics {
        let config = model.config;
        let t = batch.steps();
        let (b, a) = (batch.len(), batch.actions.size()[2]);
        let n = b * t;
        let features = self.backbone.features(model.net, &batch.fields, true);
        let h = features.joint();
        let d = h.size()[2];
        let h_now = h.narrow(1, 0, t);
        let pred_loss = prediction_loss(
            &model.net.predict(&h_now),
            &batch.targets,
            config.loss_divisor(),
        );
        let rewards = recompute_rewards(&batch.base_rewards, &pred_loss).view([n]);
        let alpha = self.log_alpha.exp().detach();
        // Next actions for every observation o_0..o_T, as the official code samples them over
        // the whole sequence (the critic pass below needs one for each row).
        let (next_action, next_log_pi) = tch::no_grad(|| {
            let (mean, log_std) = model.net.policy(&h);
            let (_, a, log_pi) = model.net.policy_kind().sample_raw(&mean, &log_std);
            (a, log_pi)
        });
        // Steps `from..from + T` of each episode of a value over every observation, `[B * (T +
        // 1)]`, as `[B * T]`.
        let rows = b * (t + 1);
        let by_step = |q: &Tensor, from: i64| q.view([b, t + 1]).narrow(1, from, t).reshape([n]);
        let h_rows = h.reshape([rows, d]);
        let next_rows = next_action.reshape([rows, a]);
        let mut target = target;
        // The critics' passes, whose values the losses are built on, and `states`, the feature
        // input the critics' gradient goes back into.
        let (states, passes, q_now, min_q_next) = match &mut target {
            None => {
                // CrossQ (the official `combined_q_evaluation`): one train-mode pass over
                // (o_t, a_t) and (o_t, a'_t) for every observation t = 0..T of the episode,
                // so the batch statistics see each state twice, as the official code's do; o_T's
                // stored action is the policy's sample there (the episode records none).
                let stored = Tensor::cat(&[&batch.actions, &next_action.narrow(1, t, 1)], 1);
                let joint = joint_q(
                    &self.critics,
                    &mut model.net.critic,
                    (&h_rows, &stored.reshape([rows, a])),
                    (&h_rows, &next_rows),
                );
                let values = joint.passes.each_ref().map(CriticPass::value);
                let q_now = values.each_ref().map(|q| by_step(&q.narrow(0, 0, rows), 0));
                let [next0, next1] = values
                    .each_ref()
                    .map(|q| by_step(&q.narrow(0, rows, rows).detach(), 1));
                let min_q_next = next0.minimum(&next1);
                (joint.states, joint.passes, q_now, min_q_next)
            }
            Some(Target {
                net: target_net, ..
            }) => {
                // SAC (the official code with `compute_targets_in_train_mode`): the target
                // network in train mode (dropout, batch statistics it does not keep) over every
                // observation o_0..o_T with the online policy's next actions; the online critic
                // over o_0..o_{T-1} with the stored ones.
                let h_target = self
                    .backbone
                    .features_no_grad(target_net, &batch.fields, true)
                    .reshape([rows, d]);
                let min_q_next = tch::no_grad(|| {
                    let q_next = target_net.critic.forward(&h_target, &next_rows, true);
                    by_step(&q_next.min_dim(0, false).0, 1)
                });
                let states = h_now.reshape([n, d]);
                let passes = self.critics.forward(
                    &mut model.net.critic,
                    &states,
                    &batch.actions.reshape([n, a]),
                    true,
                );
                let q_now = passes.each_ref().map(CriticPass::value);
                (states, passes, q_now, min_q_next)
            }
        };
        let next_log_pi = next_log_pi.narrow(1, 1, t).reshape([n]);
        let not_done = (-&batch.terminated + 1.0).view([n]);
        let soft_next = min_q_next - &alpha * next_log_pi;
        let td_target = (&rewards + not_done * config.gamma * soft_next).detach();
        let valid = batch.valid.view([n]);
        let critic_loss = masked_mean(&(&q_now[0] - &td_target).square(), &valid)
            + masked_mean(&(&q_now[1] - &td_target).square(), &valid);
        self.zero_all_grads(model.flat);
        let (d_states, _) =
            self.critics
                .backward(&mut model.net.critic, passes, &critic_loss, false);
        if let Some(d_states) = d_states {
            (states * d_states).sum(Kind::Float).backward();
        }
        self.backbone.backward(model.net, features);
        let lr = config.lr(config.lr_critic, progress);
        self.critic_opt.step(lr);
        if let Some(target) = target {
            polyak(target, model.flat, model.vs, config.tau);
        }
        let mut m = Metrics::new();
        m.insert("losses/critic", critic_loss.double_value(&[]));
        m.insert(
            "losses/prediction",
            masked_mean(&pred_loss, &batch.valid).double_value(&[]),
        );
        m.insert(
            "values/q",
            masked_mean(&q_now[0].detach(), &valid).double_value(&[]),
        );
        m.insert(
            "values/reward",
            masked_mean(&rewards, &valid).double_value(&[]),
        );
        m.insert("charts/lr_critic", lr);
        m
    }

    /// One actor step and one temperature step.
    fn actor_step(
        &mut self,
        model: &mut Model<'_>,
        batch: &EpisodeBatch,
        progress: f64,
    ) -> Metrics {
        let config = model.config;
        let t = batch.steps();
        let (b, a) = (batch.len(), batch.actions.size()[2]);
        let d = model.net.feature_width();
        let features = self.backbone.features(model.net, &batch.fields, true);
        let h = features.joint();
        let h_now = h.narrow(1, 0, t);
        // The official actor loss runs over every observation o_0..o_T and masks o_T out of
        // the mean; o_T still enters the critic's hidden batch statistics.
        let rows = b * (t + 1);
        // The critic sees stop-gradient features (`docs/reference/official-implementation.md`, "Agent": "the critic features are stop-gradient
        // in the actor loss"). The policy head sees live ones, as in the official code, where
        // -Q's gradient reaches the backbone through the sampled action; with
        // `policy_gradient_to_backbone` off it sees stop-gradient features too and only the
        // critic and prediction losses shape the backbone (`tap bench perception --agent`:
        // on scripted episodes that learns perception more steadily).
        let critic_features = h.detach();
        let policy_features = if config.policy_gradient_to_backbone {
            h.shallow_clone()
        } else {
            h.detach()
        };
        let (mean, log_std) = model.net.policy(&policy_features);
        let (_, action, log_pi) = model.net.policy_kind().sample_raw(&mean, &log_std);
        // The actor loss needs dQ/da, never dQ/d(critic): with the critics' parameters out of
        // autograd for this pass, backward skips their weight gradients (a third of the pass's
        // backward arithmetic), which the actor optimiser would not use anyway.
        set_requires_grad(&self.critic_params, false);
        let action_rows = action.reshape([rows, a]);
        let passes = self.critics.forward(
            &mut model.net.critic,
            &critic_features.reshape([rows, d]),
            &action_rows,
            false,
        );
        set_requires_grad(&self.critic_params, true);
        let min_q = passes[0]
            .value()
            .minimum(&passes[1].value())
            .view([b, t + 1])
            .narrow(1, 0, t);
        let log_pi = log_pi.narrow(1, 0, t);
        let alpha = self.log_alpha.exp().detach();
        let pred = model.net.predict(&h_now);
        let divisor = config.loss_divisor();
        let pred_loss = prediction_loss(&pred, &batch.targets, divisor);
        let policy_loss = masked_mean(&(&alpha * &log_pi - min_q), &batch.valid);
        let pred_term = masked_mean(&pred_loss, &batch.valid);
        let actor_loss = &policy_loss + &pred_term * config.prediction_loss_weight;
        self.zero_all_grads(model.flat);
        // -Q's gradient dL/da through the critics (on their threads), then one backward
        // through the policy and the backbone that carries it with the rest of the loss.
        let (_, d_action) = self
            .critics
            .backward(&mut model.net.critic, passes, &actor_loss, true);
        match d_action {
            Some(d_action) => (actor_loss + (action_rows * d_action).sum(Kind::Float)).backward(),
            None => actor_loss.backward(),
        }
        self.backbone.backward(model.net, features);
        let lr = config.lr(config.lr_actor, progress);
        self.actor_opt.step(lr);
        // The official code's temperature loss: alpha * (H - target), H the batch's mean
        // entropy estimate -log pi (gradient alpha * (H - target) on log alpha).
        let entropy = -masked_mean(&log_pi.detach(), &batch.valid);
        let alpha_loss = self.log_alpha.exp() * (&entropy - self.target_entropy);
        self.zero_alpha_grad();
        alpha_loss.backward();
        self.alpha_opt.step(config.lr(config.lr_alpha, progress));
        let mut m = Metrics::new();
        m.insert("losses/actor", policy_loss.double_value(&[]));
        m.insert("losses/alpha", alpha_loss.double_value(&[]));
        m.insert("charts/alpha", self.alpha());
        m.insert("charts/entropy", entropy.double_value(&[]));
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

    /// The temperature and the optimisers' states.
    fn state(&self, out: &mut Vec<(String, Tensor)>) {
        out.push(("log_alpha".into(), self.log_alpha.shallow_clone()));
        out.extend(self.actor_opt.state("opt.actor"));
        out.extend(self.critic_opt.state("opt.critic"));
        out.extend(self.alpha_opt.state("opt.alpha"));
    }

    /// Restores what [`SoftActorCritic::state`] saved.
    fn load_state(&mut self, saved: &HashMap<String, Tensor>) -> Result<(), String> {
        let saved_alpha = saved
            .get("log_alpha")
            .ok_or("checkpoint lacks `log_alpha`")?;
        tch::no_grad(|| {
            self.log_alpha
                .copy_(&saved_alpha.to_device(self.log_alpha.device()))
        });
        self.actor_opt.load_state("opt.actor", saved)?;
        self.critic_opt.load_state("opt.critic", saved)?;
        self.alpha_opt.load_state("opt.alpha", saved)
    }
}

fn set_requires_grad(params: &[Tensor], on: bool) {
    for p in params {
        let _ = p.set_requires_grad(on);
    }
}

/// CrossQ's critic pass: one train-mode forward over the concatenation of the current pairs
/// `(s, a)` and the next pairs `(s', a')`, so batch normalisation normalises both with the same
/// statistics. Each pass's value is `[2N]`: `Q_k(s, a)` in rows `0..N`, `Q_k(s', a')` in
/// `N..2N`.
pub fn joint_q(
    pair: &CriticPair,
    critic: &mut TwinCritic,
    now: (&Tensor, &Tensor),
    next: (&Tensor, &Tensor),
) -> JointQ {
    let states = Tensor::cat(&[now.0, next.0], 0);
    let actions = Tensor::cat(&[now.1, next.1], 0);
    let passes = pair.forward(critic, &states, &actions, true);
    JointQ { states, passes }
}

/// [`joint_q`]'s passes and the concatenated states they saw.
pub struct JointQ {
    /// `[s; s']`, `[2N, S]`.
    pub states: Tensor,
    /// Each critic's pass.
    pub passes: [CriticPass; 2],
}

/// `target <- tau * online + (1 - tau) * target`, every variable: the trainable ones in one op
/// over the flat layouts, then the running statistics one by one.
fn polyak(target: &Target, online_flat: &FlatParams, online: &nn::VarStore, tau: f64) {
    let online = online.variables();
    tch::no_grad(|| {
        let _ = target
            .flat
            .values()
            .shallow_clone()
            .lerp_(online_flat.values(), tau);
        for (name, mut t) in target.vs.variables() {
            if target.flat.contains(&name) {
                continue;
            }
            if let Some(o) = online.get(&name) {
                let _ = t.lerp_(o, tau);
            }
        }
    });
}
