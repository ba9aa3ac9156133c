//! The on-policy objectives of the paper's comparison systems, each written once on `[B, T]`
//! batches of whole episodes (row = episode, `valid` marks its steps):
//!
//! - PPO (Schulman et al. 2017): generalised advantage estimation (GAE, their eq. 11) and the
//!   clipped surrogate objective (eq. 7), with a squared-error value loss;
//! - HAM (Fleer et al. 2020; `docs/reference/official-implementation.md` "HAM baseline"): REINFORCE on the reward-to-go with a
//!   learned baseline, as the official code computes it (the baseline is fit to the
//!   reward-to-go, not to the immediate reward).
//!
//! These are the pure pieces an update is built from, tested against hand-derived values.

use tch::{Kind, Tensor};

fn masked_mean(x: &Tensor, valid: &Tensor) -> Tensor {
    (x * valid).sum(Kind::Float) / valid.sum(Kind::Float).clamp_min(1.0)
}

/// GAE advantages and value targets (eq. 11 of the PPO paper):
/// `delta_t = r_t + gamma V(s_{t+1}) - V(s_t)`, `A_t = delta_t + gamma lambda A_{t+1}`.
///
/// `rewards`, `values`, `valid`: `[B, T]` (an episode's steps first, then padding);
/// `bootstrap`: `[B]`, the value after an episode's last step — `V(s_T)` when it was cut off by
/// the step limit, 0 when it terminated. Returns `(advantages, returns = A + V)`, zero on
/// padding.
pub fn gae(
    rewards: &Tensor,
    values: &Tensor,
    valid: &Tensor,
    bootstrap: &Tensor,
    gamma: f64,
    lambda: f64,
) -> (Tensor, Tensor) {
    let _guard = tch::no_grad_guard();
    let t_len = rewards.size()[1];
    let valid = valid.to_kind(Kind::Float);
    let mut advantages: Vec<Tensor> = Vec::with_capacity(t_len as usize);
    let mut next_advantage = bootstrap.zeros_like();
    let mut next_valid = bootstrap.zeros_like();
    let mut next_value = bootstrap.zeros_like();
    for t in (0..t_len).rev() {
        let (r, v, m) = (
            rewards.select(1, t),
            values.select(1, t),
            valid.select(1, t),
        );
        // After an episode's last valid step comes the bootstrap, not the padding's value.
        let v_next = &next_valid * &next_value + (1.0 - &next_valid) * bootstrap;
        let delta = &r + gamma * &v_next - &v;
        let a = (&delta + gamma * lambda * &next_advantage * &next_valid) * &m;
        next_advantage = a.shallow_clone();
        next_valid = m;
        next_value = v;
        advantages.push(a);
    }
    advantages.reverse();
    let advantages = Tensor::stack(&advantages, 1);
    let returns = (&advantages + values) * &valid;
    (advantages, returns)
}

/// PPO's clipped surrogate loss (the negative of eq. 7), averaged over valid steps:
/// `-min(rho A, clip(rho, 1 - eps, 1 + eps) A)` with `rho = exp(log pi - log pi_old)`.
pub fn clipped_surrogate_loss(
    log_prob: &Tensor,
    old_log_prob: &Tensor,
    advantages: &Tensor,
    clip: f64,
    valid: &Tensor,
) -> Tensor {
    // A clamped log-ratio keeps exp finite for actions far in a tail; where it binds, the clip
    // would have cut the gradient anyway.
    let ratio = (log_prob - old_log_prob.detach()).clamp(-20.0, 20.0).exp();
    let advantages = advantages.detach();
    let unclipped = &ratio * &advantages;
    let clipped = ratio.clamp(1.0 - clip, 1.0 + clip) * &advantages;
    -masked_mean(&unclipped.minimum(&clipped), &valid.to_kind(Kind::Float))
}

/// The value head's loss: `0.5 (V - target)^2` over valid steps.
pub fn value_loss(values: &Tensor, targets: &Tensor, valid: &Tensor) -> Tensor {
    0.5 * masked_mean(
        &(values - targets.detach()).square(),
        &valid.to_kind(Kind::Float),
    )
}

/// PPO's clipped value loss (the official code's `clip_vloss`):
/// `0.5 max((V - R)^2, (V_old + clip(V - V_old, -eps, eps) - R)^2)` over valid steps.
pub fn clipped_value_loss(
    values: &Tensor,
    old_values: &Tensor,
    targets: &Tensor,
    clip: f64,
    valid: &Tensor,
) -> Tensor {
    let targets = targets.detach();
    let old = old_values.detach();
    let clipped = &old + (values - &old).clamp(-clip, clip);
    let worst = (values - &targets)
        .square()
        .maximum(&(clipped - &targets).square());
    0.5 * masked_mean(&worst, &valid.to_kind(Kind::Float))
}

/// Advantages standardised over the valid steps (zero on padding).
pub fn normalize_advantages(advantages: &Tensor, valid: &Tensor) -> Tensor {
    let valid = valid.to_kind(Kind::Float);
    let n = valid.sum(Kind::Float).clamp_min(1.0);
    let mean = (advantages * &valid).sum(Kind::Float) / &n;
    let var = ((advantages - &mean).square() * &valid).sum(Kind::Float) / &n;
    (advantages - mean) / (var.sqrt() + 1e-8) * valid
}

/// The discounted reward-to-go `G_t = sum_{k >= t} gamma^(k - t) r_k` of each episode.
pub fn reward_to_go(rewards: &Tensor, valid: &Tensor, gamma: f64) -> Tensor {
    let _guard = tch::no_grad_guard();
    let valid = valid.to_kind(Kind::Float);
    let t_len = rewards.size()[1];
    let mut out = Vec::with_capacity(t_len as usize);
    let mut next = rewards.select(1, 0).zeros_like();
    for t in (0..t_len).rev() {
        let g = (rewards.select(1, t) + gamma * &next) * valid.select(1, t);
        next = g.shallow_clone();
        out.push(g);
    }
    out.reverse();
    Tensor::stack(&out, 1)
}

/// REINFORCE with a learned baseline: `(-sg(G - b) log pi, (G - b)^2)` averaged over valid
/// steps — the policy term (no gradient reaches the baseline through it) and the baseline's
/// regression loss. HAM's hybrid loss weighs them with the classifier's loss (`docs/reference/official-implementation.md`).
pub fn reinforce_with_baseline(
    log_prob: &Tensor,
    returns: &Tensor,
    baseline: &Tensor,
    valid: &Tensor,
) -> (Tensor, Tensor) {
    let valid = valid.to_kind(Kind::Float);
    let error = returns.detach() - baseline;
    let policy = -masked_mean(&(error.detach() * log_prob), &valid);
    let baseline_loss = masked_mean(&error.square(), &valid);
    (policy, baseline_loss)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn t(rows: &[&[f32]]) -> Tensor {
        let cols = rows[0].len() as i64;
        let flat: Vec<f32> = rows.iter().flat_map(|r| r.iter().copied()).collect();
        Tensor::from_slice(&flat).view([rows.len() as i64, cols])
    }

    fn values(x: &Tensor) -> Vec<f32> {
        Vec::<f32>::try_from(x.flatten(0, -1)).unwrap()
    }

    fn close(got: &[f32], want: &[f32]) {
        assert_eq!(got.len(), want.len());
        for (g, w) in got.iter().zip(want) {
            assert!((g - w).abs() < 1e-5, "got {got:?}, want {want:?}");
        }
    }

    #[test]
    fn gae_matches_hand_derivation() {
        // Row 0 terminates after 3 steps; row 1 is cut off after 2 (bootstrap V = 1).
        // gamma 0.9, lambda 0.8, so gamma lambda = 0.72.
        // Row 0: delta = [1 + 0.9 - 0.5, 0 + 1.35 - 1, 2 + 0 - 1.5] = [1.4, 0.35, 0.5];
        //        A_2 = 0.5, A_1 = 0.35 + 0.72 * 0.5 = 0.71, A_0 = 1.4 + 0.72 * 0.71 = 1.9112.
        // Row 1: delta = [1 + 0.9 - 1, 1 + 0.9 * 1 - 1] = [0.9, 0.9]; A = [1.548, 0.9, 0].
        let rewards = t(&[&[1.0, 0.0, 2.0], &[1.0, 1.0, 5.0]]);
        let v = t(&[&[0.5, 1.0, 1.5], &[1.0, 1.0, 7.0]]);
        let valid = t(&[&[1.0, 1.0, 1.0], &[1.0, 1.0, 0.0]]);
        let bootstrap = Tensor::from_slice(&[0.0f32, 1.0]);
        let (a, r) = gae(&rewards, &v, &valid, &bootstrap, 0.9, 0.8);
        close(&values(&a), &[1.9112, 0.71, 0.5, 1.548, 0.9, 0.0]);
        close(&values(&r), &[2.4112, 1.71, 2.0, 2.548, 1.9, 0.0]);
        // lambda = 1 gives the discounted return minus the value (Monte Carlo advantage).
        let (a, _) = gae(&rewards, &v, &valid, &bootstrap, 0.9, 1.0);
        let g0 = 1.0 + 0.9 * 0.0 + 0.81 * 2.0;
        close(&values(&a.select(0, 0)), &[g0 - 0.5, 1.8 - 1.0, 0.5]);
    }

    #[test]
    fn clipped_surrogate_matches_hand_derivation() {
        // Ratios 1.5, 0.5, 1.5, 0.5 against advantages +1, +1, -1, -1, eps 0.2:
        // min terms 1.2 (clipped), 0.5, -1.5, -0.8 (clipped): loss = -(-0.6) / 4 = 0.15.
        let old = Tensor::zeros([1, 4], (Kind::Float, tch::Device::Cpu));
        let new = Tensor::from_slice(&[1.5f32.ln(), 0.5f32.ln(), 1.5f32.ln(), 0.5f32.ln()])
            .view([1, 4])
            .set_requires_grad(true);
        let adv = t(&[&[1.0, 1.0, -1.0, -1.0]]);
        let valid = t(&[&[1.0, 1.0, 1.0, 1.0]]);
        let loss = clipped_surrogate_loss(&new, &old, &adv, 0.2, &valid);
        close(&values(&loss), &[0.15]);
        loss.backward();
        // Where the clip binds there is no gradient; elsewhere d/dlogp = -rho A / 4.
        close(&values(&new.grad()), &[0.0, -0.125, 0.375, 0.0]);
    }

    #[test]
    fn value_loss_is_half_the_masked_squared_error() {
        let v = t(&[&[1.0, 2.0, 9.0]]);
        let target = t(&[&[0.0, 4.0, 0.0]]);
        let valid = t(&[&[1.0, 1.0, 0.0]]);
        close(
            &values(&value_loss(&v, &target, &valid)),
            &[0.5 * (1.0 + 4.0) / 2.0],
        );
    }

    #[test]
    fn clipped_value_loss_takes_the_worse_of_the_two_errors() {
        // Old 1.0, clip 0.5, target 3.0. V = 2.0: unclipped error 1, clipped (1.5) error 2.25
        // -> 2.25. V = 1.2: inside the clip, both 3.24 -> 3.24. Mean 2.745, halved 1.3725.
        let v = t(&[&[2.0, 1.2, 9.0]]).set_requires_grad(true);
        let old = t(&[&[1.0, 1.0, 0.0]]);
        let target = t(&[&[3.0, 3.0, 0.0]]);
        let valid = t(&[&[1.0, 1.0, 0.0]]);
        let loss = clipped_value_loss(&v, &old, &target, 0.5, &valid);
        close(&values(&loss), &[0.5 * (2.25 + 3.24) / 2.0]);
        loss.backward();
        // The clipped branch is flat in V; the unclipped one gives 0.5 * 2 (V - R) / 2.
        close(&values(&v.grad()), &[0.0, -0.9, 0.0]);
    }

    #[test]
    fn advantages_are_standardised_over_valid_steps() {
        let adv = t(&[&[1.0, 3.0, 100.0]]);
        let valid = t(&[&[1.0, 1.0, 0.0]]);
        close(
            &values(&normalize_advantages(&adv, &valid)),
            &[-1.0, 1.0, 0.0],
        );
    }

    #[test]
    fn reinforce_with_baseline_matches_hand_derivation() {
        // HAM's reward: 1 for a correct final prediction. gamma 1: G = [1, 1, 1].
        let rewards = t(&[&[0.0, 0.0, 1.0]]);
        let valid = t(&[&[1.0, 1.0, 1.0]]);
        let g = reward_to_go(&rewards, &valid, 1.0);
        close(&values(&g), &[1.0, 1.0, 1.0]);
        close(
            &values(&reward_to_go(&rewards, &valid, 0.5)),
            &[0.25, 0.5, 1.0],
        );
        let log_prob = Tensor::from_slice(&[-1.0f32, -2.0, -0.5])
            .view([1, 3])
            .set_requires_grad(true);
        let baseline = Tensor::from_slice(&[0.5f32, 0.25, 1.0])
            .view([1, 3])
            .set_requires_grad(true);
        let (policy, baseline_loss) = reinforce_with_baseline(&log_prob, &g, &baseline, &valid);
        // -(0.5 * -1 + 0.75 * -2 + 0 * -0.5) / 3 = 2 / 3.
        close(&values(&policy), &[2.0 / 3.0]);
        close(&values(&baseline_loss), &[(0.25 + 0.5625) / 3.0]);
        policy.backward();
        close(&values(&log_prob.grad()), &[-0.5 / 3.0, -0.25, 0.0]);
        // The policy term leaves the baseline alone.
        let bg = baseline.grad();
        assert!(!bg.defined() || values(&bg).iter().all(|x| *x == 0.0));
        baseline_loss.backward();
        close(
            &values(&baseline.grad()),
            &[-2.0 * 0.5 / 3.0, -2.0 * 0.75 / 3.0, 0.0],
        );
    }
}
