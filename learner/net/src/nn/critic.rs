//! The twin critics (`NOTES.md`, "Heads"): each normalises its state-feature and action inputs,
//! concatenates them, and applies two 256-wide layers with normalisation, ReLU and a skip
//! connection, then Dense(1).
//!
//! ```text
//! x  = [Norm(s), Norm(a)]
//! h1 = ReLU(Norm(Dense_256(x)))
//! h2 = ReLU(Norm(Dense_256(h1))) + h1
//! Q  = Dense_1(h2)
//! ```
//! `Norm` is [`BatchRenorm`]: plain batch normalisation for CrossQ, Batch Renormalization for SAC.
//! Inputs are `[N, features]` (the caller flattens batch and time); the output is `[N]`.

use crate::nn::norm::{BatchRenorm, RenormConfig};
use tch::{nn, Tensor};

/// Hidden width of each critic.
pub const HIDDEN: i64 = 256;

/// One Q-function.
#[derive(Debug)]
pub struct Critic {
    norm_state: BatchRenorm,
    norm_action: BatchRenorm,
    fc1: nn::Linear,
    norm1: BatchRenorm,
    fc2: nn::Linear,
    norm2: BatchRenorm,
    out: nn::Linear,
}

impl Critic {
    /// A critic of `state_dim` features and `action_dim` actions under `path`.
    pub fn new(path: &nn::Path, state_dim: i64, action_dim: i64, norm: RenormConfig) -> Self {
        Self {
            norm_state: BatchRenorm::new(path / "norm_state", state_dim, norm),
            norm_action: BatchRenorm::new(path / "norm_action", action_dim, norm),
            fc1: nn::linear(
                path / "fc1",
                state_dim + action_dim,
                HIDDEN,
                Default::default(),
            ),
            norm1: BatchRenorm::new(path / "norm1", HIDDEN, norm),
            fc2: nn::linear(path / "fc2", HIDDEN, HIDDEN, Default::default()),
            norm2: BatchRenorm::new(path / "norm2", HIDDEN, norm),
            out: nn::linear(path / "out", HIDDEN, 1, Default::default()),
        }
    }

    /// `Q(s, a)` for `state: [N, S]`, `action: [N, A]`; train mode uses and updates batch statistics.
    pub fn forward(&mut self, state: &Tensor, action: &Tensor, train: bool) -> Tensor {
        let x = Tensor::cat(
            &[
                self.norm_state.forward(state, train),
                self.norm_action.forward(action, train),
            ],
            -1,
        );
        let h1 = self.norm1.forward(&x.apply(&self.fc1), train).relu();
        let h2 = self.norm2.forward(&h1.apply(&self.fc2), train).relu() + &h1;
        h2.apply(&self.out).squeeze_dim(-1)
    }
}

/// The ensemble of two critics.
#[derive(Debug)]
pub struct TwinCritic {
    /// The two Q-functions.
    pub critics: [Critic; 2],
}

impl TwinCritic {
    /// Two critics under `path/q0` and `path/q1`.
    pub fn new(path: &nn::Path, state_dim: i64, action_dim: i64, norm: RenormConfig) -> Self {
        Self {
            critics: [
                Critic::new(&(path / "q0"), state_dim, action_dim, norm),
                Critic::new(&(path / "q1"), state_dim, action_dim, norm),
            ],
        }
    }

    /// Both Q-values, `[2, N]`.
    pub fn forward(&mut self, state: &Tensor, action: &Tensor, train: bool) -> Tensor {
        let [q0, q1] = &mut self.critics;
        Tensor::stack(
            &[
                q0.forward(state, action, train),
                q1.forward(state, action, train),
            ],
            0,
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::{Device, Kind};

    #[test]
    fn twin_critics_are_independent_and_shaped() {
        tch::manual_seed(0);
        let vs = nn::VarStore::new(Device::Cpu);
        let mut twin = TwinCritic::new(&vs.root(), 6, 2, RenormConfig::batch_norm());
        let s = Tensor::randn([10, 6], (Kind::Float, Device::Cpu));
        let a = Tensor::randn([10, 2], (Kind::Float, Device::Cpu));
        let q = twin.forward(&s, &a, true);
        assert_eq!(q.size(), [2, 10]);
        let gap = (q.get(0) - q.get(1)).abs().max().double_value(&[]);
        assert!(gap > 1e-4, "two differently initialised critics");
        // Eval mode runs on running statistics, so a single row is fine.
        let q1 = twin.forward(&s.narrow(0, 0, 1), &a.narrow(0, 0, 1), false);
        assert_eq!(q1.size(), [2, 1]);
        // The action input reaches the output.
        let a2 = &a + 1.0;
        let qa = twin.forward(&s, &a2, false);
        let qb = twin.forward(&s, &a, false);
        assert!((qa - qb).abs().max().double_value(&[]) > 1e-5);
    }
}
