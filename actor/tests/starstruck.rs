//! Starstruck episodes through the real sensor model: labels, reproduction, splits.

use rand::SeedableRng;
use rand_pcg::Pcg64;
use tap_actor::env::registry::make;
use tap_actor::env::starstruck::{Scene, Shape, STEP_LIMIT};
use tap_actor::env::{Observation, Split, Target};

/// The star-shaped objects of `scene`, counted by shape.
fn stars_in(scene: &Scene) -> usize {
    scene
        .objects
        .iter()
        .filter(|(shape, _)| *shape == Shape::Star)
        .count()
}

#[test]
fn episodes_count_stars_and_reproduce() {
    let mut env = make("starstruck", Split::Eval).expect("the task");
    let spec = env.spec().clone();
    assert_eq!(spec.step_limit, 32);
    let mut rng = Pcg64::seed_from_u64(2);
    let mut obs = Observation::zeros(&spec);
    env.reset(&mut rng, &mut obs);
    let episode = env.episode();
    let scene = Scene::generate(Split::Eval, episode["scene"].as_u64().unwrap());
    let stars = stars_in(&scene);
    assert!((1..=3).contains(&stars), "{stars} stars");
    // The class of one star is 0.
    assert_eq!(episode["label"].as_u64().unwrap() as usize, stars - 1);
    let mut frames = vec![obs.fields[0].clone()];
    let mut target = Target::Class(9);
    for t in 0..STEP_LIMIT {
        let a = [(t as f32 * 0.7).sin(), (t as f32 * 0.3).cos(), 0.0];
        let r = env.step(&mut rng, &a, &mut obs, &mut target);
        assert_eq!(target, Target::Class(scene.label()));
        assert_eq!(r.terminated, t + 1 == STEP_LIMIT);
        frames.push(obs.fields[0].clone());
    }
    assert!(
        frames.windows(2).any(|w| w[0] != w[1]),
        "the images change as it moves"
    );
    let mut again = make("starstruck", Split::Eval).unwrap();
    again.reset_to(&episode, &mut obs).unwrap();
    assert_eq!(obs.fields[0], frames[0]);
    for t in 0..STEP_LIMIT {
        let a = [(t as f32 * 0.7).sin(), (t as f32 * 0.3).cos(), 0.0];
        again.step(&mut rng, &a, &mut obs, &mut target);
        assert_eq!(obs.fields[0], frames[t as usize + 1], "step {t}");
    }
    let mut train = make("starstruck", Split::Train).unwrap();
    assert!(
        train.reset_to(&episode, &mut obs).is_err(),
        "eval scenes stay out of training"
    );
}

#[test]
fn scenes_hold_one_to_three_stars_apart_among_up_to_five_distractors() {
    let mut per_label = [0usize; 3];
    for index in 0..300 {
        let scene = Scene::generate(Split::Train, index);
        let stars = stars_in(&scene);
        assert!((1..=3).contains(&stars), "scene {index}: {stars} stars");
        assert!(scene.objects.len() - stars <= 5, "scene {index}");
        per_label[stars - 1] += 1;
        for (i, (_, a)) in scene.objects.iter().enumerate() {
            for (_, b) in &scene.objects[i + 1..] {
                assert!((a.x - b.x).hypot(a.y - b.y) > 0.02, "scene {index}");
            }
        }
    }
    // Star counts are uniform over 1-3: each class about 100 of 300 times.
    assert!(per_label.iter().all(|&n| n > 70), "{per_label:?}");
}
