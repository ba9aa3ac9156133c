//! Mutual TLS with per-process identity, with real processes on loopback: `tap deploy tls`'s
//! certificates get in and nothing else does, an actor publishes under its own id only, and the
//! bytes on the wire are not plaintext (a relay in the test records them); a replay in shards and
//! actors sharing the pool's certificate work through the same rules.

mod common;

use common::*;
use std::io::{Read, Write};
use std::net::{TcpListener, TcpStream};
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use tap_proto::keys::RunKeys;
use tap_proto::{encode, fixtures, ZenohArgs};

const RUN: &str = "it-tls";

/// A TCP relay from a loopback port to `upstream` that keeps every byte it forwards.
struct Relay {
    port: u16,
    seen: Arc<Mutex<Vec<u8>>>,
}

impl Relay {
    fn to(upstream: u16) -> Relay {
        let listener = TcpListener::bind("127.0.0.1:0").expect("binding the relay");
        let port = listener.local_addr().unwrap().port();
        let seen = Arc::new(Mutex::new(Vec::new()));
        let record = seen.clone();
        std::thread::spawn(move || {
            for client in listener.incoming().flatten() {
                let Ok(server) = TcpStream::connect(("127.0.0.1", upstream)) else {
                    continue;
                };
                for (mut from, mut to) in [
                    (client.try_clone().unwrap(), server.try_clone().unwrap()),
                    (server, client),
                ] {
                    let record = record.clone();
                    std::thread::spawn(move || {
                        let mut buf = [0u8; 16384];
                        while let Ok(n) = from.read(&mut buf) {
                            if n == 0 || to.write_all(&buf[..n]).is_err() {
                                break;
                            }
                            record.lock().unwrap().extend_from_slice(&buf[..n]);
                        }
                        let _ = to.shutdown(std::net::Shutdown::Both);
                    });
                }
            }
        });
        Relay { port, seen }
    }

    fn saw(&self, text: &str) -> bool {
        let seen = self.seen.lock().unwrap();
        seen.windows(text.len()).any(|w| w == text.as_bytes())
    }

    fn bytes(&self) -> usize {
        self.seen.lock().unwrap().len()
    }
}

fn deploy(dir: &Path, actors: &str) -> PathBuf {
    deploy_with(dir, actors, &[])
}

fn deploy_with(dir: &Path, actors: &str, extra: &[&str]) -> PathBuf {
    let out = dir.to_path_buf();
    let status = tap()
        .args(["deploy", "tls", "--out"])
        .arg(&out)
        .args(extra)
        .args([
            "--actor",
            actors,
            "--router-name",
            "127.0.0.1",
            "--days",
            "2",
        ])
        .env("RUST_LOG", "error")
        .status()
        .expect("running tap deploy tls");
    assert!(status.success());
    out
}

/// `--tls-*` flags for the process whose certificate is `name` in `certs`, trusting `ca`.
fn tls_flags(ca: &Path, certs: &Path, name: &str) -> Vec<String> {
    vec![
        "--tls-ca".into(),
        ca.join("ca.pem").display().to_string(),
        "--tls-cert".into(),
        certs.join(format!("{name}.pem")).display().to_string(),
        "--tls-key".into(),
        certs.join(format!("{name}.key")).display().to_string(),
    ]
}

/// `tap stats --once` with `flags`: the stats, or what it said on stderr.
fn stats_as(endpoint: &str, flags: &[String]) -> Result<tap_proto::ReplayStats, String> {
    let out = tap()
        .args(["stats", "--once", "--json", "--timeout", "4", "--run", RUN])
        .args(["--connect", endpoint])
        .args(flags)
        .env("RUST_LOG", "error")
        .output()
        .expect("running tap stats");
    let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
    if !out.status.success() {
        return Err(stderr);
    }
    serde_json::from_slice(&out.stdout).map_err(|e| format!("{e}: {stderr}"))
}

/// Whether the router refused the session (rather than the session opening and finding
/// nothing): the TLS handshake fails, so zenoh cannot connect at all.
fn refused(result: Result<tap_proto::ReplayStats, String>) -> bool {
    matches!(result, Err(e) if e.contains("opening the zenoh session"))
}

/// A router with the deployment's TLS configuration on a free loopback port: the process, the
/// port and its endpoint.
fn tls_router(dir: &Path, certs: &Path) -> (Proc, u16, String) {
    let port = free_port();
    let endpoint = format!("tls/127.0.0.1:{port}");
    let config = certs.join("router-tls.json5");
    let router = Proc::spawn(
        "router",
        dir,
        &[
            "router",
            "--zenoh-config",
            config.to_str().unwrap(),
            "--listen",
            &endpoint,
        ],
    );
    (router, port, endpoint)
}

/// A replay with the deployment's replay certificate, storing in `dir/<name>`, with `extra`
/// arguments.
fn tls_replay(dir: &Path, certs: &Path, endpoint: &str, name: &str, extra: &[&str]) -> Proc {
    let storage = dir.join(name);
    let mut args = vec![
        "replay",
        "--run",
        RUN,
        "--connect",
        endpoint,
        "--dir",
        storage.to_str().unwrap(),
        "--stats-secs",
        "0.2",
    ];
    args.extend_from_slice(extra);
    spawn_with(name, dir, &args, &tls_flags(certs, certs, "replay"))
}

fn spawn_with(name: &str, dir: &Path, args: &[&str], flags: &[String]) -> Proc {
    let mut all: Vec<&str> = args.to_vec();
    all.extend(flags.iter().map(String::as_str));
    Proc::spawn(name, dir, &all)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn mutual_tls_admits_the_deployment_and_binds_each_actor_to_its_key() {
    let dir = tempfile::tempdir().unwrap();
    let certs = deploy(&dir.path().join("tls"), "a1,a2");
    let other = deploy(&dir.path().join("other-ca"), "a1");
    let (_router, port, endpoint) = tls_router(dir.path(), &certs);
    let _replay = tls_replay(dir.path(), &certs, &endpoint, "replay", &[]);
    let observer = tls_flags(&certs, &certs, "observer");
    let started = Instant::now();
    while stats_as(&endpoint, &observer).is_err() {
        assert!(
            started.elapsed() < Duration::from_secs(60),
            "no stats over TLS"
        );
        std::thread::sleep(Duration::from_millis(300));
    }

    // An actor through a relay that records the wire: its episodes arrive, acknowledged.
    let relay = Relay::to(port);
    let via_relay = format!("tls/127.0.0.1:{}", relay.port);
    let actor = spawn_with(
        "a1",
        dir.path(),
        &[
            "actor",
            "--run",
            RUN,
            "--id",
            "a1",
            "--connect",
            &via_relay,
            "--max-episodes",
            "40",
        ],
        &tls_flags(&certs, &certs, "actor-a1"),
    );
    exits_cleanly(actor, Duration::from_secs(120));
    let stats = stats_as(&endpoint, &observer).expect("stats");
    assert_eq!(stats.actors["a1"].episodes, 40);
    assert_eq!(stats.actors["a1"].seq_gaps, 0);
    assert!(
        relay.bytes() > 40 * 2000,
        "the episodes went through the relay"
    );
    for plain in ["circle-square", "glimpse_pos", RUN] {
        assert!(!relay.saw(plain), "`{plain}` in plaintext on the wire");
    }

    // No certificate, or one another CA signed: refused.
    let ca_only = vec![
        "--cfg".to_string(),
        format!(
            "transport/link/tls/root_ca_certificate:\"{}\"",
            certs.join("ca.pem").display()
        ),
    ];
    assert!(
        refused(stats_as(&endpoint, &ca_only)),
        "no client certificate"
    );
    assert!(
        refused(stats_as(&endpoint, &tls_flags(&certs, &other, "actor-a1"))),
        "a certificate of another CA"
    );
    assert!(
        stats_as(&endpoint, &observer).is_ok(),
        "the router is still up"
    );

    // With a1's certificate: its own episode key works, a2's does not.
    let args = ZenohArgs {
        connect: vec![endpoint.clone()],
        tls_ca: Some(certs.join("ca.pem")),
        tls_cert: Some(certs.join("actor-a1.pem")),
        tls_key: Some(certs.join("actor-a1.key")),
        ..ZenohArgs::default()
    };
    let session = args
        .open(tap_proto::net::MEMBER_MODE)
        .await
        .expect("a1's session");
    let keys = RunKeys::new(RUN).unwrap();
    put(
        &session,
        keys.episodes("a2"),
        encode(&fixtures::episode("a2", 0, 16)),
    )
    .await;
    let mut own = fixtures::episode("a1", 0, 16);
    own.incarnation = 77;
    put(&session, keys.episodes("a1"), encode(&own)).await;
    let started = Instant::now();
    let after = loop {
        let s = stats_as(&endpoint, &observer).expect("stats");
        if s.actors.get("a1").is_some_and(|a| a.episodes == 41) {
            break s;
        }
        assert!(
            started.elapsed() < Duration::from_secs(20),
            "a1's own put: {s:#?}"
        );
        std::thread::sleep(Duration::from_millis(200));
    };
    assert!(!after.actors.contains_key("a2"), "a1 published as a2");
    let _ = session.close().await;
}

#[test]
fn the_wire_check_sees_plaintext_without_tls() {
    let dir = tempfile::tempdir().unwrap();
    let port = free_port();
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let _replay = start_replay(dir.path(), &endpoint, RUN, &[]);
    wait_replay_up(&endpoint, RUN);
    let relay = Relay::to(port);
    let actor = start_actor(
        dir.path(),
        &format!("tcp/127.0.0.1:{}", relay.port),
        RUN,
        "a1",
        &["--max-episodes", "5"],
    );
    exits_cleanly(actor, Duration::from_secs(60));
    assert!(relay.saw("circle-square") && relay.saw(RUN));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_sharded_replay_and_the_actor_pool_work_through_the_tls_rules() {
    const SHARDS: u32 = 2;
    const EPISODES: u64 = 20;
    let dir = tempfile::tempdir().unwrap();
    let certs = deploy_with(&dir.path().join("tls"), "a1", &["--actor-pool"]);
    let (_router, _, endpoint) = tls_router(dir.path(), &certs);
    let shards = SHARDS.to_string();
    let _replays: Vec<Proc> = (0..SHARDS)
        .map(|i| {
            let shard = format!("{i}/{SHARDS}");
            let name = format!("replay-{i}");
            tls_replay(dir.path(), &certs, &endpoint, &name, &["--shard", &shard])
        })
        .collect();
    let observer = tls_flags(&certs, &certs, "observer");
    let started = Instant::now();
    while !stats_as(&endpoint, &observer).is_ok_and(|s| s.shard.as_deref() == Some("0/2,1/2")) {
        assert!(
            started.elapsed() < Duration::from_secs(60),
            "the observer does not see both shards: {:?}",
            stats_as(&endpoint, &observer)
        );
        std::thread::sleep(Duration::from_millis(300));
    }
    // Two actors under the pool's certificate, with ids of their own choosing, one per shard.
    let ids: Vec<String> = (0..SHARDS)
        .map(|i| {
            (0..)
                .map(|n| format!("pool{n}"))
                .find(|id| tap_proto::keys::Shard::of_actor(id, SHARDS).index() == i)
                .unwrap()
        })
        .collect();
    let actors: Vec<Proc> = ids
        .iter()
        .map(|id| {
            spawn_with(
                id,
                dir.path(),
                &[
                    "actor",
                    "--run",
                    RUN,
                    "--id",
                    id,
                    "--connect",
                    &endpoint,
                    "--replay-shards",
                    &shards,
                    "--max-episodes",
                    &EPISODES.to_string(),
                ],
                &tls_flags(&certs, &certs, "actor-pool"),
            )
        })
        .collect();
    for actor in actors {
        exits_cleanly(actor, Duration::from_secs(120));
    }
    let stats = stats_as(&endpoint, &observer).expect("stats");
    for id in &ids {
        assert_eq!(stats.actors[id].episodes, EPISODES, "{id}: {stats:#?}");
        assert_eq!(stats.actors[id].seq_gaps, 0);
    }
    assert_eq!(stats.episodes_stored, EPISODES * u64::from(SHARDS));
    assert_eq!(stats.rejected_total, 0, "{:?}", stats.rejected);
}
