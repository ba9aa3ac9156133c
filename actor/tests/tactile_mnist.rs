//! TactileMNIST: the digit data and its split, the digit solids, and episodes through the real
//! sensor model.

use rand::SeedableRng;
use rand_pcg::Pcg64;
use std::collections::HashSet;
use tap_actor::data::data_dir;
use tap_actor::data::mnist::Mnist;
use tap_actor::env::registry::make;
use tap_actor::env::tactile_mnist::{digit_height_field, DIGIT_HEIGHT_M, STEP_LIMIT};
use tap_actor::env::{FieldData, Observation, Split, Target};

fn digits(train: bool) -> Mnist {
    Mnist::load(&data_dir().join("mnist"), train).expect("MNIST (scripts/setup.sh)")
}

#[test]
fn the_splits_are_the_60k_and_10k_digits_and_share_none() {
    let train = digits(true);
    let test = digits(false);
    assert_eq!((train.len(), test.len()), (60_000, 10_000));
    let seen: HashSet<&[u8]> = (0..train.len()).map(|i| train.image(i)).collect();
    let shared = (0..test.len())
        .filter(|&i| seen.contains(test.image(i)))
        .count();
    assert_eq!(shared, 0, "test digits found in the training set");
    // The first training digit of MNIST is a 5, the first test digit a 7.
    assert_eq!((train.labels[0], test.labels[0]), (5, 7));
}

#[test]
fn a_digit_becomes_an_upright_solid_of_the_documented_size() {
    let test = digits(false);
    let field = digit_height_field(test.image(0));
    // The stroke's ridge, within a grid sample of the skeleton.
    let top = field.max_height();
    assert!(
        top <= DIGIT_HEIGHT_M && top > 0.99 * DIGIT_HEIGHT_M,
        "{top}"
    );
    let [hx, hy] = field.half_extent();
    // The glyph's larger side (its height, for a 7) is 9 cm, plus half a stroke at each end.
    assert!(hx > 0.01 && hx < hy, "{hx} {hy}");
    assert!((2.0 * hy - (0.09 + 0.010)).abs() < 0.002, "{hy}");
    // A 7: the top bar is wide, the bottom is a narrow stem.
    let row_width = |y: f64| {
        (0..200)
            .filter(|&i| field.sample(-hx + 2.0 * hx * i as f64 / 199.0, y) > 0.0025)
            .count()
    };
    assert!(row_width(0.8 * hy) > 2 * row_width(-0.8 * hy));
    // Blank images make a bare plate.
    assert_eq!(digit_height_field(&[0; 784]).max_height(), 0.0);
}

fn field_f32(obs: &Observation, i: usize) -> Vec<f32> {
    match &obs.fields[i] {
        FieldData::F32(v) => v.clone(),
        FieldData::U8(_) => panic!("field {i} is u8"),
    }
}

#[test]
fn episodes_feel_the_digit_and_reproduce_from_their_description() {
    let mut env = make("tactile-mnist", Split::Eval).expect("the task");
    let spec = env.spec().clone();
    assert_eq!(spec.observation[0].shape, [32, 32, 3]);
    assert_eq!(spec.action_dim, 3);
    let mut rng = Pcg64::seed_from_u64(7);
    let mut obs = Observation::zeros(&spec);
    env.reset(&mut rng, &mut obs);
    let episode = env.episode();
    assert_eq!(episode["split"], "eval");
    let label = episode["label"].as_u64().unwrap() as u32;
    assert_eq!(
        label,
        u32::from(digits(false).labels[episode["digit"].as_u64().unwrap() as usize])
    );
    let mut images = vec![obs.fields[0].clone()];
    let mut positions = vec![field_f32(&obs, 1)];
    let mut target = Target::Class(99);
    let mut z_values = HashSet::new();
    for t in 0..STEP_LIMIT {
        // Sweep right, then up.
        let a = if t < 8 {
            [1.0, 0.0, 0.0]
        } else {
            [0.0, 1.0, 0.0]
        };
        let r = env.step(&mut rng, &a, &mut obs, &mut target);
        assert_eq!(target, Target::Class(label));
        assert!(
            (r.base_reward + 1e-3 / 3.0).abs() < 1e-7,
            "{}",
            r.base_reward
        );
        assert_eq!(r.terminated, t + 1 == STEP_LIMIT);
        let p = field_f32(&obs, 1);
        assert!(p.iter().all(|v| (-1.0..=1.0).contains(v)));
        assert!((field_f32(&obs, 2)[0] - ((t + 1) as f32 / 8.0 - 1.0)).abs() < 1e-6);
        z_values.insert((p[2] * 1000.0).round() as i32);
        images.push(obs.fields[0].clone());
        positions.push(p);
    }
    // z over [0, 20 mm] in [-1, 1]: the sensor rests 2.125 mm below the highest point under it,
    // so between the bare plate (2.125 mm, -0.7875) and a 5 mm stroke's top (7.125 mm,
    // -0.2875), and this sweep crosses the digit.
    assert!(
        z_values.iter().all(|z| (-788..=-287).contains(z)),
        "{z_values:?}"
    );
    assert!(z_values.contains(&-288), "never on a stroke: {z_values:?}");
    // The sensor moved 1.5 cm per step until the plate's edge stopped it.
    assert!(positions[8][0] > positions[0][0]);
    assert!(positions[16][1] > positions[8][1]);
    // Replaying the description gives the same first observation and, with the same actions,
    // the same sequence (the pose noise comes from the episode's own seed).
    let mut again = make("tactile-mnist", Split::Eval).unwrap();
    let mut obs2 = Observation::zeros(&spec);
    again.reset_to(&episode, &mut obs2).unwrap();
    assert_eq!(obs2.fields[0], images[0]);
    for t in 0..STEP_LIMIT {
        let a = if t < 8 {
            [1.0, 0.0, 0.0]
        } else {
            [0.0, 1.0, 0.0]
        };
        again.step(&mut rng, &a, &mut obs2, &mut target);
        assert_eq!(obs2.fields[0], images[t as usize + 1], "step {t}");
    }
    // A training environment refuses an evaluation episode.
    let mut train = make("tactile-mnist", Split::Train).unwrap();
    assert!(train.reset_to(&episode, &mut obs2).is_err());
}

#[test]
fn on_the_digit_the_sensor_sits_higher_and_sees_contact() {
    // Over many random touches some land on strokes (z = 5 mm + 2.125 mm) and some on the
    // bare plate (z = 2.125 mm); the images of the two differ.
    let mut env = make("tactile-mnist-depth", Split::Train).unwrap();
    let spec = env.spec().clone();
    assert_eq!(spec.observation[0].shape, [32, 32, 1]);
    let mut rng = Pcg64::seed_from_u64(1);
    let mut obs = Observation::zeros(&spec);
    let (mut on, mut off) = (0, 0);
    for _ in 0..60 {
        env.reset(&mut rng, &mut obs);
        let z = field_f32(&obs, 1)[2];
        let img = match &obs.fields[0] {
            FieldData::U8(v) => v.clone(),
            FieldData::F32(_) => unreachable!(),
        };
        let pressed = img.iter().filter(|&&v| v < 128).count();
        // z normalised over [0, 20 mm]: the plate alone 2.125 mm -> -0.7875; a stroke under
        // the footprint 7.125 mm -> -0.2875; a stroke's edge grazing the footprint in between.
        assert!((-0.7876..=-0.2874).contains(&z), "z {z}");
        if (z + 0.2875).abs() < 1e-3 {
            on += 1;
            assert!(pressed > 0, "on a stroke some of the gel is pressed");
        } else if (z + 0.7875).abs() < 1e-3 {
            assert_eq!(
                pressed,
                32 * 32,
                "on the bare plate the gel is pressed evenly"
            );
            off += 1;
        }
    }
    assert!(
        on > 3 && off > 3,
        "{on} touches on strokes, {off} on the plate"
    );
}

#[test]
fn a_procedural_stroke_has_the_configured_width_height_and_rounded_profile() {
    use tap_actor::env::tactile_mnist::{digit_solid, DigitShape};
    // A horizontal bar, 20 pixels long and 3 thick: its skeleton is a line along it.
    let mut pixels = [0u8; 784];
    for r in 12..15 {
        for c in 4..24 {
            pixels[r * 28 + c] = 255;
        }
    }
    let shape = DigitShape {
        glyph: 0.08,
        stroke_width: 0.008,
        stroke_height: 0.004,
    };
    let field = digit_solid(&pixels, &shape);
    let [hx, hy] = field.half_extent();
    // The glyph's larger side spans `glyph`, plus the stroke's radius at each end.
    assert!((2.0 * hx - (0.08 + 0.008)).abs() < 0.002, "{hx}");
    assert!(hy < 0.012, "{hy}");
    // Across the stroke, half way along: h(d) = H sqrt(1 - (2d / w)^2), within the grid.
    let ridge = (-40..=40)
        .map(|k| f64::from(field.sample(0.0, k as f64 * 1e-4)))
        .fold(0.0, f64::max);
    let centre = (-40..=40)
        .map(|k| k as f64 * 1e-4)
        .max_by(|a, b| field.sample(0.0, *a).total_cmp(&field.sample(0.0, *b)))
        .unwrap();
    assert!((ridge - 0.004).abs() < 1e-4, "{ridge}");
    for d in [0.0, 0.001, 0.002, 0.003, 0.0035] {
        let want = 0.004 * (1.0 - (2.0 * d / 0.008f64).powi(2)).sqrt();
        let got = f64::from(field.sample(0.0, centre + d));
        assert!((got - want).abs() < 2.5e-4, "d {d}: {got} vs {want}");
    }
    assert_eq!(
        field.sample(0.0, centre + 0.0045),
        0.0,
        "narrower than the stroke's width"
    );
    // Bad sizes are refused, naming the field.
    let mut objects = tap_actor::objects::ObjectsConfig::procedural();
    objects.digit_stroke_width_mm = 0.0;
    let err = DigitShape::of(&objects).unwrap_err().to_string();
    assert!(err.contains("task.objects.digit_stroke_width_mm"), "{err}");
    objects.digit_stroke_width_mm = 6.0;
    objects.digit_glyph_mm = 120.0;
    let err = DigitShape::of(&objects).unwrap_err().to_string();
    assert!(err.contains("task.objects.digit_glyph_mm"), "{err}");
}
