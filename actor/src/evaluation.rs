//! Evaluation: run a policy on a task's evaluation split and score its predictions step by
//! step (average and final accuracy, per-step accuracy and correct-label probability as in the
//! paper's Fig. 5, and the share of correct-label probabilities above chance that the official
//! curves call accuracy; MSE for regression tasks).

use crate::env::{registry, EnvEvent, Split, VectorEnv};
use crate::error::{ActorError, Result};
use crate::policy::Policy;
use crate::recorder::EpisodeRecorder;
use tap_proto::{Episode, EvalReport, Targets};

/// Plays `episodes` evaluation episodes of `task` (its objects from `objects`) with `policy` (which must act for `envs`
/// environments) and scores them.
pub fn evaluate(
    policy: &mut dyn Policy,
    task: &str,
    objects: &crate::objects::ObjectsConfig,
    envs: usize,
    episodes: usize,
    seed: u64,
) -> Result<(EvalReport, Vec<Episode>)> {
    if policy.prediction_dim() == 0 {
        return Err(ActorError::NoPredictions);
    }
    let all = (0..envs.max(1))
        .map(|_| registry::make_with(task, Split::Eval, objects))
        .collect::<Result<Vec<_>, _>>()?;
    let mut venv = VectorEnv::new(all, seed)?;
    let spec = venv.spec().clone();
    let n = venv.len();
    let (a, p) = (spec.action_dim, policy.prediction_dim());
    let mut recorders: Vec<_> = (0..n)
        .map(|_| EpisodeRecorder::new(&spec, "eval", p))
        .collect();
    let mut actions = vec![0f32; n * a];
    let mut predictions = vec![0f32; n * p];
    let mut done = Vec::new();
    let mut events = venv.reset().to_vec();
    while done.len() < episodes {
        for (i, e) in events.iter().enumerate() {
            if *e == EnvEvent::Reset {
                policy.begin_episode(i);
                recorders[i].record(e, &[], &[], 0, &venv.observations()[i], 0);
            }
        }
        policy.act(venv.observations(), &mut actions, &mut predictions);
        let version = policy.version();
        events.clone_from_slice(venv.step(&actions));
        for (i, e) in events.iter().enumerate() {
            if *e == EnvEvent::Reset {
                continue;
            }
            let finished = recorders[i].record(
                e,
                &actions[i * a..(i + 1) * a],
                &predictions[i * p..(i + 1) * p],
                version,
                &venv.observations()[i],
                done.len() as u64,
            );
            if let Some(ep) = finished {
                if done.len() < episodes {
                    done.push(ep);
                }
            }
        }
    }
    Ok((score(task, policy.version(), &done), done))
}

fn log_softmax(logits: &[f32]) -> Vec<f64> {
    let max = logits.iter().fold(f32::NEG_INFINITY, |m, &x| m.max(x)) as f64;
    let sum: f64 = logits.iter().map(|&x| (x as f64 - max).exp()).sum();
    logits.iter().map(|&x| x as f64 - max - sum.ln()).collect()
}

/// The mean over the steps of a per-step score, and its value at the last step.
fn avg_and_final(per_step: &[f64]) -> (Option<f64>, Option<f64>) {
    let n = per_step.len().max(1) as f64;
    (
        Some(per_step.iter().sum::<f64>() / n),
        per_step.last().copied(),
    )
}

/// Scores episodes whose predictions the actor recorded.
pub fn score(task: &str, policy_version: u64, episodes: &[Episode]) -> EvalReport {
    let steps = episodes.iter().map(|e| e.steps as usize).max().unwrap_or(0);
    let mut report = EvalReport {
        task: task.to_owned(),
        policy_version,
        episodes: episodes.len() as u64,
        ..EvalReport::default()
    };
    let mut count = vec![0f64; steps];
    let mut correct = vec![0f64; steps];
    let mut prob = vec![0f64; steps];
    let mut above_chance = vec![0f64; steps];
    let mut sq = vec![0f64; steps];
    let mut position_err = vec![0f64; steps];
    let mut angle_err = vec![0f64; steps];
    let decode_pose = crate::env::registry::pose_decoder(task);
    let mut loss_sum = 0f64;
    let mut loss_n = 0f64;
    for e in episodes {
        let p = e.prediction_dim as usize;
        report.avg_base_return += e.base_rewards.iter().map(|&r| r as f64).sum::<f64>();
        for t in 0..e.steps as usize {
            let pred = &e.predictions[t * p..(t + 1) * p];
            count[t] += 1.0;
            match &e.targets {
                Targets::Class { labels, .. } => {
                    let label = labels[t] as usize;
                    let lp = log_softmax(pred);
                    let best = (0..p)
                        .max_by(|&i, &j| pred[i].total_cmp(&pred[j]))
                        .unwrap_or(0);
                    correct[t] += f64::from(u8::from(best == label));
                    let p_label = lp[label].exp();
                    prob[t] += p_label;
                    // ap-gym 0.5.0's `accuracy`: `softmax(prediction)[target] > 1 / K`.
                    above_chance[t] += f64::from(u8::from(p_label > 1.0 / p as f64));
                    loss_sum -= lp[label];
                }
                Targets::Regression { dim, values } => {
                    let d = *dim as usize;
                    let err: f64 = (0..d)
                        .map(|k| (pred[k] as f64 - values[t * d + k] as f64).powi(2))
                        .sum::<f64>()
                        / d as f64;
                    sq[t] += err;
                    loss_sum += err;
                    if let Some(decode) = decode_pose.filter(|_| d == 4) {
                        let (p, y) = (decode(pred), decode(&values[t * d..(t + 1) * d]));
                        position_err[t] += (p[0] - y[0]).hypot(p[1] - y[1]);
                        // The smallest angle between the two yaws.
                        let da = (p[2] - y[2]).rem_euclid(std::f64::consts::TAU);
                        angle_err[t] += da.min(std::f64::consts::TAU - da);
                    }
                }
            }
            loss_n += 1.0;
        }
    }
    let per_step =
        |v: &[f64]| -> Vec<f64> { v.iter().zip(&count).map(|(x, n)| x / n.max(1.0)).collect() };
    report.avg_base_return /= (episodes.len() as f64).max(1.0);
    report.avg_loss = loss_sum / loss_n.max(1.0);
    match episodes.first().map(|e| &e.targets) {
        Some(Targets::Class { .. }) => {
            report.per_step_accuracy = per_step(&correct);
            report.per_step_correct_prob = per_step(&prob);
            report.per_step_above_chance = per_step(&above_chance);
            (report.avg_accuracy, report.final_accuracy) = avg_and_final(&report.per_step_accuracy);
            (report.avg_above_chance, report.final_above_chance) =
                avg_and_final(&report.per_step_above_chance);
        }
        Some(Targets::Regression { .. }) => {
            report.per_step_mse = per_step(&sq);
            if decode_pose.is_some() {
                report.per_step_position_error_m = per_step(&position_err);
                report.per_step_angle_error_rad = per_step(&angle_err);
            }
        }
        None => {}
    }
    report
}

#[cfg(test)]
mod tests {
    use super::*;
    use tap_proto::ObsColumn;

    fn episode(preds: Vec<f32>, label: u32) -> Episode {
        Episode {
            actor_id: "e".into(),
            episode_id: 0,
            incarnation: 0,
            policy_version: 1,
            task: "t".into(),
            steps: 2,
            observations: vec![ObsColumn {
                name: "x".into(),
                shape: vec![1],
                data: tap_proto::ObsData::F32(vec![0.0; 3]),
            }],
            action_dim: 1,
            actions: vec![0.0; 2],
            raw_actions: vec![],
            base_rewards: vec![-0.5, -0.5],
            targets: Targets::Class {
                num_classes: 2,
                labels: vec![label; 2],
            },
            terminated: vec![false, true],
            prediction_dim: 2,
            predictions: preds,
        }
    }

    #[test]
    fn scores_by_hand() {
        // Episode 1 (label 1): step 0 wrong (logits 1, 0), step 1 right with p = 3/4.
        // Episode 2 (label 0): both right, p = 1/2 + tie broken... use clear logits.
        let e1 = episode(vec![1.0, 0.0, 0.0, 3f32.ln()], 1);
        let e2 = episode(vec![2.0, 0.0, 2.0, 0.0], 0);
        let r = score("t", 1, &[e1, e2]);
        assert_eq!(r.per_step_accuracy, [0.5, 1.0]);
        assert_eq!(r.final_accuracy, Some(1.0));
        assert_eq!(r.avg_accuracy, Some(0.75));
        let p_wrong = 1.0 / (1.0 + 1f64.exp()); // p(label 1 | logits 1, 0)
        let p_e2 = 2f64.exp() / (2f64.exp() + 1.0);
        assert!((r.per_step_correct_prob[0] - (p_wrong + p_e2) / 2.0).abs() < 1e-6);
        assert!((r.per_step_correct_prob[1] - (0.75 + p_e2) / 2.0).abs() < 1e-6);
        assert!((r.avg_base_return + 1.0).abs() < 1e-9);
        // Two classes: above chance is the argmax accuracy.
        assert_eq!(r.per_step_above_chance, r.per_step_accuracy);
    }

    /// Three classes: a correct label's probability can beat 1/3 without being the largest,
    /// and the official curves count that as correct.
    #[test]
    fn above_chance_counts_what_argmax_does_not() {
        let three = |preds: Vec<f32>, label: u32| {
            let mut e = episode(preds, label);
            e.prediction_dim = 3;
            e.targets = Targets::Class {
                num_classes: 3,
                labels: vec![label; 2],
            };
            e
        };
        // Label 0. Step 0: p = e / (e + e^2 + 1) = 0.24, below 1/3, and not the largest.
        // Step 1: p = e / (e + e^1.2 + e^-3) = 0.45, above 1/3, and still not the largest.
        let e1 = three(vec![1.0, 2.0, 0.0, 1.0, 1.2, -3.0], 0);
        // Label 2. Step 0: the largest. Step 1: p = 1 / (e^3 + 2) = 0.045.
        let e2 = three(vec![0.0, 0.0, 5.0, 3.0, 0.0, 0.0], 2);
        let r = score("t", 1, &[e1, e2]);
        assert_eq!(r.per_step_accuracy, [0.5, 0.0]);
        assert_eq!(r.per_step_above_chance, [0.5, 0.5]);
        assert_eq!(r.final_accuracy, Some(0.0));
        assert_eq!(r.final_above_chance, Some(0.5));
        assert_eq!(r.avg_above_chance, Some(0.5));
        assert_eq!(r.avg_accuracy, Some(0.25));
    }
}
