//! Disk faults with real processes: the replay's disk fills mid-run (a small tmpfs in a mount
//! namespace the test makes), and its log ends in a torn record at restart.

mod common;

use common::*;
use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};
use tap_proto::keys::RunKeys;
use tap_proto::{client, SampleReply, SampleRequest};

const RUN: &str = "it-disk";

/// A tmpfs of a fixed size, mounted in a user and mount namespace of its own that a holder
/// process keeps alive; processes enter it with `nsenter`. Nothing outside the test sees it.
struct SmallDisk {
    holder: Child,
    mount: PathBuf,
}

impl SmallDisk {
    fn new(mount: &Path, kib: u64) -> SmallDisk {
        std::fs::create_dir_all(mount).unwrap();
        let script = format!(
            "mount -t tmpfs -o size={kib}k tmpfs \"$0\" && echo mounted && exec sleep 3600"
        );
        let mut holder = Command::new("unshare")
            .args([
                "--user",
                "--map-root-user",
                "--mount",
                "--propagation",
                "private",
            ])
            .args(["sh", "-c", &script])
            .arg(mount)
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .expect("running unshare (util-linux)");
        let mut line = String::new();
        let stdout = holder.stdout.take().expect("piped stdout");
        let _ = BufReader::new(stdout).read_line(&mut line);
        if line.trim() != "mounted" {
            let _ = holder.kill();
            let out = holder.wait_with_output().expect("unshare's output");
            panic!(
                "this test needs a tmpfs in a user and mount namespace of its own \
                 (unshare --user --map-root-user --mount): {}",
                String::from_utf8_lossy(&out.stderr)
            );
        }
        SmallDisk {
            holder,
            mount: mount.to_owned(),
        }
    }

    /// `program args` inside the namespace.
    fn command(&self, program: &str) -> Command {
        let mut c = Command::new("nsenter");
        c.args([
            "-t",
            &self.holder.id().to_string(),
            "-U",
            "-m",
            "--preserve-credentials",
        ])
        .arg("--")
        .arg(program);
        c
    }

    /// A shell script inside the namespace, with the mount point as `$0`.
    fn sh(&self, script: &str) {
        let out = self
            .command("sh")
            .args(["-c", script])
            .arg(&self.mount)
            .output()
            .expect("running nsenter");
        assert_success(&out);
    }

    /// A replay storing on this disk, listening on `endpoint`.
    fn replay(&self, dir: &Path, endpoint: &str, name: &str) -> Proc {
        let storage = self.mount.join("replay");
        let log = dir.join(format!("{name}.log"));
        let child = self
            .command(env!("CARGO_BIN_EXE_tap"))
            .args(["replay", "--run", RUN, "--listen", endpoint])
            .args(["--dir", storage.to_str().expect("utf-8 path")])
            .args(["--stats-secs", "0.2", "--checkpoint-secs", "0.5"])
            .env("RUST_LOG", "info,zenoh=warn")
            .stdout(Stdio::null())
            .stderr(std::fs::File::create(&log).expect("a log file"))
            .spawn()
            .expect("starting the replay in the namespace");
        Proc {
            name: name.into(),
            child,
            log,
        }
    }
}

impl Drop for SmallDisk {
    fn drop(&mut self) {
        let _ = self.holder.kill();
        let _ = self.holder.wait();
    }
}

async fn sample_batch(session: &zenoh::Session) -> usize {
    let keys = RunKeys::new(RUN).unwrap();
    let request = SampleRequest {
        batch_size: 8,
        max_wait_ms: 2000,
        samples_per_insert: None,
        min_policy_version: None,
    };
    match client::sample(session, &keys, &request, Duration::from_secs(5)).await {
        Ok(SampleReply::Batch { episodes, .. }) => episodes.len(),
        other => panic!("no batch: {other:?}"),
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_full_disk_refuses_inserts_loses_nothing_and_takes_them_once_space_returns() {
    let dir = tempfile::tempdir().unwrap();
    let disk = SmallDisk::new(&dir.path().join("disk"), 4096);
    // About 300 kB left: ~100 CircleSquare episodes, a fraction of what the actor sends.
    disk.sh("head -c 3887104 /dev/zero > \"$0/filler\"");
    let endpoint = format!("tcp/127.0.0.1:{}", free_port());
    let replay = disk.replay(dir.path(), &endpoint, "replay");
    let session = test_session(&endpoint).await;
    wait_replay_up(&endpoint, RUN);
    let budget = 1_000u64;
    let actor = start_actor(
        dir.path(),
        &endpoint,
        RUN,
        "a1",
        &[
            "--max-episodes",
            &budget.to_string(),
            "--envs",
            "4",
            "--ack-timeout-secs",
            "120",
        ],
    );

    // The disk fills: inserts are refused and counted; what is stored stays, and serves.
    let full = wait_stats(
        &endpoint,
        RUN,
        Duration::from_secs(60),
        "the disk to fill",
        |s| s.insert_failures > 0,
    );
    let stored = full.episodes_stored;
    assert!(stored > 10 && stored < budget, "{full:#?}");
    assert_eq!(sample_batch(&session).await, 8, "sampling goes on");
    std::thread::sleep(Duration::from_secs(1));
    let still = stats_once(&endpoint, RUN).expect("stats");
    assert!(still.episodes_stored >= stored, "nothing stored is lost");
    assert!(still.episodes_stored < budget, "the disk is still full");

    // Space returns: the actor's unacknowledged episodes go in, each once.
    disk.sh("rm \"$0/filler\"");
    exits_cleanly(actor, Duration::from_secs(150));
    let settled = wait_stats(
        &endpoint,
        RUN,
        Duration::from_secs(20),
        "every episode stored",
        |s| {
            s.actors
                .get("a1")
                .is_some_and(|a| a.episodes == budget && a.seq_gaps == 0)
        },
    );
    assert_eq!(settled.episodes_stored, budget);
    assert!(settled.insert_failures > 0);

    // A torn record at the log's end (a crash mid-append): cut at restart, all before it served.
    drop(session);
    assert!(replay.terminate().success());
    disk.sh("printf '\\001\\002\\003\\004\\005' >> \"$0/replay/episodes.log\"");
    let _replay = disk.replay(dir.path(), &endpoint, "replay-restarted");
    let session = test_session(&endpoint).await;
    let back = wait_stats(
        &endpoint,
        RUN,
        Duration::from_secs(30),
        "the restarted replay",
        |_| true,
    );
    assert_eq!(back.storage.restored_episodes, budget);
    assert_eq!(back.actors["a1"].episodes, budget);
    assert_eq!(sample_batch(&session).await, 8);
    let started = Instant::now();
    let restarted_log = dir.path().join("replay-restarted.log");
    while !std::fs::read_to_string(&restarted_log)
        .unwrap_or_default()
        .contains("cutting off a torn last record")
    {
        assert!(started.elapsed() < Duration::from_secs(10), "no cut logged");
        std::thread::sleep(Duration::from_millis(100));
    }
}
