//! AdamW over an explicit parameter list, with its state in plain tensors (so checkpoints hold
//! it and a resumed run continues bit for bit), and the learning-rate and UTD schedules.
//!
//! AdamW (Loshchilov & Hutter; optax's `adamw` defaults b1 0.9, b2 0.999, eps 1e-8, weight decay
//! 1e-4 applied to every parameter):
//! ```text
//! m <- b1 m + (1 - b1) g,   v <- b2 v + (1 - b2) g^2
//! p <- p - lr * ( (m / (1 - b1^k)) / (sqrt(v / (1 - b2^k)) + eps) + wd * p )
//! ```

use tch::Tensor;

/// AdamW hyperparameters.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct AdamWConfig {
    /// `b1`.
    pub beta1: f64,
    /// `b2`.
    pub beta2: f64,
    /// `eps`.
    pub eps: f64,
    /// Decoupled weight decay.
    pub weight_decay: f64,
}

impl Default for AdamWConfig {
    fn default() -> Self {
        Self {
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            weight_decay: 1e-4,
        }
    }
}

/// The optimiser: parameters, their moment estimates and the step count.
#[derive(Debug)]
pub struct AdamW {
    config: AdamWConfig,
    params: Vec<Tensor>,
    m: Vec<Tensor>,
    v: Vec<Tensor>,
    steps: u64,
}

impl AdamW {
    /// An optimiser over `params` (shared tensors of a `VarStore`).
    pub fn new(params: Vec<Tensor>, config: AdamWConfig) -> Self {
        let m = params.iter().map(|p| p.zeros_like()).collect();
        let v = params.iter().map(|p| p.zeros_like()).collect();
        Self {
            config,
            params,
            m,
            v,
            steps: 0,
        }
    }

    /// Steps taken.
    pub fn steps(&self) -> u64 {
        self.steps
    }

    /// Clears the gradients of this optimiser's parameters.
    pub fn zero_grad(&mut self) {
        for p in &mut self.params {
            p.zero_grad();
        }
    }

    /// One update with learning rate `lr` from the gradients now in the parameters.
    pub fn step(&mut self, lr: f64) {
        let c = self.config;
        self.steps += 1;
        let k = self.steps as f64;
        let bias1 = 1.0 - c.beta1.powf(k);
        let bias2 = 1.0 - c.beta2.powf(k);
        tch::no_grad(|| {
            for ((p, m), v) in self.params.iter_mut().zip(&mut self.m).zip(&mut self.v) {
                let g = p.grad();
                if !g.defined() {
                    continue;
                }
                m.copy_(&(&*m * c.beta1 + &g * (1.0 - c.beta1)));
                v.copy_(&(&*v * c.beta2 + g.square() * (1.0 - c.beta2)));
                let update = (&*m / bias1) / ((&*v / bias2).sqrt() + c.eps) + &*p * c.weight_decay;
                let _ = p.g_sub_(&(update * lr));
            }
        });
    }

    /// The state as named tensors under `prefix` (for checkpoints).
    pub fn state(&self, prefix: &str) -> Vec<(String, Tensor)> {
        let mut out = vec![(
            format!("{prefix}.steps"),
            Tensor::from_slice(&[self.steps as i64]),
        )];
        for (i, (m, v)) in self.m.iter().zip(&self.v).enumerate() {
            out.push((format!("{prefix}.m.{i}"), m.shallow_clone()));
            out.push((format!("{prefix}.v.{i}"), v.shallow_clone()));
        }
        out
    }

    /// Restores a state made by [`AdamW::state`].
    pub fn load_state(
        &mut self,
        prefix: &str,
        state: &std::collections::HashMap<String, Tensor>,
    ) -> Result<(), String> {
        let get = |name: String| {
            state
                .get(&name)
                .ok_or_else(|| format!("checkpoint lacks `{name}`"))
        };
        self.steps = get(format!("{prefix}.steps"))?.int64_value(&[0]) as u64;
        tch::no_grad(|| {
            for (i, (m, v)) in self.m.iter_mut().zip(&mut self.v).enumerate() {
                let (sm, sv) = (
                    get(format!("{prefix}.m.{i}"))?,
                    get(format!("{prefix}.v.{i}"))?,
                );
                if sm.size() != m.size() || sv.size() != v.size() {
                    return Err(format!("optimiser state {prefix}.{i} has another shape"));
                }
                m.copy_(sm);
                v.copy_(sv);
            }
            Ok(())
        })
    }
}

/// A value that ramps linearly from `start` to `end` over the first `fraction` of training, then
/// stays (the UTD schedule: CrossQ 0.25 -> 3.5 over 45%, SAC 0.25 -> 1.5 over 40%).
pub fn linear_ramp(start: f64, end: f64, fraction: f64, progress: f64) -> f64 {
    if fraction <= 0.0 {
        return end;
    }
    start + (end - start) * (progress / fraction).clamp(0.0, 1.0)
}

/// Linear warm-up over the first `warmup` fraction, then cosine decay to 0 (TAP-SAC's learning
/// rates, 15% warm-up).
pub fn warmup_cosine(peak: f64, warmup: f64, progress: f64) -> f64 {
    let progress = progress.clamp(0.0, 1.0);
    if progress < warmup {
        return peak * progress / warmup;
    }
    let decay = (progress - warmup) / (1.0 - warmup).max(1e-12);
    peak * 0.5 * (1.0 + (std::f64::consts::PI * decay).cos())
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::{Device, Kind};

    #[test]
    fn adamw_first_step_by_hand() {
        let p = Tensor::from_slice(&[1.0f64, -2.0]).set_requires_grad(true);
        let mut opt = AdamW::new(vec![p.shallow_clone()], AdamWConfig::default());
        let loss = (&p * &p).sum(Kind::Double); // gradient 2p = (2, -4)
        loss.backward();
        opt.step(0.1);
        // First step: m/(1-b1) = g, v/(1-b2) = g^2, so the update is sign(g) (up to eps) + wd p.
        let got = Vec::<f64>::try_from(p.detach()).unwrap();
        let expected = [1.0 - 0.1 * (1.0 + 1e-4), -2.0 - 0.1 * (-1.0 - 2e-4)];
        for (g, e) in got.iter().zip(expected) {
            assert!((g - e).abs() < 1e-7, "{got:?} vs {expected:?}");
        }
        assert_eq!(opt.steps(), 1);
    }

    #[test]
    fn state_round_trips() {
        let p = Tensor::randn([3], (Kind::Float, Device::Cpu)).set_requires_grad(true);
        let mut opt = AdamW::new(vec![p.shallow_clone()], AdamWConfig::default());
        (&p * 3.0).sum(Kind::Float).backward();
        opt.step(0.01);
        let state: std::collections::HashMap<_, _> = opt.state("actor").into_iter().collect();
        let q = p.detach().copy().set_requires_grad(true);
        let mut other = AdamW::new(vec![q.shallow_clone()], AdamWConfig::default());
        other.load_state("actor", &state).unwrap();
        assert_eq!(other.steps(), 1);
        opt.zero_grad();
        other.zero_grad();
        (&p * 3.0).sum(Kind::Float).backward();
        (&q * 3.0).sum(Kind::Float).backward();
        opt.step(0.01);
        other.step(0.01);
        assert_eq!(
            Vec::<f32>::try_from(p.detach()).unwrap(),
            Vec::<f32>::try_from(q.detach()).unwrap()
        );
    }

    #[test]
    fn schedules() {
        assert_eq!(linear_ramp(0.25, 3.5, 0.45, 0.0), 0.25);
        assert!((linear_ramp(0.25, 3.5, 0.45, 0.225) - 1.875).abs() < 1e-12);
        assert_eq!(linear_ramp(0.25, 3.5, 0.45, 0.9), 3.5);
        assert_eq!(warmup_cosine(1.0, 0.15, 0.0), 0.0);
        assert!((warmup_cosine(1.0, 0.15, 0.075) - 0.5).abs() < 1e-12);
        assert!((warmup_cosine(1.0, 0.15, 0.15) - 1.0).abs() < 1e-12);
        assert!((warmup_cosine(1.0, 0.15, 0.575) - 0.5).abs() < 1e-12);
        assert!(warmup_cosine(1.0, 0.15, 1.0).abs() < 1e-12);
    }
}
