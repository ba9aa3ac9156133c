//! The samples-per-insert rate limiter through real processes: sampling waits instead of
//! over-sampling, and actors pause while the insert gate is closed, resuming as samples come.

mod common;

use common::*;
use std::time::{Duration, Instant};

use tap_proto::keys::RunKeys;
use tap_proto::{SampleReply, SampleRequest};

const RUN: &str = "it-limit";

/// A replay of `run` at 2 samples per insert (min size 4, error buffer 8: diff = 2 * inserts -
/// samples in [0, 16]) and one actor holding one episode, once the actor is held at 8 inserts.
fn replay_held_at_eight_inserts(dir: &std::path::Path, endpoint: &str, run: &str) -> (Proc, Proc) {
    let replay = start_replay(
        dir,
        endpoint,
        run,
        &[
            "--samples-per-insert",
            "2",
            "--min-size",
            "4",
            "--error-buffer",
            "8",
        ],
    );
    let actor = start_actor(dir, endpoint, run, "a1", &["--envs", "1", "--backlog", "1"]);
    wait_stats(endpoint, run, Duration::from_secs(30), "8 inserts", |s| {
        s.episodes_inserted >= 8
    });
    std::thread::sleep(Duration::from_millis(1500));
    (replay, actor)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sampling_waits_and_actors_pause_on_the_gate() {
    let dir = tempfile::tempdir().unwrap();
    let endpoint = format!("tcp/127.0.0.1:{}", free_port());
    // With nobody sampling, grants stop at 8 inserts (diff 16) and the actor holds, exactly.
    let (replay, actor) = replay_held_at_eight_inserts(dir.path(), &endpoint, RUN);
    let keys = RunKeys::new(RUN).unwrap();
    let held = stats_once(&endpoint, RUN).unwrap();
    assert_eq!(held.episodes_inserted, 8, "no insert past the ratio");
    assert!(!held.rate_limiter.can_insert);
    assert_eq!(held.rate_limiter.inserts_without_grant, 0);

    // Sampling 4 episodes makes room for 2 inserts, and the waiting actor takes exactly those.
    let session = test_session(&endpoint).await;
    let batch_of = |n: u32, wait: u32| SampleRequest {
        batch_size: n,
        max_wait_ms: wait,
        samples_per_insert: None,
        min_policy_version: None,
    };
    let slack = Duration::from_secs(5);
    let reply = tap_proto::client::sample(&session, &keys, &batch_of(4, 0), slack)
        .await
        .unwrap();
    assert!(matches!(reply, SampleReply::Batch { ref episodes, .. } if episodes.len() == 4));
    wait_stats(
        &endpoint,
        RUN,
        Duration::from_secs(10),
        "2 more inserts",
        |s| s.episodes_inserted >= 10,
    );
    std::thread::sleep(Duration::from_millis(1000));
    assert_eq!(stats_once(&endpoint, RUN).unwrap().episodes_inserted, 10);
    assert!(actor.terminate().success());

    // diff = 2 * 10 - 4 = 16: four more batches of 4, then sampling would over-sample and waits.
    for _ in 0..4 {
        let reply = tap_proto::client::sample(&session, &keys, &batch_of(4, 0), slack)
            .await
            .unwrap();
        assert!(matches!(reply, SampleReply::Batch { .. }), "{reply:?}");
    }
    match tap_proto::client::sample(&session, &keys, &batch_of(1, 300), slack)
        .await
        .unwrap()
    {
        SampleReply::NotReady { reason } => assert!(reason.contains("rate limiter"), "{reason}"),
        other => panic!("over-sampled: {other:?}"),
    }
    let s = stats_once(&endpoint, RUN).unwrap();
    assert_eq!((s.episodes_sampled, s.episodes_inserted), (20, 10));

    // A waiting request is served as soon as a new actor's inserts arrive.
    let waiting = tokio::spawn({
        let (session, keys) = (session.clone(), keys.clone());
        async move { tap_proto::client::sample(&session, &keys, &batch_of(2, 4000), slack).await }
    });
    tokio::time::sleep(Duration::from_millis(300)).await;
    let actor = start_actor(dir.path(), &endpoint, RUN, "a2", &["--envs", "1"]);
    let reply = waiting.await.unwrap().unwrap();
    assert!(matches!(reply, SampleReply::Batch { .. }), "{reply:?}");
    assert!(actor.terminate().success());

    // A batch wider than the limiter's window can never be served, and says so at once.
    let wide = SampleRequest {
        batch_size: 17,
        max_wait_ms: 4000,
        samples_per_insert: None,
        min_policy_version: None,
    };
    let started = Instant::now();
    match tap_proto::client::sample(&session, &keys, &wide, Duration::from_secs(5))
        .await
        .unwrap()
    {
        SampleReply::NotReady { reason } => assert!(reason.contains("window"), "{reason}"),
        other => panic!("{other:?}"),
    }
    assert!(started.elapsed() < Duration::from_secs(2));
    drop(session);
    assert!(replay.terminate().success());
}

/// The ratio a learner's sample request carries (`SampleRequest::samples_per_insert`, its UTD
/// schedule) is what the replay then applies to the inserts that follow: started at 2 samples
/// per insert, a request carrying 0.5 makes the 4 samples it takes room for 8 inserts, where
/// the replay's own ratio would have let 2 through.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_sample_request_sets_the_ratio_for_the_inserts_that_follow() {
    const RUN: &str = "it-ratio";
    let dir = tempfile::tempdir().unwrap();
    let endpoint = format!("tcp/127.0.0.1:{}", free_port());
    let (replay, actor) = replay_held_at_eight_inserts(dir.path(), &endpoint, RUN);
    let keys = RunKeys::new(RUN).unwrap();
    assert_eq!(stats_once(&endpoint, RUN).unwrap().episodes_inserted, 8);

    let session = test_session(&endpoint).await;
    let request = SampleRequest {
        batch_size: 4,
        max_wait_ms: 0,
        samples_per_insert: Some(0.5),
        min_policy_version: None,
    };
    let reply = tap_proto::client::sample(&session, &keys, &request, Duration::from_secs(5))
        .await
        .unwrap();
    assert!(matches!(reply, SampleReply::Batch { ref episodes, .. } if episodes.len() == 4));
    // diff 16 - 4 = 12: room for 4 / 0.5 = 8 more inserts at the new ratio.
    wait_stats(&endpoint, RUN, Duration::from_secs(20), "16 inserts", |s| {
        s.episodes_inserted >= 16
    });
    std::thread::sleep(Duration::from_millis(1500));
    let s = stats_once(&endpoint, RUN).unwrap();
    assert_eq!(s.rate_limiter.samples_per_insert, Some(0.5));
    assert_eq!(s.episodes_inserted, 16, "inserts at the request's ratio");
    assert!(!s.rate_limiter.can_insert);
    drop(session);
    assert!(actor.terminate().success());
    assert!(replay.terminate().success());
}
