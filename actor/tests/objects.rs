//! Meshes written by the test, loaded through the product's readers and baked: each baked
//! field equals its analytic height field within a grid cell, and bad inputs are refused with
//! errors that name the file and the row.

use std::f64::consts::PI;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use tap_actor::objects::{self, bake, mesh_file, Limits, ObjectError};
use tap_actor::sensor::touch::HeightField;

type Mesh = (Vec<[f64; 3]>, Vec<[usize; 3]>);

const SPACING: f64 = 0.000_3;

fn write_obj(path: &Path, (v, t): &Mesh) {
    let mut s = String::new();
    for p in v {
        writeln!(s, "v {} {} {}", p[0], p[1], p[2]).unwrap();
    }
    for f in t {
        writeln!(s, "f {} {} {}", f[0] + 1, f[1] + 1, f[2] + 1).unwrap();
    }
    std::fs::write(path, s).unwrap();
}

fn write_stl(path: &Path, (v, t): &Mesh) {
    let mut s = String::from("solid test\n");
    for f in t {
        s.push_str("facet normal 0 0 0\nouter loop\n");
        for &k in f {
            writeln!(s, "vertex {} {} {}", v[k][0], v[k][1], v[k][2]).unwrap();
        }
        s.push_str("endloop\nendfacet\n");
    }
    s.push_str("endsolid test\n");
    std::fs::write(path, s).unwrap();
}

fn write_ply(path: &Path, (v, t): &Mesh) {
    let mut s = format!(
        "ply\nformat ascii 1.0\nelement vertex {}\nproperty float x\nproperty float y\n\
         property float z\nelement face {}\nproperty list uchar int vertex_indices\nend_header\n",
        v.len(),
        t.len()
    );
    for p in v {
        writeln!(s, "{} {} {}", p[0], p[1], p[2]).unwrap();
    }
    for f in t {
        writeln!(s, "3 {} {} {}", f[0], f[1], f[2]).unwrap();
    }
    std::fs::write(path, s).unwrap();
}

use dataset::cuboid;

fn join(a: Mesh, b: Mesh) -> Mesh {
    let n = a.0.len();
    let mut v = a.0;
    v.extend(b.0);
    let mut t = a.1;
    t.extend(b.1.into_iter().map(|f| f.map(|k| k + n)));
    (v, t)
}

/// The upper half of a sphere of radius `r` (rings of `n` points) closed by a base disk.
fn hemisphere(r: f64, n: usize) -> Mesh {
    let rings = n / 4;
    let mut v = vec![[0.0, 0.0, r]];
    for i in 1..=rings {
        let polar = (i as f64 / rings as f64) * PI / 2.0;
        for k in 0..n {
            let az = k as f64 / n as f64 * 2.0 * PI;
            v.push([
                r * polar.sin() * az.cos(),
                r * polar.sin() * az.sin(),
                r * polar.cos(),
            ]);
        }
    }
    let ring = |i: usize, k: usize| 1 + (i - 1) * n + k % n;
    let mut t = Vec::new();
    for k in 0..n {
        t.push([0, ring(1, k), ring(1, k + 1)]);
    }
    for i in 1..rings {
        for k in 0..n {
            t.push([ring(i, k), ring(i + 1, k), ring(i + 1, k + 1)]);
            t.push([ring(i, k), ring(i + 1, k + 1), ring(i, k + 1)]);
        }
    }
    let centre = v.len();
    v.push([0.0, 0.0, 0.0]);
    for k in 0..n {
        t.push([centre, ring(rings, k + 1), ring(rings, k)]);
    }
    (v, t)
}

/// A stroke: a half cylinder of radius `r` lying along x over `[-len, len]`, flat ends.
fn stroke(r: f64, len: f64, n: usize) -> Mesh {
    let profile: Vec<[f64; 2]> = (0..=n)
        .map(|k| {
            let a = k as f64 / n as f64 * PI;
            [r * a.cos(), r * a.sin()]
        })
        .collect();
    let mut v = Vec::new();
    for x in [-len, len] {
        for p in &profile {
            v.push([x, p[0], p[1]]);
        }
    }
    let m = profile.len();
    let mut t = Vec::new();
    for k in 0..m - 1 {
        t.push([k, m + k, m + k + 1]);
        t.push([k, m + k + 1, k + 1]);
    }
    // The flat bottom and the two end caps (fans).
    t.push([0, m - 1, 2 * m - 1]);
    t.push([0, 2 * m - 1, m]);
    for k in 1..m - 1 {
        t.push([0, k + 1, k]);
        t.push([m, m + k, m + k + 1]);
    }
    (v, t)
}

/// Compares `field` with `analytic` at every sample farther than `edge` from a discontinuity
/// (`near_edge`), within `tolerance` (m); returns the samples compared.
fn compare(
    field: &HeightField,
    analytic: impl Fn(f64, f64) -> f64,
    near_edge: impl Fn(f64, f64) -> bool,
    tolerance: f64,
) -> usize {
    let (cx, cy) = ((field.nx as f64 - 1.0) / 2.0, (field.ny as f64 - 1.0) / 2.0);
    let mut compared = 0;
    for j in 0..field.ny {
        for i in 0..field.nx {
            let (x, y) = (
                (i as f64 - cx) * field.spacing,
                (j as f64 - cy) * field.spacing,
            );
            if near_edge(x, y) {
                continue;
            }
            let got = f64::from(field.heights[j * field.nx + i]);
            let want = analytic(x, y);
            assert!(
                (got - want).abs() <= tolerance,
                "at ({:.2}, {:.2}) mm: baked {:.4} mm, analytic {:.4} mm",
                x * 1e3,
                y * 1e3,
                got * 1e3,
                want * 1e3
            );
            compared += 1;
        }
    }
    compared
}

fn temp() -> tempfile::TempDir {
    tempfile::tempdir().unwrap()
}

#[test]
fn a_box_bakes_to_its_height_field() {
    let dir = temp();
    let path = dir.path().join("box.obj");
    // 20 x 10 x 5 mm, off the origin, standing on z = 2 mm (lifted to 0 by the bake).
    write_obj(
        &path,
        &cuboid([-0.007, -0.002, 0.002], [0.013, 0.008, 0.007]),
    );
    let field = bake::top_envelope(&mesh_file::read(&path).unwrap(), SPACING);
    let inside = |x: f64, y: f64| (-0.007..=0.013).contains(&x) && (-0.002..=0.008).contains(&y);
    let near = |x: f64, y: f64| {
        let d = [x + 0.007, x - 0.013, y + 0.002, y - 0.008];
        d.iter().any(|v| v.abs() < SPACING)
    };
    let n = compare(
        &field,
        |x, y| if inside(x, y) { 0.005 } else { 0.0 },
        near,
        1e-7,
    );
    assert!(n > 2000, "{n} samples");
    // The grid is centred on the mesh's origin and covers it.
    assert!(field.half_extent()[0] >= 0.013 && field.half_extent()[1] >= 0.008);
    assert!((field.sample(0.003, 0.003) - 0.005).abs() < 1e-7);
    assert_eq!(field.sample(-0.012, 0.0), 0.0);
}

#[test]
fn a_hemisphere_bakes_to_its_height_field() {
    let dir = temp();
    let path = dir.path().join("dome.stl");
    let r = 0.008;
    write_stl(&path, &hemisphere(r, 128));
    let field = bake::top_envelope(&mesh_file::read(&path).unwrap(), SPACING);
    // Chord sag of 128 segments: r (1 - cos(pi/128)) = 2.4 um; 10 um allows for the 32 rings
    // up to 0.8 r (beyond, the slope turns the rings' chord error into more height error).
    let n = compare(
        &field,
        |x, y| (r * r - x * x - y * y).max(0.0).sqrt(),
        |x, y| x.hypot(y) > 0.8 * r && x.hypot(y) < r + SPACING,
        1e-5,
    );
    assert!(n > 1500, "{n} samples");
    // Outside the rim, the plate.
    assert_eq!(field.sample(r + 2.0 * SPACING, 0.0), 0.0);
}

#[test]
fn a_digit_stroke_bakes_to_its_rounded_profile() {
    let dir = temp();
    let path = dir.path().join("stroke.ply");
    let (r, len) = (0.002, 0.015);
    write_ply(&path, &stroke(r, len, 64));
    let field = bake::top_envelope(&mesh_file::read(&path).unwrap(), SPACING);
    let n = compare(
        &field,
        |x, y| {
            if x.abs() <= len {
                (r * r - y * y).max(0.0).sqrt()
            } else {
                0.0
            }
        },
        |x, y| (x.abs() - len).abs() < SPACING || (y.abs() - r).abs() < 2.0 * SPACING,
        1e-5,
    );
    assert!(n > 600, "{n} samples");
}

#[test]
fn an_overhang_bakes_to_its_top_envelope() {
    let dir = temp();
    let path = dir.path().join("mushroom.obj");
    // A 2 x 2 mm post 10 mm tall under a 12 x 12 mm cap from 10 to 12 mm: from above, only
    // the cap's top at 12 mm, never the post's top or the cap's underside at 10 mm.
    let mesh = join(
        cuboid([-0.001, -0.001, 0.0], [0.001, 0.001, 0.010]),
        cuboid([-0.006, -0.006, 0.010], [0.006, 0.006, 0.012]),
    );
    write_obj(&path, &mesh);
    let field = bake::top_envelope(&mesh_file::read(&path).unwrap(), SPACING);
    let n = compare(
        &field,
        |x, y| {
            if x.abs() <= 0.006 && y.abs() <= 0.006 {
                0.012
            } else {
                0.0
            }
        },
        |x, y| (x.abs() - 0.006).abs() < SPACING || (y.abs() - 0.006).abs() < SPACING,
        1e-7,
    );
    assert!(n > 1000, "{n} samples");
}

#[test]
fn the_rasterizer_matches_a_ray_per_sample() {
    let dir = temp();
    let path = dir.path().join("dome.obj");
    // Shifted off the grid's lines: a ray exactly along a mesh edge can slip between faces.
    let (mut v, t) = join(
        hemisphere(0.006, 48),
        cuboid([0.004, 0.0, 0.0], [0.012, 0.003, 0.009]),
    );
    for p in &mut v {
        p[0] += 1.37e-5;
        p[1] += 2.91e-5;
    }
    write_obj(&path, &(v, t));
    let mesh = mesh_file::read(&path).unwrap();
    let raster = bake::top_envelope(&mesh, SPACING);
    let rays = bake::top_envelope_by_rays(&mesh, SPACING);
    assert_eq!((raster.nx, raster.ny), (rays.nx, rays.ny));
    // Only samples on a silhouette edge (the dome's rim, the box's outline) may fall either way.
    let on_edge = |x: f64, y: f64| {
        let near = |v: f64| v.abs() < SPACING;
        near(x.hypot(y) - 0.006)
            || ((near(x - 0.004) || near(x - 0.012)) && (-SPACING..0.003 + SPACING).contains(&y))
            || ((near(y) || near(y - 0.003)) && (0.004 - SPACING..0.012 + SPACING).contains(&x))
    };
    let (cx, cy) = (
        (raster.nx as f64 - 1.0) / 2.0,
        (raster.ny as f64 - 1.0) / 2.0,
    );
    let mut compared = 0;
    for j in 0..raster.ny {
        for i in 0..raster.nx {
            let (x, y) = ((i as f64 - cx) * SPACING, (j as f64 - cy) * SPACING);
            let (a, b) = (
                raster.heights[j * raster.nx + i],
                rays.heights[j * raster.nx + i],
            );
            if !on_edge(x, y) {
                assert!((a - b).abs() < 1e-6, "({x}, {y}): {a} vs {b}");
                compared += 1;
            }
        }
    }
    assert!(compared > 3000, "{compared}");
}

fn limits() -> Limits {
    Limits {
        classes: 10,
        cell: 0.12,
        margin: 0.01,
        spacing: SPACING,
        at_origin: false,
    }
}

/// A folder with a manifest of `rows` (after the header) and a good box mesh `box.obj`.
fn manifest(rows: &str) -> (tempfile::TempDir, PathBuf) {
    let dir = temp();
    write_obj(&dir.path().join("box.obj"), &cuboid([-0.01; 3], [0.01; 3]));
    let path = dir.path().join("manifest.csv");
    std::fs::write(&path, format!("file,label,split\n{rows}")).unwrap();
    (dir, path)
}

#[test]
fn a_manifest_loads_its_split() {
    let (dir, _) = manifest("box.obj,3,train\nbox.obj,7,test\nbox.obj,1,\n");
    let train = objects::load(dir.path(), "train", limits()).unwrap();
    let labels: Vec<u32> = train.iter().map(|o| o.label).collect();
    assert_eq!(labels, [3, 1]);
    let test = objects::load(dir.path(), "test", limits()).unwrap();
    assert_eq!(test.iter().map(|o| o.label).collect::<Vec<_>>(), [7, 1]);
    let err = objects::load(dir.path(), "holdout", limits());
    let only_unsplit = err.unwrap();
    assert_eq!(only_unsplit.len(), 1);
}

#[test]
fn bad_objects_are_refused_naming_the_file_and_the_row() {
    let message = |rows: &str, extra: &dyn Fn(&Path)| -> String {
        let (dir, path) = manifest(rows);
        extra(dir.path());
        let err = objects::load(&path, "train", limits())
            .map(|_| ())
            .unwrap_err();
        err.to_string()
    };
    let none = |_: &Path| {};
    // A label outside 0-9, on the second row.
    let m = message("box.obj,3,train\nbox.obj,10,train\n", &none);
    assert!(
        m.contains("manifest.csv, row 2") && m.contains("label 10"),
        "{m}"
    );
    // A missing mesh file.
    let m = message("gone.obj,1,train\n", &none);
    assert!(m.contains("row 1") && m.contains("gone.obj"), "{m}");
    // A mesh with no triangles.
    let m = message("empty.obj,1,train\n", &|d: &Path| {
        std::fs::write(d.join("empty.obj"), "v 0 0 0\nv 1 0 0\n").unwrap();
    });
    assert!(m.contains("empty.obj") && m.contains("no triangles"), "{m}");
    // A vertex that is not finite.
    let m = message("nan.obj,1,train\n", &|d: &Path| {
        let (mut v, t) = cuboid([0.0; 3], [0.01; 3]);
        v[5][2] = f64::NAN;
        write_obj(&d.join("nan.obj"), &(v, t));
    });
    assert!(m.contains("nan.obj") && m.contains("is not finite"), "{m}");
    // An object larger than the plate (a 20 cm box on the 12 cm plate).
    let m = message("big.stl,1,train\n", &|d: &Path| {
        write_stl(
            &d.join("big.stl"),
            &cuboid([-0.1, -0.01, 0.0], [0.1, 0.01, 0.005]),
        );
    });
    assert!(
        m.contains("big.stl") && m.contains("larger than the 120 mm plate"),
        "{m}"
    );
    // A corrupt file.
    let m = message("junk.stl,1,train\n", &|d: &Path| {
        std::fs::write(d.join("junk.stl"), b"\x00\x01garbage").unwrap();
    });
    assert!(m.contains("junk.stl"), "{m}");
    // A malformed row, and an unknown split.
    let m = message("box.obj,three,train\n", &none);
    assert!(m.contains("row 1"), "{m}");
    let m = message("box.obj,3,validation\n", &none);
    assert!(m.contains("row 1") && m.contains("validation"), "{m}");
    // A bad row anywhere fails the whole set, whatever split it is in.
    let (_dir, path) = manifest("box.obj,3,train\nbox.obj,12,test\n");
    assert!(matches!(
        objects::load(&path, "train", limits()),
        Err(ObjectError::Row { row: 2, .. })
    ));
}

#[test]
fn tactile_mnist_draws_mesh_digits_by_split_and_feels_them() {
    use rand_pcg::Pcg64;
    use tap_actor::env::tactile::SensorKind;
    use tap_actor::env::tactile_mnist::TactileMnist;
    use tap_actor::env::{Environment, Observation, Split};
    let dir = temp();
    let mut rows = String::new();
    // Label k: a bar 8 (k + 1) mm long; labels 0-4 train, 5-9 test, and a holdout digit.
    for k in 0..10 {
        let name = format!("bar{k}.obj");
        let half = 0.004 * (k as f64 + 1.0);
        write_obj(
            &dir.path().join(&name),
            &cuboid([-half, -0.003, 0.0], [half, 0.003, 0.004]),
        );
        let split = if k < 5 { "train" } else { "test" };
        writeln!(rows, "{name},{k},{split}").unwrap();
    }
    writeln!(rows, "bar9.obj,9,holdout").unwrap();
    std::fs::write(
        dir.path().join("manifest.csv"),
        format!("file,label,split\n{rows}"),
    )
    .unwrap();
    let objects = objects::ObjectsConfig::from_source(dir.path());
    let kind = SensorKind::Depth;
    let mut train = TactileMnist::with_objects(Split::Train, kind, &objects).unwrap();
    let mut eval = TactileMnist::with_objects(Split::Eval, kind, &objects).unwrap();
    let mut rng = Pcg64::new(1, 2);
    let mut obs = Observation::zeros(train.spec());
    let (mut seen_train, mut seen_eval) = (Vec::new(), Vec::new());
    let mut felt = false;
    for _ in 0..40 {
        train.reset(&mut rng, &mut obs);
        let episode = train.episode();
        let object = episode["object"].as_str().unwrap().to_owned();
        assert!(
            object.ends_with(&format!("bar{}.obj", train.label())),
            "{episode}"
        );
        seen_train.push(train.label());
        // The sensor rests on the bar (4 mm) or on the plate.
        felt |= train.sensor_position()[2] > 0.003;
        eval.reset(&mut rng, &mut obs);
        seen_eval.push(eval.label());
        // Replaying an episode from its JSON gives the same digit and pose.
        let mut again = TactileMnist::with_objects(Split::Train, kind, &objects).unwrap();
        again.reset_to(&episode, &mut obs).unwrap();
        assert_eq!(again.label(), seen_train[seen_train.len() - 1]);
        assert_eq!(again.pose(), train.pose());
    }
    assert!(seen_train.iter().all(|&l| l < 5), "{seen_train:?}");
    assert!(seen_eval.iter().all(|&l| l >= 5), "{seen_eval:?}");
    assert!(seen_train.iter().any(|&l| l != seen_train[0]));
    assert!(felt, "no touch landed on a bar");
    // The holdout split when asked.
    let holdout = objects::ObjectsConfig {
        eval_split: "holdout".into(),
        ..objects.clone()
    };
    let mut h = TactileMnist::with_objects(Split::Eval, kind, &holdout).unwrap();
    h.reset(&mut rng, &mut obs);
    assert_eq!(h.label(), 9);
    let wrong = objects::ObjectsConfig {
        eval_split: "validation".into(),
        ..objects
    };
    let err = TactileMnist::with_objects(Split::Eval, kind, &wrong)
        .err()
        .unwrap();
    assert!(err.to_string().contains("eval_split"), "{err}");
}

#[path = "../../tests/common/dataset.rs"]
mod dataset;

/// Writes `rows` of `(id, label, mesh)` as a parquet file in the reference datasets' schema.
fn write_dataset(path: &Path, rows: &[(&str, i64, Mesh)]) {
    let rows: Vec<dataset::Row> = rows
        .iter()
        .map(|(id, label, (v, t))| dataset::Row {
            id: id.to_string(),
            label: *label,
            vertices: v.clone(),
            faces: t.clone(),
        })
        .collect();
    dataset::write(path, &rows);
}

#[test]
fn a_dataset_in_the_reference_schema_loads_by_split() {
    let dir = temp();
    let data = dir.path().join("data");
    std::fs::create_dir_all(&data).unwrap();
    let bar = |len: f64| cuboid([-len / 2.0, -0.003, 0.0], [len / 2.0, 0.003, 0.005]);
    write_dataset(
        &data.join("train-00000-of-00001.parquet"),
        &[("a", 3, bar(0.02)), ("b", 8, bar(0.05))],
    );
    write_dataset(
        &data.join("test-00000-of-00001.parquet"),
        &[("c", 1, bar(0.03))],
    );
    let train = objects::load(dir.path(), "train", limits()).unwrap();
    assert_eq!(train.iter().map(|o| o.label).collect::<Vec<_>>(), [3, 8]);
    assert!(
        train[1]
            .name
            .contains("train-00000-of-00001.parquet#2 (id b)"),
        "{}",
        train[1].name
    );
    // The mesh as written: a 50 mm bar baked to 5 mm over its length.
    let field = bake::top_envelope(train[1].mesh(), SPACING);
    assert!((field.sample(0.024, 0.0) - 0.005).abs() < 1e-6);
    assert_eq!(field.sample(0.026, 0.0), 0.0);
    let test = objects::load(dir.path(), "test", limits()).unwrap();
    assert_eq!(test.iter().map(|o| o.label).collect::<Vec<_>>(), [1]);
    assert!(matches!(
        objects::load(dir.path(), "holdout", limits()),
        Err(ObjectError::EmptySplit { .. })
    ));

    // Bad rows: each an error naming the file and the row.
    let bad = |rows: &[(&str, i64, Mesh)]| {
        write_dataset(&data.join("train-00000-of-00001.parquet"), rows);
        objects::load(dir.path(), "train", limits())
            .map(|_| ())
            .unwrap_err()
            .to_string()
    };
    let m = bad(&[("a", 3, bar(0.02)), ("b", 11, bar(0.02))]);
    assert!(
        m.contains("train-00000-of-00001.parquet, row 2") && m.contains("label 11"),
        "{m}"
    );
    let m = bad(&[("a", 3, (bar(0.02).0, vec![]))]);
    assert!(m.contains("row 1") && m.contains("no triangles"), "{m}");
    let (mut v, t) = bar(0.02);
    v[2][0] = f64::INFINITY;
    let m = bad(&[("a", 3, (v, t))]);
    assert!(m.contains("row 1") && m.contains("not finite"), "{m}");
    let m = bad(&[("a", 3, bar(0.2))]);
    assert!(m.contains("row 1") && m.contains("larger than"), "{m}");
    std::fs::write(
        data.join("train-00000-of-00001.parquet"),
        b"PAR1 not really",
    )
    .unwrap();
    let m = objects::load(dir.path(), "train", limits())
        .map(|_| ())
        .unwrap_err()
        .to_string();
    assert!(m.contains("train-00000-of-00001.parquet"), "{m}");
}

/// `good` damaged every way a short test can: each truncation, and 3,000 copies with one byte
/// overwritten at a random place (headers, counts, lengths and payload each get hit).
fn damaged_copies(good: &[u8]) -> Vec<(String, Vec<u8>)> {
    use rand::{Rng, SeedableRng};
    let mut copies: Vec<(String, Vec<u8>)> = (0..good.len())
        .map(|n| (format!("cut to {n} bytes"), good[..n].to_vec()))
        .collect();
    let mut rng = rand_pcg::Pcg64::seed_from_u64(7);
    for _ in 0..3000 {
        let mut bytes = good.to_vec();
        let at = rng.gen_range(0..bytes.len());
        let value: u8 = rng.gen();
        bytes[at] = value;
        copies.push((format!("byte {at} set to {value}"), bytes));
    }
    copies
}

/// Writes each damaged copy of `file`'s good bytes to `file` and loads it: each is refused with
/// an error naming the file, or loads (a changed coordinate can still make a good mesh), and
/// none panics.
fn damage_is_refused<T>(file: &Path, load: impl Fn() -> Result<T, ObjectError>) {
    let good = std::fs::read(file).unwrap();
    assert!(load().is_ok(), "the undamaged file loads");
    let name = file.file_name().unwrap().to_string_lossy().into_owned();
    let mut refused = 0;
    for (what, bytes) in damaged_copies(&good) {
        std::fs::write(file, &bytes).unwrap();
        match std::panic::catch_unwind(std::panic::AssertUnwindSafe(&load)) {
            Err(_) => panic!("{name}, {what}: the reader panicked"),
            Ok(Err(e)) => {
                let m = e.to_string();
                assert!(m.contains(&name), "{name}, {what}: {m}");
                refused += 1;
            }
            Ok(Ok(_)) => {}
        }
    }
    // At least every truncation short of the whole file.
    assert!(refused >= good.len() / 2, "{name}: only {refused} refused");
}

#[test]
fn a_damaged_dataset_file_is_an_error_naming_it_never_a_crash() {
    let dir = temp();
    let data = dir.path().join("data");
    std::fs::create_dir_all(&data).unwrap();
    let file = data.join("train-00000-of-00001.parquet");
    let bar = |len: f64| cuboid([-len / 2.0, -0.003, 0.0], [len / 2.0, 0.003, 0.005]);
    write_dataset(&file, &[("a", 3, bar(0.02)), ("b", 8, bar(0.05))]);
    damage_is_refused(&file, || objects::load(dir.path(), "train", limits()));
}

/// A binary STL (80-byte header, triangle count, 50 bytes a triangle), the form most tools
/// write.
fn write_binary_stl(path: &Path, (v, t): &Mesh) {
    let mut bytes = vec![0u8; 80];
    bytes.extend_from_slice(&(t.len() as u32).to_le_bytes());
    for f in t {
        bytes.extend_from_slice(&[0u8; 12]);
        for &k in f {
            for c in v[k] {
                bytes.extend_from_slice(&(c as f32).to_le_bytes());
            }
        }
        bytes.extend_from_slice(&[0u8; 2]);
    }
    std::fs::write(path, bytes).unwrap();
}

#[test]
fn a_damaged_mesh_file_is_an_error_naming_it_never_a_crash() {
    let dir = temp();
    let mesh = cuboid([-0.01, -0.01, 0.0], [0.01, 0.01, 0.005]);
    type Writer = fn(&Path, &Mesh);
    let writers: [(&str, Writer); 4] = [
        ("box.obj", write_obj),
        ("box.stl", write_stl),
        ("binary.stl", write_binary_stl),
        ("box.ply", write_ply),
    ];
    for (name, write) in writers {
        let file = dir.path().join(name);
        write(&file, &mesh);
        damage_is_refused(&file, || mesh_file::read(&file));
    }
}

#[test]
fn starstruck_scenes_from_a_dataset_stand_where_their_meshes_put_them() {
    use rand_pcg::Pcg64;
    use serde_json::json;
    use tap_actor::env::starstruck::Starstruck;
    use tap_actor::env::tactile::SensorKind;
    use tap_actor::env::{Environment, Observation, Split};
    let dir = temp();
    let data = dir.path().join("data");
    std::fs::create_dir_all(&data).unwrap();
    // Blocks 16 mm wide and 5 mm tall, as tall as the reference's stars.
    let block = |x: f64, y: f64| cuboid([x - 0.008, y - 0.008, 0.0], [x + 0.008, y + 0.008, 0.005]);
    let three = join(
        join(block(0.03, 0.02), block(-0.03, 0.02)),
        block(0.0, -0.035),
    );
    write_dataset(
        &data.join("train-00000-of-00001.parquet"),
        &[("three", 2, three)],
    );
    write_dataset(
        &data.join("test-00000-of-00001.parquet"),
        &[("one", 0, block(-0.02, -0.02))],
    );
    let objects = objects::ObjectsConfig::from_source(dir.path());
    let kind = SensorKind::Depth;
    let mut train = Starstruck::with_objects(Split::Train, kind, &objects).unwrap();
    let mut rng = Pcg64::new(1, 2);
    let mut obs = Observation::zeros(train.spec());
    train.reset(&mut rng, &mut obs);
    assert_eq!(train.label(), 2);
    let episode = train.episode();
    assert_eq!(episode["label"], 2);
    assert!(
        episode["object"].as_str().unwrap().contains("(id three)"),
        "{episode}"
    );
    // Unturned and unmoved: the sensor rests 5 mm higher (on a block) exactly where the mesh
    // has one than where a turned or mirrored scene would have one (on the plate).
    let mut rests_at = |x: f64, y: f64| {
        let mut start = episode.clone();
        start["sensor_x"] = json!(x);
        start["sensor_y"] = json!(y);
        train.reset_to(&start, &mut obs).unwrap();
        train.sensor_position()[2]
    };
    let plate = rests_at(0.0, 0.0);
    for (x, y) in [(0.03, -0.02), (-0.03, -0.02), (0.0, 0.035)] {
        let z = rests_at(x, y);
        assert!(
            (z - plate).abs() < 1e-9,
            "({x}, {y}): {z} vs the plate's {plate}"
        );
    }
    for (x, y) in [(0.03, 0.02), (-0.03, 0.02), (0.0, -0.035)] {
        let z = rests_at(x, y);
        assert!((z - plate - 0.005).abs() < 5e-4, "({x}, {y}): {z}");
    }
    // Evaluation draws the test split; a scene index past the split is refused.
    let mut eval = Starstruck::with_objects(Split::Eval, kind, &objects).unwrap();
    eval.reset(&mut rng, &mut obs);
    assert_eq!(eval.label(), 0);
    let mut past = episode.clone();
    past["scene"] = json!(1);
    let err = train.reset_to(&past, &mut obs).unwrap_err();
    assert!(err.to_string().contains("out of range"), "{err}");

    // A label beyond 3 stars, or a scene off the plate: one error naming the file and the row.
    let bad = |rows: &[(&str, i64, Mesh)]| {
        write_dataset(&data.join("train-00000-of-00001.parquet"), rows);
        let source = temp();
        let copy = source.path().join("data");
        std::fs::create_dir_all(&copy).unwrap();
        for f in [
            "train-00000-of-00001.parquet",
            "test-00000-of-00001.parquet",
        ] {
            std::fs::copy(data.join(f), copy.join(f)).unwrap();
        }
        // A fresh folder per case: sets are loaded once per process and source.
        let objects = objects::ObjectsConfig::from_source(source.path());
        Starstruck::with_objects(Split::Train, kind, &objects)
            .err()
            .unwrap()
            .to_string()
    };
    let m = bad(&[("a", 1, block(0.0, 0.0)), ("b", 3, block(0.0, 0.0))]);
    assert!(
        m.contains("train-00000-of-00001.parquet, row 2") && m.contains("label 3"),
        "{m}"
    );
    let m = bad(&[("a", 1, block(0.055, 0.0))]);
    assert!(m.contains("row 1") && m.contains("reaches 63.0 mm"), "{m}");
}
