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
        Self::from_gemms(&ForwardGemms::of(spec, b, t + 1)?, config, b, t)
    }

    /// The same from the network's products `g` over `b` episodes of `t + 1` observations
    /// (`ForwardGemms::of(spec, b, t + 1)`), for a caller that times those products too.
    pub fn from_gemms(g: &ForwardGemms, config: &AgentConfig, b: i64, t: i64) -> Option<Self> {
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
