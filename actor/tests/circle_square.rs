//! CircleSquare against hand-computed values (`docs/reference/official-implementation.md`, "CircleSquare").

use rand_pcg::Pcg64;
use serde_json::json;
use tap_actor::env::circle_square::*;
use tap_actor::env::*;

const DIAGONAL: f64 = 39.597_979_746_446_66; // sqrt(28^2 + 28^2)

fn env_at(label: u32, row: u32, col: u32, start: [f64; 2]) -> (CircleSquare, Observation) {
    let mut env = CircleSquare::new();
    let mut obs = Observation::zeros(env.spec());
    env.reset_to(
        &json!({"label": label, "row": row, "col": col, "start": start}),
        &mut obs,
    )
    .unwrap();
    (env, obs)
}

fn field(obs: &Observation, i: usize) -> Vec<f32> {
    match &obs.fields[i] {
        FieldData::F32(v) => v.clone(),
        FieldData::U8(_) => panic!("f32 field expected"),
    }
}

fn rng() -> Pcg64 {
    Pcg64::new(1, 1)
}

fn close(a: f32, b: f64) -> bool {
    (f64::from(a) - b).abs() < 1e-6
}

#[test]
fn spec_matches_ap_gym() {
    let env = CircleSquare::new();
    let spec = env.spec();
    let names: Vec<_> = spec.observation.iter().map(|f| f.name.as_str()).collect();
    assert_eq!(names, ["glimpse", "glimpse_pos", "time_step"]);
    assert_eq!(spec.observation[0].shape, [5, 5, 1]);
    assert_eq!(spec.action_dim, 2);
    assert_eq!(
        spec.prediction,
        PredictionSpec::Classification { num_classes: 2 }
    );
    assert_eq!(spec.step_limit, 16);
    assert_eq!(DATASET_SIZE, 1568);
}

#[test]
fn dataset_index_layout() {
    let e = CircleSquareEpisode::from_index(57, [0.0, 0.0]);
    assert_eq!((e.label, e.col, e.row), (1, 0, 1));
    let e = CircleSquareEpisode::from_index(1567, [0.0, 0.0]);
    assert_eq!((e.label, e.col, e.row), (1, 27, 27));
    let e = CircleSquareEpisode::from_index(6, [0.0, 0.0]);
    assert_eq!((e.label, e.col, e.row), (0, 3, 0));
}

#[test]
fn images_have_objects_on_a_gradient() {
    let square = render_image(0, 10, 10);
    assert_eq!(square[6 * 28 + 6], 1.0); // corner of the 9x9 square
    assert_eq!(square[14 * 28 + 14], 1.0);
    assert!(close(square[5 * 28 + 10], 1.0 - 5.0 / DIAGONAL)); // just outside
    let circle = render_image(1, 10, 10);
    assert_eq!(circle[10 * 28 + 14], 1.0); // distance 4: inside
    assert!(close(circle[13 * 28 + 13], 1.0 - 18f64.sqrt() / DIAGONAL)); // corner: outside
    assert!(close(circle[6 * 28 + 6], 1.0 - 32f64.sqrt() / DIAGONAL));
    // An object on an edge pixel is cut by the border.
    let edge = render_image(0, 0, 27);
    assert_eq!(edge[27], 1.0);
    assert_eq!(edge[4 * 28 + 23], 1.0);
    assert!(edge[5 * 28 + 27] < 1.0);
}

#[test]
fn glimpse_at_the_corners_hits_pixel_centres() {
    // Position (1, 1) puts the glimpse centre at pixel (25, 25): samples at rows/cols 23..=27.
    let (_, obs) = env_at(0, 0, 0, [1.0, 1.0]);
    let g = field(&obs, 0);
    for a in 0..5 {
        for b in 0..5 {
            let (r, c) = ((23 + a) as f64, (23 + b) as f64);
            let expected = 1.0 - (r * r + c * c).sqrt() / DIAGONAL;
            assert!(close(g[a * 5 + b], expected), "({a},{b}): {}", g[a * 5 + b]);
        }
    }
    // Position (-1, -1): rows/cols 0..=4, inside a square centred at (2, 2).
    let (_, obs) = env_at(0, 2, 2, [-1.0, -1.0]);
    assert!(field(&obs, 0).iter().all(|&v| v == 1.0));
    assert_eq!(field(&obs, 1), [-1.0, -1.0]);
}

#[test]
fn glimpse_is_bilinear_between_pixels() {
    // Position (0, 0): samples at 11.5..=15.5, each the mean of four pixels.
    let (_, obs) = env_at(1, 20, 3, [0.0, 0.0]);
    let image = render_image(1, 20, 3);
    let g = field(&obs, 0);
    let px = |r: usize, c: usize| f64::from(image[r * 28 + c]);
    for (a, b) in [(0, 0), (2, 3), (4, 4)] {
        let (r, c) = (11 + a, 11 + b);
        let expected = (px(r, c) + px(r + 1, c) + px(r, c + 1) + px(r + 1, c + 1)) / 4.0;
        assert!((f64::from(g[a * 5 + b]) - expected).abs() < 1e-6);
    }
    // x moves along columns: x = 2/11.5 shifts the samples right by 2 pixels exactly.
    let (_, obs) = env_at(1, 20, 3, [2.0 / 11.5, -11.5 / 11.5]);
    let g = field(&obs, 0);
    // y = -1: rows 0..=4 exactly; x: columns 13.5 + 2 - 2 = 13.5 -> mean of columns 13 and 14.
    let expected = (px(0, 13) + px(0, 14)) / 2.0;
    assert!((f64::from(g[0]) - expected).abs() < 1e-6);
}

#[test]
fn long_actions_are_projected_and_penalised_as_given() {
    let (mut env, mut obs) = env_at(0, 5, 5, [0.5, 0.5]);
    let mut target = Target::Class(9);
    let r = env.step(&mut rng(), &[3.0, 4.0], &mut obs, &mut target);
    assert!((f64::from(r.base_reward) + 0.005).abs() < 1e-9); // -1e-3 * |(3, 4)|
    let [x, y] = env.position();
    assert!(
        (x - 0.62).abs() < 1e-12 && (y - 0.66).abs() < 1e-12,
        "{x} {y}"
    );
    assert_eq!(target, Target::Class(0));
    // Inside the disk, no projection.
    let r = env.step(&mut rng(), &[0.3, -0.4], &mut obs, &mut target);
    assert!((f64::from(r.base_reward) + 0.0005).abs() < 1e-9);
    let [x, y] = env.position();
    assert!((x - 0.68).abs() < 1e-7 && (y - 0.58).abs() < 1e-7); // f32 actions
    assert!(close(field(&obs, 1)[0], 0.68f32 as f64));
}

#[test]
fn positions_are_clipped() {
    let (mut env, mut obs) = env_at(1, 14, 14, [0.95, -0.9]);
    let mut target = Target::Class(0);
    env.step(&mut rng(), &[1.0, -1.0], &mut obs, &mut target);
    let [x, y] = env.position();
    assert_eq!(x, 1.0); // 0.95 + 0.2 * 0.707 clipped
    assert_eq!(y, -1.0);
    assert_eq!(field(&obs, 1), [1.0, -1.0]);
}

#[test]
fn time_step_reward_and_termination() {
    let (mut env, mut obs) = env_at(1, 3, 3, [0.0, 0.0]);
    assert_eq!(field(&obs, 2), [-1.0]);
    let mut target = Target::Class(0);
    for t in 1..=16 {
        let r = env.step(&mut rng(), &[0.0, 0.0], &mut obs, &mut target);
        assert_eq!(r.base_reward, 0.0);
        assert!(close(field(&obs, 2)[0], t as f64 / 8.0 - 1.0));
        assert_eq!(r.terminated, t == 16, "step {t}");
        assert_eq!(target, Target::Class(1));
    }
    assert_eq!(field(&obs, 2), [1.0]);
}

#[test]
fn vector_env_auto_resets_on_the_next_call() {
    let envs: Vec<Box<dyn Environment>> =
        (0..3).map(|_| Box::new(CircleSquare::new()) as _).collect();
    let mut venv = VectorEnv::new(envs, 42).unwrap();
    assert!(venv.reset().iter().all(|e| *e == EnvEvent::Reset));
    let actions = vec![0.5f32; 6];
    for t in 1..=16 {
        let events = venv.step(&actions);
        for e in events {
            match e {
                EnvEvent::Transition { result, .. } => assert_eq!(result.terminated, t == 16),
                EnvEvent::Reset => panic!("reset before the step limit"),
            }
        }
    }
    let before: Vec<_> = (0..3).map(|i| venv.episode(i)).collect();
    // The call after the terminating step resets: no transition, o_0 of a new episode.
    let events = venv.step(&[9.0; 6]).to_vec();
    assert!(events.iter().all(|e| *e == EnvEvent::Reset));
    for (i, obs) in venv.observations().iter().enumerate() {
        assert_eq!(field(obs, 2), [-1.0]);
        let start = venv.episode(i)["start"].clone();
        let pos = field(obs, 1);
        assert!(close(pos[0], start[0].as_f64().unwrap() as f32 as f64));
    }
    let after: Vec<_> = (0..3).map(|i| venv.episode(i)).collect();
    assert_ne!(before, after);
    // Then stepping continues normally.
    assert!(matches!(
        venv.step(&actions)[0],
        EnvEvent::Transition { .. }
    ));
}

#[test]
fn streams_are_reproducible_from_the_seed() {
    let make = |seed| {
        let envs: Vec<Box<dyn Environment>> =
            (0..4).map(|_| Box::new(CircleSquare::new()) as _).collect();
        let mut venv = VectorEnv::new(envs, seed).unwrap();
        venv.reset();
        (0..4).map(|i| venv.episode(i)).collect::<Vec<_>>()
    };
    assert_eq!(make(7), make(7));
    assert_ne!(make(7), make(8));
    let episodes = make(7);
    assert_ne!(episodes[0], episodes[1], "each env has its own stream");
}

#[test]
fn bad_episode_specs_are_refused() {
    let mut env = CircleSquare::new();
    let mut obs = Observation::zeros(env.spec());
    for bad in [
        json!({"label": 2, "row": 0, "col": 0, "start": [0.0, 0.0]}),
        json!({"label": 0, "row": 28, "col": 0, "start": [0.0, 0.0]}),
        json!({"label": 0, "row": 0, "col": 0, "start": [1.5, 0.0]}),
        json!({"label": 0, "row": 0, "col": 0}),
        json!({"label": 0, "row": 0, "col": 0, "start": [0.0, 0.0], "colour": 1}),
    ] {
        assert!(env.reset_to(&bad, &mut obs).is_err(), "{bad}");
    }
}
