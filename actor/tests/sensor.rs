//! The simulated GelSight Mini with the real calibration: background, a pressed sphere, value
//! range, shadows, and the touch model feeding it.

use tap_actor::sensor::taxim::{default_calibration_dir, Calibration, Taxim};
use tap_actor::sensor::touch::{Footprint, HeightField, Pose2};

fn calibration() -> Calibration {
    Calibration::load(&default_calibration_dir()).expect("the Taxim calibration (scripts/setup.sh)")
}

/// A sphere of `radius_mm` pressed `depth_mm` into the gel at the image centre, on an image
/// whose pixels are 18.88 / w by 14.16 / h mm (the GelSight Mini surface).
fn pressed_sphere(h: usize, w: usize, radius_mm: f32, depth_mm: f32) -> Vec<f32> {
    let (px, py) = (18.88 / w as f32, 14.16 / h as f32);
    let mut hm = vec![0f32; h * w];
    for r in 0..h {
        for c in 0..w {
            let x = (c as f32 + 0.5 - w as f32 / 2.0) * px;
            let y = (r as f32 + 0.5 - h as f32 / 2.0) * py;
            let d2 = x * x + y * y;
            // Height of the sphere's surface below its lowest point, minus the press depth.
            hm[r * w + c] = if d2 < radius_mm * radius_mm {
                radius_mm - (radius_mm * radius_mm - d2).sqrt() - depth_mm
            } else {
                radius_mm - depth_mm + 1.0
            };
        }
    }
    hm
}

fn mean_abs_diff(a: &[f32], b: &[f32], pixels: impl Iterator<Item = usize>) -> f32 {
    let mut total = 0.0;
    let mut n = 0;
    for p in pixels {
        for k in 0..3 {
            total += (a[p * 3 + k] - b[p * 3 + k]).abs();
        }
        n += 3;
    }
    total / n.max(1) as f32
}

#[test]
fn no_contact_gives_the_background_frame() {
    let taxim = Taxim::new(&calibration(), 64, 64, Some(0.6));
    // Nothing touches the gel: 1 mm away everywhere, or a tilted plane 0.5-3 mm away.
    let far = taxim.render(&vec![1.0; 64 * 64], true);
    let tilted: Vec<f32> = (0..64 * 64).map(|p| 0.5 + (p % 64) as f32 / 25.0).collect();
    assert_eq!(
        taxim.render(&tilted, true),
        far,
        "untouched gel looks the same whatever is near"
    );
    // That image is the calibration's background frame plus the table's zero-gradient row
    // (taxim renders untouched gel the same way; see the `taxim` module doc).
    let bg = taxim.background();
    let worst = far
        .data
        .iter()
        .zip(&bg.data)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f32::max);
    assert!(
        worst < 0.2,
        "an untouched sensor differs from its background by {worst}"
    );
    // The background is the real calibration frame: lit unevenly, not flat grey.
    let mean: f32 = bg.data.iter().sum::<f32>() / bg.data.len() as f32;
    assert!(mean > 0.1 && mean < 0.9, "background mean {mean}");
    assert!(bg.data.iter().any(|&v| (v - mean).abs() > 0.05));
}

#[test]
fn a_pressed_sphere_gives_a_ring_of_shading() {
    let taxim = Taxim::new(&calibration(), 64, 64, Some(0.6));
    let hm = pressed_sphere(64, 64, 4.0, 1.0);
    let img = taxim.render(&hm, true);
    let untouched = taxim.render(&vec![1.0; 64 * 64], true);
    assert!(
        img.data.iter().all(|v| (0.0..=1.0).contains(v)),
        "values in [0, 1]"
    );
    // Contact radius sqrt(2 R d - d^2) = sqrt(7) = 2.65 mm; the slope is steepest at its rim.
    let (px, py) = (18.88 / 64.0, 14.16 / 64.0);
    let radius = |p: usize| {
        let (r, c) = (p / 64, p % 64);
        let x = (c as f32 + 0.5 - 32.0) * px;
        let y = (r as f32 + 0.5 - 32.0) * py;
        (x * x + y * y).sqrt()
    };
    let diff = |keep: &dyn Fn(f32) -> bool| {
        mean_abs_diff(
            &img.data,
            &untouched.data,
            (0..4096).filter(|&p| keep(radius(p))),
        )
    };
    let centre = diff(&|r| r < 0.5);
    let ring = diff(&|r| (1.8..3.0).contains(&r));
    let outside = diff(&|r| r > 6.0);
    assert!(ring > 0.05, "the rim shades the image: {ring}");
    assert!(ring > 2.0 * centre, "ring {ring} vs flat top {centre}");
    assert!(
        ring > 3.0 * outside,
        "ring {ring} vs untouched gel {outside}"
    );
}

#[test]
fn shadows_at_64_px_and_at_full_resolution() {
    let calib = calibration();
    // At 64 x 64 the shadow attachment kernel rounds to one pixel: the reference casts no
    // shadow there, and both of its blurs round to one tap.
    let small = Taxim::new(&calib, 64, 64, Some(0.6));
    let hm = pressed_sphere(64, 64, 4.0, 1.0);
    assert_eq!(small.render(&hm, true), small.render(&hm, false));
    // At 240 x 320 shadows are cast: only pixels near the contact get darker.
    let big = Taxim::new(&calib, 240, 320, Some(0.6));
    let hm = pressed_sphere(240, 320, 4.0, 1.0);
    let with = big.render(&hm, true);
    let without = big.render(&hm, false);
    assert!(with.data.iter().all(|v| (0.0..=1.0).contains(v)));
    let (px, py) = (18.88 / 320.0, 14.16 / 240.0);
    let mut darkened_near = 0;
    for p in 0..240 * 320 {
        let (r, c) = (p / 320, p % 320);
        let x = (c as f32 + 0.5 - 160.0) * px;
        let y = (r as f32 + 0.5 - 120.0) * py;
        let dist = (x * x + y * y).sqrt();
        let darker = (0..3).any(|k| with.data[p * 3 + k] < without.data[p * 3 + k] - 0.05);
        if darker {
            assert!(dist < 5.0, "a shadow {dist} mm from the contact centre");
            darkened_near += 1;
        }
    }
    assert!(darkened_near > 20, "only {darkened_near} shadowed pixels");
}

#[test]
fn touching_a_box_through_the_optical_model() {
    let taxim = Taxim::new(&calibration(), 64, 64, Some(0.6));
    let fp = Footprint::new(64, 64);
    let n = 101;
    let block = HeightField {
        nx: n,
        ny: n,
        spacing: 0.000_1,
        heights: vec![0.003; n * n],
    };
    // The box's edge under the middle of the sensor: the left half is pressed 2.125 mm.
    let touch = fp.touch([0.005, 0.0], &[(&block, Pose2::new(0.0, 0.0, 0.0))]);
    let img = taxim.render(&touch.taxim_height_map(), true);
    let untouched = taxim.render(&vec![1.0; 64 * 64], true);
    // Away from the edge both halves are flat, so the image shows the edge itself.
    let edge = mean_abs_diff(
        &img.data,
        &untouched.data,
        (0..4096).filter(|p| (29..35).contains(&(p % 64))),
    );
    let far = mean_abs_diff(
        &img.data,
        &untouched.data,
        (0..4096).filter(|p| p % 64 > 44),
    );
    assert!(
        edge > 3.0 * far,
        "the box edge ({edge}) stands out from the free gel ({far})"
    );
}
