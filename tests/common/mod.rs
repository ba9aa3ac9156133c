//! Helpers for integration tests that start real `tap` processes on loopback.
#![allow(dead_code)]

pub mod dataset;

use std::net::TcpListener;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};
use tap_proto::ReplayStats;

/// The `tap` binary under test.
pub fn tap() -> Command {
    Command::new(env!("CARGO_BIN_EXE_tap"))
}

/// Fails the test with the command's stderr unless it exited successfully.
pub fn assert_success(out: &std::process::Output) {
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
}

/// The stderr of a command that must have failed.
pub fn failure(out: &std::process::Output) -> String {
    assert!(!out.status.success(), "the command should have failed");
    String::from_utf8_lossy(&out.stderr).into_owned()
}

/// A loopback port nobody listens on right now.
pub fn free_port() -> u16 {
    TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .map(|a| a.port())
        .expect("binding a loopback port")
}

/// A running `tap` process; killed (SIGKILL) when dropped, its log kept in the test folder.
pub struct Proc {
    pub name: String,
    pub child: Child,
    pub log: PathBuf,
}

impl Proc {
    pub fn spawn(name: &str, dir: &Path, args: &[&str]) -> Proc {
        let log = dir.join(format!("{name}.log"));
        let file = std::fs::File::create(&log).expect("creating a log file");
        let child = tap()
            .args(args)
            // TAP_TEST_LOG: a RUST_LOG filter for the processes a test starts (debugging).
            .env(
                "RUST_LOG",
                std::env::var("TAP_TEST_LOG").unwrap_or_else(|_| "info,zenoh=warn".into()),
            )
            .stdout(Stdio::null())
            .stderr(file)
            .spawn()
            .expect("starting tap");
        Proc {
            name: name.into(),
            child,
            log,
        }
    }

    pub fn pid(&self) -> i32 {
        self.child.id() as i32
    }

    pub fn signal(&self, signal: &str) {
        let status = Command::new("kill")
            .args([&format!("-{signal}"), &self.pid().to_string()])
            .status()
            .expect("running kill");
        assert!(status.success(), "kill -{signal} {}", self.name);
    }

    /// Sends SIGTERM and waits for a clean exit.
    pub fn terminate(mut self) -> std::process::ExitStatus {
        self.signal("TERM");
        let status = wait_exit(&mut self.child, Duration::from_secs(20)).unwrap_or_else(|| {
            panic!(
                "{} did not stop after SIGTERM:\n{}",
                self.name,
                self.log_text()
            )
        });
        std::mem::forget(self);
        status
    }

    /// SIGKILL, then reap.
    pub fn kill9(mut self) {
        self.signal("KILL");
        let _ = self.child.wait();
        std::mem::forget(self);
    }

    /// Waits for the process to exit by itself.
    pub fn wait(mut self, timeout: Duration) -> std::process::ExitStatus {
        let status = wait_exit(&mut self.child, timeout)
            .unwrap_or_else(|| panic!("{} did not exit:\n{}", self.name, self.log_text()));
        std::mem::forget(self);
        status
    }

    pub fn log_text(&self) -> String {
        std::fs::read_to_string(&self.log).unwrap_or_default()
    }

    pub fn is_running(&mut self) -> bool {
        matches!(self.child.try_wait(), Ok(None))
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn wait_exit(child: &mut Child, timeout: Duration) -> Option<std::process::ExitStatus> {
    let started = Instant::now();
    while started.elapsed() < timeout {
        if let Ok(Some(status)) = child.try_wait() {
            return Some(status);
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    None
}

/// One stats snapshot through `tap stats --once --json`, as a user would get it.
pub fn stats_once(endpoint: &str, run: &str) -> Option<ReplayStats> {
    let out = tap()
        .args([
            "stats",
            "--once",
            "--json",
            "--timeout",
            "3",
            "--run",
            run,
            "--connect",
            endpoint,
        ])
        .env("RUST_LOG", "error")
        .output()
        .expect("running tap stats");
    if !out.status.success() {
        return None;
    }
    serde_json::from_slice(&out.stdout).ok()
}

/// Polls the stats until `done` holds; panics with the last snapshot after `timeout`.
pub fn wait_stats(
    endpoint: &str,
    run: &str,
    timeout: Duration,
    what: &str,
    done: impl Fn(&ReplayStats) -> bool,
) -> ReplayStats {
    let started = Instant::now();
    let mut last = None;
    while started.elapsed() < timeout {
        if let Some(s) = stats_once(endpoint, run) {
            if done(&s) {
                return s;
            }
            last = Some(s);
        }
        std::thread::sleep(Duration::from_millis(200));
    }
    panic!("timed out waiting for {what}; last stats: {last:#?}");
}

/// The number after ` field=` on the first log line that contains `marker` and has it
/// (tracing's `key=value` fields), e.g. `logged_number(log, "actor stopped", "episodes")`.
pub fn logged_number(log: &str, marker: &str, field: &str) -> Option<u64> {
    let key = format!(" {field}=");
    log.lines().filter(|l| l.contains(marker)).find_map(|l| {
        l.split(key.as_str())
            .nth(1)?
            .split_whitespace()
            .next()?
            .parse()
            .ok()
    })
}

/// Waits until the replay of `run` at `endpoint` publishes its stats.
pub fn wait_replay_up(endpoint: &str, run: &str) -> ReplayStats {
    wait_stats(endpoint, run, Duration::from_secs(30), "the replay", |_| {
        true
    })
}

/// Waits for a process that must exit by itself, and successfully, within `timeout`; its log.
pub fn exits_cleanly(process: Proc, timeout: Duration) -> String {
    let (name, log) = (process.name.clone(), process.log.clone());
    let status = process.wait(timeout);
    let text = std::fs::read_to_string(&log).unwrap_or_default();
    assert!(status.success(), "{name} failed:\n{text}");
    text
}

/// Starts a replay server on `endpoint` storing in `dir/replay`; `extra` flags replace the
/// test defaults of the same name (stats every 0.2 s, a checkpoint every 0.5 s).
pub fn start_replay(dir: &Path, endpoint: &str, run: &str, extra: &[&str]) -> Proc {
    let storage = dir.join("replay");
    let storage = storage.to_str().expect("utf-8 path");
    let mut args = vec![
        "replay", "--run", run, "--listen", endpoint, "--dir", storage,
    ];
    for (flag, value) in [("--stats-secs", "0.2"), ("--checkpoint-secs", "0.5")] {
        if !extra.contains(&flag) {
            args.extend([flag, value]);
        }
    }
    args.extend_from_slice(extra);
    Proc::spawn("replay", dir, &args)
}

/// A replay on `endpoint` storing in `dir/replay` and a test session beside it, once the replay
/// publishes its stats.
pub async fn ready_replay(
    dir: &Path,
    endpoint: &str,
    run: &str,
    extra: &[&str],
) -> (Proc, zenoh::Session) {
    let replay = start_replay(dir, endpoint, run, extra);
    let session = test_session(endpoint).await;
    wait_stats(endpoint, run, Duration::from_secs(30), "the replay", |_| {
        true
    });
    (replay, session)
}

/// Starts an actor.
pub fn start_actor(dir: &Path, endpoint: &str, run: &str, id: &str, extra: &[&str]) -> Proc {
    let mut args = vec!["actor", "--run", run, "--connect", endpoint, "--id", id];
    args.extend_from_slice(extra);
    Proc::spawn(id, dir, &args)
}

/// A zenoh peer session for the test process itself, on loopback.
pub async fn test_session(endpoint: &str) -> zenoh::Session {
    tap_proto::ZenohArgs::connect_to(endpoint)
        .open(tap_proto::net::MEMBER_MODE)
        .await
        .expect("opening a test session")
}

/// A put that waits for room rather than dropping (what a test's sender wants).
pub async fn put(session: &zenoh::Session, key: String, bytes: Vec<u8>) {
    session
        .put(key, bytes)
        .congestion_control(zenoh::qos::CongestionControl::Block)
        .await
        .expect("a put is accepted locally");
}

/// Queries `key` with a raw payload; whether the (first) answer is an error reply.
pub async fn query_is_refused(session: &zenoh::Session, key: &str, payload: &[u8]) -> bool {
    let replies = session
        .get(key)
        .payload(payload.to_vec())
        .timeout(Duration::from_secs(5))
        .await
        .expect("a query is accepted locally");
    let reply = replies.recv_async().await.expect("an answer");
    reply.result().is_err()
}
