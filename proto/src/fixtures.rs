//! Small valid messages for tests and benchmarks (feature `fixtures`).

use crate::messages::*;

/// A valid CircleSquare-shaped episode of `steps` transitions whose values encode `episode_id`.
pub fn episode(actor_id: &str, episode_id: u64, steps: u32) -> Episode {
    let t = steps as usize;
    let base = episode_id as f32;
    Episode {
        actor_id: actor_id.into(),
        episode_id,
        incarnation: 1,
        policy_version: 0,
        task: "circle-square".into(),
        steps,
        observations: vec![
            ObsColumn {
                name: "glimpse".into(),
                shape: vec![5, 5, 1],
                data: ObsData::F32((0..(t + 1) * 25).map(|i| base + i as f32 * 1e-3).collect()),
            },
            ObsColumn {
                name: "glimpse_pos".into(),
                shape: vec![2],
                data: ObsData::F32(vec![0.5; (t + 1) * 2]),
            },
            ObsColumn {
                name: "time_step".into(),
                shape: vec![1],
                data: ObsData::F32((0..=t).map(|i| i as f32 / t as f32 * 2.0 - 1.0).collect()),
            },
        ],
        action_dim: 2,
        actions: vec![0.25; t * 2],
        raw_actions: vec![],
        base_rewards: vec![-1e-3; t],
        targets: Targets::Class {
            num_classes: 2,
            labels: vec![(episode_id % 2) as u32; t],
        },
        terminated: (0..t).map(|i| i + 1 == t).collect(),
        prediction_dim: 0,
        predictions: Vec::new(),
    }
}
