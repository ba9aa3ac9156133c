//! Malformed, wrong-version, oversize and NaN-carrying messages on every topic the replay and
//! actors read: each is rejected and counted, no process crashes, valid traffic goes on.

mod common;

use common::*;
use std::time::Duration;
use tap_proto::keys::RunKeys;
use tap_proto::{encode, fixtures, NamedTensor, ObsData, SampleReply, SampleRequest, Weights};
use zenoh::qos::CongestionControl;

const RUN: &str = "it-bad";

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_messages_are_rejected_and_counted() {
    let dir = tempfile::tempdir().unwrap();
    let endpoint = format!("tcp/127.0.0.1:{}", free_port());
    let (mut replay, session) = ready_replay(
        dir.path(),
        &endpoint,
        RUN,
        &["--max-message-bytes", "100000"],
    )
    .await;
    let keys = RunKeys::new(RUN).unwrap();

    let put = |key: String, bytes: Vec<u8>| {
        let session = session.clone();
        async move {
            session
                .put(key, bytes)
                .congestion_control(CongestionControl::Block)
                .await
                .expect("put");
        }
    };
    let key = keys.episodes("intruder");
    let good = fixtures::episode("intruder", 0, 16);
    // Garbage, JSON, wrong kind, wrong version, truncated.
    put(key.clone(), b"\x00\x01garbage".to_vec()).await;
    put(key.clone(), br#"{"episode": 1}"#.to_vec()).await;
    let weights = Weights {
        version: 1,
        architecture: "x".into(),
        tensors: vec![],
    };
    put(key.clone(), encode(&weights)).await;
    let mut wrong_version = encode(&good);
    wrong_version[4] ^= 0x7f;
    put(key.clone(), wrong_version).await;
    let full = encode(&good);
    put(key.clone(), full[..full.len() / 2].to_vec()).await;
    // NaN in an observation, inconsistent shapes, oversize, wrong actor for the key.
    let mut nan = good.clone();
    if let ObsData::F32(v) = &mut nan.observations[0].data {
        v[3] = f32::NAN;
    }
    put(key.clone(), encode(&nan)).await;
    let mut short = good.clone();
    short.base_rewards.pop();
    put(key.clone(), encode(&short)).await;
    put(key.clone(), encode(&fixtures::episode("intruder", 1, 1000))).await; // ~ 125 kB
    put(
        key.clone(),
        encode(&fixtures::episode("someone-else", 2, 16)),
    )
    .await;
    // Then one valid episode.
    put(key.clone(), encode(&good)).await;

    // A malformed sample request and a request without payload get an error reply.
    assert!(
        query_is_refused(&session, &keys.sample(), b"not a request").await,
        "a malformed request is answered with an error"
    );
    let replies = session
        .get(keys.sample())
        .timeout(Duration::from_secs(5))
        .await
        .unwrap();
    assert!(replies
        .recv_async()
        .await
        .expect("an answer")
        .result()
        .is_err());
    let zero = SampleRequest {
        batch_size: 0,
        max_wait_ms: 0,
        samples_per_insert: None,
        min_policy_version: None,
    };
    let err = tap_proto::client::sample(&session, &keys, &zero, Duration::from_secs(5)).await;
    assert!(err.is_err());

    let expected = [
        ("not_tap", 4), // 2 episodes, 2 sample requests
        ("wrong_kind", 1),
        ("wrong_version", 1),
        ("malformed", 1),
        ("invalid", 4), // NaN, short rewards, wrong actor, zero batch
        ("oversize", 1),
    ];
    let total: u64 = expected.iter().map(|(_, n)| n).sum();
    let s = wait_stats(
        &endpoint,
        RUN,
        Duration::from_secs(20),
        "all rejections",
        |s| s.rejected_total >= total && s.episodes_inserted >= 1,
    );
    for (reason, n) in expected {
        assert_eq!(
            s.rejected.get(reason),
            Some(&n),
            "{reason}: {:?}",
            s.rejected
        );
    }
    assert_eq!(s.rejected_total, total);
    assert_eq!(s.episodes_stored, 1, "only the valid episode is stored");
    let ok = SampleRequest {
        batch_size: 1,
        max_wait_ms: 500,
        samples_per_insert: None,
        min_policy_version: None,
    };
    match tap_proto::client::sample(&session, &keys, &ok, Duration::from_secs(5))
        .await
        .unwrap()
    {
        SampleReply::Batch { episodes, .. } => assert_eq!(episodes[0], good),
        other => panic!("{other:?}"),
    }
    assert!(replay.is_running());

    // An actor refuses bad weights (and counts them), keeps acting, and exits cleanly.
    let actor = start_actor(dir.path(), &endpoint, RUN, "a1", &["--envs", "2"]);
    wait_stats(&endpoint, RUN, Duration::from_secs(30), "the actor", |s| {
        s.actors
            .get("a1")
            .is_some_and(|a| a.alive && a.episodes > 0)
    });
    let mut nan_weights = Weights {
        version: 3,
        architecture: "tap".into(),
        tensors: vec![NamedTensor {
            name: "w".into(),
            shape: vec![2],
            data: vec![1.0, f32::NAN],
        }],
    };
    put(keys.weights(), encode(&nan_weights)).await;
    put(keys.weights(), b"junk".to_vec()).await;
    nan_weights.tensors[0].data[1] = 2.0;
    put(keys.weights(), encode(&nan_weights)).await; // valid, but the random policy has no use
    let before = stats_once(&endpoint, RUN).unwrap().actors["a1"].episodes;
    wait_stats(
        &endpoint,
        RUN,
        Duration::from_secs(30),
        "the actor to go on",
        |s| s.actors["a1"].episodes > before + 10,
    );
    assert!(actor.terminate().success());
    let log = std::fs::read_to_string(dir.path().join("a1.log")).unwrap();
    assert!(
        log.contains("rejected=2"),
        "the actor counts 2 rejected weights:\n{log}"
    );
    assert!(log.contains("weights_refused=1"), "{log}");
    drop(session);
    assert!(replay.terminate().success());
}
