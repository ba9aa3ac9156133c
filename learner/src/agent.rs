//! TAP-CrossQ, TAP-SAC and TAP-RND: one update of the network from one batch of whole episodes.
//!
//! Notation: `h_t` backbone features after `o_0..o_t`, `a_t` the stored action, `y_t` the
//! target, `l_t = loss(pred(h_t), y_t)` the prediction loss (cross-entropy or MSE).
//!
//! Reward, recomputed at replay time with the *current* predictor (paper, Sec. III;
//! `docs/reference/official-implementation.md`, "Agent"):
//! ```text
//! r_t = base_reward_t - sg(l_t)
//! ```
//! Critic (paper eq. for L_critic; twin Q, entropy-regularised target):
//! ```text
//! a'_{t+1} ~ pi(. | h_{t+1}),   target_t = r_t + gamma (1 - done_t) sg( min_k Q'_k(h_{t+1}, a'_{t+1}) - alpha log pi(a'_{t+1}) )
//! L_critic = sum_k mean_t (Q_k(h_t, a_t) - target_t)^2        (the official code's sum, no 0.5)
//! ```
//! with `Q' = Q` evaluated in the *same* train-mode pass over the concatenation of
//! `(h_t, a_t)` and `(h_{t+1}, a'_{t+1})` for CrossQ (no target network, batch normalisation sees
//! both), and `Q'` a Polyak-averaged target network (tau 0.005, Batch Renormalization) for SAC.
//! Actor (every `policy_delay` critic steps), the critic on stop-gradient features; -Q's gradient
//! reaches the backbone through the sampled action, as in the official code (a switch,
//! `policy_gradient_to_backbone`, stops it there too):
//! ```text
//! a_t ~ pi(. | h_t),   L_actor = mean_t [ alpha log pi(a_t) - min_k Q_k(sg(h_t), a_t) ] + w_pred mean_t l_t
//! L_alpha = alpha (H - target_entropy),   H = -mean_t log pi(a_t),   target_entropy = -dim(A)
//! ```
//! Means run over real (not padded) transitions `t = 0..T-1`; the terminal observation `o_T`
//! only enters as a next state. The shared encoder and backbone are updated by both the critic
//! and the actor optimiser (`docs/reference/official-implementation.md`, "Agent"). TAP-RND trains no action policy (paper, Sec. IV-A; the
//! official `random_act` settings: `disable_critic_update`, actor-loss coefficient `a_coef = 0`,
//! no target networks): its actors act at random, and each round of actor updates is
//! ```text
//! L_RND = w_pred mean_t l_t
//! ```
//! through the actor optimiser alone, on the same schedule as the actor updates above.
//!
//! The on-policy comparison systems have their own modules: [`ppo`] (PPO-TAP, PPO-LSTM) and
//! [`ham`] (HAM).

mod ham;
mod ppo;

pub use ham::{final_correct_rewards, HamConfig};
pub use ppo::PpoConfig;

use crate::batch::{BatchTargets, EpisodeBatch};
use crate::flat::FlatParams;
use crate::optim::{exponential_decay, warmup_cosine, AdamW, AdamWConfig, Sgd};
use crate::utd::UtdSchedule;
use std::collections::{BTreeMap, HashMap};
use tap_net::nn::network::{NetworkSpec, TapNetwork};
pub use tap_net::nn::norm::CriticNorm;
use tap_net::nn::policy_head::PolicyKind;
use tch::{nn, Device, Kind, Tensor};

/// Which algorithm.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Algorithm {
    /// TAP-CrossQ: no target networks, joint critic pass, batch normalisation.
    CrossQ,
    /// TAP-SAC: target networks, Batch Renormalization.
    Sac,
    /// Random actions; only the prediction loss trains (no critic, no policy term).
    Rnd,
    /// PPO-TAP: on-policy (the replay in its fifo mode), GAE, the clipped surrogate, a value
    /// head on the shared backbone, the prediction loss trained jointly.
    Ppo,
    /// HAM: REINFORCE with a learned baseline for a right final classification, on-policy.
    Ham,
}

impl Algorithm {
    /// Whether it learns from fresh episodes only (the replay's fifo mode).
    pub fn is_on_policy(self) -> bool {
        matches!(self, Self::Ppo | Self::Ham)
    }
}

/// How the learning rates evolve over training.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LrSchedule {
    /// Constant.
    Constant,
    /// Linear warm-up over the fraction given, then cosine decay.
    WarmupCosine {
        /// Warm-up fraction of training.
        warmup: f64,
    },
    /// Exponential decay from the configured rate to `final_value` at the end (HAM).
    Exponential {
        /// The rate at the end of training.
        final_value: f64,
    },
}

/// The `[agent]` section of a training configuration: the update's hyperparameters and the
/// learner's schedule. Unknown fields are refused by name.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AgentConfig {
    /// crossq, sac, rnd, ppo or ham.
    pub algorithm: Algorithm,
    /// Discount.
    pub gamma: f64,
    /// Actor (and predictor) learning rate.
    pub lr_actor: f64,
    /// Critic learning rate.
    pub lr_critic: f64,
    /// Temperature learning rate.
    pub lr_alpha: f64,
    /// Learning-rate schedule (applies to all three): "constant" or
    /// `{ warmup_cosine = { warmup = 0.15 } }`.
    pub lr_schedule: LrSchedule,
    /// Critic updates per round of actor updates.
    pub policy_delay: u64,
    /// Actor updates in each round.
    pub policy_updates: u64,
    /// Target-network Polyak rate (SAC).
    pub tau: f64,
    /// The critics' normalisation: batch_norm or batch_renorm.
    pub critic_norm: CriticNorm,
    /// BatchRenorm warm-up steps.
    #[serde(default = "default_renorm_warmup")]
    pub renorm_warmup: u64,
    /// Weight of the prediction loss in the actor loss.
    #[serde(default = "one")]
    pub prediction_loss_weight: f64,
    /// Whether the policy term's gradient (through the sampled action and the entropy) reaches
    /// the shared backbone. The official implementation lets it (only the critic's state input
    /// is stop-gradient); off, only the critic and prediction losses train the backbone.
    #[serde(default = "yes")]
    pub policy_gradient_to_backbone: bool,
    /// Divide the cross-entropy by ln(K) (ap-gym 0.5.0's image tasks; off for the paper's numbers).
    #[serde(default)]
    pub normalize_cross_entropy: bool,
    /// Episodes per batch.
    #[serde(default = "eight")]
    pub batch_episodes: u32,
    /// Update-to-data ratio at the start of training (critic updates per env step).
    pub utd_start: f64,
    /// Update-to-data ratio after the ramp.
    pub utd_end: f64,
    /// Fraction of training over which the UTD ramps.
    pub utd_ramp: f64,
    /// Broadcast weights every this many updates.
    #[serde(default = "default_weights_every")]
    pub weights_every: u64,
    /// Checkpoint every this many updates.
    #[serde(default = "default_checkpoint_every")]
    pub checkpoint_every: u64,
    /// Initial log temperature (not a configuration field: the official 0).
    #[serde(skip)]
    pub initial_log_alpha: f64,
    /// The optimiser's constants (not a configuration field: the official ones).
    #[serde(skip)]
    pub adamw: AdamWConfig,
    /// PPO's settings (`algorithm = "ppo"`; one update is one PPO iteration on a batch of
    /// fresh episodes).
    #[serde(default)]
    pub ppo: PpoConfig,
    /// HAM's settings (`algorithm = "ham"`; one update is one step on a batch of fresh
    /// episodes).
    #[serde(default)]
    pub ham: HamConfig,
}

impl AgentConfig {
    /// The update-to-data schedule.
    pub fn utd(&self) -> UtdSchedule {
        UtdSchedule {
            start: self.utd_start,
            end: self.utd_end,
            ramp: self.utd_ramp,
        }
    }
}

fn default_renorm_warmup() -> u64 {
    100_000
}
fn one() -> f64 {
    1.0
}
fn yes() -> bool {
    true
}
fn eight() -> u32 {
    8
}
fn default_weights_every() -> u64 {
    50
}
fn default_checkpoint_every() -> u64 {
    5000
}

/// One update's numbers, by metric name.
pub type Metrics = BTreeMap<&'static str, f64>;

/// The learner's trainable state.
pub struct Agent {
    /// The online network's parameters.
    pub vs: nn::VarStore,
    /// The online network.
    pub net: TapNetwork,
    /// The online parameters and gradients, laid out critic | encoder+backbone | actor+predictor.
    flat: FlatParams,
    target: Option<Target>,
    log_alpha: Tensor,
    actor_opt: AdamW,
    critic_opt: AdamW,
    alpha_opt: AdamW,
    config: AgentConfig,
    critic_updates: u64,
    actor_updates: u64,
    target_entropy: f64,
    /// The on-policy systems' value head (PPO's critic, HAM's baseline) on the backbone.
    value_head: Option<nn::Linear>,
    /// PPO's one optimiser over every parameter.
    ppo_opt: Option<AdamW>,
    /// HAM's one optimiser over every parameter.
    ham_opt: Option<Sgd>,
    /// The critics' trainable parameters, taken out of autograd for the actor loss's critic
    /// pass (see [`Agent::actor_step`]).
    critic_params: Vec<Tensor>,
}

/// The parameter groups of the flat layout, in order: the critic optimiser owns groups 0..=1,
/// the actor optimiser groups 1..=2, so each is one contiguous slice and both update the shared
/// encoder and backbone (`docs/reference/official-implementation.md`, "Agent").
const GROUPS: [&[&str]; 3] = [
    &["critic"],
    &["encoder", "backbone"],
    &["actor", "predictor"],
];

/// SAC's target network: its own parameters in the same flat layout, so Polyak averaging is one
/// op over the trainable values, plus the running statistics.
struct Target {
    vs: nn::VarStore,
    net: TapNetwork,
    flat: FlatParams,
}

/// Per-transition prediction loss `[B, T]` of predictions `[B, T, P]`.
pub fn prediction_loss(pred: &Tensor, targets: &BatchTargets, normalize: bool) -> Tensor {
    match targets {
        BatchTargets::Class(labels) => {
            let k = pred.size()[2];
            let log_p = pred.log_softmax(-1, Kind::Float);
            let nll = -log_p
                .gather(-1, &labels.unsqueeze(-1), false)
                .squeeze_dim(-1);
            if normalize {
                nll / (k as f64).ln()
            } else {
                nll
            }
        }
        BatchTargets::Values(values) => (pred - values).square().mean_dim(-1, false, Kind::Float),
    }
}

/// The reward at replay time: `r_t = base_reward_t - sg(l_t)`.
pub fn recompute_rewards(base_rewards: &Tensor, prediction_loss: &Tensor) -> Tensor {
    base_rewards - prediction_loss.detach()
}

/// The fraction of valid steps whose predicted class is the label (classification only).
fn accuracy(pred: &Tensor, targets: &BatchTargets, valid: &Tensor) -> Option<f64> {
    let BatchTargets::Class(labels) = targets else {
        return None;
    };
    let correct = pred
        .argmax(-1, false)
        .eq_tensor(labels)
        .to_kind(Kind::Float);
    Some(masked_mean(&correct, valid).double_value(&[]))
}

fn masked_mean(x: &Tensor, valid: &Tensor) -> Tensor {
    (x * valid).sum(Kind::Float) / valid.sum(Kind::Float).clamp_min(1.0)
}

impl Agent {
    /// A fresh agent for `spec` on `device`, initialised from `seed`.
    pub fn new(spec: NetworkSpec, config: AgentConfig, device: Device, seed: i64) -> Self {
        tch::manual_seed(seed);
        let vs = nn::VarStore::new(device);
        let net = TapNetwork::new(&vs, spec.clone());
        // The value head sits in the critic group ("critic_value"), before the flat layout.
        let value_head = config.algorithm.is_on_policy().then(|| {
            let d = net.feature_width();
            let config = nn::LinearConfig {
                ws_init: nn::Init::Randn {
                    mean: 0.0,
                    stdev: (1.0 / d as f64).sqrt(),
                },
                bs_init: Some(nn::Init::Const(0.0)),
                bias: true,
            };
            nn::linear(vs.root() / "critic_value", d, 1, config)
        });
        let flat = FlatParams::new(&vs, &GROUPS, true).expect("every parameter in a group");
        let target = match config.algorithm {
            Algorithm::CrossQ | Algorithm::Rnd | Algorithm::Ppo | Algorithm::Ham => None,
            Algorithm::Sac => {
                let mut tvs = nn::VarStore::new(device);
                let mut tnet = TapNetwork::new(&tvs, spec.clone());
                // The official target pass runs in train mode and discards its statistics;
                // the target's running statistics follow the online ones by Polyak averaging.
                tnet.critic.freeze_statistics();
                let tflat = FlatParams::new(&tvs, &GROUPS, false).expect("the same layout");
                tvs.copy(&vs)
                    .expect("a target network of the same architecture");
                tvs.freeze();
                Some(Target {
                    vs: tvs,
                    net: tnet,
                    flat: tflat,
                })
            }
        };
        let log_alpha = Tensor::from_slice(&[config.initial_log_alpha as f32])
            .to_device(device)
            .set_requires_grad(true);
        (log_alpha.shallow_clone() * 0.0).backward(); // defines its gradient tensor
        let (critic_values, critic_grads) = flat.span(0, 1);
        let critic_opt = AdamW::new(critic_values, critic_grads, config.adamw);
        let (actor_values, actor_grads) = flat.span(1, 2);
        let actor_opt = AdamW::new(actor_values, actor_grads, config.adamw);
        let alpha_opt = AdamW::new(
            log_alpha.shallow_clone(),
            log_alpha.grad(),
            AdamWConfig {
                weight_decay: 0.0,
                ..config.adamw
            },
        );
        let (all_values, all_grads) = flat.span(0, 2);
        let ppo_opt = (config.algorithm == Algorithm::Ppo).then(|| {
            AdamW::new(
                all_values.shallow_clone(),
                all_grads.shallow_clone(),
                config.adamw,
            )
        });
        let ham_opt = (config.algorithm == Algorithm::Ham).then(|| {
            Sgd::new(
                all_values,
                all_grads,
                config.ham.momentum,
                config.ham.nesterov,
            )
        });
        let critic_params = vs
            .variables()
            .into_iter()
            .filter(|(name, t)| name.starts_with("critic.") && t.requires_grad())
            .map(|(_, t)| t)
            .collect();
        Self {
            critic_params,
            value_head,
            ppo_opt,
            ham_opt,
            target_entropy: -(spec.action_dim as f64),
            vs,
            net,
            flat,
            target,
            log_alpha,
            actor_opt,
            critic_opt,
            alpha_opt,
            config,
            critic_updates: 0,
            actor_updates: 0,
        }
    }

    /// The configuration.
    pub fn config(&self) -> &AgentConfig {
        &self.config
    }

    /// The temperature.
    pub fn alpha(&self) -> f64 {
        self.log_alpha.exp().double_value(&[0])
    }

    /// Critic updates so far.
    pub fn updates(&self) -> u64 {
        self.critic_updates
    }

    fn lr(&self, peak: f64, progress: f64) -> f64 {
        match self.config.lr_schedule {
            LrSchedule::Constant => peak,
            LrSchedule::WarmupCosine { warmup } => warmup_cosine(peak, warmup, progress),
            LrSchedule::Exponential { final_value } => {
                exponential_decay(peak, final_value, progress)
            }
        }
    }

    /// The actions' pre-squash samples `u` the on-policy updates score: the actors' own, else
    /// (episodes recorded without them) recovered from the stored actions, by atanh for the
    /// tanh-Gaussian and as they are for the clipped Gaussian; either way a saturated or
    /// clipped action then gets a wrong log-probability.
    fn raw_actions(&self, batch: &EpisodeBatch) -> Tensor {
        match (&batch.raw_actions, self.net.policy_kind()) {
            (Some(raw), _) => raw.shallow_clone(),
            (None, PolicyKind::TanhGaussian) => {
                batch.actions.clamp(-1.0 + 1e-6, 1.0 - 1e-6).atanh()
            }
            (None, PolicyKind::ClippedGaussian) => batch.actions.shallow_clone(),
        }
    }

    fn zero_all_grads(&mut self) {
        self.flat.zero_grad();
        self.zero_alpha_grad();
    }

    fn zero_alpha_grad(&mut self) {
        let _ = self.log_alpha.grad().zero_();
    }

    /// One critic update (and, every `policy_delay`, actor and temperature updates) from
    /// `batch`; `progress` in [0, 1] drives the learning-rate schedule. TAP-RND's update has no
    /// critic step and its actor steps train the prediction loss alone.
    pub fn update(&mut self, batch: &EpisodeBatch, progress: f64) -> Metrics {
        let on_policy = match self.config.algorithm {
            Algorithm::Ppo => Some(self.ppo_iteration(batch, progress)),
            Algorithm::Ham => Some(self.ham_iteration(batch, progress)),
            Algorithm::CrossQ | Algorithm::Sac | Algorithm::Rnd => None,
        };
        if let Some(metrics) = on_policy {
            self.critic_updates += 1;
            return metrics;
        }
        let random_actions = self.config.algorithm == Algorithm::Rnd;
        let mut metrics = if random_actions {
            Metrics::new()
        } else {
            self.critic_step(batch, progress)
        };
        self.critic_updates += 1;
        if self
            .critic_updates
            .is_multiple_of(self.config.policy_delay.max(1))
        {
            for _ in 0..self.config.policy_updates.max(1) {
                metrics.extend(if random_actions {
                    self.prediction_step(batch, progress)
                } else {
                    self.actor_step(batch, progress)
                });
                self.actor_updates += 1;
            }
        }
        metrics
    }

    /// TAP-RND's actor step: `L_RND = w_pred mean_t l_t` (the official actor loss with
    /// `a_coef = 0`: the policy and entropy terms, and so the critic and the temperature, drop
    /// out), through the actor optimiser, so the encoder, backbone and predictor learn from
    /// the prediction loss only.
    fn prediction_step(&mut self, batch: &EpisodeBatch, progress: f64) -> Metrics {
        let h = self.net.features(&batch.fields, true);
        let pred = self.net.predict(&h.narrow(1, 0, batch.steps()));
        let pred_loss = prediction_loss(&pred, &batch.targets, self.config.normalize_cross_entropy);
        let pred_term = masked_mean(&pred_loss, &batch.valid);
        let loss = &pred_term * self.config.prediction_loss_weight;
        self.zero_all_grads();
        loss.backward();
        let lr = self.lr(self.config.lr_actor, progress);
        self.actor_opt.step(lr);
        let mut m = Metrics::new();
        m.insert("losses/prediction", pred_term.double_value(&[]));
        m.insert("charts/lr_actor", lr);
        if let Some(accuracy) = accuracy(&pred, &batch.targets, &batch.valid) {
            m.insert("train/accuracy", accuracy);
        }
        m
    }

    fn critic_step(&mut self, batch: &EpisodeBatch, progress: f64) -> Metrics {
        let t = batch.steps();
        let (b, a) = (batch.len(), batch.actions.size()[2]);
        let n = b * t;
        let h = self.net.features(&batch.fields, true);
        let d = h.size()[2];
        let h_now = h.narrow(1, 0, t);
        let pred_loss = prediction_loss(
            &self.net.predict(&h_now),
            &batch.targets,
            self.config.normalize_cross_entropy,
        );
        let rewards = recompute_rewards(&batch.base_rewards, &pred_loss).view([n]);
        let alpha = self.log_alpha.exp().detach();
        // Next actions for every observation o_0..o_T, as the official code samples them over
        // the whole sequence (the critic pass below needs one for each row).
        let (next_action, next_log_pi) = tch::no_grad(|| {
            let (mean, log_std) = self.net.policy(&h);
            let (_, a, log_pi) = self.net.policy_kind().sample_raw(&mean, &log_std);
            (a, log_pi)
        });
        // Critic passes over every observation come back `[2, B * (T + 1)]`; `by_step` keeps
        // steps `from..from + T` of each episode as `[2, B * T]`.
        let rows = b * (t + 1);
        let by_step =
            |q: Tensor, from: i64| q.view([2, b, t + 1]).narrow(2, from, t).reshape([2, n]);
        let h_rows = h.reshape([rows, d]);
        let next_rows = next_action.reshape([rows, a]);
        let (q_now, q_next) = match &mut self.target {
            None => {
                // CrossQ (the official `combined_q_evaluation`): one train-mode pass over
                // (o_t, a_t) and (o_t, a'_t) for every observation t = 0..T of the episode,
                // so the batch statistics see each state twice, as the official code's do; o_T's
                // stored action is the policy's sample there (the episode records none).
                let stored = Tensor::cat(&[&batch.actions, &next_action.narrow(1, t, 1)], 1);
                let (q_all, q_all_next) = joint_q(
                    &mut self.net.critic,
                    (&h_rows, &stored.reshape([rows, a])),
                    (&h_rows, &next_rows),
                );
                (by_step(q_all, 0), by_step(q_all_next, 1))
            }
            Some(Target { net: target, .. }) => {
                // SAC (the official code with `compute_targets_in_train_mode`): the target
                // network in train mode (dropout, batch statistics it does not keep) over every
                // observation o_0..o_T with the online policy's next actions; the online critic
                // over o_0..o_{T-1} with the stored ones.
                let q_next = tch::no_grad(|| {
                    let h_target = target.features(&batch.fields, true).reshape([rows, d]);
                    by_step(target.critic.forward(&h_target, &next_rows, true), 1)
                });
                let q_now = self.net.critic.forward(
                    &h_now.reshape([n, d]),
                    &batch.actions.reshape([n, a]),
                    true,
                );
                (q_now, q_next)
            }
        };
        let next_log_pi = next_log_pi.narrow(1, 1, t).reshape([n]);
        let not_done = (-&batch.terminated + 1.0).view([n]);
        let soft_next = q_next.min_dim(0, false).0 - &alpha * next_log_pi;
        let target = (&rewards + not_done * self.config.gamma * soft_next).detach();
        let valid = batch.valid.view([n]);
        let critic_loss = masked_mean(&(q_now.get(0) - &target).square(), &valid)
            + masked_mean(&(q_now.get(1) - &target).square(), &valid);
        self.zero_all_grads();
        critic_loss.backward();
        let lr = self.lr(self.config.lr_critic, progress);
        self.critic_opt.step(lr);
        if let Some(target) = &mut self.target {
            polyak(target, &self.flat, &self.vs, self.config.tau);
        }
        let mut m = Metrics::new();
        m.insert("losses/critic", critic_loss.double_value(&[]));
        m.insert(
            "losses/prediction",
            masked_mean(&pred_loss, &batch.valid).double_value(&[]),
        );
        m.insert(
            "values/q",
            masked_mean(&q_now.get(0).detach(), &valid).double_value(&[]),
        );
        m.insert(
            "values/reward",
            masked_mean(&rewards, &valid).double_value(&[]),
        );
        m.insert("charts/lr_critic", lr);
        m
    }

    fn actor_step(&mut self, batch: &EpisodeBatch, progress: f64) -> Metrics {
        let t = batch.steps();
        let (b, a) = (batch.len(), batch.actions.size()[2]);
        let d = self.net.feature_width();
        let h = self.net.features(&batch.fields, true);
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
        let policy_features = if self.config.policy_gradient_to_backbone {
            h.shallow_clone()
        } else {
            h.detach()
        };
        let (mean, log_std) = self.net.policy(&policy_features);
        let (_, action, log_pi) = self.net.policy_kind().sample_raw(&mean, &log_std);
        // The actor loss needs dQ/da, never dQ/d(critic): with the critics' parameters out of
        // autograd for this pass, backward skips their weight gradients (a third of the pass's
        // backward arithmetic), which the actor optimiser would not use anyway.
        set_requires_grad(&self.critic_params, false);
        let q = self.net.critic.forward(
            &critic_features.reshape([rows, d]),
            &action.reshape([rows, a]),
            false,
        );
        set_requires_grad(&self.critic_params, true);
        let min_q = q.min_dim(0, false).0.view([b, t + 1]).narrow(1, 0, t);
        let log_pi = log_pi.narrow(1, 0, t);
        let alpha = self.log_alpha.exp().detach();
        let pred = self.net.predict(&h_now);
        let pred_loss = prediction_loss(&pred, &batch.targets, self.config.normalize_cross_entropy);
        let policy_loss = masked_mean(&(&alpha * &log_pi - min_q), &batch.valid);
        let pred_term = masked_mean(&pred_loss, &batch.valid);
        let actor_loss = &policy_loss + &pred_term * self.config.prediction_loss_weight;
        self.zero_all_grads();
        actor_loss.backward();
        let lr = self.lr(self.config.lr_actor, progress);
        self.actor_opt.step(lr);
        // The official code's temperature loss: alpha * (H - target), H the batch's mean
        // entropy estimate -log pi (gradient alpha * (H - target) on log alpha).
        let entropy = -masked_mean(&log_pi.detach(), &batch.valid);
        let alpha_loss = self.log_alpha.exp() * (&entropy - self.target_entropy);
        self.zero_alpha_grad();
        alpha_loss.backward();
        self.alpha_opt.step(self.lr(self.config.lr_alpha, progress));
        let mut m = Metrics::new();
        m.insert("losses/actor", policy_loss.double_value(&[]));
        m.insert("losses/alpha", alpha_loss.double_value(&[]));
        m.insert("charts/alpha", self.alpha());
        m.insert("charts/entropy", entropy.double_value(&[]));
        m.insert("charts/lr_actor", lr);
        if let Some(accuracy) = accuracy(&pred, &batch.targets, &batch.valid) {
            m.insert("train/accuracy", accuracy);
        }
        m
    }

    /// Everything a checkpoint must hold to resume bit for bit, as named tensors.
    pub fn state(&self) -> Vec<(String, Tensor)> {
        let mut out: Vec<(String, Tensor)> = self
            .vs
            .variables()
            .into_iter()
            .map(|(k, v)| (format!("net.{k}"), v))
            .collect();
        if let Some(target) = &self.target {
            out.extend(
                target
                    .vs
                    .variables()
                    .into_iter()
                    .map(|(k, v)| (format!("target.{k}"), v)),
            );
        }
        out.push(("log_alpha".into(), self.log_alpha.shallow_clone()));
        out.extend(self.actor_opt.state("opt.actor"));
        out.extend(self.critic_opt.state("opt.critic"));
        out.extend(self.alpha_opt.state("opt.alpha"));
        if let Some(opt) = &self.ppo_opt {
            out.extend(opt.state("opt.ppo"));
        }
        if let Some(opt) = &self.ham_opt {
            out.extend(opt.state("opt.ham"));
        }
        out.push((
            "counters".into(),
            Tensor::from_slice(&[self.critic_updates as i64, self.actor_updates as i64]),
        ));
        out
    }

    /// Restores a state made by [`Agent::state`] for the same spec and configuration.
    pub fn load_state(&mut self, state: Vec<(String, Tensor)>) -> Result<(), String> {
        let map: HashMap<String, Tensor> = state.into_iter().collect();
        let load_vs = |vs: &nn::VarStore, prefix: &str| -> Result<(), String> {
            tch::no_grad(|| {
                for (name, mut var) in vs.variables() {
                    let saved = map
                        .get(&format!("{prefix}.{name}"))
                        .ok_or_else(|| format!("checkpoint lacks `{prefix}.{name}`"))?;
                    if saved.size() != var.size() {
                        return Err(format!("`{name}` has another shape in the checkpoint"));
                    }
                    var.copy_(&saved.to_device(var.device()));
                }
                Ok(())
            })
        };
        load_vs(&self.vs, "net")?;
        if let Some(target) = &self.target {
            load_vs(&target.vs, "target")?;
        }
        let saved_alpha = map.get("log_alpha").ok_or("checkpoint lacks `log_alpha`")?;
        tch::no_grad(|| {
            self.log_alpha
                .copy_(&saved_alpha.to_device(self.log_alpha.device()))
        });
        self.actor_opt.load_state("opt.actor", &map)?;
        self.critic_opt.load_state("opt.critic", &map)?;
        self.alpha_opt.load_state("opt.alpha", &map)?;
        if let Some(opt) = &mut self.ppo_opt {
            opt.load_state("opt.ppo", &map)?;
        }
        if let Some(opt) = &mut self.ham_opt {
            opt.load_state("opt.ham", &map)?;
        }
        let counters = map.get("counters").ok_or("checkpoint lacks `counters`")?;
        self.critic_updates = counters.int64_value(&[0]) as u64;
        self.actor_updates = counters.int64_value(&[1]) as u64;
        Ok(())
    }
}

fn set_requires_grad(params: &[Tensor], on: bool) {
    for p in params {
        let _ = p.set_requires_grad(on);
    }
}

/// CrossQ's critic pass: one train-mode forward over the concatenation of the current pairs
/// `(s, a)` and the next pairs `(s', a')`, so batch normalisation normalises both with the same
/// statistics; returns `(Q(s, a), sg(Q(s', a')))`, each `[2, N]`.
pub fn joint_q(
    critic: &mut tap_net::nn::critic::TwinCritic,
    now: (&Tensor, &Tensor),
    next: (&Tensor, &Tensor),
) -> (Tensor, Tensor) {
    let n = now.0.size()[0];
    let states = Tensor::cat(&[now.0, next.0], 0);
    let actions = Tensor::cat(&[now.1, next.1], 0);
    let q = critic.forward(&states, &actions, true);
    (q.narrow(1, 0, n), q.narrow(1, n, n).detach())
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
