//! `tap train` end to end through real zenoh sessions: a short CrossQ run with a small network
//! must run, checkpoint, evaluate, and learn well beyond chance on an easy setting:
//! `circle-square-easy`, CircleSquare with every episode starting on the object's corner, where
//! the first glimpse already tells the class (learning beyond chance on the real task takes tens
//! of thousands of env steps, too long for a test). Measured: eval 0.86 / 0.89 average / final
//! accuracy after 6,000 env steps, with the policy term kept off the backbone (with it on, one
//! try in three stayed at chance; `docs/design-decisions.md`).

mod common;

use common::*;
use std::time::Duration;

fn metric(csv: &str, name: &str) -> Vec<f64> {
    csv.lines()
        .filter_map(|l| {
            let cols: Vec<&str> = l.split(',').collect();
            (cols.len() == 5 && cols[3] == name).then(|| cols[4].parse().ok())?
        })
        .collect()
}

/// `tap train` of `config` as run `name` in the run folder `runs`, on the CPU, with `sets`.
fn train_args(config: &str, name: &str, runs: &std::path::Path, sets: &[&str]) -> Vec<String> {
    let mut args: Vec<String> = ["train", "--config", config, "--no-progress"]
        .map(String::from)
        .into();
    let fixed = [
        format!("run.name={name}"),
        format!("run.dir=\"{}\"", runs.display()),
        "run.device=\"cpu\"".to_owned(),
    ];
    for s in fixed.into_iter().chain(sets.iter().map(|s| s.to_string())) {
        args.extend(["--set".to_owned(), s]);
    }
    args
}

/// The path of `configs/<name>.toml`.
fn shipped_config(name: &str) -> String {
    format!("{}/configs/{name}.toml", env!("CARGO_MANIFEST_DIR"))
}

/// A run folder's `checkpoint/progress.json`.
fn read_progress(run: &std::path::Path) -> serde_json::Value {
    serde_json::from_slice(&std::fs::read(run.join("checkpoint/progress.json")).unwrap()).unwrap()
}

/// A small transformer, for runs that must go through the loop rather than learn the task.
const SMALL_TRANSFORMER: [&str; 4] = [
    "network.width=32",
    "network.layers=1",
    "network.heads=4",
    "network.mlp_width=32",
];

/// A finished `tap train` run: the configuration `configs/<config>.toml` with `run.name`, a
/// fresh `run.dir`, the CPU and `sets`; the test fails with the run's log unless it succeeds.
struct TrainRun {
    /// Holds the temporary folder for the run's life.
    _dir: tempfile::TempDir,
    /// The run folder.
    run: std::path::PathBuf,
    log: String,
}

impl TrainRun {
    fn new(config: &str, name: &str, sets: &[&str], limit: Duration) -> Self {
        let dir = tempfile::tempdir().unwrap();
        let config = shipped_config(config);
        let runs = dir.path().join("runs");
        let args = train_args(&config, name, &runs, sets);
        let args: Vec<&str> = args.iter().map(String::as_str).collect();
        let status = Proc::spawn("train", dir.path(), &args).wait(limit);
        let log = std::fs::read_to_string(dir.path().join("train.log")).unwrap();
        assert!(status.success(), "tap train failed:\n{log}");
        Self {
            run: runs.join(name),
            _dir: dir,
            log,
        }
    }

    /// `metrics.csv`.
    fn csv(&self) -> String {
        std::fs::read_to_string(self.run.join("metrics.csv")).unwrap()
    }

    /// A JSON file of the run folder.
    fn json(&self, file: &str) -> serde_json::Value {
        serde_json::from_slice(&std::fs::read(self.run.join(file)).unwrap()).unwrap()
    }
}

/// On-policy pacing (`tap_actor::acting`): actors against an on-policy learner send only
/// episodes of the policy it will train on next, so nearly all of the budget's env steps reach an
/// update (without pacing, actors would go on acting with each old policy while the learner
/// trains, and about a third of the budget would be trained on). `progress` is the run's
/// `checkpoint/progress.json`: one weights version before the first update, one per update and
/// one after the last; a CircleSquare episode is 16 steps.
fn assert_budget_trained_on(progress: &serde_json::Value, batch_episodes: u64, log: &str) {
    let updates = progress["weights_version"]
        .as_u64()
        .unwrap()
        .saturating_sub(2);
    let used = updates * batch_episodes * 16;
    let counted = progress["env_steps"].as_u64().unwrap();
    assert!(
        used as f64 >= 0.85 * counted as f64,
        "{updates} updates of {batch_episodes} episodes used {used} of {counted} env steps\n{log}"
    );
}

#[test]
fn a_short_training_run_learns_and_evaluates() {
    let t = TrainRun::new(
        "circle_square_crossq",
        "it-train",
        &[
            &SMALL_TRANSFORMER[..],
            &[
                "task.id=\"circle-square-easy\"",
                "task.total_env_steps=6000",
                "task.learning_starts=800",
                "task.envs_per_actor=8",
                "agent.utd_start=0.4",
                "agent.utd_end=0.4",
                "network.dropout=0.0",
                "agent.lr_actor=1e-3",
                "agent.lr_critic=3e-4",
                // The policy term kept off the backbone: with it on (the reference's default) this
                // short run learned in two of three tries and stayed at chance once (loss 0.689).
                "agent.policy_gradient_to_backbone=false",
                "eval.episodes=64",
                "eval.every_s=1.0",
            ],
        ]
        .concat(),
        Duration::from_secs(900),
    );
    let run = &t.run;
    for file in [
        "config.toml",
        "metrics.csv",
        "eval.csv",
        "eval.json",
        "checkpoint/agent.ot",
        "checkpoint/progress.json",
    ] {
        assert!(run.join(file).exists(), "{file} missing");
    }
    assert!(std::fs::read_dir(run.join("tensorboard")).unwrap().count() >= 1);
    let csv = t.csv();
    let loss = metric(&csv, "losses/prediction");
    assert!(loss.len() >= 4, "too few logged updates:\n{csv}");
    let n = loss.len();
    let early = loss[..2].iter().sum::<f64>() / 2.0;
    let late = loss[n - 3..].iter().sum::<f64>() / 3.0;
    assert!(
        late < early - 0.03,
        "prediction loss {early:.3} -> {late:.3}"
    );
    assert!(late < 0.5, "well below chance (ln 2 = 0.693): {late:.3}");
    let eval = t.json("eval.json");
    assert_eq!(eval["episodes"], 64);
    let final_accuracy = eval["final_accuracy"].as_f64().unwrap();
    assert!(
        final_accuracy > 0.7,
        "the evaluation beats chance (0.5) clearly: {final_accuracy}"
    );
    assert_eq!(eval["per_step_accuracy"].as_array().unwrap().len(), 16);
    // Two classes: a correct-class probability above 1/2 is the argmax.
    assert_eq!(eval["final_above_chance"].as_f64(), Some(final_accuracy));
    assert_eq!(eval["per_step_above_chance"], eval["per_step_accuracy"]);
    let evals = metric(&csv, "eval/avg_accuracy");
    assert!(
        !evals.is_empty(),
        "evaluations during training reach the metrics"
    );

    // `tap eval` on the run folder reproduces the final table.
    let out = tap()
        .args([
            "eval",
            "--checkpoint",
            run.to_str().unwrap(),
            "--episodes",
            "64",
        ])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        text.contains("average accuracy")
            && text.contains("p(correct)")
            && text.contains("above chance"),
        "{text}"
    );
    let again = t.json("eval.json");
    assert_eq!(
        again["avg_accuracy"], eval["avg_accuracy"],
        "deterministic evaluation"
    );
}

/// TactileMNIST through the real loop (actors rendering Taxim images, the learner's ViT path,
/// evaluation on the held-out digits): a tiny budget that must run to the end, not learn.
#[test]
fn a_tactile_mnist_smoke_run_goes_through_the_loop() {
    let t = TrainRun::new(
        "tactile_mnist_crossq",
        "it-tactile",
        &[
            &SMALL_TRANSFORMER[..],
            &[
                "task.total_env_steps=640",
                "task.learning_starts=320",
                "agent.utd_start=0.05",
                "agent.utd_end=0.05",
                "replay.capacity=100000",
                "eval.episodes=8",
                "eval.every_s=5.0",
            ],
        ]
        .concat(),
        Duration::from_secs(900),
    );
    let log = &t.log;
    let progress = t.json("checkpoint/progress.json");
    assert!(progress["env_steps"].as_u64().unwrap() >= 640, "{progress}");
    let csv = t.csv();
    assert!(
        !metric(&csv, "losses/prediction").is_empty(),
        "the learner updated on tactile batches:\n{log}"
    );
    let eval = t.json("eval.json");
    assert_eq!(eval["episodes"], 8);
    assert_eq!(eval["per_step_accuracy"].as_array().unwrap().len(), 16);
    // Ten classes: the argmax class has a probability of at least 1/10, so the official
    // curves' accuracy is never below the argmax one.
    let per_step = |k: &str| -> Vec<f64> {
        let v = eval[k].as_array().unwrap_or_else(|| panic!("{k} missing"));
        v.iter().map(|x| x.as_f64().unwrap()).collect()
    };
    let (argmax, above) = (
        per_step("per_step_accuracy"),
        per_step("per_step_above_chance"),
    );
    assert_eq!(above.len(), 16);
    assert!(
        argmax.iter().zip(&above).all(|(a, b)| b >= a),
        "{argmax:?} {above:?}"
    );
}

#[test]
fn a_tactile_mnist_run_on_a_mesh_dataset_trains_and_evaluates_on_its_test_split() {
    // A dataset in the reference's parquet schema, as `datasets` keeps mnist3d: label k is a bar
    // 8 (k + 1) mm long, 6 mm wide and 4 mm tall, in both splits.
    let meshes = tempfile::tempdir().unwrap();
    let data = meshes.path().join("data");
    std::fs::create_dir_all(&data).unwrap();
    let rows: Vec<dataset::Row> = (0..10)
        .map(|k| {
            let half = 0.004 * (k as f64 + 1.0);
            let (vertices, faces) = dataset::cuboid([-half, -0.003, 0.0], [half, 0.003, 0.004]);
            dataset::Row {
                id: format!("bar{k}"),
                label: k,
                vertices,
                faces,
            }
        })
        .collect();
    dataset::write(&data.join("train-00000-of-00001.parquet"), &rows);
    dataset::write(&data.join("test-00000-of-00001.parquet"), &rows);
    let source = format!("task.objects.source=\"{}\"", meshes.path().display());
    let t = TrainRun::new(
        "tactile_mnist_crossq",
        "it-tactile-meshes",
        &[
            &SMALL_TRANSFORMER[..],
            &[
                &source,
                "task.total_env_steps=640",
                "task.learning_starts=320",
                "agent.utd_start=0.05",
                "agent.utd_end=0.05",
                "replay.capacity=100000",
                "eval.episodes=4",
                "eval.every_s=5.0",
            ],
        ]
        .concat(),
        Duration::from_secs(900),
    );
    let csv = t.csv();
    assert!(
        !metric(&csv, "losses/prediction").is_empty(),
        "the learner updated on batches of the dataset's digits:\n{}",
        t.log
    );
    // The run folder records where its objects came from, for `tap eval` and `tap render`.
    let config = std::fs::read_to_string(t.run.join("config.toml")).unwrap();
    assert!(
        config.contains(&meshes.path().display().to_string()),
        "{config}"
    );
    let eval = t.json("eval.json");
    assert_eq!(eval["episodes"], 4);
}

#[test]
fn a_ppo_run_trains_on_policy_through_the_loop() {
    let t = TrainRun::new(
        "circle_square_ppo",
        "it-ppo",
        &[
            &SMALL_TRANSFORMER[..],
            &[
                "task.id=\"circle-square-easy\"",
                "task.total_env_steps=4000",
                "task.envs_per_actor=8",
                "agent.batch_episodes=16",
                "agent.ppo.minibatch_episodes=8",
                "agent.ppo.epochs=2",
                "eval.episodes=16",
                "eval.every_s=2.0",
                // No row falls due during the run: its metrics are the closing row's.
                "run.metrics_every_s=1e6",
            ],
        ]
        .concat(),
        Duration::from_secs(600),
    );
    let log = &t.log;
    let csv = t.csv();
    // PPO's own numbers, finite, averaged over the run's iterations in the row written when
    // it stopped.
    for name in ["losses/value", "charts/approx_kl", "charts/clip_fraction"] {
        let values = metric(&csv, name);
        assert!(!values.is_empty(), "no {name}:\n{log}");
        assert!(values.iter().all(|v| v.is_finite()), "{name}: {values:?}");
    }
    // On-policy: every batch came from the weights the learner had just published.
    let lag = metric(&csv, "charts/batch_policy_lag");
    assert!(!lag.is_empty(), "{log}");
    assert!(lag.iter().all(|&l| l == 0.0), "stale batches: {lag:?}");
    let progress = t.json("checkpoint/progress.json");
    assert!(
        progress["weights_version"].as_u64().unwrap() >= 3,
        "{progress}"
    );
    assert_budget_trained_on(&progress, 16, log);
    let eval = t.json("eval.json");
    assert_eq!(eval["episodes"], 16);
}

/// On-policy pacing while the learner is busy: PPO iterations that each take longer than the
/// actor's wait for new weights (2 s), on a 4-env actor. The actor acts about one round of
/// episodes per wait to hear from the replay again, not for the whole iteration.
#[test]
fn actors_wait_out_long_on_policy_iterations() {
    // Epochs enough for iterations past the wait on this machine and build: a run whose
    // iterations were quicker goes again with proportionally more.
    let mut epochs = 400.0_f64;
    let (t, update_ms) = loop {
        let epochs_set = format!("agent.ppo.epochs={epochs}");
        let t = TrainRun::new(
            "circle_square_ppo",
            "it-ppo-slow",
            &[
                &SMALL_TRANSFORMER[..],
                &[
                    "task.id=\"circle-square-easy\"",
                    "task.total_env_steps=1536",
                    "task.envs_per_actor=4",
                    "agent.batch_episodes=16",
                    "agent.ppo.minibatch_episodes=16",
                    &epochs_set,
                    "eval.episodes=8",
                    "eval.every_s=600.0",
                    // One row per iteration, so the row's time is the iteration's.
                    "run.metrics_every_s=0",
                ],
            ]
            .concat(),
            Duration::from_secs(600),
        );
        let update_ms = metric(&t.csv(), "timing/update_ms");
        let longest = update_ms.iter().copied().fold(0.0, f64::max);
        if longest > 2000.0 {
            break (t, update_ms);
        }
        assert!(
            epochs < 400.0 * 100.0 && longest > 0.0,
            "the iterations were too quick to test the wait at {epochs} epochs: {update_ms:?}"
        );
        epochs = (epochs * 3000.0 / longest).ceil();
    };
    let log = &t.log;
    let stopped = log
        .lines()
        .find(|l| l.contains("actor stopped"))
        .unwrap_or_else(|| panic!("no actor report:\n{log}"));
    let field = |name: &str| -> u64 {
        stopped
            .split_whitespace()
            .find_map(|w| w.strip_prefix(&format!("{name}=")))
            .and_then(|v| v.parse().ok())
            .unwrap_or_else(|| panic!("no {name} in {stopped}"))
    };
    let acted = field("env_steps");
    let progress = t.json("checkpoint/progress.json");
    let counted = progress["env_steps"].as_u64().unwrap();
    assert!(
        acted <= 3 * counted,
        "the actor acted {acted} env steps for a budget of {counted} (iterations of {update_ms:?} ms):\n{log}"
    );
}

#[test]
fn a_ham_run_trains_on_policy_through_the_loop() {
    let t = TrainRun::new(
        "circle_square_ham",
        "it-ham",
        &[
            "task.total_env_steps=8000",
            "task.envs_per_actor=8",
            "agent.batch_episodes=16",
            "network.lstm_width=64",
            "eval.episodes=16",
            "eval.every_s=2.0",
            // A row per HAM step, however fast this machine runs them.
            "run.metrics_every_s=0",
        ],
        Duration::from_secs(600),
    );
    let log = &t.log;
    let csv = t.csv();
    // HAM's own numbers: the baseline's loss, the share of right final predictions, one row
    // per step; how many steps it took is also in the weights version (one per step).
    for name in ["losses/value", "losses/actor", "train/final_correct"] {
        let values = metric(&csv, name);
        assert!(!values.is_empty(), "no {name}:\n{log}");
        assert!(values.iter().all(|v| v.is_finite()), "{name}: {values:?}");
    }
    let progress = t.json("checkpoint/progress.json");
    assert!(
        progress["weights_version"].as_u64().unwrap() >= 4,
        "{progress}\n{log}"
    );
    assert_budget_trained_on(&progress, 16, log);
    // The share of right final predictions on the hard task after a few dozen steps: about
    // chance (1/2), neither stuck at 0 or 1 nor constant.
    let correct = metric(&csv, "train/final_correct");
    let mean = correct.iter().sum::<f64>() / correct.len() as f64;
    assert!(
        (0.25..=0.8).contains(&mean) && correct.windows(2).any(|w| w[0] != w[1]),
        "{correct:?}"
    );
    // The learning rate decays from 8e-4 to 3.7358e-4 with the run's progress: below its
    // start from the first step on (the first batch already moved the progress), never rising,
    // and at its end once the budget is spent.
    let lr = metric(&csv, "charts/lr_actor");
    assert!(
        lr.iter().all(|r| (3.7358e-4..8e-4).contains(r)) && lr.windows(2).all(|w| w[1] <= w[0]),
        "{lr:?}"
    );
    let lag = metric(&csv, "charts/batch_policy_lag");
    assert!(
        !lag.is_empty() && lag.iter().all(|&l| l == 0.0),
        "stale batches: {lag:?}"
    );
    let eval = t.json("eval.json");
    assert_eq!(eval["episodes"], 16);
}

/// TAP-SAC-LSTM on TactileMNIST through the real loop: the ViT before the LSTM, target
/// networks, weights the actors load into their recurrent policy; a tiny budget that must run
/// to the end, not learn.
#[test]
fn an_lstm_backbone_over_the_vit_runs_through_the_loop() {
    let t = TrainRun::new(
        "tactile_mnist_sac_lstm",
        "it-lstm",
        &[
            "task.total_env_steps=640",
            "task.learning_starts=320",
            "agent.utd_start=0.05",
            "agent.utd_end=0.05",
            "agent.weights_every=1",
            "replay.capacity=100000",
            "eval.episodes=8",
            "eval.every_s=5.0",
        ],
        Duration::from_secs(900),
    );
    let (run, log) = (&t.run, &t.log);
    let config = std::fs::read_to_string(run.join("config.toml")).unwrap();
    assert!(config.contains("backbone = \"lstm\""), "{config}");
    let csv = t.csv();
    for name in ["losses/critic", "losses/prediction", "charts/alpha"] {
        let values = metric(&csv, name);
        assert!(!values.is_empty(), "no {name}:\n{log}");
        assert!(values.iter().all(|v| v.is_finite()), "{name}: {values:?}");
    }
    // One broadcast per update (`weights_every = 1`), and one more after the last.
    let updates = last_updates(&csv);
    let progress = t.json("checkpoint/progress.json");
    assert!(updates >= 1, "no update:\n{log}");
    assert!(
        progress["weights_version"].as_u64().unwrap() > updates,
        "{progress} after {updates} updates"
    );
    let eval = t.json("eval.json");
    assert_eq!(eval["episodes"], 8);
}

/// A `tap train` run killed (SIGKILL) before its learner's first checkpoint goes on after a
/// restart: the learner comes back above the last weights version it broadcast
/// (`checkpoint/published_version`), not from 1 again (actors ignore versions no newer than what
/// they hold, and the on-policy replay would take the dead learner's episodes for the new
/// one's), and the on-policy replay's queue admits actors again (its bound once came from
/// checkpointed counters that missed the takes since, which locked both sides out). HAM on
/// CircleSquare: on-policy, one broadcast per step.
#[test]
fn a_killed_on_policy_run_resumes_above_its_last_broadcast() {
    let dir = tempfile::tempdir().unwrap();
    let config = format!(
        "{}/configs/circle_square_ham.toml",
        env!("CARGO_MANIFEST_DIR")
    );
    let runs = dir.path().join("runs");
    let sets = [
        "task.envs_per_actor=8",
        "agent.batch_episodes=16",
        "agent.checkpoint_every=1000000",
        "network.lstm_width=64",
        "eval.episodes=8",
    ];
    let args = train_args(&config, "it-resume", &runs, &sets);
    let args: Vec<&str> = args.iter().map(String::as_str).collect();
    let published = runs.join("it-resume/checkpoint/published_version");
    let version = || -> u64 {
        std::fs::read_to_string(&published)
            .ok()
            .and_then(|t| t.trim().parse().ok())
            .unwrap_or(0)
    };

    let first = Proc::spawn("first", dir.path(), &args);
    wait_for("five broadcasts", &first, &|| version() >= 5);
    first.kill9();
    let before = version();
    assert!(
        !runs.join("it-resume/checkpoint/progress.json").exists(),
        "a checkpoint was written: the test needs the learner to die before its first"
    );

    let second = Proc::spawn("second", dir.path(), &args);
    wait_for("broadcasts above the last one", &second, &|| {
        version() > before + 2
    });
    let log = second.log_text();
    let status = second.terminate();
    assert!(status.success(), "{log}");
    assert!(
        log.contains(&format!("published={before}")),
        "the restarted learner did not start above version {before}:\n{log}"
    );
    let progress = read_progress(&runs.join("it-resume"));
    // One version per update and two more (before the first, after the last), on top of the
    // first learner's: the restarted one's updates are the metrics' last row's (it had no
    // checkpoint, so it counts from 0).
    let csv = std::fs::read_to_string(runs.join("it-resume/metrics.csv")).unwrap();
    let updates: u64 = csv
        .lines()
        .last()
        .and_then(|l| l.split(',').nth(2))
        .and_then(|u| u.parse().ok())
        .unwrap();
    let version = progress["weights_version"].as_u64().unwrap();
    assert!(
        version >= before + updates + 2,
        "version {version} after {updates} updates, the first learner broadcast {before}"
    );
}

/// Waits up to 300 s for `done`, failing with `proc`'s log.
fn wait_for(what: &str, proc: &Proc, done: &dyn Fn() -> bool) {
    let started = std::time::Instant::now();
    while !done() {
        assert!(
            started.elapsed() < Duration::from_secs(300),
            "timed out waiting for {what}:\n{}",
            proc.log_text()
        );
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// A run told to stop early (`task.stop_at_env_steps`) ends by itself there, checkpointed, with
/// its schedules still set by `task.total_env_steps`: an exponential learning-rate decay over a
/// million env steps is still near its start at the stop, where a schedule over the stop's
/// budget would have reached its end. The same command with a later stop goes on from the
/// checkpoint and stops there.
#[test]
fn a_run_stopped_early_keeps_its_schedule_and_goes_on_to_a_later_stop() {
    let dir = tempfile::tempdir().unwrap();
    let config = shipped_config("circle_square_crossq");
    let runs = dir.path().join("runs");
    let run = runs.join("it-stop");
    let mut env_steps = Vec::new();
    for stop in [1_000u64, 4_000] {
        let sets: Vec<String> = SMALL_TRANSFORMER
            .iter()
            .map(|s| s.to_string())
            .chain([
                "task.total_env_steps=1000000".into(),
                format!("task.stop_at_env_steps={stop}"),
                "task.learning_starts=400".into(),
                "agent.lr_actor=1e-3".into(),
                "agent.lr_schedule={ exponential = { final_value = 1e-7 } }".into(),
                "eval.episodes=8".into(),
            ])
            .collect();
        let sets: Vec<&str> = sets.iter().map(String::as_str).collect();
        let args = train_args(&config, "it-stop", &runs, &sets);
        let args: Vec<&str> = args.iter().map(String::as_str).collect();
        let name = format!("stop-{stop}");
        let status = Proc::spawn(&name, dir.path(), &args).wait(Duration::from_secs(600));
        let log =
            std::fs::read_to_string(dir.path().join(format!("{name}.log"))).unwrap_or_default();
        assert!(status.success(), "{log}");
        let reached = read_progress(&run)["env_steps"].as_u64().unwrap();
        // The learner checks after each batch, and actors run ahead of it by a few episodes
        // (the first stop's overshoot stays below the second stop).
        assert!(
            (stop..stop + 2_000).contains(&reached),
            "stopped at {reached} env steps, asked {stop}\n{log}"
        );
        env_steps.push(reached);
    }
    assert!(env_steps[1] > env_steps[0], "{env_steps:?}");
    let csv = std::fs::read_to_string(run.join("metrics.csv")).unwrap();
    let lr = metric(&csv, "charts/lr_actor");
    let last = *lr.last().expect("the learning rate is logged");
    assert!(
        last > 0.9e-3,
        "the decay runs over 1M env steps, so at 4k the rate is near 1e-3: {last}"
    );
}

/// The updates of the last row of a `metrics.csv` (0 if it has none).
fn last_updates(csv: &str) -> u64 {
    csv.lines()
        .last()
        .and_then(|l| l.split(',').nth(2))
        .and_then(|u| u.parse().ok())
        .unwrap_or(0)
}

/// A `tap train` run stopped with SIGINT writes its checkpoint on the way out (periodic
/// checkpoints are out of reach here, so the one it leaves can only come from the signal), and
/// a second `tap train` of the same run resumes from that checkpoint: it starts at the updates
/// the first one had made and goes on counting from there.
#[test]
fn a_run_stopped_by_sigint_checkpoints_and_a_restart_resumes_from_it() {
    let dir = tempfile::tempdir().unwrap();
    let config = shipped_config("circle_square_crossq");
    let runs = dir.path().join("runs");
    let run = runs.join("it-sigint");
    let sets: Vec<&str> = SMALL_TRANSFORMER
        .iter()
        .copied()
        .chain([
            "task.total_env_steps=1000000",
            "task.learning_starts=400",
            "agent.checkpoint_every=100000000",
            "eval.episodes=8",
        ])
        .collect();
    let args = train_args(&config, "it-sigint", &runs, &sets);
    let args: Vec<&str> = args.iter().map(String::as_str).collect();
    let metrics = || std::fs::read_to_string(run.join("metrics.csv")).unwrap_or_default();

    let first = Proc::spawn("first", dir.path(), &args);
    wait_for("50 updates", &first, &|| last_updates(&metrics()) >= 50);
    assert!(
        !run.join("checkpoint/progress.json").exists(),
        "a periodic checkpoint was written: the test needs the signal's alone"
    );
    first.signal("INT");
    let log = first.log_text();
    let status = first.wait(Duration::from_secs(60));
    assert!(status.success(), "{log}");
    let progress = read_progress(&run);
    let stopped_at = last_updates(&metrics());
    let rows_before = metrics().lines().count();
    assert!(progress["env_steps"].as_u64().unwrap() > 400, "{progress}");

    let second = Proc::spawn("second", dir.path(), &args);
    wait_for("updates beyond the first run's", &second, &|| {
        last_updates(&metrics()) > stopped_at + 20
    });
    let log = second.log_text();
    assert!(second.terminate().success(), "{log}");
    let resumed: u64 = log
        .lines()
        .find(|l| l.contains("resumed from checkpoint"))
        .and_then(|l| l.split("updates=").nth(1))
        .and_then(|rest| rest.split_whitespace().next())
        .and_then(|n| n.parse().ok())
        .unwrap_or_else(|| panic!("no resume from the checkpoint:\n{log}"));
    // The checkpoint holds every update the first run logged, and the second counts on from it.
    assert!(
        resumed >= stopped_at,
        "resumed at {resumed}, the first run logged {stopped_at}"
    );
    let rows_after: Vec<u64> = metrics()
        .lines()
        .skip(rows_before)
        .filter_map(|l| l.split(',').nth(2)?.parse().ok())
        .collect();
    assert!(
        !rows_after.is_empty() && rows_after.iter().all(|&u| u > resumed),
        "rows after the restart: {rows_after:?} (resumed at {resumed})"
    );
}
