//! Toolbox: pose targets through the real sensor loop, and the evaluation's pose errors.

use rand::SeedableRng;
use rand_pcg::Pcg64;
use tap_actor::env::registry::make;
use tap_actor::env::toolbox::decode_pose;
use tap_actor::env::{Observation, Split, Target};
use tap_actor::evaluation::score;
use tap_proto::{Episode, ObsColumn, ObsData, Targets};

#[test]
fn targets_follow_the_noisy_pose_and_evaluation_decodes_them() {
    let mut env = make("toolbox", Split::Eval).expect("the task");
    let spec = env.spec().clone();
    assert_eq!(spec.step_limit, 64);
    let mut rng = Pcg64::seed_from_u64(5);
    let mut obs = Observation::zeros(&spec);
    env.reset(&mut rng, &mut obs);
    let start = env.episode();
    let (x0, y0) = (start["x"].as_f64().unwrap(), start["y"].as_f64().unwrap());
    let mut target = Target::Class(0);
    let mut targets = Vec::new();
    for _ in 0..64 {
        env.step(&mut rng, &[0.3, -0.2, 0.0], &mut obs, &mut target);
        let Target::Values(v) = &target else {
            panic!("a regression target")
        };
        targets.push(v.clone());
    }
    // The wrench drifts by the pose noise (1 mm per touch): targets stay near the start pose
    // but do move.
    let first = decode_pose(&targets[0]);
    let last = decode_pose(&targets[63]);
    assert!((first.x - x0).hypot(first.y - y0) < 0.005);
    assert!((last.x - first.x).hypot(last.y - first.y) > 1e-4);
    // Scoring: perfect predictions give zero pose error; a prediction 3 cm and 90 degrees off
    // gives exactly that.
    let episode = |preds: Vec<f32>| Episode {
        actor_id: "t".into(),
        episode_id: 0,
        incarnation: 0,
        policy_version: 1,
        task: "toolbox".into(),
        steps: 1,
        observations: vec![ObsColumn {
            name: "x".into(),
            shape: vec![1],
            data: ObsData::F32(vec![0.0, 0.0]),
        }],
        action_dim: 3,
        actions: vec![0.0; 3],
        raw_actions: vec![],
        base_rewards: vec![0.0],
        terminated: vec![true],
        prediction_dim: 4,
        predictions: preds,
        targets: Targets::Regression {
            dim: 4,
            values: vec![0.0, 0.0, 1.0, 0.0],
        },
    };
    let exact = score("toolbox", 1, &[episode(vec![0.0, 0.0, 1.0, 0.0])]);
    assert_eq!(exact.per_step_position_error_m, [0.0]);
    assert_eq!(exact.per_step_angle_error_rad, [0.0]);
    let off = score("toolbox", 1, &[episode(vec![0.2, 0.0, 0.0, 1.0])]);
    assert!((off.per_step_position_error_m[0] - 0.03).abs() < 1e-6);
    assert!((off.per_step_angle_error_rad[0] - std::f64::consts::FRAC_PI_2).abs() < 1e-6);
}
