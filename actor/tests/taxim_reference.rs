//! This crate's Taxim against the real `taxim` 1.4.1 package (JAX backend, GelSight Mini
//! calibration, contact scale 0.6): images it rendered for fixed height maps are committed in
//! `tests/fixtures/taxim/` (made by `scripts/taxim_golden.py`).
//!
//! The gradient field must agree everywhere; the image wherever the gel is deformed (gradient
//! magnitude above 1e-4 rad). Where it is not, the reference's direction is FFT rounding noise
//! (see the `taxim` module doc), so those pixels are compared only loosely. Along steep edges
//! (slopes near 45 degrees) rounding differences between the reference's f32 FFT blur and
//! this direct blur move a few pixels across a table bin (bins are 0.0127 rad wide, and
//! neighbouring bins differ by ~0.01 there): measured 46 of 2640 values in `box64`, worst 0.013.

use std::path::PathBuf;
use tap_actor::sensor::npy::NpyArray;
use tap_actor::sensor::taxim::{default_calibration_dir, Calibration, Taxim};

fn fixture(name: &str) -> NpyArray {
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/taxim")
        .join(name);
    NpyArray::read(&path).expect("a committed fixture")
}

/// How a render compares with the reference's.
struct Comparison {
    /// Values (pixel x channel) where the gel is deformed.
    deformed: usize,
    /// Mean absolute difference over the deformed values.
    mean: f64,
    /// Share of the deformed values off by more than 1/255.
    off: f64,
    /// Mean absolute difference over the untouched values.
    untouched_mean: f64,
}

/// Renders `case` and compares with the reference: asserts the gradient magnitudes agree and
/// that no value is far off.
fn compare(case: &str, shadow: bool) -> Comparison {
    let hm = fixture(&format!("{case}_hm.npy"));
    let expected = fixture(&format!(
        "{case}_{}.npy",
        if shadow { "shadow" } else { "plain" }
    ));
    let ref_mag = fixture(&format!("{case}_mag.npy"));
    let (h, w) = (hm.shape[0], hm.shape[1]);
    assert_eq!(expected.shape, [h, w, 3]);
    let calib = Calibration::load(&default_calibration_dir()).expect("the Taxim calibration");
    let taxim = Taxim::new(&calib, h, w, Some(0.6));
    let values: Vec<f32> = hm.values.iter().map(|&v| v as f32).collect();
    let (mag, _) = taxim.gradients(&values);
    let worst_mag = mag
        .iter()
        .zip(&ref_mag.values)
        .map(|(a, b)| (f64::from(*a) - b).abs())
        .fold(0.0, f64::max);
    assert!(
        worst_mag < 1e-4,
        "{case}: gradient magnitudes differ by up to {worst_mag}"
    );
    let got = taxim.render(&values, shadow);
    let mut diffs = Vec::new();
    let mut untouched = Vec::new();
    let mut loose = 0.0f64;
    let mut worst = 0.0f64;
    for p in 0..h * w {
        for k in 0..3 {
            let d = (f64::from(got.data[p * 3 + k]) - expected.values[p * 3 + k]).abs();
            if ref_mag.values[p] > 1e-4 {
                diffs.push(d);
                worst = worst.max(d);
            } else {
                loose = loose.max(d);
                untouched.push(d);
            }
        }
    }
    assert!(loose < 0.08, "{case}: untouched gel differs by {loose}");
    assert!(worst < 0.03, "{case}: a deformed pixel differs by {worst}");
    let mean = diffs.iter().sum::<f64>() / diffs.len().max(1) as f64;
    let off = diffs.iter().filter(|&&d| d > 1.0 / 255.0).count() as f64 / diffs.len().max(1) as f64;
    let untouched_mean = untouched.iter().sum::<f64>() / untouched.len().max(1) as f64;
    eprintln!(
        "{case} shadow={shadow}: {} deformed values, mean {mean:.6}, >1/255: {off:.4}; untouched mean {untouched_mean:.6}, worst {loose:.4}",
        diffs.len()
    );
    Comparison {
        deformed: diffs.len(),
        mean,
        off,
        untouched_mean,
    }
}

#[test]
fn matches_the_reference_at_64_px() {
    for case in ["sphere64", "box64", "ridge64"] {
        for shadow in [false, true] {
            let c = compare(case, shadow);
            assert!(c.deformed > 1000, "{case}: {} deformed values", c.deformed);
            assert!(c.mean < 2e-3, "{case}: mean difference {}", c.mean);
            assert!(
                c.off < 0.05,
                "{case}: {} of the values differ by more than 1/255",
                c.off
            );
            assert!(c.untouched_mean < 0.01, "{case}: {}", c.untouched_mean);
        }
    }
}

/// An undeformed gel has no deformed pixel to compare, so the whole image is compared: the
/// background frame, with the reference's rounding noise in the gradient direction.
#[test]
fn the_flat_gel_matches_the_reference_everywhere() {
    for shadow in [false, true] {
        let c = compare("flat64", shadow);
        assert_eq!(c.deformed, 0);
        assert!(
            c.untouched_mean < 0.01,
            "mean difference {}",
            c.untouched_mean
        );
    }
}

#[test]
fn matches_the_reference_with_shadows_at_240_by_320() {
    for shadow in [false, true] {
        let c = compare("sphere240x320", shadow);
        assert!(c.deformed > 10_000, "{} deformed values", c.deformed);
        assert!(c.mean < 2e-3, "mean difference {}", c.mean);
        assert!(
            c.off < 0.01,
            "{} of the values differ by more than 1/255",
            c.off
        );
    }
}
