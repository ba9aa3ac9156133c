//! Batch normalisation and Batch Renormalization, as in the CrossQ reference code
//! (`docs/reference/official-implementation.md`, "BatchRenorm, as in the CrossQ reference code").
//!
//! For input `x: [N, C]`, in train mode with batch statistics `mu_B`, `var_B` (biased):
//! ```text
//! sigma_B = sqrt(var_B + eps),  sigma_ra = sqrt(var_ra + eps)
//! r = clip(sg(sigma_B / sigma_ra), 1/r_max, r_max),  d = clip(sg((mu_B - mu_ra) / sigma_ra), -d_max, d_max)
//! after the warm-up:  mu* = mu_B - d * sqrt(var_B) / r,  v* = var_B / r^2    (else mu* = mu_B, v* = var_B)
//! y = gamma * (x - mu*) / sqrt(v* + eps) + beta
//! mu_ra <- m * mu_ra + (1 - m) * mu_B,  var_ra <- m * var_ra + (1 - m) * var_B
//! ```
//! and in eval mode `y = gamma * (x - mu_ra) / sqrt(var_ra + eps) + beta`. Plain batch
//! normalisation (CrossQ's critics) is the same layer that never leaves its warm-up.
//! The running statistics and the step counter live in the `VarStore` (not trainable), so a
//! checkpoint holds them and a restored layer computes exactly what the saved one did.
//!
//! The critics can also use LayerNorm or no normalisation ([`Normalization`]), as the official
//! LSTM experiments do: `critic_norm: LAYER_NORM` for CrossQ-LSTM, `NONE` for SAC-LSTM
//! (`docs/reference/official-implementation.md`, "The LSTM experiments").

use tch::{nn, Kind, Tensor};

/// Settings of one normalisation layer.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RenormConfig {
    /// Running-statistics momentum `m` (0.99).
    pub momentum: f64,
    /// `eps` (0.001).
    pub eps: f64,
    /// `r_max` (3).
    pub r_max: f64,
    /// `d_max` (5).
    pub d_max: f64,
    /// Train steps before the renormalisation corrections apply (`None`: never, plain batch
    /// normalisation).
    pub warmup_steps: Option<u64>,
}

impl RenormConfig {
    /// Plain batch normalisation with CrossQ's momentum and eps.
    pub fn batch_norm() -> Self {
        Self {
            momentum: 0.99,
            eps: 1e-3,
            r_max: 3.0,
            d_max: 5.0,
            warmup_steps: None,
        }
    }

    /// Batch Renormalization as TAP-SAC uses it (100k warm-up steps).
    pub fn batch_renorm() -> Self {
        Self {
            warmup_steps: Some(100_000),
            ..Self::batch_norm()
        }
    }
}

/// Which normalisation the critics use (`agent.critic_norm`, `agent.critic_input_norm`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CriticNorm {
    /// Plain batch normalisation (CrossQ).
    BatchNorm,
    /// Batch Renormalization (SAC), its corrections on after `warmup_steps` train steps.
    BatchRenorm,
    /// LayerNorm over the features (flax's `nn.LayerNorm`: eps 1e-6, scale and bias).
    LayerNorm,
    /// No normalisation.
    None,
}

impl CriticNorm {
    /// The layers' settings, with `warmup_steps` for Batch Renormalization.
    pub fn layer_config(self, warmup_steps: u64) -> NormConfig {
        match self {
            Self::BatchNorm => NormConfig::Batch(RenormConfig::batch_norm()),
            Self::BatchRenorm => NormConfig::Batch(RenormConfig {
                warmup_steps: Some(warmup_steps),
                ..RenormConfig::batch_renorm()
            }),
            Self::LayerNorm => NormConfig::Layer,
            Self::None => NormConfig::Identity,
        }
    }
}

/// How one normalisation layer is made.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum NormConfig {
    /// Batch normalisation or Batch Renormalization.
    Batch(RenormConfig),
    /// LayerNorm, eps [`LAYER_NORM_EPS`].
    Layer,
    /// The identity.
    Identity,
}

/// flax's `nn.LayerNorm` default, which the official critics' LayerNorm uses.
pub const LAYER_NORM_EPS: f64 = 1e-6;

/// The critics' normalisations: of the state and action inputs (`Norm_s`, `Norm_a`), and of the
/// dense backbone (its input and each hidden layer).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CriticNormConfig {
    /// `Norm_s` and `Norm_a` (the official `critic_state_norm`, `critic_action_hint_norm`).
    pub inputs: NormConfig,
    /// The backbone's (the official `critic_norm`).
    pub hidden: NormConfig,
}

impl CriticNormConfig {
    /// Plain batch normalisation everywhere (TAP-CrossQ).
    pub fn batch_norm() -> Self {
        let bn = NormConfig::Batch(RenormConfig::batch_norm());
        Self {
            inputs: bn,
            hidden: bn,
        }
    }

    /// A short tag for the network's architecture name when the layers' variables differ from
    /// batch normalisation's (`None` for batch normalisation and Batch Renormalization, whose
    /// variables are the same).
    pub fn tag(&self) -> Option<String> {
        let code = |n: NormConfig| match n {
            NormConfig::Batch(_) => 'b',
            NormConfig::Layer => 'l',
            NormConfig::Identity => 'n',
        };
        let (inputs, hidden) = (code(self.inputs), code(self.hidden));
        ((inputs, hidden) != ('b', 'b')).then(|| format!("q{inputs}{hidden}"))
    }
}

/// One of the critics' normalisation layers over the last dimension of `[N, C]` inputs.
#[derive(Debug)]
pub enum Normalization {
    /// Batch normalisation or Batch Renormalization.
    Batch(BatchRenorm),
    /// LayerNorm (no statistics: train and eval mode compute the same).
    Layer(nn::LayerNorm),
    /// The identity.
    Identity,
}

impl Normalization {
    /// A layer of `channels` channels under `path`.
    pub fn new(path: nn::Path, channels: i64, config: NormConfig) -> Self {
        match config {
            NormConfig::Batch(c) => Self::Batch(BatchRenorm::new(path, channels, c)),
            NormConfig::Layer => Self::Layer(nn::layer_norm(
                path,
                vec![channels],
                nn::LayerNormConfig {
                    eps: LAYER_NORM_EPS,
                    ..Default::default()
                },
            )),
            NormConfig::Identity => Self::Identity,
        }
    }

    /// Normalises `x: [N, C]`; train mode matters to batch normalisation only.
    pub fn forward(&mut self, x: &Tensor, train: bool) -> Tensor {
        match self {
            Self::Batch(bn) => bn.forward(x, train),
            Self::Layer(ln) => x.apply(ln),
            Self::Identity => x.shallow_clone(),
        }
    }

    /// A batch normalisation keeps its running statistics in train mode from now on.
    pub fn freeze_statistics(&mut self) {
        if let Self::Batch(bn) = self {
            bn.freeze_statistics();
        }
    }
}

/// A normalisation layer over the last dimension of `[N, C]` inputs.
#[derive(Debug)]
pub struct BatchRenorm {
    config: RenormConfig,
    gamma: Tensor,
    beta: Tensor,
    running_mean: Tensor,
    running_var: Tensor,
    steps: Tensor,
    /// Train mode leaves the running statistics and the step counter alone (a target network's
    /// layers: the official code discards the statistics its target pass computes).
    frozen: bool,
}

impl BatchRenorm {
    /// A layer of `channels` channels under `path`.
    pub fn new(path: nn::Path, channels: i64, config: RenormConfig) -> Self {
        Self {
            config,
            gamma: path.ones("gamma", &[channels]),
            beta: path.zeros("beta", &[channels]),
            running_mean: path.zeros_no_train("running_mean", &[channels]),
            running_var: path.ones_no_train("running_var", &[channels]),
            steps: path.zeros_no_train("steps", &[1]),
            frozen: false,
        }
    }

    /// From now on, train mode normalises with batch statistics (and Batch Renormalization's
    /// corrections) without updating the running statistics.
    pub fn freeze_statistics(&mut self) {
        self.frozen = true;
    }

    /// Train steps taken so far.
    pub fn steps(&self) -> u64 {
        self.steps.double_value(&[0]) as u64
    }

    /// Normalises `x: [N, C]`; in train mode it uses (and updates) batch statistics.
    pub fn forward(&mut self, x: &Tensor, train: bool) -> Tensor {
        let eps = self.config.eps;
        if !train {
            // gamma * (x - mu_ra) / sqrt(var_ra + eps) + beta, fused.
            return x
                .native_batch_norm(
                    Some(&self.gamma),
                    Some(&self.beta),
                    Some(&self.running_mean),
                    Some(&self.running_var),
                    false,
                    0.0,
                    eps,
                )
                .0;
        }
        let warm = self.config.warmup_steps.is_some_and(|w| self.steps() >= w);
        if !warm {
            return self.batch_norm(x);
        }
        let mean = x.mean_dim(0, false, Kind::Float);
        // The biased variance as the mean square deviation: libtorch's `var_dim` over the batch
        // dimension (a strided Welford reduction) costs about 50 times as much here.
        let var = (x - &mean).square().mean_dim(0, false, Kind::Float);
        let (mu, v) = {
            let sigma_ra = (&self.running_var + eps).sqrt();
            let sigma_b = (&var + eps).sqrt();
            let r = (sigma_b / &sigma_ra)
                .detach()
                .clamp(1.0 / self.config.r_max, self.config.r_max);
            let d = ((&mean - &self.running_mean) / &sigma_ra)
                .detach()
                .clamp(-self.config.d_max, self.config.d_max);
            (&mean - &d * var.sqrt() / &r, &var / (&r * &r))
        };
        let y = (x - mu) / (v + eps).sqrt() * &self.gamma + &self.beta;
        self.update_statistics(&mean, &var);
        y
    }

    /// Train mode before (or without) the renormalisation corrections: plain batch
    /// normalisation, `y = gamma * (x - mu_B) / sqrt(var_B + eps) + beta`, as libtorch's fused
    /// kernel (one op forward, one backward, instead of about ten of each; on these small
    /// tensors the op count is what costs, see `docs/design-decisions.md`). libtorch's own running
    /// update would use the unbiased variance, so the statistics are updated here with the
    /// biased one the reference code keeps, recovered from the kernel's `1 / sqrt(var_B + eps)`.
    fn batch_norm(&mut self, x: &Tensor) -> Tensor {
        let eps = self.config.eps;
        let (y, mean, inv_std) = x.native_batch_norm(
            Some(&self.gamma),
            Some(&self.beta),
            None::<&Tensor>,
            None::<&Tensor>,
            true,
            0.0,
            eps,
        );
        if !self.frozen {
            let var = tch::no_grad(|| (inv_std.square().reciprocal() - eps).clamp_min(0.0));
            self.update_statistics(&mean, &var);
        }
        y
    }

    /// `mu_ra <- m mu_ra + (1 - m) mu_B`, `var_ra <- m var_ra + (1 - m) var_B`, one more step;
    /// nothing for a frozen layer.
    fn update_statistics(&mut self, mean: &Tensor, var: &Tensor) {
        if self.frozen {
            return;
        }
        tch::no_grad(|| {
            let m = self.config.momentum;
            let _ = self.running_mean.lerp_(&mean.detach(), 1.0 - m);
            let _ = self.running_var.lerp_(&var.detach(), 1.0 - m);
            let _ = self.steps.g_add_scalar_(1.0);
        });
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::Device;

    fn values(t: &Tensor) -> Vec<f64> {
        Vec::<f64>::try_from(t.to_kind(Kind::Double).flatten(0, -1)).unwrap()
    }

    fn close(a: &[f64], b: &[f64], tol: f64) {
        assert_eq!(a.len(), b.len());
        for (x, y) in a.iter().zip(b) {
            assert!((x - y).abs() < tol, "{a:?} vs {b:?}");
        }
    }

    // One channel, batch [1, 2, 3, 6]: mean 3, biased variance 3.5.
    fn batch() -> Tensor {
        Tensor::from_slice(&[1f32, 2.0, 3.0, 6.0]).view([4, 1])
    }

    #[test]
    fn batch_norm_train_and_eval_by_hand() {
        let vs = nn::VarStore::new(Device::Cpu);
        let mut bn = BatchRenorm::new(vs.root(), 1, RenormConfig::batch_norm());
        let y = bn.forward(&batch(), true);
        let s = (3.5f64 + 1e-3).sqrt();
        close(&values(&y), &[-2.0 / s, -1.0 / s, 0.0, 3.0 / s], 1e-6);
        // Running stats: 0.99 * (0, 1) + 0.01 * (3, 3.5).
        close(&values(&bn.running_mean), &[0.03], 1e-7);
        close(&values(&bn.running_var), &[1.025], 1e-7);
        assert_eq!(bn.steps(), 1);
        let y = bn.forward(&Tensor::from_slice(&[2f32]).view([1, 1]), false);
        close(
            &values(&y),
            &[(2.0 - 0.03) / (1.025f64 + 1e-3).sqrt()],
            1e-6,
        );
        // Eval mode leaves the statistics alone.
        close(&values(&bn.running_mean), &[0.03], 1e-7);
    }

    #[test]
    fn batch_renorm_after_warmup_by_hand() {
        let vs = nn::VarStore::new(Device::Cpu);
        let config = RenormConfig {
            warmup_steps: Some(1),
            ..RenormConfig::batch_norm()
        };
        let mut brn = BatchRenorm::new(vs.root(), 1, config);
        let first = brn.forward(&batch(), true); // warm-up step: plain batch norm
        let s = (3.5f64 + 1e-3).sqrt();
        close(&values(&first), &[-2.0 / s, -1.0 / s, 0.0, 3.0 / s], 1e-6);
        // Second step: running mean 0.03, var 1.025.
        let y = brn.forward(&batch(), true);
        let eps = 1e-3;
        let sigma_ra = (1.025f64 + eps).sqrt();
        let r = ((3.5f64 + eps).sqrt() / sigma_ra).clamp(1.0 / 3.0, 3.0);
        let d = ((3.0 - 0.03) / sigma_ra).clamp(-5.0, 5.0);
        let mu = 3.0 - d * 3.5f64.sqrt() / r;
        let v = 3.5 / (r * r);
        let expected: Vec<f64> = [1.0, 2.0, 3.0, 6.0]
            .iter()
            .map(|x| (x - mu) / (v + eps).sqrt())
            .collect();
        close(&values(&y), &expected, 1e-5);
        // r and d are stop-gradient: the gradient through the warmed-up layer is that of the
        // formula with r and d held constant, and not that of the formula differentiated
        // through them. (Neither is clipped here: r = 1.85, d = 2.93.)
        let (mean_ra, var_ra) = (values(&brn.running_mean)[0], values(&brn.running_var)[0]);
        let upstream = Tensor::from_slice(&[0.3f32, -1.0, 2.0, 0.5]).view([4, 1]);
        let x = batch().set_requires_grad(true);
        (brn.forward(&x, true) * &upstream)
            .sum(Kind::Float)
            .backward();
        let got = values(&x.grad());
        let explicit_gradient = |through_r_and_d: bool| {
            let x = batch().set_requires_grad(true);
            let mean = x.mean_dim(0, false, Kind::Float);
            let var = (&x - &mean).square().mean_dim(0, false, Kind::Float);
            let sigma_ra = (var_ra + eps).sqrt();
            let mut r = (&var + eps).sqrt() / sigma_ra;
            let mut d = (&mean - mean_ra) / sigma_ra;
            if !through_r_and_d {
                r = r.detach();
                d = d.detach();
            }
            let mu = &mean - &d * var.sqrt() / &r;
            let v = &var / (&r * &r);
            (((&x - mu) / (v + eps).sqrt()) * &upstream)
                .sum(Kind::Float)
                .backward();
            values(&x.grad())
        };
        close(&got, &explicit_gradient(false), 1e-5);
        let through = explicit_gradient(true);
        let apart = got.iter().zip(&through).map(|(a, b)| (a - b).abs());
        assert!(
            apart.fold(0.0, f64::max) > 1e-2,
            "{got:?} is also the gradient through r and d ({through:?})"
        );
    }

    #[test]
    fn the_fused_kernel_has_the_explicit_formulas_values_and_gradients() {
        tch::manual_seed(3);
        let vs = nn::VarStore::new(Device::Cpu);
        let mut bn = BatchRenorm::new(vs.root(), 5, RenormConfig::batch_norm());
        tch::no_grad(|| {
            bn.gamma
                .copy_(&Tensor::from_slice(&[0.5f32, 1.0, 2.0, -1.0, 3.0]));
            bn.beta
                .copy_(&Tensor::from_slice(&[0.1f32, -0.2, 0.0, 1.0, 0.3]));
        });
        let x =
            (Tensor::randn([7, 5], (Kind::Float, Device::Cpu)) * 3.0 + 1.0).set_requires_grad(true);
        let upstream = Tensor::randn([7, 5], (Kind::Float, Device::Cpu));
        let y = bn.forward(&x, true);
        (&y * &upstream).sum(Kind::Float).backward();
        let (fused_dx, fused_dgamma) = (x.grad().copy(), bn.gamma.grad().copy());
        let _ = x.grad().zero_();
        let _ = bn.gamma.grad().zero_();
        // The explicit formula, differentiated by autograd.
        let mean = x.mean_dim(0, false, Kind::Float);
        let var = x.var_dim(0, false, false);
        let explicit = (&x - &mean) / (&var + 1e-3).sqrt() * &bn.gamma + &bn.beta;
        (&explicit * &upstream).sum(Kind::Float).backward();
        close(&values(&y), &values(&explicit), 1e-5);
        close(&values(&fused_dx), &values(&x.grad()), 1e-4);
        close(&values(&fused_dgamma), &values(&bn.gamma.grad()), 1e-4);
        // Running statistics with the biased variance: 0.99 * (0, 1) + 0.01 * (mean, var).
        close(&values(&bn.running_mean), &values(&(&mean * 0.01)), 1e-6);
        close(
            &values(&bn.running_var),
            &values(&(&var * 0.01 + 0.99)),
            1e-5,
        );
        // Eval mode, fused, against the explicit running-statistics formula.
        let x = Tensor::randn([3, 5], (Kind::Float, Device::Cpu));
        let explicit =
            (&x - &bn.running_mean) / (&bn.running_var + 1e-3).sqrt() * &bn.gamma + &bn.beta;
        close(&values(&bn.forward(&x, false)), &values(&explicit), 1e-5);
    }

    #[test]
    fn layer_norm_and_identity_by_hand() {
        let vs = nn::VarStore::new(Device::Cpu);
        let mut ln = Normalization::new(vs.root() / "ln", 4, CriticNorm::LayerNorm.layer_config(0));
        // One row [1, 2, 3, 6]: mean 3, biased variance 3.5; eps 1e-6, in both modes.
        let row = batch().view([1, 4]);
        let s = (3.5f64 + 1e-6).sqrt();
        for train in [true, false] {
            close(
                &values(&ln.forward(&row, train)),
                &[-2.0 / s, -1.0 / s, 0.0, 3.0 / s],
                1e-6,
            );
        }
        // Each row alone: a row's output does not depend on the rows beside it.
        let two = Tensor::cat(&[&row, &(&row * 10.0 + 1.0)], 0);
        close(
            &values(&ln.forward(&two, true).get(0)),
            &values(&ln.forward(&row, true)),
            1e-6,
        );
        let mut id = Normalization::new(vs.root() / "id", 4, CriticNorm::None.layer_config(0));
        close(&values(&id.forward(&row, true)), &values(&row), 1e-12);
        let names: Vec<String> = vs.variables().into_keys().collect();
        assert_eq!(
            names.len(),
            2,
            "LayerNorm's scale and bias, nothing for the identity: {names:?}"
        );
    }

    #[test]
    fn only_layer_norm_and_identity_name_the_architecture() {
        let config = |inputs: CriticNorm, hidden: CriticNorm| CriticNormConfig {
            inputs: inputs.layer_config(10),
            hidden: hidden.layer_config(10),
        };
        assert_eq!(CriticNormConfig::batch_norm().tag(), None);
        assert_eq!(
            config(CriticNorm::BatchRenorm, CriticNorm::BatchRenorm).tag(),
            None
        );
        assert_eq!(
            config(CriticNorm::BatchNorm, CriticNorm::LayerNorm)
                .tag()
                .as_deref(),
            Some("qbl")
        );
        assert_eq!(
            config(CriticNorm::None, CriticNorm::None).tag().as_deref(),
            Some("qnn")
        );
    }

    #[test]
    fn clipping_of_r_and_d() {
        let vs = nn::VarStore::new(Device::Cpu);
        let config = RenormConfig {
            warmup_steps: Some(0),
            ..RenormConfig::batch_norm()
        };
        let mut brn = BatchRenorm::new(vs.root(), 1, config);
        // Running stats (0, 1); a batch with mean 100 and std 10: d clips at 5, r at 3.
        let x = Tensor::from_slice(&[90f32, 110.0]).view([2, 1]);
        let y = brn.forward(&x, true);
        let (eps, r, d) = (1e-3f64, 3.0, 5.0);
        let mu = 100.0 - d * 10.0 / r;
        let v = 100.0 / (r * r);
        close(
            &values(&y),
            &[
                (90.0 - mu) / (v + eps).sqrt(),
                (110.0 - mu) / (v + eps).sqrt(),
            ],
            1e-4,
        );
    }
}
