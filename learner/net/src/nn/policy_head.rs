//! The actor head's action distribution, one of two:
//!
//! - TAP's tanh-squashed Gaussian (`crate::nn::tanh_gaussian`): `a = tanh(u)`,
//!   `u ~ N(mean, std^2)`, log-std bounded to [-5, 2].
//! - HAM's Gaussian location policy (`docs/reference/official-implementation.md` "HAM baseline": "Gaussian location policy (mean
//!   tanh)"; the official `ham` agent config: the mean bounded by tanh, the standard deviation by
//!   a sigmoid, so `log std <= 0`):
//!   ```text
//!   mean = tanh(Dense(h)),  std = sigmoid(Dense(h)) (log std >= -5),  u ~ N(mean, std^2),
//!   a = clip(u, -1, 1),     log pi(u) = sum_i log N(u_i; mean_i, std_i)
//!   ```
//!   The official code samples a *truncated* normal instead of clipping; clipping keeps the
//!   density a plain Gaussian's, as RAM/HAM's own code does for its locations.
//!
//! Both keep the pre-squash sample `u` the actors record (`Episode.raw_actions`), and the
//! on-policy updates score `u`, never the stored (squashed or clipped) action.

use crate::nn::tanh_gaussian::{self, LOG_STD_MIN};
use tch::{Kind, Tensor};

/// Which distribution the actor head parameterises (`network.policy`: `tanh_gaussian` or
/// `clipped_gaussian`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PolicyKind {
    /// TAP's tanh-squashed Gaussian.
    #[default]
    TanhGaussian,
    /// HAM's Gaussian with a tanh-bounded mean and sigmoid-bounded std, actions clipped.
    ClippedGaussian,
}

impl PolicyKind {
    /// `(mean, log_std)` from the head's two raw outputs.
    pub fn parameters(self, raw_mean: &Tensor, raw_std: &Tensor) -> (Tensor, Tensor) {
        match self {
            Self::TanhGaussian => (
                raw_mean.shallow_clone(),
                tanh_gaussian::bound_log_std(raw_std),
            ),
            // log(sigmoid(x)), floored so a collapsing std keeps log-probabilities finite.
            Self::ClippedGaussian => (
                raw_mean.tanh(),
                raw_std.log_sigmoid().clamp_min(LOG_STD_MIN),
            ),
        }
    }

    /// `log pi` of the pre-squash samples `u`, summed over the last dimension.
    pub fn log_prob(self, mean: &Tensor, log_std: &Tensor, u: &Tensor) -> Tensor {
        match self {
            Self::TanhGaussian => tanh_gaussian::log_prob(mean, log_std, u),
            Self::ClippedGaussian => gaussian_log_prob(mean, log_std, u),
        }
    }

    /// A reparameterised sample `(u, a, log pi(u))`.
    pub fn sample_raw(self, mean: &Tensor, log_std: &Tensor) -> (Tensor, Tensor, Tensor) {
        match self {
            Self::TanhGaussian => tanh_gaussian::sample_raw(mean, log_std),
            Self::ClippedGaussian => {
                let u = mean + log_std.exp() * mean.randn_like();
                let log_pi = gaussian_log_prob(mean, log_std, &u);
                let a = u.clamp(-1.0, 1.0);
                (u, a, log_pi)
            }
        }
    }

    /// The deterministic action (evaluation).
    pub fn mode(self, mean: &Tensor) -> Tensor {
        match self {
            Self::TanhGaussian => tanh_gaussian::mode(mean),
            Self::ClippedGaussian => mean.clamp(-1.0, 1.0),
        }
    }

    /// A short name for the network's architecture string.
    pub fn tag(self) -> &'static str {
        match self {
            Self::TanhGaussian => "tanh",
            Self::ClippedGaussian => "clip",
        }
    }
}

/// `sum_i log N(u_i; mean_i, exp(log_std_i))`.
fn gaussian_log_prob(mean: &Tensor, log_std: &Tensor, u: &Tensor) -> Tensor {
    let z = (u - mean) / log_std.exp();
    (z.square() * -0.5 - log_std - 0.5 * (2.0 * std::f64::consts::PI).ln()).sum_dim_intlist(
        -1,
        false,
        Kind::Float,
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::Device;

    fn t(v: &[f32]) -> Tensor {
        Tensor::from_slice(v).view([1, v.len() as i64])
    }

    #[test]
    fn the_location_policy_by_hand() {
        let kind = PolicyKind::ClippedGaussian;
        let (mean, log_std) = kind.parameters(&t(&[0.5, -3.0]), &t(&[0.0, -100.0]));
        let mean_v = Vec::<f32>::try_from(mean.flatten(0, -1)).unwrap();
        let log_std_v = Vec::<f32>::try_from(log_std.flatten(0, -1)).unwrap();
        assert!((mean_v[0] - 0.5f32.tanh()).abs() < 1e-6);
        assert!((mean_v[1] - (-3.0f32).tanh()).abs() < 1e-6);
        // log(sigmoid(0)) = -ln 2; a vanishing std stops at the floor.
        assert!((log_std_v[0] + std::f32::consts::LN_2).abs() < 1e-6);
        assert!((log_std_v[1] - LOG_STD_MIN as f32).abs() < 1e-6);
        // N(0.3; 0.2, 0.5) in one dimension.
        let lp = kind
            .log_prob(&t(&[0.2]), &t(&[0.5f32.ln()]), &t(&[0.3]))
            .double_value(&[0]);
        let z: f64 = (0.3 - 0.2) / 0.5;
        let expected = -0.5 * z * z - 0.5f64.ln() - 0.5 * (2.0 * std::f64::consts::PI).ln();
        assert!((lp - expected).abs() < 1e-5, "{lp} vs {expected}");
    }

    #[test]
    fn samples_are_clipped_and_scored_unclipped() {
        tch::manual_seed(0);
        let kind = PolicyKind::ClippedGaussian;
        let mean = Tensor::full([4000, 2], 0.9, (Kind::Float, Device::Cpu));
        let log_std = Tensor::full([4000, 2], -0.5, (Kind::Float, Device::Cpu));
        let (u, a, log_pi) = kind.sample_raw(&mean, &log_std);
        assert!(a.abs().max().double_value(&[]) <= 1.0);
        assert!(u.abs().max().double_value(&[]) > 1.0);
        // log pi is the unclipped sample's density under N(0.9, exp(-0.5)^2) in each of the 2
        // dimensions, computed here by hand.
        let sigma = (-0.5f64).exp();
        let by_hand = (((&u - 0.9) / sigma).square() * -0.5
            - sigma.ln()
            - 0.5 * (2.0 * std::f64::consts::PI).ln())
        .sum_dim_intlist(-1, false, Kind::Float);
        assert_eq!(log_pi.size(), [4000]);
        assert!((by_hand - &log_pi).abs().max().double_value(&[]) < 1e-5);
        assert_eq!(kind.mode(&mean), mean);
        // The sample's mean is the distribution's.
        let m = u.mean(Kind::Float).double_value(&[]);
        assert!((m - 0.9).abs() < 0.05, "{m}");
    }
}
