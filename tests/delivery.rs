//! Delivery that loses nothing, with real processes on loopback: actors that exit at full speed
//! (their episode budget spent, or SIGTERM) through a router leave exactly what they sent in the
//! replay; one whose replay is killed mid-run sends again what did not reach the log; a resend is
//! stored once, across compaction and a restart of the replay too.

mod common;

use common::*;
use std::path::Path;
use std::time::{Duration, Instant};
use tap_proto::keys::RunKeys;
use tap_proto::{client, encode, fixtures, AckReply, AckRequest, ReplayStats};

const RUN: &str = "it-delivery";

/// Actors per round: as many as the loss showed with before delivery was acknowledged.
const ACTORS: usize = 8;

/// The count an actor's closing log line gives as published (acknowledged by the replay).
fn published(name: &str, log: &str) -> u64 {
    logged_number(log, "actor stopped", "episodes")
        .unwrap_or_else(|| panic!("{name}: no closing count in its log:\n{log}"))
}

/// A replay that connects to the router at `endpoint` rather than listening itself.
fn replay_behind(dir: &Path, endpoint: &str, extra: &[&str]) -> Proc {
    let storage = dir.join("replay");
    let mut args = vec![
        "replay",
        "--run",
        RUN,
        "--connect",
        endpoint,
        "--dir",
        storage.to_str().expect("utf-8 path"),
        "--stats-secs",
        "0.2",
    ];
    args.extend_from_slice(extra);
    Proc::spawn("replay", dir, &args)
}

/// Waits until the replay holds exactly `expected` episodes of each actor, with no gap in any
/// actor's sequence; panics with the stats otherwise. More than expected never settles either.
fn assert_holds_exactly(endpoint: &str, expected: &[(String, u64)]) -> ReplayStats {
    wait_stats(
        endpoint,
        RUN,
        Duration::from_secs(20),
        "the replay to hold exactly what the actors published",
        |s| {
            expected.iter().all(|(id, n)| {
                s.actors
                    .get(id)
                    .is_some_and(|a| a.episodes == *n && a.seq_gaps == 0)
            })
        },
    )
}

#[test]
fn actors_exiting_at_full_speed_through_a_router_leave_all_they_sent() {
    let dir = tempfile::tempdir().unwrap();
    let endpoint = format!("tcp/127.0.0.1:{}", free_port());
    let _router = Proc::spawn("router", dir.path(), &["router", "--listen", &endpoint]);
    let mut replay = replay_behind(dir.path(), &endpoint, &[]);
    wait_replay_up(&endpoint, RUN);

    // Their episode budget spent, all at once, three times over (the loss was intermittent).
    for round in 0..3 {
        let budget = 1_000u64;
        let actors: Vec<Proc> = (0..ACTORS)
            .map(|i| {
                let id = format!("r{round}-a{i}");
                let seed = (round * ACTORS + i).to_string();
                let max = budget.to_string();
                start_actor(
                    dir.path(),
                    &endpoint,
                    RUN,
                    &id,
                    &["--max-episodes", &max, "--envs", "4", "--seed", &seed],
                )
            })
            .collect();
        let mut expected = Vec::new();
        for actor in actors {
            let name = actor.name.clone();
            let text = exits_cleanly(actor, Duration::from_secs(180));
            assert_eq!(published(&name, &text), budget, "{name}'s own count");
            expected.push((name, budget));
        }
        assert_holds_exactly(&endpoint, &expected);
    }

    // SIGTERM to every actor at once while they publish at full speed.
    let actors: Vec<Proc> = (0..ACTORS)
        .map(|i| {
            let seed = (100 + i).to_string();
            start_actor(
                dir.path(),
                &endpoint,
                RUN,
                &format!("term-a{i}"),
                &["--envs", "4", "--seed", &seed],
            )
        })
        .collect();
    let ids: Vec<String> = actors.iter().map(|a| a.name.clone()).collect();
    wait_stats(
        &endpoint,
        RUN,
        Duration::from_secs(60),
        "every actor to publish",
        |s| {
            ids.iter()
                .all(|id| s.actors.get(id).is_some_and(|a| a.episodes >= 100))
        },
    );
    for actor in &actors {
        actor.signal("TERM");
    }
    let mut expected = Vec::new();
    for actor in actors {
        let name = actor.name.clone();
        let text = exits_cleanly(actor, Duration::from_secs(30));
        let n = published(&name, &text);
        assert!(n >= 100, "{name} published {n}");
        expected.push((name, n));
    }
    let settled = assert_holds_exactly(&endpoint, &expected);
    let total: u64 = settled.actors.values().map(|a| a.episodes).sum();
    assert_eq!(
        settled.episodes_inserted, total,
        "stats totals = sum over actors"
    );
    assert!(replay.is_running());
}

#[test]
fn an_actor_sends_again_what_a_killed_replay_did_not_log() {
    let dir = tempfile::tempdir().unwrap();
    let endpoint = format!("tcp/127.0.0.1:{}", free_port());
    let _router = Proc::spawn("router", dir.path(), &["router", "--listen", &endpoint]);
    let replay = replay_behind(dir.path(), &endpoint, &[]);
    wait_replay_up(&endpoint, RUN);
    let budget = 6_000u64;
    let actor = start_actor(
        dir.path(),
        &endpoint,
        RUN,
        "a1",
        &["--max-episodes", &budget.to_string(), "--envs", "4"],
    );
    wait_stats(
        &endpoint,
        RUN,
        Duration::from_secs(60),
        "the actor to publish",
        |s| s.actors.get("a1").is_some_and(|a| a.episodes >= 200),
    );
    // Killed while episodes travel: whatever was queued in it and not yet in its log is gone.
    replay.kill9();
    std::thread::sleep(Duration::from_millis(500));
    let _replay = replay_behind(dir.path(), &endpoint, &[]);
    exits_cleanly(actor, Duration::from_secs(180));
    let settled = assert_holds_exactly(&endpoint, &[("a1".into(), budget)]);
    assert!(
        settled.storage.restored_episodes > 0,
        "the log was restored"
    );
}

async fn ack(session: &zenoh::Session, incarnation: u64) -> AckReply {
    let keys = RunKeys::new(RUN).unwrap();
    let request = AckRequest {
        actor_id: "a1".into(),
        incarnation,
    };
    client::acknowledged(session, &keys, &request, Duration::from_secs(5))
        .await
        .expect("the replay acknowledges")
}

/// Publishes episodes `ids` of actor `a1`'s process 1 and waits until the replay has seen them
/// all (stored or dropped as resends).
async fn publish(session: &zenoh::Session, endpoint: &str, ids: std::ops::Range<u64>) {
    let keys = RunKeys::new(RUN).unwrap();
    let before = stats_once(endpoint, RUN).expect("stats");
    let seen = |s: &ReplayStats| s.actors.get("a1").map_or(0, |a| a.episodes + a.duplicates);
    let n = ids.end - ids.start;
    for id in ids {
        put(
            session,
            keys.episodes("a1"),
            encode(&fixtures::episode("a1", id, 16)),
        )
        .await;
    }
    let target = seen(&before) + n;
    let started = Instant::now();
    while stats_once(endpoint, RUN).is_none_or(|s| seen(&s) < target) {
        assert!(
            started.elapsed() < Duration::from_secs(20),
            "the episodes did not arrive"
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_resend_is_stored_once_across_compaction_and_a_restart() {
    let dir = tempfile::tempdir().unwrap();
    let endpoint = format!("tcp/127.0.0.1:{}", free_port());
    // 20 episodes of 16 steps fit: most of the 100 are evicted and compacted out of the log.
    let (replay, session) = ready_replay(dir.path(), &endpoint, RUN, &["--capacity", "320"]).await;
    publish(&session, &endpoint, 0..100).await;
    publish(&session, &endpoint, 0..100).await;
    let s = stats_once(&endpoint, RUN).expect("stats");
    let a1 = &s.actors["a1"];
    assert_eq!((a1.episodes, a1.duplicates, a1.seq_gaps), (100, 100, 0));
    assert_eq!(s.episodes_inserted, 100);
    assert_eq!(s.episodes_stored, 20);
    assert_eq!(
        ack(&session, 1).await,
        AckReply {
            received: 100,
            beyond: vec![]
        }
    );
    assert_eq!(ack(&session, 2).await.received, 0, "another process of a1");

    drop(session);
    assert!(replay.terminate().success());
    let (_replay, session) = ready_replay(dir.path(), &endpoint, RUN, &["--capacity", "320"]).await;
    assert_eq!(ack(&session, 1).await.received, 100, "restored");
    publish(&session, &endpoint, 0..100).await;
    // A gap: 100-104 are missing until they arrive.
    publish(&session, &endpoint, 105..107).await;
    let s = stats_once(&endpoint, RUN).expect("stats");
    let a1 = &s.actors["a1"];
    assert_eq!((a1.episodes, a1.duplicates, a1.seq_gaps), (102, 100, 5));
    assert_eq!(s.episodes_inserted, 102);
    assert_eq!(
        ack(&session, 1).await,
        AckReply {
            received: 100,
            beyond: vec![105, 106]
        }
    );
    publish(&session, &endpoint, 100..105).await;
    let s = stats_once(&endpoint, RUN).expect("stats");
    assert_eq!((s.actors["a1"].episodes, s.actors["a1"].seq_gaps), (107, 0));
    assert_eq!(ack(&session, 1).await.received, 107);
}

#[test]
fn episodes_made_while_no_replay_is_up_are_all_published_once_one_is() {
    let dir = tempfile::tempdir().unwrap();
    let endpoint = format!("tcp/127.0.0.1:{}", free_port());
    let _router = Proc::spawn("router", dir.path(), &["router", "--listen", &endpoint]);
    let budget = 300u64;
    let actor = start_actor(
        dir.path(),
        &endpoint,
        RUN,
        "early",
        &["--max-episodes", &budget.to_string(), "--backlog", "64"],
    );
    // It fills its backlog and waits: nothing is lost while nobody stores.
    let started = Instant::now();
    while !actor
        .log_text()
        .contains("holding episodes until a replay server is alive")
    {
        assert!(
            started.elapsed() < Duration::from_secs(60),
            "{}",
            actor.log_text()
        );
        std::thread::sleep(Duration::from_millis(100));
    }
    std::thread::sleep(Duration::from_secs(1));
    let _replay = replay_behind(dir.path(), &endpoint, &[]);
    let text = exits_cleanly(actor, Duration::from_secs(120));
    assert_eq!(published("early", &text), budget);
    assert_holds_exactly(&endpoint, &[("early".into(), budget)]);
}
