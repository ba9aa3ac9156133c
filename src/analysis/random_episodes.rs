//! Whole episodes of a task under uniformly random actions, recorded as actors record them: the
//! data the learner benchmark and the perception diagnostic train on.

use crate::error::Result;
use rand::Rng;
use rand_pcg::Pcg64;
use tap_actor::env::{registry, EnvEvent, EnvSpec, Split, VectorEnv};
use tap_actor::recorder::EpisodeRecorder;
use tap_proto::Episode;

/// Environments stepped together while collecting.
const ENVS: usize = 8;

/// `n` episodes of `task` drawn from `split`, its procedural objects, uniformly random actions;
/// `seed` fixes the environments' and the actions' streams. Returns the task's spec too.
pub fn collect(task: &str, split: Split, n: usize, seed: u64) -> Result<(EnvSpec, Vec<Episode>)> {
    let envs = (0..ENVS)
        .map(|_| registry::make(task, split))
        .collect::<Result<Vec<_>, _>>()?;
    let mut venv = VectorEnv::new(envs, seed)?;
    let spec = venv.spec().clone();
    let mut recorders: Vec<_> = (0..ENVS)
        .map(|_| EpisodeRecorder::new(&spec, "random", 0))
        .collect();
    let mut rng = Pcg64::new(u128::from(seed) + 1, 4);
    let mut episodes = Vec::with_capacity(n);
    let mut events = venv.reset().to_vec();
    let a = spec.action_dim;
    let mut actions = vec![0f32; ENVS * a];
    while episodes.len() < n {
        for (i, e) in events.iter().enumerate() {
            if *e == EnvEvent::Reset {
                recorders[i].record(e, &[], &[], 0, &venv.observations()[i], 0);
            }
        }
        for x in actions.iter_mut() {
            *x = rng.gen_range(-1.0..=1.0);
        }
        events = venv.step(&actions).to_vec();
        for (i, e) in events.iter().enumerate() {
            let id = episodes.len() as u64;
            if let Some(ep) = recorders[i].record(
                e,
                &actions[i * a..(i + 1) * a],
                &[],
                0,
                &venv.observations()[i],
                id,
            ) {
                if episodes.len() < n {
                    episodes.push(ep);
                }
            }
        }
    }
    Ok((spec, episodes))
}
