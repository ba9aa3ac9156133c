//! Matrix-product FLOPs of one update, per phase, counted from the network's shapes
//! ([`tap_net::nn::flops`]) and the passes each algorithm's steps make (`agent::soft_actor_critic`,
//! `agent::rnd`). For `b` episodes of `t` transitions (`t + 1` observations):
//!
//! ```text
//! CrossQ critic step   fwd: F + P + pi(no grad) + 2 Q(2 b (t+1) rows)   bwd: 2 (F + P + Q)
//! SAC critic step      fwd: F + P + pi(no grad) + F' + Q'(b (t+1)) + Q(b t)  bwd: 2 (F + P + Q)
//! actor step           fwd: F + pi + P + Q(b (t+1))                      bwd: 2 (F + pi + P) + Q
//! RND step             fwd: F + P                                        bwd: 2 (F + P)
//! ```
//! F: encoder and backbone over every observation; P: predictor over the `t` steps; pi: actor
//! head; Q: both critics; primes: SAC's target network. Backward costs twice the forward where
//! both a layer's input and weight gradients are needed, once where only the input's is (the
//! actor step's critic, its weights frozen), and nothing under `no_grad`. The first layer's
//! unneeded input gradient is counted too: an overcount below 1%.

use crate::agent::{AgentConfig, Algorithm};
use tap_net::nn::flops::{total, ForwardGemms};
use tap_net::nn::network::NetworkSpec;

/// Forward and backward matrix-product FLOPs of one optimiser step.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct StepFlops {
    /// The forward passes.
    pub forward: f64,
    /// The backward pass.
    pub backward: f64,
}

impl StepFlops {
    /// Forward plus backward.
    pub fn total(&self) -> f64 {
        self.forward + self.backward
    }
}

/// One update's FLOPs, by phase.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct UpdateFlops {
    /// The critic step (`None` for TAP-RND, which has no critic).
    pub critic: Option<StepFlops>,
    /// One actor step (TAP-RND: its prediction step).
    pub actor: StepFlops,
    /// Actor steps per update on average (`policy_updates / policy_delay`).
    pub actor_steps_per_update: f64,
}

impl UpdateFlops {
    /// The FLOPs of `algorithm`'s update of `spec` on `b` episodes of `t` transitions; `None`
    /// for the on-policy systems and the LSTM or glimpse networks, which are not counted.
    pub fn of(spec: &NetworkSpec, config: &AgentConfig, b: i64, t: i64) -> Option<Self> {
        let g = ForwardGemms::of(spec, b, t + 1)?;
        let rows = (b * (t + 1)) as f64;
        let f = g.features();
        // The predictor and policy heads: `ForwardGemms` counts them over every observation;
        // the predictor scores the `t` steps only.
        let p = total(&g.predictor) * t as f64 / (t + 1) as f64;
        let pi = total(&g.policy);
        let q_row = total(&g.critic_row);
        let actor_steps_per_update =
            config.policy_updates.max(1) as f64 / config.policy_delay.max(1) as f64;
        let critic = match config.algorithm {
            Algorithm::CrossQ => {
                let q = q_row * 2.0 * rows;
                Some(StepFlops {
                    forward: f + p + pi + q,
                    backward: 2.0 * (f + p + q),
                })
            }
            Algorithm::Sac => {
                let q = q_row * (b * t) as f64;
                Some(StepFlops {
                    forward: f + p + pi + f + q_row * rows + q,
                    backward: 2.0 * (f + p + q),
                })
            }
            Algorithm::Rnd => None,
            Algorithm::Ppo | Algorithm::Ham => return None,
        };
        let actor = match config.algorithm {
            Algorithm::Rnd => StepFlops {
                forward: f + p,
                backward: 2.0 * (f + p),
            },
            _ => {
                let q = q_row * rows;
                StepFlops {
                    forward: f + pi + p + q,
                    backward: 2.0 * (f + pi + p) + q,
                }
            }
        };
        Some(Self {
            critic,
            actor,
            actor_steps_per_update,
        })
    }

    /// FLOPs per update on average: the critic step and the update's share of actor steps.
    pub fn per_update(&self) -> f64 {
        self.critic.map_or(0.0, |c| c.total()) + self.actor.total() * self.actor_steps_per_update
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tap_net::nn::network::ObsField;

    fn spec() -> NetworkSpec {
        NetworkSpec {
            fields: vec![ObsField {
                name: "glimpse".into(),
                shape: vec![27],
                is_u8: false,
            }],
            action_dim: 2,
            prediction_dim: 2,
            transformer: Default::default(),
            lstm: None,
            vit: Default::default(),
            critic_norm: tap_net::nn::norm::RenormConfig::batch_norm(),
            glimpse: None,
            policy: Default::default(),
        }
    }

    fn config(algorithm: Algorithm) -> AgentConfig {
        AgentConfig {
            algorithm,
            gamma: 0.99,
            lr_actor: 3e-4,
            lr_critic: 6e-5,
            lr_alpha: 6e-5,
            lr_schedule: crate::agent::LrSchedule::Constant,
            policy_delay: 2,
            policy_updates: 2,
            tau: 0.005,
            critic_norm: tap_net::nn::norm::CriticNorm::BatchNorm,
            renorm_warmup: 100_000,
            prediction_loss_weight: 1.0,
            policy_gradient_to_backbone: true,
            normalize_loss: true,
            blind_guess_loss: 1.0,
            batch_episodes: 8,
            utd_start: 1.0,
            utd_end: 1.0,
            utd_ramp: 0.0,
            weights_every: 50,
            checkpoint_every: 5000,
            initial_log_alpha: 0.0,
            adamw: crate::optim::AdamWConfig::default(),
            ppo: Default::default(),
            ham: Default::default(),
        }
    }

    /// The phases differ by exactly the passes the table in the module doc says they do.
    #[test]
    fn each_phase_counts_the_passes_its_step_makes() {
        let s = spec();
        let (b, t) = (8, 16);
        let g = ForwardGemms::of(&s, b, t + 1).expect("counted");
        let rows = (b * (t + 1)) as f64;
        let q_row = total(&g.critic_row);
        let crossq = UpdateFlops::of(&s, &config(Algorithm::CrossQ), b, t).expect("counted");
        let critic = crossq.critic.expect("CrossQ has a critic step");
        // The joint pass scores twice the rows the actor step's critic does.
        assert!((critic.forward - crossq.actor.forward - q_row * rows).abs() < 1.0);
        // Critic step: everything it runs with gradients, twice; the actor step's critic
        // only passes its input gradient back.
        let pi = total(&g.policy);
        assert!((critic.backward - 2.0 * (critic.forward - pi)).abs() < 1.0);
        assert!((crossq.actor.backward - (2.0 * crossq.actor.forward - q_row * rows)).abs() < 1.0);
        assert_eq!(crossq.actor_steps_per_update, 1.0);
        assert_eq!(crossq.per_update(), critic.total() + crossq.actor.total());
        // TAP-RND: features and predictor only.
        let rnd = UpdateFlops::of(&s, &config(Algorithm::Rnd), b, t).expect("counted");
        assert!(rnd.critic.is_none());
        let p = total(&g.predictor) * t as f64 / (t + 1) as f64;
        assert!((rnd.actor.forward - (g.features() + p)).abs() < 1.0);
        // SAC's critic step adds the target network's features and critic.
        let sac = UpdateFlops::of(&s, &config(Algorithm::Sac), b, t).expect("counted");
        let sac_critic = sac.critic.expect("SAC has a critic step");
        assert!(sac_critic.forward > critic.forward + g.features() - q_row * rows);
        assert!(UpdateFlops::of(&s, &config(Algorithm::Ppo), b, t).is_none());
    }
}
