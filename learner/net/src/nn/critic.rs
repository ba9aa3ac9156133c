//! The twin critics (`docs/reference/official-implementation.md`, "Agent"): each normalises its state-feature and action inputs,
//! concatenates them, and applies two 256-wide layers with normalisation, ReLU and a skip
//! connection, then Dense(1). The layout is the official implementation's
//! (`agent/critic_head.py`, `QFunctionCriticHead` + `DenseQFunctionBackbone` with
//! `critic_skip_connections: true`):
//!
//! ```text
//! j  = [Norm_s(s), Norm_a(a)]
//! h1 = ReLU(Norm_1(Dense_256(Norm_in(j))))
//! h2 = ReLU(Norm_2(Dense_256(h1)) + pad_256(j))    the skip carries the input, zero-padded
//! Q  = Dense_1(h2)
//! ```
//! `Norm` is [`BatchRenorm`]: plain batch normalisation for CrossQ, Batch Renormalization for SAC.
//! `Norm_1` and `Norm_2` always run on batch statistics, in evaluation too: the official backbone
//! calls them without its `evaluation_mode` flag, so they are in train mode on every call, and
//! the published numbers were made that way. `Norm_s` and `Norm_a` can differ from `Norm_in`,
//! `Norm_1` and `Norm_2`, and either set can be LayerNorm or nothing ([`CriticNormConfig`]), as
//! in the official LSTM experiments. Inputs are `[N, features]` (the caller flattens batch and
//! time); the output is `[N]`.

use crate::nn::norm::{CriticNormConfig, Normalization};
use tch::{nn, Tensor};

/// Hidden width of each critic.
pub const HIDDEN: i64 = 256;

/// One Q-function.
#[derive(Debug)]
pub struct Critic {
    norm_state: Normalization,
    norm_action: Normalization,
    norm_in: Normalization,
    fc1: nn::Linear,
    norm1: Normalization,
    fc2: nn::Linear,
    norm2: Normalization,
    out: nn::Linear,
}

impl Critic {
    /// A critic of `state_dim` features and `action_dim` actions under `path`.
    pub fn new(path: &nn::Path, state_dim: i64, action_dim: i64, norm: CriticNormConfig) -> Self {
        let (inputs, hidden) = (norm.inputs, norm.hidden);
        Self {
            norm_state: Normalization::new(path / "norm_state", state_dim, inputs),
            norm_action: Normalization::new(path / "norm_action", action_dim, inputs),
            norm_in: Normalization::new(path / "norm_in", state_dim + action_dim, hidden),
            fc1: nn::linear(
                path / "fc1",
                state_dim + action_dim,
                HIDDEN,
                Default::default(),
            ),
            norm1: Normalization::new(path / "norm1", HIDDEN, hidden),
            fc2: nn::linear(path / "fc2", HIDDEN, HIDDEN, Default::default()),
            norm2: Normalization::new(path / "norm2", HIDDEN, hidden),
            out: nn::linear(path / "out", HIDDEN, 1, Default::default()),
        }
    }

    /// `Q(s, a)` for `state: [N, S]`, `action: [N, A]`; train mode uses and updates batch
    /// statistics in the input normalisations (the hidden ones always do, see the module doc).
    pub fn forward(&mut self, state: &Tensor, action: &Tensor, train: bool) -> Tensor {
        let joined = Tensor::cat(
            &[
                self.norm_state.forward(state, train),
                self.norm_action.forward(action, train),
            ],
            -1,
        );
        let x = self.norm_in.forward(&joined, train);
        let h1 = self.norm1.forward(&x.apply(&self.fc1), true).relu();
        let skip = Self::fit_width(&joined, HIDDEN);
        let h2 = (self.norm2.forward(&h1.apply(&self.fc2), true) + skip).relu();
        h2.apply(&self.out).squeeze_dim(-1)
    }

    /// Every normalisation keeps its running statistics in train mode (a target critic).
    pub fn freeze_statistics(&mut self) {
        for norm in [
            &mut self.norm_state,
            &mut self.norm_action,
            &mut self.norm_in,
            &mut self.norm1,
            &mut self.norm2,
        ] {
            norm.freeze_statistics();
        }
    }

    /// `x: [N, F]` zero-padded or cut to `[N, width]`, as the official skip connection does.
    fn fit_width(x: &Tensor, width: i64) -> Tensor {
        let features = x.size()[1];
        if features >= width {
            x.narrow(1, 0, width)
        } else {
            x.constant_pad_nd([0, width - features])
        }
    }
}

/// The ensemble of two critics.
#[derive(Debug)]
pub struct TwinCritic {
    /// The two Q-functions.
    pub critics: [Critic; 2],
}

impl TwinCritic {
    /// Both critics keep their running statistics in train mode (a target network).
    pub fn freeze_statistics(&mut self) {
        for critic in &mut self.critics {
            critic.freeze_statistics();
        }
    }

    /// Two critics under `path/q0` and `path/q1`.
    pub fn new(path: &nn::Path, state_dim: i64, action_dim: i64, norm: CriticNormConfig) -> Self {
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
        let mut twin = TwinCritic::new(&vs.root(), 6, 2, CriticNormConfig::batch_norm());
        let s = Tensor::randn([10, 6], (Kind::Float, Device::Cpu));
        let a = Tensor::randn([10, 2], (Kind::Float, Device::Cpu));
        let q = twin.forward(&s, &a, true);
        assert_eq!(q.size(), [2, 10]);
        let gap = (q.get(0) - q.get(1)).abs().max().double_value(&[]);
        assert!(gap > 1e-4, "two differently initialised critics");
        // Eval mode runs the input normalisations on running statistics; the hidden ones use the
        // batch, so the output of one row depends on the rows beside it.
        let q1 = twin.forward(&s.narrow(0, 0, 1), &a.narrow(0, 0, 1), false);
        assert_eq!(q1.size(), [2, 1]);
        let together = twin.forward(&s, &a, false);
        let alone = twin.forward(&s.narrow(0, 0, 5), &a.narrow(0, 0, 5), false);
        let gap = (together.narrow(1, 0, 5) - alone)
            .abs()
            .max()
            .double_value(&[]);
        assert!(
            gap > 1e-5,
            "hidden layers normalise over the batch in eval mode too"
        );
        // The action input reaches the output.
        let a2 = &a + 1.0;
        let qa = twin.forward(&s, &a2, false);
        let qb = twin.forward(&s, &a, false);
        assert!((qa - qb).abs().max().double_value(&[]) > 1e-5);
    }
}
