//! The command line as a user meets it: rollouts, the live stats table, clear errors.

mod common;

use common::*;
use serde_json::Value;
use std::process::Stdio;
use std::time::Duration;

#[test]
fn env_rollout_prints_json_lines() {
    let out = tap()
        .args([
            "env",
            "rollout",
            "--task",
            "circle-square",
            "--episode",
            r#"{"label":0,"row":2,"col":2,"start":[-1.0,-1.0]}"#,
            "--actions",
            "[[3,4],[0,0]]",
        ])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let lines: Vec<Value> = String::from_utf8(out.stdout)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(lines.len(), 3);
    assert_eq!(lines[0]["episode"]["label"], 0);
    // Position (-1, -1) inside a square centred at pixel (2, 2): an all-ones glimpse.
    let glimpse = lines[0]["obs"]["glimpse"].as_array().unwrap();
    assert!(glimpse.iter().all(|v| v.as_f64() == Some(1.0)));
    assert_eq!(lines[0]["obs"]["time_step"][0], -1.0);
    let reward = lines[1]["base_reward"].as_f64().unwrap();
    assert!((reward + 0.005).abs() < 1e-8, "-1e-3 * |(3, 4)|");
    let pos = lines[1]["obs"]["glimpse_pos"].as_array().unwrap();
    assert!((pos[0].as_f64().unwrap() + 0.88).abs() < 1e-6); // -1 + 0.2 * 0.6
    assert!((pos[1].as_f64().unwrap() + 0.84).abs() < 1e-6); // -1 + 0.2 * 0.8
    assert_eq!(lines[2]["base_reward"], 0.0);
    assert_eq!(lines[2]["terminated"], false);
    assert_eq!(lines[2]["target"], 0);
}

#[test]
fn bad_arguments_are_one_clear_error() {
    let ham = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/configs/circle_square_ham.toml"
    );
    let cases: [(&[&str], &str); 8] = [
        (&["env", "rollout", "--task", "nope"], "unknown task `nope`"),
        (
            &[
                "env",
                "rollout",
                "--episode",
                r#"{"label":5,"row":0,"col":0,"start":[0,0]}"#,
            ],
            "label 5",
        ),
        (
            &["env", "rollout", "--actions", "[[1,2,3]]"],
            "action 0 has 3 values",
        ),
        (
            &[
                "replay",
                "--samples-per-insert",
                "4",
                "--error-buffer",
                "1",
                "--listen",
                "tcp/127.0.0.1:1",
            ],
            "error_buffer",
        ),
        // Overrides without a configuration would be ignored silently; they are refused.
        (
            &["stats", "--set", "run.name=x", "--once"],
            "needs --config",
        ),
        (
            &[
                "learner",
                "--config",
                concat!(
                    env!("CARGO_MANIFEST_DIR"),
                    "/configs/circle_square_ppo.toml"
                ),
                "--set",
                "agent.ppo.clip_range=0.1",
            ],
            "clip_range",
        ),
        // What only the task shows: HAM rewards classifications; glimpse fields must exist.
        (
            &["learner", "--config", ham, "--set", "task.id=\"toolbox\""],
            "agent.algorithm: ham rewards right classifications",
        ),
        (
            &[
                "learner",
                "--config",
                ham,
                "--set",
                "network.glimpse.location_fields=[\"sensor_pos\"]",
            ],
            "network.glimpse.location_fields: glimpse location field `sensor_pos`",
        ),
    ];
    // `tap train` reads TAP_CONFIG, as every command with --config does.
    let out = tap()
        .args(["train", "--no-progress"])
        .env("TAP_CONFIG", "/nonexistent/from-the-environment.toml")
        .env_remove("TAP_SET")
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("/nonexistent/from-the-environment.toml"),
        "{err}"
    );
    for (args, expected) in cases {
        let out = tap()
            .args(args)
            .env_remove("TAP_CONFIG")
            .env_remove("TAP_SET")
            .output()
            .unwrap();
        assert!(!out.status.success(), "{args:?} should fail");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains(expected), "{args:?}: {err}");
    }
}

#[test]
fn stats_shows_a_live_table() {
    let dir = tempfile::tempdir().unwrap();
    let endpoint = format!("tcp/127.0.0.1:{}", free_port());
    let replay = start_replay(dir.path(), &endpoint, "it-cli", &[]);
    let actor = start_actor(dir.path(), &endpoint, "it-cli", "a1", &["--envs", "2"]);
    wait_stats(
        &endpoint,
        "it-cli",
        Duration::from_secs(30),
        "episodes",
        |s| s.episodes_stored > 0,
    );
    let mut live = tap()
        .args(["stats", "--run", "it-cli", "--connect", &endpoint])
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    // Snapshots arrive about every 0.5 s; read until three have (a loaded machine is slower).
    let stdout = live.stdout.take().unwrap();
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        use std::io::BufRead;
        for line in std::io::BufReader::new(stdout)
            .lines()
            .map_while(Result::ok)
        {
            if tx.send(line).is_err() {
                break;
            }
        }
    });
    let mut text = String::new();
    let deadline = std::time::Instant::now() + Duration::from_secs(30);
    while text.matches("inserts/s").count() < 3 && std::time::Instant::now() < deadline {
        if let Ok(line) = rx.recv_timeout(Duration::from_millis(200)) {
            text.push_str(&line);
            text.push('\n');
        }
    }
    live.kill().unwrap();
    let _ = live.wait();
    assert!(
        text.matches("inserts/s").count() >= 3,
        "one table per snapshot:\n{text}"
    );
    assert!(text.contains("a1") && text.contains("yes"), "{text}");
    // Without --run or --config, the run is the one live replay's.
    let out = tap()
        .args(["stats", "--once", "--connect", &endpoint])
        .env_remove("TAP_CONFIG")
        .env_remove("TAP_SET")
        .output()
        .unwrap();
    let table = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(
        table.contains("it-cli") && table.contains("inserts/s"),
        "{table}"
    );
    assert!(actor.terminate().success());
    assert!(replay.terminate().success());
    // Without a replay, stats says so instead of hanging.
    let out = tap()
        .args([
            "stats",
            "--once",
            "--timeout",
            "1",
            "--run",
            "it-cli",
            "--connect",
            &endpoint,
        ])
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("no stats"));
}

#[test]
fn render_draws_a_tactile_episode_and_sensor_render_renders_a_height_map() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("starstruck");
    let status = tap()
        .args([
            "render",
            "--task",
            "starstruck",
            "--random",
            "--size",
            "120",
            "--out",
        ])
        .arg(&out)
        .status()
        .unwrap();
    assert!(status.success());
    // The plate with the sensor's path and the tactile frames: real pictures, not one colour.
    for png in ["plate.png", "tactile.png"] {
        let (w, h, pixels) = decode_png(&out.join(png));
        assert!(w >= 64 && h >= 64, "{png}: {w}x{h}");
        let distinct: std::collections::BTreeSet<&[u8]> = pixels.chunks(3).collect();
        assert!(distinct.len() > 50, "{png}: {} colours", distinct.len());
    }
    let summary: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("episode.json")).unwrap()).unwrap();
    assert_eq!(summary["steps"].as_array().unwrap().len(), 32);
    // Without a checkpoint or --random: a clear error.
    let failed = tap()
        .args(["render", "--task", "starstruck", "--out"])
        .arg(&out)
        .output()
        .unwrap();
    assert!(!failed.status.success());
    assert!(String::from_utf8_lossy(&failed.stderr).contains("--checkpoint RUN or --random"));

    // tap sensor render: a JSON height map (a pressed bump) to JSON and PNG.
    let hm: Vec<Vec<f64>> = (0..64)
        .map(|r| {
            (0..64)
                .map(|c| {
                    let d = ((r as f64 - 32.0).powi(2) + (c as f64 - 32.0).powi(2)).sqrt();
                    if d < 8.0 {
                        -1.0 + d / 8.0
                    } else {
                        0.5
                    }
                })
                .collect()
        })
        .collect();
    let hm_path = dir.path().join("hm.json");
    std::fs::write(&hm_path, serde_json::to_vec(&hm).unwrap()).unwrap();
    for out in ["img.json", "img.png", "img.npy"] {
        let status = tap()
            .args(["sensor", "render", "--height-map"])
            .arg(&hm_path)
            .arg("--out")
            .arg(dir.path().join(out))
            .status()
            .unwrap();
        assert!(status.success(), "{out}");
    }
    let img: Vec<Vec<Vec<f64>>> =
        serde_json::from_slice(&std::fs::read(dir.path().join("img.json")).unwrap()).unwrap();
    assert_eq!((img.len(), img[0].len(), img[0][0].len()), (64, 64, 3));
    assert!(img
        .iter()
        .flatten()
        .flatten()
        .all(|v| (0.0..=1.0).contains(v)));
    // The PNG is the same image, each value rounded to a byte, and the bump shows in it.
    let (w, h, pixels) = decode_png(&dir.path().join("img.png"));
    assert_eq!((w, h), (64, 64));
    let from_json: Vec<u8> = img
        .iter()
        .flatten()
        .flatten()
        .map(|v| (v * 255.0).round() as u8)
        .collect();
    assert_eq!(pixels, from_json);
    let centre = &pixels[(32 * 64 + 32) * 3..][..3];
    let corner = &pixels[..3];
    assert_ne!(centre, corner, "the pressed bump is not in the image");
    // A ragged height map is refused with a message.
    std::fs::write(&hm_path, "[[0.0, 1.0], [0.0]]").unwrap();
    let bad = tap()
        .args(["sensor", "render", "--height-map"])
        .arg(&hm_path)
        .args(["--out", "x.png"])
        .output()
        .unwrap();
    assert!(!bad.status.success());
    assert!(String::from_utf8_lossy(&bad.stderr).contains("rows of different lengths"));
}

/// A PNG file's width, height and RGB bytes.
fn decode_png(path: &std::path::Path) -> (u32, u32, Vec<u8>) {
    let file = std::io::BufReader::new(std::fs::File::open(path).unwrap());
    let mut reader = png::Decoder::new(file).read_info().unwrap();
    let mut pixels = vec![0; reader.output_buffer_size().unwrap()];
    let info = reader.next_frame(&mut pixels).unwrap();
    assert_eq!(info.color_type, png::ColorType::Rgb, "{}", path.display());
    pixels.truncate(info.buffer_size());
    (info.width, info.height, pixels)
}

/// A unit cube scaled to `w x d x h` metres, corner at the origin, as OBJ text (quads).
fn box_obj(w: f64, d: f64, h: f64) -> String {
    let mut s = String::new();
    for k in 0..8 {
        let c = |bit: usize, v: f64| if k & bit == 0 { 0.0 } else { v };
        s += &format!(
            "v {} {} {}\n",
            c(1, w) - w / 2.0,
            c(2, d) - d / 2.0,
            c(4, h)
        );
    }
    s + "f 1 3 4 2\nf 5 6 8 7\nf 1 2 6 5\nf 3 7 8 4\nf 1 5 7 3\nf 2 4 8 6\n"
}

#[test]
fn objects_from_meshes_drive_rollouts_and_bad_ones_stop_a_run_before_it_starts() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(dir.path().join("slab.obj"), box_obj(0.04, 0.02, 0.004)).unwrap();
    std::fs::write(dir.path().join("huge.obj"), box_obj(0.5, 0.02, 0.004)).unwrap();
    std::fs::write(
        dir.path().join("manifest.csv"),
        "file,label,split\nslab.obj,4,train\nslab.obj,6,test\n",
    )
    .unwrap();
    let rollout = |task: &str, objects: &std::path::Path, eval: bool| {
        let mut cmd = tap();
        cmd.args(["env", "rollout", "--task", task, "--objects"])
            .arg(objects);
        if eval {
            cmd.arg("--eval");
        }
        cmd.output().unwrap()
    };
    let out = rollout("tactile-mnist-depth", dir.path(), false);
    assert_success(&out);
    let first: Value =
        serde_json::from_str(String::from_utf8_lossy(&out.stdout).lines().next().unwrap()).unwrap();
    assert_eq!(first["episode"]["label"], 4, "{first}");
    assert!(first["episode"]["object"]
        .as_str()
        .unwrap()
        .ends_with("slab.obj"));
    let out = rollout("tactile-mnist-depth", dir.path(), true);
    let first: Value =
        serde_json::from_str(String::from_utf8_lossy(&out.stdout).lines().next().unwrap()).unwrap();
    assert_eq!(first["episode"]["label"], 6, "the test split evaluates");
    // `tap render` draws the procedural object beside the mesh.
    let out = tap()
        .args([
            "render",
            "--task",
            "tactile-mnist-depth",
            "--random",
            "--size",
            "100",
        ])
        .arg("--objects")
        .arg(dir.path())
        .arg("--out")
        .arg(dir.path().join("render"))
        .output()
        .unwrap();
    assert_success(&out);
    let (w, h, pixels) = decode_png(&dir.path().join("render/objects.png"));
    assert_eq!((w, h), (200, 100));
    let brightest = |half: std::ops::Range<usize>| {
        (0..100)
            .flat_map(|r| half.clone().map(move |c| r * 200 + c))
            .map(|i| pixels[3 * i])
            .max()
            .unwrap()
    };
    // Both halves show an object standing above the plate's gray.
    assert!(brightest(0..100) > 200 && brightest(100..200) > 200);
    // One mesh file is Toolbox's wrench.
    let out = rollout("toolbox-depth", &dir.path().join("slab.obj"), false);
    assert_success(&out);

    // A bad object: one error naming the file and the row, and the run never starts.
    std::fs::write(
        dir.path().join("manifest.csv"),
        "file,label,split\nslab.obj,4,train\nhuge.obj,2,test\n",
    )
    .unwrap();
    let out = tap()
        .current_dir(dir.path())
        .args(["train", "--no-progress", "--config"])
        .arg(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/configs/tactile_mnist_crossq.toml"
        ))
        .args(["--set", "run.dir=\"runs\"", "--objects"])
        .arg(dir.path())
        .env_remove("TAP_CONFIG")
        .env_remove("TAP_SET")
        .output()
        .unwrap();
    let err = failure(&out);
    assert!(
        err.contains("manifest.csv, row 2") && err.contains("huge.obj") && err.contains("larger"),
        "{err}"
    );
    assert!(
        !dir.path().join("runs").exists(),
        "nothing of the run was written"
    );
    // Objects on a task that takes none.
    let out = rollout("circle-square", dir.path(), false);
    assert!(String::from_utf8_lossy(&out.stderr).contains("takes no mesh objects"));
    // Starstruck's classes are 0-2 (1-3 stars): the manifest's label 4 is refused by row.
    let out = rollout("starstruck-depth", dir.path(), false);
    let err = failure(&out);
    assert!(err.contains("row 1") && err.contains("label 4"), "{err}");
}
