//! The episode recorder keeps a stochastic policy's pre-squash samples beside the actions,
//! only when every step of the episode has one.

use tap_actor::env::{registry, Split, VectorEnv};
use tap_actor::recorder::EpisodeRecorder;

fn one_episode(raw_on: impl Fn(usize) -> bool) -> tap_proto::Episode {
    let env = registry::make("circle-square", Split::Train).unwrap();
    let mut venv = VectorEnv::new(vec![env], 3).unwrap();
    let spec = venv.spec().clone();
    let mut recorder = EpisodeRecorder::new(&spec, "a1", 0);
    let events = venv.reset().to_vec();
    recorder.record(&events[0], &[], &[], 1, &venv.observations()[0], 0);
    for step in 0..1000 {
        let u: Vec<f32> = (0..spec.action_dim)
            .map(|i| (step + i) as f32 * 0.1 - 3.0)
            .collect();
        let action: Vec<f32> = u.iter().map(|x| x.tanh()).collect();
        if raw_on(step) {
            recorder.record_raw_action(&u);
        }
        let events = venv.step(&action).to_vec();
        let obs = venv.observations()[0].clone();
        if let Some(e) = recorder.record(&events[0], &action, &[], 1, &obs, 0) {
            return e;
        }
    }
    panic!("no episode ended");
}

#[test]
fn raw_actions_travel_with_the_episode_when_every_step_has_one() {
    let e = one_episode(|_| true);
    assert_eq!(e.raw_actions.len(), e.actions.len());
    for (u, a) in e.raw_actions.iter().zip(&e.actions) {
        assert!((u.tanh() - a).abs() < 1e-6);
    }
    // A policy that gave them for some steps only (random actions before its weights): none.
    let e = one_episode(|step| step > 3);
    assert!(e.raw_actions.is_empty());
}
