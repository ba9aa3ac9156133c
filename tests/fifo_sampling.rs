//! The replay's on-policy mode (`tap replay --sampling fifo`) through a real process: batches
//! are the oldest episodes of the requested policy version or newer, each handed out once;
//! older episodes are discarded and counted; admission tells actors which versions the learner
//! still trains on; the stats say which mode the table is in.

mod common;

use common::*;
use std::time::Duration;
use tap_proto::keys::RunKeys;
use tap_proto::{encode, fixtures, AdmitReply, AdmitRequest, Episode, SampleReply, SampleRequest};

const RUN: &str = "it-fifo";

async fn take(
    session: &zenoh::Session,
    keys: &RunKeys,
    n: u32,
    min_version: u64,
    wait_ms: u32,
) -> Option<Vec<Episode>> {
    let request = SampleRequest {
        batch_size: n,
        max_wait_ms: wait_ms,
        samples_per_insert: None,
        min_policy_version: Some(min_version),
    };
    match retry(|| tap_proto::client::sample(session, keys, &request, Duration::from_secs(5))).await
    {
        SampleReply::Batch { episodes, .. } => Some(episodes),
        SampleReply::NotReady { .. } => None,
    }
}

/// A query's answer; after a replay restart this session may need a moment to reach it again.
async fn retry<T, E: std::fmt::Debug, F: std::future::Future<Output = Result<T, E>>>(
    query: impl Fn() -> F,
) -> T {
    let started = std::time::Instant::now();
    loop {
        match query().await {
            Ok(answer) => return answer,
            Err(e) if started.elapsed() > Duration::from_secs(20) => {
                panic!("the replay does not answer: {e:?}")
            }
            Err(_) => tokio::time::sleep(Duration::from_millis(200)).await,
        }
    }
}

/// Asks admission for one episode of `policy_version` (as actor `a1`).
async fn admit(session: &zenoh::Session, keys: &RunKeys, policy_version: u64) -> AdmitReply {
    let request = AdmitRequest {
        actor_id: "a1".into(),
        episodes: 1,
        policy_version,
        max_wait_ms: 200,
    };
    retry(|| tap_proto::client::admit(session, keys, &request, Duration::from_secs(5))).await
}

fn ids(episodes: &[Episode]) -> Vec<u64> {
    episodes.iter().map(|e| e.episode_id).collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn fifo_hands_out_fresh_episodes_once_oldest_first() {
    let dir = tempfile::tempdir().unwrap();
    let endpoint = format!("tcp/127.0.0.1:{}", free_port());
    let (mut replay, session) =
        ready_replay(dir.path(), &endpoint, RUN, &["--sampling", "fifo"]).await;
    let keys = RunKeys::new(RUN).unwrap();

    // Episodes 0..5 of one actor, acted with policy versions 1, 1, 2, 2, 3.
    for (id, version) in [(0, 1), (1, 1), (2, 2), (3, 2), (4, 3)] {
        let mut e = fixtures::episode("a1", id, 16);
        e.policy_version = version;
        put(&session, keys.episodes("a1"), encode(&e)).await;
    }
    let s = wait_stats(&endpoint, RUN, Duration::from_secs(20), "5 episodes", |s| {
        s.episodes_inserted == 5
    });
    assert_eq!(s.sampling, "fifo");

    // The two oldest of version >= 2; versions 1 are discarded on the way.
    let batch = take(&session, &keys, 2, 2, 1000).await.expect("a batch");
    assert_eq!(ids(&batch), [2, 3]);
    // The learner trains on version 2 now and publishes 3 next: admission tells actors to keep
    // only episodes of version 3 on, and grants nothing to one of version 2.
    assert_eq!(
        admit(&session, &keys, 2).await,
        AdmitReply::OnPolicy {
            granted: 0,
            min_policy_version: 3
        }
    );
    assert_eq!(
        admit(&session, &keys, 3).await,
        AdmitReply::OnPolicy {
            granted: 1,
            min_policy_version: 3
        }
    );
    // Only one fresh episode is left: a batch of two waits, then is refused, and loses nothing.
    assert!(take(&session, &keys, 2, 2, 300).await.is_none());
    let batch = take(&session, &keys, 1, 3, 1000)
        .await
        .expect("the last one");
    assert_eq!(ids(&batch), [4]);
    // Each episode once: nothing is left.
    assert!(take(&session, &keys, 1, 0, 300).await.is_none());

    // An episode arriving while a request waits completes it.
    let waiting = {
        let (session, keys) = (session.clone(), keys.clone());
        tokio::spawn(async move { take(&session, &keys, 1, 3, 5000).await })
    };
    tokio::time::sleep(Duration::from_millis(300)).await;
    let mut late = fixtures::episode("a1", 5, 16);
    late.policy_version = 4;
    put(&session, keys.episodes("a1"), encode(&late)).await;
    let batch = waiting
        .await
        .unwrap()
        .expect("the waiting request is served");
    assert_eq!(ids(&batch), [5]);

    let s = wait_stats(
        &endpoint,
        RUN,
        Duration::from_secs(20),
        "the counters",
        |s| s.episodes_sampled == 4,
    );
    assert_eq!(s.episodes_discarded_stale, 2, "{s:#?}");
    assert_eq!((s.episodes_stored, s.sample_batches), (0, 3));
    assert!(replay.is_running());
    drop(session);
    assert!(replay.terminate().success());
}

/// A fifo replay killed (SIGKILL) after handing out a batch comes back with only what it had
/// not handed out (each episode once, across crashes too), and its queue takes inserts again:
/// its bound is on what it holds, not on counters from its last checkpoint.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_killed_fifo_replay_neither_serves_twice_nor_locks_actors_out() {
    let dir = tempfile::tempdir().unwrap();
    let endpoint = format!("tcp/127.0.0.1:{}", free_port());
    let queue = [
        "--sampling",
        "fifo",
        "--samples-per-insert",
        "1",
        "--error-buffer",
        "4",
    ];
    let (replay, session) = ready_replay(dir.path(), &endpoint, RUN, &queue).await;
    let keys = RunKeys::new(RUN).unwrap();
    for id in 0..3 {
        let mut e = fixtures::episode("a1", id, 16);
        e.policy_version = 1;
        put(&session, keys.episodes("a1"), encode(&e)).await;
    }
    wait_stats(&endpoint, RUN, Duration::from_secs(20), "3 episodes", |s| {
        s.episodes_inserted == 3
    });
    let batch = take(&session, &keys, 2, 1, 1000).await.expect("a batch");
    assert_eq!(ids(&batch), [0, 1]);
    replay.kill9();

    let replay = start_replay(dir.path(), &endpoint, RUN, &queue);
    let s = wait_stats(
        &endpoint,
        RUN,
        Duration::from_secs(30),
        "the restart",
        |_| true,
    );
    assert_eq!((s.episodes_stored, s.episodes_inserted), (1, 3), "{s:#?}");
    let batch = take(&session, &keys, 1, 1, 1000)
        .await
        .expect("the untaken one");
    assert_eq!(ids(&batch), [2]);
    assert!(take(&session, &keys, 1, 0, 300).await.is_none());
    // The queue, empty now, admits actors.
    match admit(&session, &keys, 1).await {
        AdmitReply::OnPolicy { granted, .. } => assert!(granted >= 1, "granted {granted}"),
        other => panic!("{other:?}"),
    }
    drop(session);
    assert!(replay.terminate().success());
}
