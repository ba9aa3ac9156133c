//! The deployment of deploy/docker-compose.yml on real containers, and the faults of a real
//! cluster: an actor killed with SIGKILL mid-episode, the replay server stopped and restarted,
//! the learner killed and restarted by its restart policy, an actor cut off the network for 30 s,
//! and malformed messages on every topic. The image is built from the binary under test
//! (deploy/build-image.sh, which makes the Debian base image from Debian's packages when it
//! cannot be pulled); the stats are read from the host through the router's published port,
//! bound to 127.0.0.1.
//!
//! Last, the same deployment with deploy/docker-compose.secure.yml (mutual TLS, certificates from
//! deploy/make-tls.sh) and its replay in two shards (deploy/compose-shards.sh --tls 2): sessions
//! without a certificate of the deployment's CA are refused, the roles train through the access
//! rules, each shard stores the episodes of its actors and the learner samples both.
//!
//! Needs a Docker engine and Compose (v2 `docker compose` or v1 `docker-compose`); without one
//! it fails, unless `TAP_SKIP_CONTAINERS=1` says to skip it.

mod common;

use common::*;
use std::collections::BTreeMap;
use std::process::{Command, Output};
use std::time::{Duration, Instant};
use tap_proto::keys::RunKeys;
use tap_proto::{
    encode, fixtures, LearnerStatus, NamedTensor, ObsData, ReplayStats, Weights, ZenohArgs,
};

const RUN: &str = "it-compose";
const ROOT: &str = env!("CARGO_MANIFEST_DIR");

fn run(cmd: &mut Command) -> Output {
    let out = cmd
        .output()
        .unwrap_or_else(|e| panic!("running {cmd:?}: {e}"));
    assert!(
        out.status.success(),
        "{cmd:?} failed:\n{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

fn text(out: &Output) -> String {
    String::from_utf8_lossy(&out.stdout).trim().to_owned()
}

/// A Compose project of the repository's deploy/docker-compose.yml; `down -v` when dropped.
struct Project {
    name: String,
    /// Compose files in order: names under deploy/, or absolute paths.
    files: Vec<String>,
    compose: Vec<String>,
    env: Vec<(String, String)>,
    logs: std::path::PathBuf,
    /// The router's port, published on 127.0.0.1.
    port: u16,
}

impl Project {
    /// A project of `files` running `image` with the config overrides `sets`, its router on a
    /// free loopback port, its containers' logs saved under `logs` when it goes down.
    fn new(
        name: String,
        files: Vec<String>,
        compose: &[String],
        (image, sets): (&str, &str),
        logs: std::path::PathBuf,
    ) -> Self {
        let port = free_port();
        std::fs::create_dir_all(&logs).unwrap();
        Project {
            name,
            files,
            compose: compose.to_vec(),
            env: vec![
                ("TAP_IMAGE".into(), image.into()),
                ("TAP_PORT".into(), port.to_string()),
                ("TAP_BIND".into(), "127.0.0.1".into()),
                ("TAP_SET".into(), sets.into()),
                ("TAP_LEARNER_THREADS".into(), "1".into()),
            ],
            logs,
            port,
        }
    }

    fn endpoint(&self) -> String {
        format!("tcp/127.0.0.1:{}", self.port)
    }

    fn cmd(&self, args: &[&str]) -> Command {
        let mut cmd = Command::new(&self.compose[0]);
        cmd.args(&self.compose[1..]).args(["-p", &self.name]);
        for file in &self.files {
            cmd.args(["-f", &compose_file(file)]);
        }
        cmd.args(args)
            .envs(self.env.iter().map(|(k, v)| (k.as_str(), v.as_str())));
        cmd
    }

    fn compose(&self, args: &[&str]) -> Output {
        run(&mut self.cmd(args))
    }

    /// Container ids of a service.
    fn ids(&self, service: &str) -> Vec<String> {
        text(&self.compose(&["ps", "-q", service]))
            .lines()
            .map(str::to_owned)
            .collect()
    }

    fn logs(&self, service: &str) -> String {
        let out = self.cmd(&["logs", "--no-color", service]).output();
        out.map(|o| {
            String::from_utf8_lossy(&o.stdout).into_owned() + &String::from_utf8_lossy(&o.stderr)
        })
        .unwrap_or_default()
    }
}

impl Drop for Project {
    fn drop(&mut self) {
        for service in [
            "router",
            "replay",
            "replay-1",
            "learner",
            "evaluator",
            "actor",
        ] {
            let _ = std::fs::write(self.logs.join(format!("{service}.log")), self.logs(service));
        }
        let _ = self.cmd(&["down", "-v", "--timeout", "5"]).output();
        let remote = format!("{}-remote", self.name);
        let _ = Command::new("docker")
            .args(["network", "rm", &remote])
            .output();
    }
}

/// A docker command run when dropped (removing what a step created, even when it fails).
struct Cleanup(Vec<String>);

impl Drop for Cleanup {
    fn drop(&mut self) {
        let _ = Command::new("docker").args(&self.0).output();
    }
}

fn docker(args: &[&str]) -> Output {
    run(Command::new("docker").args(args))
}

fn inspect(id: &str, format: &str) -> String {
    text(&docker(&["inspect", "-f", format, id]))
}

/// The hostname of a container: the actor id it publishes under (`<hostname>-<pid>`).
fn hostname(id: &str) -> String {
    inspect(id, "{{.Config.Hostname}}")
}

/// SIGKILL to the `tap` process inside a container, from the host: a crash, not a `docker
/// stop`, so the restart policy applies.
fn crash(id: &str) {
    let init = inspect(id, "{{.State.Pid}}");
    let children = text(&run(Command::new("pgrep").args(["-P", &init])));
    for pid in children.lines() {
        run(Command::new("kill").args(["-KILL", pid]));
    }
}

fn compose_command() -> Option<Vec<String>> {
    let works = |args: &[&str]| {
        Command::new(args[0])
            .args(&args[1..])
            .output()
            .is_ok_and(|o| o.status.success())
    };
    if works(&["docker", "compose", "version"]) {
        Some(vec!["docker".into(), "compose".into()])
    } else if works(&["docker-compose", "version"]) {
        Some(vec!["docker-compose".into()])
    } else {
        None
    }
}

/// The Compose command; `None` (skip the test) without one when `TAP_SKIP_CONTAINERS=1` says
/// so, a failure otherwise.
fn compose_or_skip() -> Option<Vec<String>> {
    let compose = compose_command();
    if compose.is_none() {
        if std::env::var("TAP_SKIP_CONTAINERS").as_deref() == Ok("1") {
            eprintln!("skipped: no Docker Compose and TAP_SKIP_CONTAINERS=1");
        } else {
            panic!(
                "the container tests need Docker and Compose (set TAP_SKIP_CONTAINERS=1 to skip)"
            );
        }
    }
    compose
}

struct Observer {
    endpoint: String,
    session: zenoh::Session,
    keys: RunKeys,
}

impl Observer {
    /// The replay's stats, summed over its shards when it has several.
    async fn stats(&self) -> Option<ReplayStats> {
        let shards: Vec<ReplayStats> = self.shards().await.into_iter().map(|(_, s)| s).collect();
        (!shards.is_empty()).then(|| ReplayStats::sum(&shards))
    }

    /// Each shard's stats, by key.
    async fn shards(&self) -> Vec<(String, ReplayStats)> {
        tap_proto::client::stats_all(&self.session, &self.keys, Duration::from_secs(2))
            .await
            .unwrap_or_default()
    }

    async fn learner(&self) -> Option<LearnerStatus> {
        let sub = self
            .session
            .declare_subscriber(self.keys.learner_status())
            .await
            .ok()?;
        let sample = tokio::time::timeout(Duration::from_secs(5), sub.recv_async())
            .await
            .ok()?
            .ok()?;
        serde_json::from_slice(&sample.payload().to_bytes()).ok()
    }

    /// Polls until `done` holds for the stats and the learner's status.
    async fn wait(
        &self,
        what: &str,
        timeout: Duration,
        done: impl Fn(&ReplayStats, Option<&LearnerStatus>) -> bool,
    ) -> (ReplayStats, Option<LearnerStatus>) {
        let started = Instant::now();
        let mut last = None;
        while started.elapsed() < timeout {
            if let Some(stats) = self.stats().await {
                let learner = self.learner().await;
                if done(&stats, learner.as_ref()) {
                    return (stats, learner);
                }
                last = Some((stats, learner));
            } else {
                tokio::time::sleep(Duration::from_millis(500)).await;
            }
        }
        panic!(
            "timed out waiting for {what} (via {}); last: {last:#?}",
            self.endpoint
        );
    }
}

fn actor_stats<'a>(
    stats: &'a ReplayStats,
    host: &str,
) -> Option<(&'a String, &'a tap_proto::ActorStats)> {
    stats
        .actors
        .iter()
        .find(|(id, _)| id.starts_with(&format!("{host}-")))
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn compose_deployment_survives_faults() {
    let Some(compose) = compose_or_skip() else {
        return;
    };
    let image = "tap:it";
    run(Command::new("bash").args([
        &format!("{ROOT}/deploy/build-image.sh"),
        "--binary",
        env!("CARGO_BIN_EXE_tap"),
        "--tag",
        image,
    ]));
    let logs = tempfile::tempdir().unwrap();
    let sets = [
        format!("run.name={RUN}"),
        "run.device=\"cpu\"".into(),
        "task.learning_starts=400".into(),
        "network.width=16".into(),
        "network.layers=1".into(),
        "network.heads=2".into(),
        "network.mlp_width=16".into(),
        "agent.weights_every=10".into(),
        "agent.checkpoint_every=20".into(),
        "eval.episodes=16".into(),
        "eval.every_s=5.0".into(),
    ]
    .join(";");
    let project = Project::new(
        format!("tapit{}", std::process::id()),
        vec!["docker-compose.yml".into()],
        &compose,
        (image, &sets),
        logs.path().to_owned(),
    );
    project.compose(&["up", "-d", "--scale", "actor=2"]);
    let endpoint = project.endpoint();
    let observer = Observer {
        session: test_session(&endpoint).await,
        endpoint: endpoint.clone(),
        keys: RunKeys::new(RUN).unwrap(),
    };
    let step_limit = 16u64;

    // Up: two actors publish, the learner trains and its weights reach the actors.
    let (stats, learner) = observer
        .wait(
            "two actors and a training learner",
            Duration::from_secs(300),
            |s, l| {
                s.actors
                    .values()
                    .filter(|a| a.alive && a.last_policy_version > 0)
                    .count()
                    == 2
                    && l.is_some_and(|l| l.updates > 0)
            },
        )
        .await;
    eprintln!(
        "up: {} episodes, learner {learner:?}",
        stats.episodes_stored
    );

    // 0. An actor on "another host": its own network, reaching only the router's address, started
    //    with the documented one-line `docker run`; it joins, shows in the stats, and leaves
    //    cleanly when stopped.
    let remote_net = format!("{}-remote", project.name);
    docker(&["network", "create", &remote_net]);
    let router = project.ids("router").pop().expect("a router container");
    docker(&["network", "connect", &remote_net, &router]);
    let router_ip = inspect(
        &router,
        &format!("{{{{(index .NetworkSettings.Networks \"{remote_net}\").IPAddress}}}}"),
    );
    let set_env = format!("TAP_SET={sets}");
    let remote = text(&docker(&[
        "run",
        "-d",
        "--network",
        &remote_net,
        "-e",
        &format!("TAP_CONNECT=tcp/{router_ip}:7447"),
        "-e",
        &set_env,
        image,
        "actor",
        "--envs",
        "2",
    ]));
    let _remote = Cleanup(vec!["rm".into(), "-f".into(), remote.clone()]);
    let remote_host = hostname(&remote);
    observer
        .wait(
            "the remote actor to join",
            Duration::from_secs(120),
            |s, _| actor_stats(s, &remote_host).is_some_and(|(_, a)| a.alive && a.episodes > 0),
        )
        .await;
    docker(&["stop", "--time", "20", &remote]);
    assert_eq!(
        inspect(&remote, "{{.State.ExitCode}}"),
        "0",
        "the remote actor did not stop cleanly"
    );
    observer
        .wait(
            "the remote actor to leave",
            Duration::from_secs(30),
            |s, _| actor_stats(s, &remote_host).is_some_and(|(_, a)| !a.alive),
        )
        .await;

    // 1. kill -9 an actor mid-episode: it leaves (liveliness), no partial episode is stored,
    //    the other actor and the learner go on.
    let actors = project.ids("actor");
    assert_eq!(actors.len(), 2);
    let (victim, survivor) = (&actors[0], &actors[1]);
    let (victim_host, survivor_host) = (hostname(victim), hostname(survivor));
    docker(&["kill", "-s", "KILL", victim]);
    let (stats, learner_at_kill) = observer
        .wait(
            "the killed actor to leave",
            Duration::from_secs(60),
            |s, _| actor_stats(s, &victim_host).is_some_and(|(_, a)| !a.alive),
        )
        .await;
    let (_, killed) = actor_stats(&stats, &victim_host).unwrap();
    assert_eq!(
        killed.transitions,
        killed.episodes * step_limit,
        "a partial episode of the killed actor was stored: {killed:?}"
    );
    let survivor_before = actor_stats(&stats, &survivor_host).map_or(0, |(_, a)| a.episodes);
    let updates_before = learner_at_kill.map_or(0, |l| l.updates);
    observer
        .wait(
            "training to go on without the killed actor",
            Duration::from_secs(120),
            |s, l| {
                actor_stats(s, &survivor_host).is_some_and(|(_, a)| a.episodes > survivor_before)
                    && l.is_some_and(|l| l.updates > updates_before)
            },
        )
        .await;
    assert_eq!(stats.rejected_total, 0, "{:?}", stats.rejected);

    // 2. Stop and restart the replay server: everything stored before is back from its
    //    checkpoint; actors and learner reconnect by themselves.
    let before = observer.stats().await.expect("stats");
    project.compose(&["stop", "replay"]);
    project.compose(&["start", "replay"]);
    let (after, _) = observer
        .wait(
            "the restarted replay to restore",
            Duration::from_secs(120),
            |s, _| s.uptime_s < 60.0 && s.storage.restored_episodes > 0,
        )
        .await;
    assert!(
        after.episodes_inserted >= before.episodes_inserted
            && after.storage.restored_episodes >= before.episodes_stored,
        "episodes lost across the restart: before {before:#?}\nafter {after:#?}"
    );
    let restored = after.episodes_inserted;
    let updates_restart = observer.learner().await.map_or(0, |l| l.updates);
    observer
        .wait(
            "actors and learner to reconnect to the replay",
            Duration::from_secs(120),
            |s, l| {
                actor_stats(s, &survivor_host).is_some_and(|(_, a)| a.alive)
                    && s.episodes_inserted > restored
                    && s.episodes_sampled > 0
                    && l.is_some_and(|l| l.updates > updates_restart)
            },
        )
        .await;

    // 3. Kill the learner (SIGKILL inside its container): the restart policy brings it back, it
    //    resumes from its last checkpoint, the actors act on the last weights meanwhile and
    //    switch to the new versions.
    let learner_id = project.ids("learner").pop().expect("a learner container");
    let status = observer.learner().await.expect("learner status");
    let version_at_kill = actor_stats(&observer.stats().await.unwrap(), &survivor_host)
        .map_or(0, |(_, a)| a.last_policy_version);
    crash(&learner_id);
    let restarted = Instant::now();
    let down = observer.stats().await.expect("stats");
    let (s, l) = observer
        .wait(
            "the learner to come back",
            Duration::from_secs(180),
            |_, l| l.is_some_and(|l| l.weights_version > status.weights_version),
        )
        .await;
    let l = l.unwrap();
    let log = project.logs("learner");
    // Where it resumed: at most one checkpoint period (20 updates, the test's setting) before
    // where it was killed, and not from scratch.
    let resumed_at = logged_number(&log, "resumed from checkpoint", "updates")
        .unwrap_or_else(|| panic!("the learner did not resume:\n{log}"));
    assert!(
        resumed_at > 0 && resumed_at + 20 >= status.updates && resumed_at <= l.updates,
        "killed at {} updates, resumed at {resumed_at}, back at {}",
        status.updates,
        l.updates
    );
    assert!(
        inspect(&learner_id, "{{.RestartCount}}") != "0",
        "the learner container was not restarted"
    );
    eprintln!(
        "learner: killed at {} updates (weights v{}), back at {} updates after {:.1} s; actors \
         inserted {} episodes meanwhile",
        status.updates,
        status.weights_version,
        l.updates,
        restarted.elapsed().as_secs_f64(),
        s.episodes_inserted - down.episodes_inserted
    );
    observer
        .wait(
            "the actors to switch to the new weights",
            Duration::from_secs(120),
            |s, _| {
                actor_stats(s, &survivor_host)
                    .is_some_and(|(_, a)| a.last_policy_version > version_at_kill)
            },
        )
        .await;

    // 4. Cut an actor off the network for 30 s and restore it: it reconnects and publishes
    //    again, including what it held meanwhile.
    let network = format!("{}_default", project.name);
    let before = observer.stats().await.unwrap();
    let (_, held) = actor_stats(&before, &survivor_host).unwrap();
    let held_episodes = held.episodes;
    docker(&["network", "disconnect", &network, survivor]);
    tokio::time::sleep(Duration::from_secs(30)).await;
    let during = observer.stats().await.unwrap();
    docker(&["network", "connect", "--alias", "actor", &network, survivor]);
    let reconnected = Instant::now();
    let (after, _) = observer
        .wait(
            "the cut-off actor to publish again",
            Duration::from_secs(120),
            |s, _| {
                actor_stats(s, &survivor_host)
                    .is_some_and(|(_, a)| a.alive && a.episodes > held_episodes + 8)
            },
        )
        .await;
    let during_count = actor_stats(&during, &survivor_host).map_or(0, |(_, a)| a.episodes);
    eprintln!(
        "network cut: {} episodes before, {} at the end of the 30 s cut (alive: {:?}), {} {:.1} s \
         after reconnecting",
        held_episodes,
        during_count,
        actor_stats(&during, &survivor_host).map(|(_, a)| a.alive),
        actor_stats(&after, &survivor_host).map_or(0, |(_, a)| a.episodes),
        reconnected.elapsed().as_secs_f64()
    );

    // 5. Malformed, wrong-version, oversize and NaN-carrying messages on every topic, sent
    //    from the host through the router: rejected and counted, no container goes down.
    let session = &observer.session;
    let keys = &observer.keys;
    let before = observer.stats().await.unwrap();
    let good = fixtures::episode("intruder", 0, 16);
    let mut wrong_version = encode(&good);
    wrong_version[4] ^= 0x7f;
    let mut nan = good.clone();
    if let ObsData::F32(v) = &mut nan.observations[0].data {
        v[3] = f32::NAN;
    }
    let learner_rejected = observer.learner().await.map_or(0, |l| l.rejected);
    let episodes = keys.episodes("intruder");
    put(session, episodes.clone(), b"\x00\x01garbage".to_vec()).await;
    put(session, episodes.clone(), wrong_version).await;
    put(session, episodes.clone(), encode(&nan)).await;
    put(session, episodes.clone(), vec![0u8; (64 << 20) + 1]).await;
    let nan_weights = Weights {
        version: u64::MAX / 2,
        architecture: "tap".into(),
        tensors: vec![NamedTensor {
            name: "w".into(),
            shape: vec![2],
            data: vec![1.0, f32::NAN],
        }],
    };
    put(session, keys.weights(), encode(&nan_weights)).await;
    put(session, keys.weights(), b"junk".to_vec()).await;
    for key in [keys.eval(), keys.learner_status(), keys.stats()] {
        put(session, key, b"{\"not\": \"this\"}".to_vec()).await;
    }
    for key in [keys.sample(), keys.admit()] {
        assert!(
            query_is_refused(session, &key, b"not a request").await,
            "{key}: a malformed request was accepted"
        );
    }
    let (after, _) = observer
        .wait(
            "the rejections to be counted",
            Duration::from_secs(30),
            // The replay's own: four episodes and two requests; the learner's: the report
            // on the eval topic. (Junk on the status and stats topics reaches only observers,
            // this one included, which skip what does not parse.)
            |s, l| {
                s.rejected_total >= before.rejected_total + 6
                    && l.is_some_and(|l| l.rejected > learner_rejected)
            },
        )
        .await;
    let diff = |reason: &str| {
        after.rejected.get(reason).copied().unwrap_or(0)
            - before.rejected.get(reason).copied().unwrap_or(0)
    };
    assert!(
        diff("wrong_version") == 1 && diff("oversize") == 1 && diff("invalid") >= 1,
        "rejections: before {:?}, after {:?}",
        before.rejected,
        after.rejected
    );
    assert!(!after.actors.contains_key("intruder"));
    // The actors go on acting on the learner's weights (not the NaN ones).
    let version = actor_stats(&after, &survivor_host).map_or(0, |(_, a)| a.last_policy_version);
    observer
        .wait(
            "the actors to go on after bad weights",
            Duration::from_secs(60),
            |s, _| {
                actor_stats(s, &survivor_host).is_some_and(|(_, a)| {
                    a.last_policy_version > version && a.last_policy_version < u64::MAX / 2
                })
            },
        )
        .await;

    // What the cut cost: the actor's own count of published episodes against the replay's.
    docker(&["stop", "--time", "20", survivor]);
    let log = text(&docker(&["logs", survivor]))
        + &String::from_utf8_lossy(&docker(&["logs", survivor]).stderr);
    let published = logged_number(&log, "actor stopped", "episodes")
        .unwrap_or_else(|| panic!("no final count in the actor's log:\n{log}"));
    let (final_stats, _) = observer
        .wait(
            "the stopped actor to be gone",
            Duration::from_secs(30),
            |s, _| actor_stats(s, &survivor_host).is_some_and(|(_, a)| !a.alive),
        )
        .await;
    let stored = actor_stats(&final_stats, &survivor_host).map_or(0, |(_, a)| a.episodes);
    // Published means acknowledged: nothing sent across the cut and the replay's restart is
    // missing, and nothing resent is stored twice.
    assert!(published > 0, "the actor published nothing:\n{log}");
    assert_eq!(
        stored, published,
        "actor {survivor_host}: published {published} episodes, the replay stored {stored}"
    );
    let gaps = actor_stats(&final_stats, &survivor_host).map_or(0, |(_, a)| a.seq_gaps);
    assert_eq!(gaps, 0, "episodes missing from {survivor_host}'s sequence");

    // 6. Every container is still up, none restarted but the crashed learner.
    let mut restarts = BTreeMap::new();
    for service in ["router", "replay", "evaluator", "actor"] {
        for id in project.ids(service) {
            if id == *victim || id == *survivor {
                continue;
            }
            assert_eq!(
                inspect(&id, "{{.State.Running}}"),
                "true",
                "{service} is down"
            );
            restarts.insert(
                format!("{service} {id:.12}"),
                inspect(&id, "{{.RestartCount}}"),
            );
        }
    }
    assert!(
        restarts.values().all(|r| r == "0"),
        "restarts: {restarts:?}"
    );
    let _ = observer.session.close().await;
    drop(project);

    // 7. The same deployment over mutual TLS, its replay in two shards: sessions without the
    //    CA's certificate are refused; the roles train through the access rules with their
    //    certificates (the actors sharing the pool's); each shard stores its actors' episodes.
    let tap = env!("CARGO_BIN_EXE_tap");
    let tls_dir = logs.path().join("tls");
    run(Command::new("bash")
        .arg(format!("{ROOT}/deploy/make-tls.sh"))
        .args(["--dir", tls_dir.to_str().unwrap()])
        .env("TAP_BIN", tap));
    let shards_file = logs.path().join("docker-compose.shards.yml");
    let shards_yml =
        run(Command::new("bash").args([&format!("{ROOT}/deploy/compose-shards.sh"), "--tls", "2"]));
    std::fs::write(&shards_file, &shards_yml.stdout).unwrap();
    let mut secure = Project::new(
        format!("tapsec{}", std::process::id()),
        vec![
            "docker-compose.yml".into(),
            "docker-compose.secure.yml".into(),
            shards_file.display().to_string(),
        ],
        &compose,
        (image, &sets),
        logs.path().join("secure"),
    );
    secure
        .env
        .push(("TAP_TLS_DIR".into(), tls_dir.display().to_string()));
    secure.compose(&["up", "-d", "--scale", "actor=3"]);
    let endpoint = format!("tls/127.0.0.1:{}", secure.port);
    let tls = |name: &str, args: &mut ZenohArgs| {
        args.tls_ca = Some(tls_dir.join("ca.pem"));
        args.tls_cert = Some(tls_dir.join(format!("{name}.pem")));
        args.tls_key = Some(tls_dir.join(format!("{name}.key")));
    };
    let mut args = ZenohArgs::connect_to(&endpoint);
    tls("observer", &mut args);
    let observer = Observer {
        session: args
            .open(tap_proto::net::MEMBER_MODE)
            .await
            .expect("the observer's session"),
        endpoint: endpoint.clone(),
        keys: RunKeys::new(RUN).unwrap(),
    };
    let (stats, learner) = observer
        .wait(
            "training over TLS with two shards",
            Duration::from_secs(300),
            |s, l| {
                s.actors
                    .values()
                    .filter(|a| a.alive && a.last_policy_version > 0)
                    .count()
                    == 3
                    && l.is_some_and(|l| l.updates > 0)
            },
        )
        .await;
    eprintln!(
        "secure: {} episodes over the shards, learner {learner:?}",
        stats.episodes_stored
    );
    // Each shard stores the episodes of the actors whose ids hash to it, and only those (it
    // lists every live actor, from their liveliness tokens). A shard busy with a batch may miss
    // one stats query's 2 s: ask until both have answered together. An episode lost on the way
    // is sent again a second after a later one is acknowledged (`tap_actor::delivery`), so a
    // gap may show for that long (once here, 8 episodes of one actor at start-up): ask until
    // none is left, and fail on one that stays.
    let started = Instant::now();
    let shards = loop {
        let shards = observer.shards().await;
        let whole = shards
            .iter()
            .all(|(_, s)| s.actors.values().all(|a| a.seq_gaps == 0));
        if (shards.len() == 2 && whole) || started.elapsed() > Duration::from_secs(60) {
            break shards;
        }
        tokio::time::sleep(Duration::from_millis(500)).await;
    };
    assert_eq!(shards.len(), 2, "{shards:#?}");
    // Three actors over two shards: unless all three hash to one, both shards store episodes.
    let hashed: std::collections::BTreeSet<_> = stats
        .actors
        .keys()
        .map(|id| tap_proto::keys::Shard::of_actor(id, 2))
        .collect();
    for (key, shard_stats) in &shards {
        let shard: tap_proto::keys::Shard = shard_stats
            .shard
            .as_deref()
            .unwrap_or_else(|| panic!("{key} does not say its shard"))
            .parse()
            .unwrap();
        for (id, actor) in &shard_stats.actors {
            if tap_proto::keys::Shard::of_actor(id, 2) != shard {
                assert_eq!(actor.episodes, 0, "{key} stores episodes of {id}");
            }
            assert_eq!(
                actor.seq_gaps, 0,
                "{key}: gaps in {id}'s episodes after 60 s: {actor:?}"
            );
        }
        assert_eq!(
            shard_stats.rejected_total, 0,
            "{key}: {:?}",
            shard_stats.rejected
        );
        assert_eq!(
            shard_stats.episodes_stored > 0,
            hashed.contains(&shard),
            "{key}: {} episodes; shards with actors: {hashed:?}",
            shard_stats.episodes_stored
        );
    }
    // No certificate, another CA's, or plain TCP: refused at the handshake.
    let refused = |mut args: ZenohArgs| {
        args.cfg.push("connect/timeout_ms:3000".into());
        args.cfg.push("connect/exit_on_failure:true".into());
        args
    };
    let plain = refused(ZenohArgs::connect_to(&format!(
        "tcp/127.0.0.1:{}",
        secure.port
    )));
    assert!(
        plain.open(tap_proto::net::MEMBER_MODE).await.is_err(),
        "a plain TCP session reached the TLS router"
    );
    let other_ca = tempfile::tempdir().unwrap();
    run(Command::new(tap).args([
        "deploy",
        "tls",
        "--out",
        other_ca.path().to_str().unwrap(),
        "--actor-pool",
    ]));
    let mut forged = refused(ZenohArgs::connect_to(&endpoint));
    tls("observer", &mut forged);
    forged.tls_cert = Some(other_ca.path().join("observer.pem"));
    forged.tls_key = Some(other_ca.path().join("observer.key"));
    assert!(
        forged.open(tap_proto::net::MEMBER_MODE).await.is_err(),
        "a certificate of another CA reached the TLS router"
    );
    let _ = observer.session.close().await;
}

#[test]
fn the_shards_override_splits_the_replay_for_every_role() {
    let Some(compose) = compose_or_skip() else {
        return;
    };
    let script = format!("{ROOT}/deploy/compose-shards.sh");
    for bad in ["1", "x", "257"] {
        let out = Command::new("bash").args([&script, bad]).output().unwrap();
        assert_eq!(out.status.code(), Some(2), "N = {bad}");
    }
    let out = Command::new("bash").args([&script, "3"]).output().unwrap();
    assert!(out.status.success());
    let dir = tempfile::tempdir().unwrap();
    let shards = dir.path().join("docker-compose.shards.yml");
    std::fs::write(&shards, &out.stdout).unwrap();
    let base = format!("{ROOT}/deploy/docker-compose.yml");
    let out = Command::new(&compose[0])
        .args(&compose[1..])
        .args(["-f", &base, "-f", shards.to_str().unwrap(), "config"])
        .env("TAP_SET", "run.name=sharded")
        .output()
        .unwrap();
    assert_success(&out);
    let config = String::from_utf8_lossy(&out.stdout);
    // One service per shard, each told its shard; every role told the split, the user's own
    // overrides kept after it.
    for (service, shard) in [("replay", "0/3"), ("replay-1", "1/3"), ("replay-2", "2/3")] {
        let block = service_block(&config, service);
        assert!(
            block.contains(&format!("TAP_SHARD: {shard}")),
            "{service}:\n{block}"
        );
    }
    assert_eq!(
        config
            .matches("TAP_SET: replay.shards=3;run.name=sharded")
            .count(),
        6,
        "every role but the router:\n{config}"
    );
}

/// A compose file named under deploy/, or an absolute path.
fn compose_file(file: &str) -> String {
    if file.starts_with('/') {
        file.to_owned()
    } else {
        format!("{ROOT}/deploy/{file}")
    }
}

/// `docker compose config` of the base file and `overrides` (names under deploy/ or paths).
fn compose_config(compose: &[String], overrides: &[&str]) -> String {
    let mut cmd = Command::new(&compose[0]);
    cmd.args(&compose[1..])
        .args(["-f", &format!("{ROOT}/deploy/docker-compose.yml")]);
    for file in overrides {
        cmd.args(["-f", &compose_file(file)]);
    }
    let out = cmd.arg("config").output().unwrap();
    assert_success(&out);
    String::from_utf8_lossy(&out.stdout).into_owned()
}

/// The block of `service` in a `docker compose config` output.
fn service_block(config: &str, service: &str) -> String {
    let block = config
        .split(&format!("\n  {service}:\n"))
        .nth(1)
        .unwrap_or_else(|| panic!("no service {service}:\n{config}"));
    // Up to the next service (the next line indented by two spaces only).
    block
        .lines()
        .take_while(|l| !l.starts_with("  ") || l.starts_with("   "))
        .collect::<Vec<_>>()
        .join("\n")
}

#[test]
fn the_secure_overrides_give_every_role_its_identity() {
    let Some(compose) = compose_or_skip() else {
        return;
    };
    // TLS, with a sharded replay: every role connects over TLS with its own certificate, the
    // actors with the pool's, the added shard with the replay's.
    let dir = tempfile::tempdir().unwrap();
    let shards = dir.path().join("docker-compose.shards.yml");
    let out = Command::new("bash")
        .args([&format!("{ROOT}/deploy/compose-shards.sh"), "--tls", "2"])
        .output()
        .unwrap();
    assert_success(&out);
    std::fs::write(&shards, &out.stdout).unwrap();
    let config = compose_config(
        &compose,
        &["docker-compose.secure.yml", shards.to_str().unwrap()],
    );
    assert!(
        service_block(&config, "router").contains("/run/secrets/router-tls.json5"),
        "{config}"
    );
    for (service, cert) in [
        ("replay", "replay"),
        ("replay-1", "replay"),
        ("learner", "learner"),
        ("evaluator", "evaluator"),
        ("actor", "actor-pool"),
    ] {
        let block = service_block(&config, service);
        for line in [
            "TAP_CONNECT: tls/router:7447".to_owned(),
            format!("TAP_TLS_CERT: /run/secrets/{cert}.pem"),
            format!("TAP_TLS_KEY: /run/secrets/{cert}.key"),
            format!("source: {cert}.key"),
        ] {
            assert!(block.contains(&line), "{service} lacks {line}:\n{block}");
        }
    }
    assert!(
        !config.contains("ca.key"),
        "the CA's key is mounted:\n{config}"
    );
    // Passwords: the router reads the dictionary, each role its own password.
    let config = compose_config(&compose, &["docker-compose.passwords.yml"]);
    assert!(service_block(&config, "router").contains("dictionary_file"));
    for role in ["replay", "learner", "evaluator", "actor"] {
        let block = service_block(&config, role);
        assert!(
            block.contains(&format!("TAP_ZENOH_USER: {role}"))
                && block.contains(&format!("TAP_ZENOH_PASSWORD_FILE: /run/secrets/tap_{role}")),
            "{role}:\n{block}"
        );
    }
}
