//! The tanh-squashed Gaussian policy distribution (SAC, `docs/reference/official-implementation.md` "SAC variant").
//!
//! `u ~ N(mean, exp(log_std)^2)`, `a = tanh(u)`, and by the change of variables
//! ```text
//! log pi(a) = sum_i [ log N(u_i; mean_i, std_i) - log(1 - tanh(u_i)^2 + 1e-6) ]
//! ```
//! The log-std head is squashed into [LOG_STD_MIN, LOG_STD_MAX] = [-5, 2] with a scaled tanh, as
//! the official code's `TANH` bounding function does, so its gradient never vanishes at a hard
//! clip:
//! ```text
//! log_std = l + (tanh(2 x / (u - l)) + 1) / 2 * (u - l),   l = -5, u = 2
//! ```
//! The input scale `2 / (u - l)` keeps the slope at `x = 0` at 1 (the official comment: "to
//! ensure that the derivative of x at 0 remains 1"): `log_std ~ -1.5 + x` near 0.

use tch::{Kind, Tensor};

/// Lower bound of the log standard deviation.
pub const LOG_STD_MIN: f64 = -5.0;
/// Upper bound of the log standard deviation.
pub const LOG_STD_MAX: f64 = 2.0;
/// Keeps `log(1 - tanh^2)` finite at saturated actions.
const SQUASH_EPS: f64 = 1e-6;

/// Maps an unbounded head output into [LOG_STD_MIN, LOG_STD_MAX], with slope 1 at 0.
pub fn bound_log_std(raw: &Tensor) -> Tensor {
    let range = LOG_STD_MAX - LOG_STD_MIN;
    ((raw * (2.0 / range)).tanh() + 1.0) * (0.5 * range) + LOG_STD_MIN
}

/// Log-density of the pre-squash sample `u`, plus the tanh correction; sums the last dimension.
pub fn log_prob(mean: &Tensor, log_std: &Tensor, u: &Tensor) -> Tensor {
    let z = (u - mean) / log_std.exp();
    let gaussian = z.square() * -0.5 - log_std - 0.5 * (2.0 * std::f64::consts::PI).ln();
    let correction = (-(u.tanh().square()) + 1.0 + SQUASH_EPS).log();
    (gaussian - correction).sum_dim_intlist(-1, false, Kind::Float)
}

/// A reparameterised sample: returns `(tanh(u), log pi)`, differentiable in `mean` and `log_std`.
pub fn sample(mean: &Tensor, log_std: &Tensor) -> (Tensor, Tensor) {
    let (_, a, log_pi) = sample_raw(mean, log_std);
    (a, log_pi)
}

/// A sample that also returns the pre-squash `u`: `(u, tanh(u), log pi)`.
pub fn sample_raw(mean: &Tensor, log_std: &Tensor) -> (Tensor, Tensor, Tensor) {
    let u = mean + log_std.exp() * mean.randn_like();
    let log_pi = log_prob(mean, log_std, &u);
    let a = u.tanh();
    (u, a, log_pi)
}

/// The entropy of the pre-squash Gaussian, `sum_i log std_i + d/2 ln(2 pi e)`, over the last
/// dimension (the squashed distribution's has no closed form).
pub fn base_entropy(log_std: &Tensor) -> Tensor {
    let d = *log_std.size().last().unwrap_or(&0) as f64;
    log_std.sum_dim_intlist(-1, false, Kind::Float)
        + 0.5 * d * (2.0 * std::f64::consts::PI * std::f64::consts::E).ln()
}

/// The deterministic action (evaluation): `tanh(mean)`.
pub fn mode(mean: &Tensor) -> Tensor {
    mean.tanh()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Density of a = tanh(u) by a numerical derivative of the inverse map, in one dimension.
    fn numeric_log_density(mean: f64, std: f64, a: f64) -> f64 {
        let normal = |u: f64| {
            (-0.5 * ((u - mean) / std).powi(2)).exp() / (std * (2.0 * std::f64::consts::PI).sqrt())
        };
        let h = 1e-6;
        let du_da = (a + h).atanh() - (a - h).atanh();
        (normal(a.atanh()) * du_da / (2.0 * h)).ln()
    }

    #[test]
    fn log_prob_matches_a_numerical_reference() {
        let means = [0.3f64, -1.2];
        let log_stds = [-0.5f64, 0.4];
        let us = [0.1f64, -0.7];
        let t = |v: &[f64]| Tensor::from_slice(v).view([1, 2]);
        let got = log_prob(&t(&means), &t(&log_stds), &t(&us)).double_value(&[0]);
        let expected: f64 = (0..2)
            .map(|i| numeric_log_density(means[i], log_stds[i].exp(), us[i].tanh()))
            .sum();
        // The 1e-6 inside the correction shifts the value by about 1e-6 / (1 - a^2).
        assert!((got - expected).abs() < 1e-4, "{got} vs {expected}");
    }

    #[test]
    fn log_std_is_bounded_and_samples_are_in_range() {
        let raw = Tensor::from_slice(&[-100f64, 0.0, 100.0]);
        let b = Vec::<f64>::try_from(bound_log_std(&raw)).unwrap();
        assert!((b[0] - LOG_STD_MIN).abs() < 1e-9 && (b[2] - LOG_STD_MAX).abs() < 1e-9);
        assert!((b[1] - (LOG_STD_MIN + LOG_STD_MAX) / 2.0).abs() < 1e-9);
        // Slope 1 at 0, as the official bounding function keeps it.
        let eps = 1e-4;
        let near = Vec::<f64>::try_from(bound_log_std(&Tensor::from_slice(&[-eps, eps]))).unwrap();
        assert!(((near[1] - near[0]) / (2.0 * eps) - 1.0).abs() < 1e-6);
        // 3.5 (half the range) above 0: tanh(1) of the way up.
        let one = Vec::<f64>::try_from(bound_log_std(&Tensor::from_slice(&[3.5f64]))).unwrap();
        assert!((one[0] - (-1.5 + 3.5 * 1f64.tanh())).abs() < 1e-9);
        let mean = Tensor::zeros([1000, 3], (Kind::Float, tch::Device::Cpu));
        let log_std = Tensor::full([1000, 3], 1.5, (Kind::Float, tch::Device::Cpu));
        let (a, log_pi) = sample(&mean, &log_std);
        assert!(a.abs().max().double_value(&[]) <= 1.0);
        assert_eq!(log_pi.size(), [1000]);
        assert!(log_pi.isfinite().all().int64_value(&[]) == 1);
    }
}
