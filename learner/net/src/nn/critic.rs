//! The twin critics (`NOTES.md`, "Heads"): each normalises its state-feature and action inputs,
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
//! the published numbers were made that way. Inputs are `[N, features]` (the caller flattens
//! batch and time); the output is `[2, N]`, one row per critic.

use crate::nn::norm::{BatchRenorm, RenormConfig};
use tch::{nn, Tensor};

/// Hidden width of each critic.
pub const HIDDEN: i64 = 256;

/// Critics in the ensemble.
pub const MEMBERS: i64 = 2;

/// `K` independent Dense layers, member `k` applied to slice `k` of `[N, K, in]`, as one batched
/// matmul (the official code vmaps its critic ensemble the same way): weight `[K, in, out]`,
/// bias `[K, 1, out]`. Initialised as flax's Dense (`init_dense_like_flax` in `network`
/// redraws it the same way inside a network).
#[derive(Debug)]
struct EnsembleDense {
    weight: Tensor,
    bias: Tensor,
}

impl EnsembleDense {
    fn new(path: nn::Path, inputs: i64, outputs: i64) -> Self {
        let stdev = (1.0 / inputs as f64).sqrt();
        Self {
            weight: path.randn("weight", &[MEMBERS, inputs, outputs], 0.0, stdev),
            bias: path.zeros("bias", &[MEMBERS, 1, outputs]),
        }
    }

    /// `x: [N, K, in]` to `[K, N, out]`.
    fn forward(&self, x: &Tensor) -> Tensor {
        self.bias
            .baddbmm(&x.transpose(0, 1), &self.weight, 1.0, 1.0)
    }
}

/// The ensemble of two Q-functions, computed together: activations are `[N, K, C]`, so each
/// normalisation is one [`BatchRenorm`] over `K * C` channels (member `k`'s statistics and
/// affine parameters are channels `k * C..(k + 1) * C`) and each Dense one batched matmul;
/// half the tensor ops of two separate critics, which is what costs on these small inputs.
#[derive(Debug)]
pub struct TwinCritic {
    norm_state: BatchRenorm,
    norm_action: BatchRenorm,
    norm_in: BatchRenorm,
    fc1: EnsembleDense,
    norm1: BatchRenorm,
    fc2: EnsembleDense,
    norm2: BatchRenorm,
    out: EnsembleDense,
}

impl TwinCritic {
    /// Both critics of `state_dim` features and `action_dim` actions under `path`.
    pub fn new(path: &nn::Path, state_dim: i64, action_dim: i64, norm: RenormConfig) -> Self {
        let joined = state_dim + action_dim;
        let norm_of =
            |name: &str, channels: i64| BatchRenorm::new(path / name, MEMBERS * channels, norm);
        Self {
            norm_state: norm_of("norm_state", state_dim),
            norm_action: norm_of("norm_action", action_dim),
            norm_in: norm_of("norm_in", joined),
            fc1: EnsembleDense::new(path / "fc1", joined, HIDDEN),
            norm1: norm_of("norm1", HIDDEN),
            fc2: EnsembleDense::new(path / "fc2", HIDDEN, HIDDEN),
            norm2: norm_of("norm2", HIDDEN),
            out: EnsembleDense::new(path / "out", HIDDEN, 1),
        }
    }

    /// Both critics keep their running statistics in train mode (a target network).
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

    /// Both Q-values `[2, N]` for `state: [N, S]`, `action: [N, A]`; train mode uses and updates
    /// batch statistics in the input normalisations (the hidden ones always do, see the module
    /// doc).
    pub fn forward(&mut self, state: &Tensor, action: &Tensor, train: bool) -> Tensor {
        let n = state.size()[0];
        let joined = Tensor::cat(
            &[
                normalize(&mut self.norm_state, &per_member(state), train),
                normalize(&mut self.norm_action, &per_member(action), train),
            ],
            -1,
        );
        let x = normalize(&mut self.norm_in, &joined, train);
        let h1 = normalize(&mut self.norm1, &self.fc1.forward(&x).transpose(0, 1), true).relu();
        let skip = fit_width(&joined, HIDDEN);
        let h2 = (normalize(
            &mut self.norm2,
            &self.fc2.forward(&h1).transpose(0, 1),
            true,
        ) + skip)
            .relu();
        self.out.forward(&h2).view([MEMBERS, n])
    }
}

/// `x: [N, F]` as `[N, K, F]` (a view; [`normalize`] makes it one tensor).
fn per_member(x: &Tensor) -> Tensor {
    let size = x.size();
    x.unsqueeze(1).expand([size[0], MEMBERS, size[1]], false)
}

/// `norm` over `x: [N, K, C]` seen as `[N, K * C]`; returns `[N, K, C]`.
fn normalize(norm: &mut BatchRenorm, x: &Tensor, train: bool) -> Tensor {
    let size = x.size();
    let flat = x.contiguous().view([size[0], size[1] * size[2]]);
    norm.forward(&flat, train).view(size.as_slice())
}

/// `x: [N, K, F]` zero-padded or cut to `[N, K, width]`, as the official skip connection does.
fn fit_width(x: &Tensor, width: i64) -> Tensor {
    let features = x.size()[2];
    if features >= width {
        x.narrow(2, 0, width)
    } else {
        x.constant_pad_nd([0, width - features])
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

    /// The batched ensemble against two critics written out one by one, each with its own slice
    /// of the parameters, in train mode; and a loss on one critic reaches only its parameters.
    #[test]
    fn the_batched_ensemble_is_two_separate_critics() {
        tch::manual_seed(4);
        let vs = nn::VarStore::new(Device::Cpu);
        let (sd, ad) = (6, 2);
        let mut twin = TwinCritic::new(&vs.root(), sd, ad, RenormConfig::batch_norm());
        let vars = vs.variables();
        tch::no_grad(|| {
            for (name, t) in &vars {
                if name.ends_with("gamma") || name.ends_with("beta") || name.ends_with("bias") {
                    t.shallow_clone().copy_(
                        &(Tensor::randn(t.size().as_slice(), (Kind::Float, Device::Cpu)) * 0.5),
                    );
                }
            }
        });
        let s = Tensor::randn([12, sd], (Kind::Float, Device::Cpu));
        let a = Tensor::randn([12, ad], (Kind::Float, Device::Cpu));
        let q = twin.forward(&s, &a, true);
        let var = |name: &str| vars[name].detach();
        let bn = |x: &Tensor, norm: &str, k: i64| {
            let c = x.size()[1];
            let gamma = var(&format!("{norm}.gamma")).narrow(0, k * c, c);
            let beta = var(&format!("{norm}.beta")).narrow(0, k * c, c);
            let mean = x.mean_dim(0, false, Kind::Float);
            let v = (x - &mean).square().mean_dim(0, false, Kind::Float);
            (x - mean) / (v + 1e-3).sqrt() * gamma + beta
        };
        let dense = |x: &Tensor, layer: &str, k: i64| {
            x.matmul(&var(&format!("{layer}.weight")).get(k)) + var(&format!("{layer}.bias")).get(k)
        };
        for k in 0..2 {
            let j = Tensor::cat(&[bn(&s, "norm_state", k), bn(&a, "norm_action", k)], -1);
            let x = bn(&j, "norm_in", k);
            let h1 = bn(&dense(&x, "fc1", k), "norm1", k).relu();
            let skip = j.constant_pad_nd([0, HIDDEN - sd - ad]);
            let h2 = (bn(&dense(&h1, "fc2", k), "norm2", k) + skip).relu();
            let expected = dense(&h2, "out", k).squeeze_dim(-1);
            let gap = (q.get(k).detach() - expected).abs().max().double_value(&[]);
            assert!(gap < 1e-4, "critic {k}: {gap}");
        }
        q.get(1).sum(Kind::Float).backward();
        let grad = |name: &str, k: i64| {
            vars[name]
                .grad()
                .get(k)
                .abs()
                .sum(Kind::Float)
                .double_value(&[])
        };
        for layer in ["fc1", "fc2", "out"] {
            let name = format!("{layer}.weight");
            assert_eq!(grad(&name, 0), 0.0, "{name}: critic 0 untouched");
            assert!(grad(&name, 1) > 0.0, "{name}: critic 1 learns");
        }
    }
}
