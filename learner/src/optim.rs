//! AdamW and SGD with (Nesterov) momentum over one flat parameter slice, with their state in
//! plain tensors (so checkpoints hold it and a resumed run continues bit for bit), and the
//! learning-rate and UTD schedules.
//!
//! AdamW (Loshchilov & Hutter; optax's `adamw` defaults b1 0.9, b2 0.999, eps 1e-8, weight decay
//! 1e-4 applied to every parameter):
//! ```text
//! m <- b1 m + (1 - b1) g,   v <- b2 v + (1 - b2) g^2
//! p <- p - lr * ( (m / (1 - b1^k)) / (sqrt(v / (1 - b2^k)) + eps) + wd * p )
//! ```
//! With `max_grad_norm` set, the gradient is first clipped as optax's `clip_by_global_norm`,
//! which the official optimiser chain puts before AdamW:
//! `g <- g * max_grad_norm / ||g||` where `||g|| > max_grad_norm`, `||g||` the L2 norm of the
//! optimiser's whole gradient slice.

use tap_net::host::{is_host_f32, values_mut};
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
    /// The global gradient norm a step clips to (`None`: no clipping).
    pub max_grad_norm: Option<f64>,
}

impl Default for AdamWConfig {
    fn default() -> Self {
        Self {
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            weight_decay: 1e-4,
            max_grad_norm: None,
        }
    }
}

/// The optimiser over one flat parameter slice (see [`crate::flat`]): its moment estimates and
/// the step count. On the CPU a step is one pass over memory; elsewhere twelve in-place tensor
/// ops, whatever the number of parameters.
#[derive(Debug)]
pub struct AdamW {
    config: AdamWConfig,
    params: Tensor,
    grads: Tensor,
    m: Tensor,
    v: Tensor,
    steps: u64,
    /// Two work buffers of the slice's size, so a step allocates nothing: fresh megabyte-sized
    /// temporaries each step cost more in page faults than the arithmetic (`docs/design-decisions.md`).
    scratch: [Tensor; 2],
    /// Whether steps run as the host loop: all four slices are contiguous CPU f32 and pairwise
    /// disjoint. Fixed at construction (the tensors are never replaced, only written).
    on_host: bool,
}

impl AdamW {
    /// An optimiser over `params`, whose gradients backward passes leave in `grads` (both flat
    /// views of the same length that stay valid for the optimiser's life).
    pub fn new(params: Tensor, grads: Tensor, config: AdamWConfig) -> Self {
        assert_eq!(
            params.size(),
            grads.size(),
            "parameters and gradients differ"
        );
        let (m, v) = (params.zeros_like(), params.zeros_like());
        let slices = [&params, &grads, &m, &v];
        let on_host = slices.iter().all(|t| is_host_f32(t)) && disjoint(&slices);
        Self {
            scratch: [params.zeros_like(), params.zeros_like()],
            m,
            v,
            config,
            params,
            grads,
            steps: 0,
            on_host,
        }
    }

    /// Steps taken.
    pub fn steps(&self) -> u64 {
        self.steps
    }

    /// One update with learning rate `lr` from the gradients now in the gradient slice.
    pub fn step(&mut self, lr: f64) {
        if let Some(max) = self.config.max_grad_norm {
            clip_by_global_norm(&self.grads, max);
        }
        let scalars = self.next_step(lr);
        if !self.apply_on_host(&scalars) {
            self.apply_with_tensor_ops(&scalars);
        }
    }

    /// Counts the step and returns its scalars.
    fn next_step(&mut self, lr: f64) -> StepScalars {
        self.steps += 1;
        let k = self.steps as f64;
        StepScalars {
            lr,
            bias1: 1.0 - self.config.beta1.powf(k),
            bias2: 1.0 - self.config.beta2.powf(k),
        }
    }

    /// The step as one pass over memory in Rust, for host tensors (returns false, doing
    /// nothing, otherwise). Twelve libtorch kernels each read and write the whole slice; on the
    /// CPU this loop reads it once and was 3 ms of a 30 ms update (`docs/design-decisions.md`). The
    /// arithmetic is [`AdamW::apply_with_tensor_ops`]'s, in f32, in the same order (tested).
    fn apply_on_host(&mut self, s: &StepScalars) -> bool {
        if !self.on_host {
            return false;
        }
        // SAFETY: four pairwise disjoint buffers (checked in `new`), and nothing else runs on
        // them during the step: the learner thread is here, not in a forward or backward pass.
        let slices = unsafe {
            (
                values_mut(&mut self.params),
                values_mut(&mut self.grads),
                values_mut(&mut self.m),
                values_mut(&mut self.v),
            )
        };
        let (Some(p), Some(g), Some(m), Some(v)) = slices else {
            return false;
        };
        let c = self.config;
        let (lerp, b2, one_minus_b2) = (
            (1.0 - c.beta1) as f32,
            c.beta2 as f32,
            (1.0 - c.beta2) as f32,
        );
        let (sqrt_bias2, eps) = (s.bias2.sqrt() as f32, c.eps as f32);
        let (step_size, decay) = (
            (-s.lr / s.bias1) as f32,
            (1.0 - s.lr * c.weight_decay) as f32,
        );
        for (((p, &g), m), v) in p
            .iter_mut()
            .zip(g.iter())
            .zip(m.iter_mut())
            .zip(v.iter_mut())
        {
            *m += lerp * (g - *m);
            *v = *v * b2 + g * one_minus_b2 * g;
            let denom = v.sqrt() / sqrt_bias2 + eps;
            *p = *p * decay + (*m * step_size) / denom;
        }
        true
    }

    /// The step as libtorch ops (any device).
    fn apply_with_tensor_ops(&mut self, s: &StepScalars) {
        let c = self.config;
        let lr = s.lr;
        tch::no_grad(|| {
            let g = &self.grads;
            let [denom, step] = &mut self.scratch;
            // m <- b1 m + (1 - b1) g   (lerp towards g by 1 - b1)
            let _ = self.m.lerp_(g, 1.0 - c.beta1);
            // v <- b2 v + (1 - b2) g^2
            let _ = self.v.g_mul_scalar_(c.beta2);
            step.copy_(g);
            let _ = step.g_mul_scalar_(1.0 - c.beta2);
            let _ = self.v.addcmul_(step, g);
            // p <- p - lr wd p - lr (m / bias1) / (sqrt(v / bias2) + eps)
            let _ = self.v.sqrt_out(denom);
            let _ = denom.g_div_scalar_(s.bias2.sqrt());
            let _ = denom.g_add_scalar_(c.eps);
            step.copy_(&self.m);
            let _ = step.g_mul_scalar_(-lr / s.bias1);
            let _ = self.params.g_mul_scalar_(1.0 - lr * c.weight_decay);
            let _ = self.params.addcdiv_(step, denom);
        });
    }

    /// The state as named tensors under `prefix` (for checkpoints).
    pub fn state(&self, prefix: &str) -> Vec<(String, Tensor)> {
        vec![
            (
                format!("{prefix}.steps"),
                Tensor::from_slice(&[self.steps as i64]),
            ),
            (format!("{prefix}.m"), self.m.shallow_clone()),
            (format!("{prefix}.v"), self.v.shallow_clone()),
        ]
    }

    /// Restores a state made by [`AdamW::state`].
    pub fn load_state(&mut self, prefix: &str, state: &SavedState) -> Result<(), String> {
        let steps = saved_steps(state, prefix)?;
        let sm = saved_like(state, prefix, "m", &self.m)?;
        let sv = saved_like(state, prefix, "v", &self.v)?;
        tch::no_grad(|| {
            self.m.copy_(sm);
            self.v.copy_(sv);
        });
        self.steps = steps;
        Ok(())
    }
}

/// optax's `clip_by_global_norm(max)` on one gradient slice, in place: scaled by
/// `max / ||g||` when its L2 norm is above `max`; returns the norm before clipping.
pub fn clip_by_global_norm(grads: &Tensor, max: f64) -> f64 {
    scale_to_norm(grads, max, 0.0)
}

/// Scales `grads` in place by `max / (||g|| + eps)` when their L2 norm `||g||` is finite and
/// above `max`; returns `||g||`. `eps` 0 is optax's clipping, 1e-6 torch's `clip_grad_norm_`.
pub fn scale_to_norm(grads: &Tensor, max: f64, eps: f64) -> f64 {
    let norm = tch::no_grad(|| grads.norm().double_value(&[]));
    if norm > max && norm.is_finite() {
        tch::no_grad(|| {
            let _ = grads.shallow_clone().g_mul_scalar_(max / (norm + eps));
        });
    }
    norm
}

/// The per-step scalars of AdamW: the learning rate and both bias corrections.
struct StepScalars {
    lr: f64,
    bias1: f64,
    bias2: f64,
}

/// Whether the tensors' memory ranges are pairwise disjoint.
fn disjoint(tensors: &[&Tensor]) -> bool {
    let ranges: Vec<(usize, usize)> = tensors
        .iter()
        .map(|t| {
            let start = t.data_ptr() as usize;
            (start, start + t.numel() * std::mem::size_of::<f32>())
        })
        .collect();
    ranges
        .iter()
        .enumerate()
        .all(|(i, a)| ranges[i + 1..].iter().all(|b| a.1 <= b.0 || b.1 <= a.0))
}

/// SGD with momentum `mu` as optax's `sgd(momentum, nesterov)` (HAM, `docs/reference/official-implementation.md`: momentum 0.9,
/// Nesterov):
/// ```text
/// t <- g + mu t,   p <- p - lr (g + mu t)   (Nesterov; plain momentum: p <- p - lr t)
/// ```
#[derive(Debug)]
pub struct Sgd {
    momentum: f64,
    nesterov: bool,
    params: Tensor,
    grads: Tensor,
    trace: Tensor,
    steps: u64,
}

impl Sgd {
    /// An optimiser over `params` whose gradients backward passes leave in `grads`.
    pub fn new(params: Tensor, grads: Tensor, momentum: f64, nesterov: bool) -> Self {
        assert_eq!(
            params.size(),
            grads.size(),
            "parameters and gradients differ"
        );
        Self {
            trace: params.zeros_like(),
            momentum,
            nesterov,
            params,
            grads,
            steps: 0,
        }
    }

    /// One update with learning rate `lr`.
    pub fn step(&mut self, lr: f64) {
        self.steps += 1;
        tch::no_grad(|| {
            let _ = self.trace.g_mul_scalar_(self.momentum);
            let _ = self.trace.g_add_(&self.grads);
            if self.nesterov {
                let update = &self.grads + &self.trace * self.momentum;
                let _ = self.params.g_add_(&(update * -lr));
            } else {
                let _ = self.params.g_add_(&(&self.trace * -lr));
            }
        });
    }

    /// The state as named tensors under `prefix` (for checkpoints).
    pub fn state(&self, prefix: &str) -> Vec<(String, Tensor)> {
        vec![
            (
                format!("{prefix}.steps"),
                Tensor::from_slice(&[self.steps as i64]),
            ),
            (format!("{prefix}.trace"), self.trace.shallow_clone()),
        ]
    }

    /// Restores a state made by [`Sgd::state`].
    pub fn load_state(&mut self, prefix: &str, state: &SavedState) -> Result<(), String> {
        let steps = saved_steps(state, prefix)?;
        let trace = saved_like(state, prefix, "trace", &self.trace)?;
        tch::no_grad(|| self.trace.copy_(trace));
        self.steps = steps;
        Ok(())
    }
}

type SavedState = std::collections::HashMap<String, Tensor>;

/// The step count an optimiser's state saved under `prefix`.
fn saved_steps(state: &SavedState, prefix: &str) -> Result<u64, String> {
    let name = format!("{prefix}.steps");
    let steps = state
        .get(&name)
        .ok_or_else(|| format!("checkpoint lacks `{name}`"))?;
    Ok(steps.int64_value(&[0]) as u64)
}

/// The saved `prefix.field`, which must have the shape of `like` (the live optimiser's).
fn saved_like<'a>(
    state: &'a SavedState,
    prefix: &str,
    field: &str,
    like: &Tensor,
) -> Result<&'a Tensor, String> {
    let name = format!("{prefix}.{field}");
    let saved = state
        .get(&name)
        .ok_or_else(|| format!("checkpoint lacks `{name}`"))?;
    if saved.size() != like.size() {
        return Err(format!(
            "optimiser state `{prefix}` has {:?} values, this network {:?}",
            saved.size(),
            like.size()
        ));
    }
    Ok(saved)
}

/// Exponential decay from `initial` to `final_value` over training (HAM's learning rate,
/// 8e-4 to 3.7358e-4): `initial (final / initial)^progress`.
pub fn exponential_decay(initial: f64, final_value: f64, progress: f64) -> f64 {
    if initial <= 0.0 {
        return initial;
    }
    initial * (final_value / initial).powf(progress.clamp(0.0, 1.0))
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

    /// A parameter and its gradient slot, as the flat layout hands them out.
    fn param(values: &[f64]) -> (Tensor, Tensor) {
        let p = Tensor::from_slice(values).to_kind(Kind::Float);
        let g = p.zeros_like();
        (p, g)
    }

    #[test]
    fn adamw_first_step_by_hand() {
        let (p, g) = param(&[1.0, -2.0]);
        let mut opt = AdamW::new(p.shallow_clone(), g.shallow_clone(), AdamWConfig::default());
        g.shallow_clone().copy_(&(&p * 2.0)); // the gradient of sum(p^2)
        opt.step(0.1);
        // First step: m/(1-b1) = g, v/(1-b2) = g^2, so the update is sign(g) (up to eps) + wd p.
        let got = Vec::<f32>::try_from(&p).unwrap();
        let expected = [1.0 - 0.1 * (1.0 + 1e-4), -2.0 - 0.1 * (-1.0 - 2e-4)];
        for (g, e) in got.iter().zip(expected) {
            assert!((*g as f64 - e).abs() < 1e-6, "{got:?} vs {expected:?}");
        }
        assert_eq!(opt.steps(), 1);
    }

    #[test]
    fn a_clipped_step_sees_the_gradient_scaled_to_the_global_norm() {
        // ||(3, 4)|| = 5. Clipped to 1: g = (0.6, 0.8). Adam's first step is sign(g) up to
        // eps whatever the scale, so the second step shows the clipping: m and v keep the
        // clipped gradients.
        let clip = AdamWConfig {
            max_grad_norm: Some(1.0),
            ..AdamWConfig::default()
        };
        let run = |config: AdamWConfig, grads: [[f64; 2]; 2]| {
            let (p, g) = param(&[0.0, 0.0]);
            let mut opt = AdamW::new(p.shallow_clone(), g.shallow_clone(), config);
            for grad in grads {
                g.shallow_clone()
                    .copy_(&Tensor::from_slice(&grad).to_kind(Kind::Float));
                opt.step(0.1);
            }
            (
                Vec::<f32>::try_from(&p).unwrap(),
                Vec::<f32>::try_from(&g).unwrap(),
            )
        };
        let (clipped, last_grad) = run(clip, [[3.0, 4.0], [0.3, 0.4]]);
        let (by_hand, _) = run(AdamWConfig::default(), [[0.6, 0.8], [0.3, 0.4]]);
        for (a, b) in clipped.iter().zip(&by_hand) {
            assert!((a - b).abs() < 1e-7, "{clipped:?} vs {by_hand:?}");
        }
        // Under the bound nothing is scaled; above, the slice holds the clipped gradient.
        assert_eq!(last_grad, [0.3, 0.4]);
        let (unclipped, _) = run(AdamWConfig::default(), [[3.0, 4.0], [0.3, 0.4]]);
        let apart = clipped.iter().zip(&unclipped).map(|(a, b)| (a - b).abs());
        assert!(
            apart.fold(0.0, f32::max) > 1e-3,
            "{clipped:?} vs {unclipped:?}"
        );
        let (g, norm) = (Tensor::from_slice(&[3f32, 4.0]), 5.0);
        assert!((clip_by_global_norm(&g, 10.0) - norm).abs() < 1e-6);
        assert_eq!(Vec::<f32>::try_from(&g).unwrap(), [3.0, 4.0]);
        clip_by_global_norm(&g, 2.5);
        assert_eq!(Vec::<f32>::try_from(&g).unwrap(), [1.5, 2.0]);
    }

    #[test]
    fn adamw_matches_the_textbook_update_over_steps() {
        let (p, g) = param(&[0.3, -0.7, 1.5]);
        let mut opt = AdamW::new(p.shallow_clone(), g.shallow_clone(), AdamWConfig::default());
        let c = AdamWConfig::default();
        let (mut q, mut m, mut v) = ([0.3f64, -0.7, 1.5], [0.0f64; 3], [0.0f64; 3]);
        for k in 1..=5 {
            // gradient of sum(p^3): 3 p^2
            g.shallow_clone().copy_(&(p.square() * 3.0));
            opt.step(0.05);
            for i in 0..3 {
                let grad = 3.0 * q[i] * q[i];
                m[i] = c.beta1 * m[i] + (1.0 - c.beta1) * grad;
                v[i] = c.beta2 * v[i] + (1.0 - c.beta2) * grad * grad;
                let mh = m[i] / (1.0 - c.beta1.powi(k));
                let vh = v[i] / (1.0 - c.beta2.powi(k));
                q[i] -= 0.05 * (mh / (vh.sqrt() + c.eps) + c.weight_decay * q[i]);
            }
        }
        let got = Vec::<f32>::try_from(&p).unwrap();
        for (g, e) in got.iter().zip(q) {
            assert!((*g as f64 - e).abs() < 1e-5, "{got:?} vs {q:?}");
        }
    }

    #[test]
    fn the_host_loop_agrees_with_the_tensor_ops() {
        tch::manual_seed(3);
        let start = Tensor::randn([1000], (Kind::Float, Device::Cpu));
        let (p1, p2) = (start.copy(), start.copy());
        let (g1, g2) = (p1.zeros_like(), p2.zeros_like());
        let mut host = AdamW::new(
            p1.shallow_clone(),
            g1.shallow_clone(),
            AdamWConfig::default(),
        );
        let mut ops = AdamW::new(
            p2.shallow_clone(),
            g2.shallow_clone(),
            AdamWConfig::default(),
        );
        for k in 0..20 {
            let grad = Tensor::randn([1000], (Kind::Float, Device::Cpu)) * (1.0 + k as f64);
            g1.shallow_clone().copy_(&grad);
            g2.shallow_clone().copy_(&grad);
            let lr = 0.01 / (1.0 + k as f64);
            let s1 = host.next_step(lr);
            assert!(
                host.apply_on_host(&s1),
                "a CPU f32 slice takes the host loop"
            );
            let s2 = ops.next_step(lr);
            ops.apply_with_tensor_ops(&s2);
        }
        let moved = (&p2 - &start).abs().max().double_value(&[]);
        assert!(moved > 1e-3, "the parameters moved ({moved})");
        for (a, b, what) in [
            (&p1, &p2, "params"),
            (&host.m, &ops.m, "m"),
            (&host.v, &ops.v, "v"),
        ] {
            let diff = (a - b).abs().max().double_value(&[]);
            let scale = b.abs().max().double_value(&[]);
            assert!(diff <= 1e-6 * scale.max(1.0), "{what}: {diff} apart");
        }
    }

    #[test]
    fn overlapping_slices_take_the_tensor_ops() {
        let flat = Tensor::zeros([10], (Kind::Float, Device::Cpu));
        let mut opt = AdamW::new(
            flat.narrow(0, 0, 6),
            flat.narrow(0, 4, 6),
            AdamWConfig::default(),
        );
        let s = opt.next_step(0.1);
        assert!(!opt.apply_on_host(&s));
    }

    #[test]
    fn state_round_trips() {
        let p = Tensor::randn([3], (Kind::Float, Device::Cpu));
        let g = Tensor::randn([3], (Kind::Float, Device::Cpu));
        let mut opt = AdamW::new(p.shallow_clone(), g.shallow_clone(), AdamWConfig::default());
        opt.step(0.01);
        let state: std::collections::HashMap<_, _> = opt.state("actor").into_iter().collect();
        let q = p.copy();
        let mut other = AdamW::new(q.shallow_clone(), g.shallow_clone(), AdamWConfig::default());
        other.load_state("actor", &state).unwrap();
        assert_eq!(other.steps(), 1);
        opt.step(0.01);
        other.step(0.01);
        assert_eq!(p, q);
        let zeros = || Tensor::zeros([2], (Kind::Float, Device::Cpu));
        let mut short = AdamW::new(zeros(), zeros(), AdamWConfig::default());
        assert!(short
            .load_state("actor", &state)
            .unwrap_err()
            .contains("actor"));
    }

    #[test]
    fn nesterov_sgd_matches_the_hand_update() {
        let (p, g) = param(&[1.0, -0.5]);
        let mut opt = Sgd::new(p.shallow_clone(), g.shallow_clone(), 0.9, true);
        let (mut q, mut t) = ([1.0f64, -0.5], [0.0f64; 2]);
        for _ in 0..4 {
            g.shallow_clone().copy_(&(p.square() * 3.0)); // gradient of sum(p^3)
            opt.step(0.1);
            for i in 0..2 {
                let grad = 3.0 * q[i] * q[i];
                t[i] = grad + 0.9 * t[i];
                q[i] -= 0.1 * (grad + 0.9 * t[i]);
            }
        }
        let got = Vec::<f32>::try_from(&p).unwrap();
        for (g, e) in got.iter().zip(q) {
            assert!((*g as f64 - e).abs() < 1e-5, "{got:?} vs {q:?}");
        }
        // Plain momentum: the first step is -lr g, the second -lr (g2 + mu g1).
        let (p, g) = param(&[2.0]);
        let mut plain = Sgd::new(p.shallow_clone(), g.shallow_clone(), 0.5, false);
        let _ = g.shallow_clone().fill_(1.0);
        plain.step(0.1);
        plain.step(0.1);
        assert!((p.double_value(&[0]) - (2.0 - 0.1 - 0.1 * 1.5)).abs() < 1e-6);
        // The state resumes the same trajectory.
        let state: std::collections::HashMap<_, _> = plain.state("ham").into_iter().collect();
        let q = p.copy();
        let mut other = Sgd::new(q.shallow_clone(), g.shallow_clone(), 0.5, false);
        other.load_state("ham", &state).unwrap();
        plain.step(0.1);
        other.step(0.1);
        assert_eq!(p, q);
    }

    #[test]
    fn schedules() {
        assert!((exponential_decay(8e-4, 3.7358e-4, 0.0) - 8e-4).abs() < 1e-15);
        assert!((exponential_decay(8e-4, 3.7358e-4, 1.0) - 3.7358e-4).abs() < 1e-12);
        let mid = exponential_decay(8e-4, 3.7358e-4, 0.5);
        assert!((mid - (8e-4f64 * 3.7358e-4).sqrt()).abs() < 1e-12);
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
