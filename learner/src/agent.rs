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
//! Each algorithm is its own module behind one trait, `Update`: `crossq` and `sac` (both built
//! on `soft_actor_critic`, which writes the two losses above once), `rnd`, and the on-policy
//! comparison systems `ppo` (PPO-TAP, PPO-LSTM) and `ham` (HAM). [`Agent`] holds the shared
//! network and the one algorithm its configuration names.

mod backbone_halves;
mod critic_pair;
mod crossq;
mod ham;
mod ppo;
mod rnd;
mod sac;
mod second_thread;
mod soft_actor_critic;

pub use backbone_halves::{BackboneHalves, Features};
pub use critic_pair::{CriticPair, CriticPass};
pub use ham::{final_correct_rewards, HamConfig};
pub use ppo::PpoConfig;
pub use second_thread::SecondThread;
pub use soft_actor_critic::{joint_q, JointQ};

use crate::batch::{BatchTargets, EpisodeBatch};
use crate::flat::FlatParams;
use crate::optim::{exponential_decay, linear_ramp, warmup_cosine, AdamWConfig};
use crate::utd::UtdSchedule;
use std::collections::{BTreeMap, HashMap};
use tap_net::nn::network::{ByHand, NetworkSpec, TapNetwork};
pub use tap_net::nn::norm::CriticNorm;
use tap_net::nn::norm::CriticNormConfig;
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
    /// Linear from the configured rate to `final_value` at the end (the official PPO-LSTM
    /// experiment's `schedule_type: LINEAR`, to its default `final_value` of 0;
    /// `docs/comparison-systems.md`).
    Linear {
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
    /// The critics' normalisation: batch_norm, batch_renorm, layer_norm or none. It is the
    /// dense backbone's (its input and hidden layers; the official `critic_norm`).
    pub critic_norm: CriticNorm,
    /// The normalisation of the critics' state and action inputs (the official
    /// `critic_state_norm` and `critic_action_hint_norm`); unset: as `critic_norm`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub critic_input_norm: Option<CriticNorm>,
    /// Each optimiser (actor, critic, temperature) scales its gradients down to this global L2
    /// norm before its step, as optax's `clip_by_global_norm` in the official optimiser chain
    /// (`max_grad_norm`); unset: no clipping, the official default (`inf`). PPO clips with
    /// `ppo.max_grad_norm` instead.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max_grad_norm: Option<f64>,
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
    /// Run the twin critics' passes at the same time, critic 0 on the update thread and critic
    /// 1 on a thread of its own, one libtorch thread each (`agent::critic_pair`). The numbers
    /// are the same either way; it pays where a core is idle while the learner updates (`tap
    /// train` with the actors held by the rate limiter, or `tap learner` on a host of its own).
    #[serde(default)]
    pub parallel_critics: bool,
    /// Run the backbone's forward and backward passes in two halves of the batch's episodes at
    /// the same time, the first on the update thread and the second on the same thread as
    /// critic 1 (`agent::backbone_halves`). The features are the same; the weight gradients
    /// are summed in two parts and the dropout masks drawn from two seed streams, so the
    /// numbers differ from one pass in the last bits and in which units are dropped.
    #[serde(default)]
    pub parallel_backbone: bool,
    /// Run the image encoders' training passes (the ViT's forward and backward) as loops
    /// written out over host memory (`tap_net::nn::vit`'s `forward_taped`) instead of through
    /// autograd, on the CPU. The same equations and dropout masks: the numbers differ from
    /// autograd's in the last bits only (tested). Off, or off the CPU: autograd.
    #[serde(default = "yes")]
    pub vit_by_hand: bool,
    /// Run the transformer backbone's blocks in the training passes as loops written out over
    /// host memory (`tap_net::nn::transformer`'s `forward_taped`) instead of through autograd,
    /// on the CPU; the input layer and the heads stay autograd's. The same equations and
    /// dropout masks: the numbers differ from autograd's in the last bits only (tested). Off,
    /// off the CPU, or with the LSTM backbone: autograd.
    #[serde(default = "yes")]
    pub backbone_by_hand: bool,
    /// Divide the prediction loss, in the reward and in the predictor's loss term, by a blind
    /// guess's expected loss ([`AgentConfig::blind_guess_loss`]), as APPLE does with the
    /// package versions it pins (`docs/reference/official-implementation.md`, "Loss
    /// scaling"). Off: the raw cross-entropy and mean squared error.
    #[serde(default = "yes")]
    pub normalize_loss: bool,
    /// The task's blind-guess loss (`ln K`, `mean(target_std^2)`). It comes from the task, not
    /// from the TOML: the run's wiring sets it from the environment's prediction spec.
    #[serde(skip, default = "one")]
    pub blind_guess_loss: f64,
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
    /// The training passes to run by hand (`vit_by_hand`, `backbone_by_hand`).
    pub fn by_hand(&self) -> ByHand {
        ByHand {
            vit: self.vit_by_hand,
            backbone: self.backbone_by_hand,
        }
    }

    /// The update-to-data schedule.
    pub fn utd(&self) -> UtdSchedule {
        UtdSchedule {
            start: self.utd_start,
            end: self.utd_end,
            ramp: self.utd_ramp,
        }
    }

    /// Whether an update runs part of its work on the learner's second thread
    /// (`agent::second_thread`): the twin critics or the backbone's halves.
    pub fn second_thread(&self) -> bool {
        self.parallel_critics || self.parallel_backbone
    }

    /// The off-policy optimisers' settings: the official AdamW constants and `max_grad_norm`.
    pub fn optimiser(&self) -> AdamWConfig {
        AdamWConfig {
            max_grad_norm: self.max_grad_norm,
            ..self.adamw
        }
    }

    /// The critics' normalisations, with `renorm_warmup` for Batch Renormalization.
    pub fn critic_norms(&self) -> CriticNormConfig {
        CriticNormConfig {
            inputs: self
                .critic_input_norm
                .unwrap_or(self.critic_norm)
                .layer_config(self.renorm_warmup),
            hidden: self.critic_norm.layer_config(self.renorm_warmup),
        }
    }

    /// What [`prediction_loss`] divides by: the blind-guess loss when `normalize_loss`, else 1.
    pub fn loss_divisor(&self) -> f64 {
        if self.normalize_loss {
            self.blind_guess_loss
        } else {
            1.0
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

/// What every algorithm's update works on: the online network, its parameters, their flat
/// layout and the configuration.
pub(crate) struct Model<'a> {
    /// The online network's parameters.
    pub vs: &'a nn::VarStore,
    /// The online network.
    pub net: &'a mut TapNetwork,
    /// The online parameters and gradients, laid out as [`GROUPS`].
    pub flat: &'a FlatParams,
    /// The configuration.
    pub config: &'a AgentConfig,
}

/// One algorithm: its own optimisers and state beside the shared network, its update, and what
/// a checkpoint keeps of it. [`Agent`] holds the one its configuration names: `crossq`, `sac`,
/// `rnd`, `ppo` or `ham`.
pub(crate) trait Update: Send {
    /// One update from `batch`; `updates` counts it (1 for the first), `progress` in [0, 1]
    /// drives the learning-rate schedules.
    fn update(
        &mut self,
        model: Model<'_>,
        batch: &EpisodeBatch,
        progress: f64,
        updates: u64,
    ) -> Metrics;

    /// Actor updates so far, where the algorithm counts them apart from its updates.
    fn actor_updates(&self) -> u64 {
        0
    }

    /// Restores the actor-update count from a checkpoint.
    fn set_actor_updates(&mut self, _count: u64) {}

    /// The temperature, where the algorithm tunes one.
    fn alpha(&self) -> Option<f64> {
        None
    }

    /// This algorithm's tensors, named, for a checkpoint.
    fn state(&self, out: &mut Vec<(String, Tensor)>);

    /// Restores them from a checkpoint's tensors.
    fn load_state(&mut self, saved: &HashMap<String, Tensor>) -> Result<(), String>;
}

/// The learner's trainable state: the network and the configured algorithm's.
pub struct Agent {
    /// The online network's parameters.
    pub vs: nn::VarStore,
    /// The online network.
    pub net: TapNetwork,
    /// The online parameters and gradients, laid out critic | encoder+backbone | actor+predictor.
    flat: FlatParams,
    config: AgentConfig,
    /// Updates so far (critic updates; one per iteration or step for the on-policy systems).
    updates: u64,
    algorithm: Box<dyn Update>,
}

/// The parameter groups of the flat layout, in order: the critic optimiser owns groups 0..=1,
/// the actor optimiser groups 1..=2, so each is one contiguous slice and both update the shared
/// encoder and backbone (`docs/reference/official-implementation.md`, "Agent").
const GROUPS: [&[&str]; 3] = [
    &["critic"],
    &["encoder", "backbone"],
    &["actor", "predictor"],
];

impl AgentConfig {
    /// The learning rate of `peak` at `progress` (0 to 1 over `task.total_env_steps`) under the
    /// schedule.
    pub fn lr(&self, peak: f64, progress: f64) -> f64 {
        match self.lr_schedule {
            LrSchedule::Constant => peak,
            LrSchedule::WarmupCosine { warmup } => warmup_cosine(peak, warmup, progress),
            LrSchedule::Exponential { final_value } => {
                exponential_decay(peak, final_value, progress)
            }
            LrSchedule::Linear { final_value } => linear_ramp(peak, final_value, 1.0, progress),
        }
    }
}

/// Per-transition prediction loss `[B, T]` of predictions `[B, T, P]`, divided by `divisor`
/// ([`AgentConfig::loss_divisor`]):
///
/// `l_t = -log softmax(pred_t)[y] / divisor` (classification),
/// `l_t = mean_j (pred_tj - y_tj)^2 / divisor` (regression).
pub fn prediction_loss(pred: &Tensor, targets: &BatchTargets, divisor: f64) -> Tensor {
    let loss = match targets {
        BatchTargets::Class(labels) => -pred
            .log_softmax(-1, Kind::Float)
            .gather(-1, &labels.unsqueeze(-1), false)
            .squeeze_dim(-1),
        BatchTargets::Values(values) => (pred - values).square().mean_dim(-1, false, Kind::Float),
    };
    if divisor == 1.0 {
        loss
    } else {
        loss / divisor
    }
}

/// The reward at replay time: `r_t = base_reward_t - sg(l_t)`.
pub fn recompute_rewards(base_rewards: &Tensor, prediction_loss: &Tensor) -> Tensor {
    base_rewards - prediction_loss.detach()
}

/// Inserts the training batch's two accuracies over its valid steps (classification only):
/// `train/accuracy`, the share whose most probable class is the label, and
/// `train/above_chance`, the share whose label has a probability above 1/K, the accuracy the
/// official curves plot (`docs/reference/official-implementation.md`, "Accuracy in the official
/// curves"; tap's evaluations report both as `eval/*_accuracy` and `eval/*_above_chance`).
///
/// The second is read off the update's own per-step loss `l_t = -log p_t(y) / divisor`
/// ([`prediction_loss`]) rather than a second softmax: `p_t(y) > 1/K  <=>  l_t divisor < ln K`.
fn insert_accuracies(
    m: &mut Metrics,
    pred: &Tensor,
    step_loss: &Tensor,
    divisor: f64,
    targets: &BatchTargets,
    valid: &Tensor,
) {
    let BatchTargets::Class(labels) = targets else {
        return;
    };
    let classes = pred.size().last().copied().unwrap_or(1).max(1);
    let argmax_correct = pred
        .argmax(-1, false)
        .eq_tensor(labels)
        .to_kind(Kind::Float);
    let above_chance = (step_loss.detach() * divisor)
        .lt((classes as f64).ln())
        .to_kind(Kind::Float);
    let shares = Tensor::stack(
        &[
            masked_mean(&argmax_correct, valid),
            masked_mean(&above_chance, valid),
        ],
        0,
    );
    let shares = Vec::<f64>::try_from(&shares).unwrap_or_default();
    if let [accuracy, above] = shares[..] {
        m.insert("train/accuracy", accuracy);
        m.insert("train/above_chance", above);
    }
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
        // The on-policy systems' value head sits in the critic group ("critic_value"), so it
        // is declared before the flat layout takes every parameter.
        let value_head = config
            .algorithm
            .is_on_policy()
            .then(|| on_policy_value_head(&vs, &net));
        let flat = FlatParams::new(&vs, &GROUPS, true).expect("every parameter in a group");
        let algorithm: Box<dyn Update> = match (config.algorithm, value_head) {
            (Algorithm::CrossQ, _) => Box::new(crossq::CrossQ::new(
                crossq::NoTarget,
                &vs,
                &flat,
                &spec,
                &config,
            )),
            // The target network is made before anything else draws from libtorch's generator
            // after the online network, so a seed gives the same networks as it always did.
            (Algorithm::Sac, _) => {
                let target = soft_actor_critic::Target::new(&vs, &spec);
                Box::new(sac::Sac::new(target, &vs, &flat, &spec, &config))
            }
            (Algorithm::Rnd, _) => Box::new(rnd::Rnd::new(&flat, &config)),
            (Algorithm::Ppo, Some(head)) => Box::new(ppo::Ppo::new(head, &flat, &config)),
            (Algorithm::Ham, Some(head)) => Box::new(ham::Ham::new(head, &flat, &config)),
            (Algorithm::Ppo | Algorithm::Ham, None) => {
                unreachable!("on-policy algorithms get a value head above")
            }
        };
        Self {
            vs,
            net,
            flat,
            config,
            updates: 0,
            algorithm,
        }
    }

    /// The configuration.
    pub fn config(&self) -> &AgentConfig {
        &self.config
    }

    /// The temperature, where the algorithm tunes one (CrossQ, SAC).
    pub fn alpha(&self) -> Option<f64> {
        self.algorithm.alpha()
    }

    /// Updates so far: critic updates, or the on-policy systems' iterations and steps.
    pub fn updates(&self) -> u64 {
        self.updates
    }

    /// One update from `batch` (see the module doc for each algorithm's); `progress` in [0, 1]
    /// drives the learning-rate schedule.
    pub fn update(&mut self, batch: &EpisodeBatch, progress: f64) -> Metrics {
        let model = Model {
            vs: &self.vs,
            net: &mut self.net,
            flat: &self.flat,
            config: &self.config,
        };
        let updates = self.updates + 1;
        let metrics = self.algorithm.update(model, batch, progress, updates);
        self.updates = updates;
        metrics
    }

    /// Everything a checkpoint must hold to resume bit for bit, as named tensors.
    pub fn state(&self) -> Vec<(String, Tensor)> {
        let mut out: Vec<(String, Tensor)> = self
            .vs
            .variables()
            .into_iter()
            .map(|(k, v)| (format!("net.{k}"), v))
            .collect();
        self.algorithm.state(&mut out);
        out.push((
            "counters".into(),
            Tensor::from_slice(&[self.updates as i64, self.algorithm.actor_updates() as i64]),
        ));
        out
    }

    /// Restores a state made by [`Agent::state`] for the same spec and configuration.
    pub fn load_state(&mut self, state: Vec<(String, Tensor)>) -> Result<(), String> {
        let map: HashMap<String, Tensor> = state.into_iter().collect();
        load_var_store(&self.vs, "net", &map)?;
        self.algorithm.load_state(&map)?;
        let counters = map.get("counters").ok_or("checkpoint lacks `counters`")?;
        self.updates = counters.int64_value(&[0]) as u64;
        self.algorithm
            .set_actor_updates(counters.int64_value(&[1]) as u64);
        Ok(())
    }
}

/// Copies the checkpoint's `prefix.<name>` tensors into every variable of `vs`.
fn load_var_store(
    vs: &nn::VarStore,
    prefix: &str,
    saved: &HashMap<String, Tensor>,
) -> Result<(), String> {
    tch::no_grad(|| {
        for (name, mut var) in vs.variables() {
            let tensor = saved
                .get(&format!("{prefix}.{name}"))
                .ok_or_else(|| format!("checkpoint lacks `{prefix}.{name}`"))?;
            if tensor.size() != var.size() {
                return Err(format!("`{name}` has another shape in the checkpoint"));
            }
            var.copy_(&tensor.to_device(var.device()));
        }
        Ok(())
    })
}

/// How many actor steps update `updates` takes: `policy_updates` every `policy_delay` updates
/// (CrossQ, SAC, and TAP-RND's prediction steps), none in between.
fn actor_schedule(config: &AgentConfig, updates: u64) -> u64 {
    if updates.is_multiple_of(config.policy_delay.max(1)) {
        config.policy_updates.max(1)
    } else {
        0
    }
}

/// The on-policy systems' value head on the backbone (PPO's critic, HAM's baseline).
fn on_policy_value_head(vs: &nn::VarStore, net: &TapNetwork) -> nn::Linear {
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
}

/// The actions' pre-squash samples `u` the on-policy updates score: the actors' own, else
/// (episodes recorded without them) recovered from the stored actions, by atanh for the
/// tanh-Gaussian and as they are for the clipped Gaussian; either way a saturated or clipped
/// action then gets a wrong log-probability.
fn raw_actions(net: &TapNetwork, batch: &EpisodeBatch) -> Tensor {
    match (&batch.raw_actions, net.policy_kind()) {
        (Some(raw), _) => raw.shallow_clone(),
        (None, PolicyKind::TanhGaussian) => batch.actions.clamp(-1.0 + 1e-6, 1.0 - 1e-6).atanh(),
        (None, PolicyKind::ClippedGaussian) => batch.actions.shallow_clone(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_training_accuracies_count_argmax_and_above_chance_over_valid_steps() {
        // Three classes, so chance is 1/3. Step 0: argmax right and p = 0.79. Step 1: argmax
        // wrong, yet p(label) = 0.47 is above chance. Step 2: both wrong. Step 3 would be
        // right in both, but it is padding.
        let pred = Tensor::from_slice(&[
            2.0f32, 0.0, 0.0, 1.0, 0.9, -5.0, 0.0, 0.0, 3.0, 5.0, 0.0, 0.0,
        ])
        .view([1, 4, 3]);
        let labels = BatchTargets::Class(Tensor::from_slice(&[0i64, 1, 0, 0]).view([1, 4]));
        let valid = Tensor::from_slice(&[1.0f32, 1.0, 1.0, 0.0]).view([1, 4]);
        let divisor = 3f64.ln();
        let step_loss = prediction_loss(&pred, &labels, divisor);
        let mut m = Metrics::new();
        insert_accuracies(&mut m, &pred, &step_loss, divisor, &labels, &valid);
        assert!((m["train/accuracy"] - 1.0 / 3.0).abs() < 1e-6, "{m:?}");
        assert!((m["train/above_chance"] - 2.0 / 3.0).abs() < 1e-6, "{m:?}");

        let values = BatchTargets::Values(Tensor::zeros([1, 4, 3], (Kind::Float, Device::Cpu)));
        let step_loss = prediction_loss(&pred, &values, 1.0);
        let mut m = Metrics::new();
        insert_accuracies(&mut m, &pred, &step_loss, 1.0, &values, &valid);
        assert!(m.is_empty(), "regression has no accuracy: {m:?}");
    }
}
