//! Round trips and every rejection reason of the wire format.

use tap_proto::validate::MAX_EPISODE_STEPS;
use tap_proto::*;

fn episode(steps: u32) -> Episode {
    let t = steps as usize;
    Episode {
        actor_id: "actor-1".into(),
        episode_id: 7,
        incarnation: 11,
        policy_version: 3,
        task: "circle-square".into(),
        steps,
        observations: vec![
            ObsColumn {
                name: "glimpse".into(),
                shape: vec![5, 5, 1],
                data: ObsData::F32((0..(t + 1) * 25).map(|i| i as f32 / 1000.0).collect()),
            },
            ObsColumn {
                name: "image".into(),
                shape: vec![2, 2, 3],
                data: ObsData::U8((0..(t + 1) * 12).map(|i| (i % 256) as u8).collect()),
            },
        ],
        action_dim: 2,
        actions: vec![0.5; t * 2],
        raw_actions: vec![],
        base_rewards: vec![-1e-3; t],
        targets: Targets::Class {
            num_classes: 2,
            labels: vec![1; t],
        },
        terminated: (0..t).map(|i| i + 1 == t).collect(),
        prediction_dim: 2,
        predictions: vec![0.1; t * 2],
    }
}

fn weights() -> Weights {
    Weights {
        version: 4,
        architecture: "tap-transformer".into(),
        tensors: vec![NamedTensor {
            name: "head/weight".into(),
            shape: vec![2, 3],
            data: vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0],
        }],
    }
}

fn reject_of<M: WireMessage + std::fmt::Debug>(bytes: &[u8]) -> Reject {
    decode::<M>(bytes, MAX_MESSAGE_BYTES).expect_err("message should be rejected")
}

fn invalid(e: &Episode) -> Reject {
    reject_of::<Episode>(&encode(e))
}

#[test]
fn every_message_round_trips() {
    let e = episode(16);
    assert_eq!(
        decode::<Episode>(&encode(&e), MAX_MESSAGE_BYTES).unwrap(),
        e
    );
    let w = weights();
    assert_eq!(
        decode::<Weights>(&encode(&w), MAX_MESSAGE_BYTES).unwrap(),
        w
    );
    let r = SampleRequest {
        batch_size: 8,
        max_wait_ms: 500,
        samples_per_insert: None,
        min_policy_version: None,
    };
    assert_eq!(
        decode::<SampleRequest>(&encode(&r), MAX_MESSAGE_BYTES).unwrap(),
        r
    );
    let reply = SampleReply::Batch {
        episodes: vec![e.clone(), e],
        transitions_inserted: 99,
    };
    assert_eq!(
        decode::<SampleReply>(&encode(&reply), MAX_MESSAGE_BYTES).unwrap(),
        reply
    );
    let regression = Episode {
        targets: Targets::Regression {
            dim: 4,
            values: vec![0.25; 64],
        },
        ..episode(16)
    };
    assert_eq!(
        decode::<Episode>(&encode(&regression), MAX_MESSAGE_BYTES).unwrap(),
        regression
    );
}

#[test]
fn framing_errors_are_rejected() {
    let bytes = encode(&episode(4));
    assert_eq!(
        decode::<Episode>(&bytes, 100),
        Err(Reject::Oversize {
            bytes: bytes.len(),
            limit: 100
        })
    );
    assert_eq!(reject_of::<Episode>(b"TA"), Reject::NotTap);
    assert_eq!(reject_of::<Episode>(b"{\"json\": true}"), Reject::NotTap);
    assert_eq!(
        reject_of::<Weights>(&bytes),
        Reject::WrongKind {
            got: 1,
            expected: 2
        }
    );
    let mut other_version = bytes.clone();
    other_version[4..6].copy_from_slice(&(PROTOCOL_VERSION + 1).to_le_bytes());
    assert_eq!(
        reject_of::<Episode>(&other_version),
        Reject::WrongVersion {
            got: PROTOCOL_VERSION + 1
        }
    );
    let truncated = &bytes[..bytes.len() - 10];
    assert_eq!(reject_of::<Episode>(truncated).label(), "malformed");
    let mut trailing = bytes.clone();
    trailing.push(0);
    assert_eq!(reject_of::<Episode>(&trailing).label(), "malformed");
    // A length prefix that claims far more data than there is must not allocate it.
    let mut garbage = bytes[..6].to_vec();
    garbage.extend_from_slice(&[0xff; 32]);
    assert_eq!(reject_of::<Episode>(&garbage).label(), "malformed");
}

#[test]
fn inconsistent_episodes_are_rejected() {
    let mut e = episode(4);
    e.observations[0].data = ObsData::F32(vec![0.0; 5 * 25 - 1]);
    assert!(matches!(invalid(&e), Reject::Invalid(m) if m.contains("glimpse")));

    let mut e = episode(4);
    e.actions.pop();
    assert!(matches!(invalid(&e), Reject::Invalid(m) if m.contains("actions")));

    let mut e = episode(4);
    e.base_rewards.push(0.0);
    assert!(matches!(invalid(&e), Reject::Invalid(m) if m.contains("base_rewards")));

    let mut e = episode(4);
    e.terminated[1] = true;
    assert!(matches!(invalid(&e), Reject::Invalid(m) if m.contains("terminal")));

    let mut e = episode(4);
    e.targets = Targets::Class {
        num_classes: 2,
        labels: vec![0, 1, 2, 0],
    };
    assert!(matches!(invalid(&e), Reject::Invalid(m) if m.contains("label 2")));

    let mut e = episode(4);
    e.steps = 0;
    assert!(matches!(invalid(&e), Reject::Invalid(_)));

    let mut e = episode(4);
    e.steps = MAX_EPISODE_STEPS + 1;
    assert!(matches!(invalid(&e), Reject::Invalid(_)));

    let mut e = episode(4);
    e.observations[1].name = "glimpse".into();
    assert!(matches!(invalid(&e), Reject::Invalid(m) if m.contains("twice")));

    let mut e = episode(4);
    e.observations[0].shape = vec![5, 0, 1];
    assert!(matches!(invalid(&e), Reject::Invalid(m) if m.contains("zero-sized")));

    let mut e = episode(4);
    e.actor_id = String::new();
    assert!(matches!(invalid(&e), Reject::Invalid(m) if m.contains("actor_id")));

    let mut e = episode(4);
    e.predictions = vec![0.0; 3];
    assert!(matches!(invalid(&e), Reject::Invalid(m) if m.contains("predictions")));
}

#[test]
fn non_finite_values_are_rejected() {
    for (what, poison) in [("nan", f32::NAN), ("inf", f32::INFINITY)] {
        let mut e = episode(4);
        if let ObsData::F32(v) = &mut e.observations[0].data {
            v[17] = poison;
        }
        assert!(
            matches!(invalid(&e), Reject::Invalid(m) if m.contains("not finite")),
            "{what} in an observation"
        );
        let mut e = episode(4);
        e.actions[3] = poison;
        assert!(matches!(invalid(&e), Reject::Invalid(m) if m.contains("actions")));
        let mut e = episode(4);
        e.base_rewards[0] = poison;
        assert!(matches!(invalid(&e), Reject::Invalid(m) if m.contains("base_rewards")));
        let mut w = weights();
        w.tensors[0].data[2] = poison;
        assert!(matches!(
            reject_of::<Weights>(&encode(&w)),
            Reject::Invalid(m) if m.contains("not finite")
        ));
    }
}

#[test]
fn bad_weights_and_requests_are_rejected() {
    let mut w = weights();
    w.tensors[0].shape = vec![4, 2];
    assert!(matches!(
        reject_of::<Weights>(&encode(&w)),
        Reject::Invalid(_)
    ));
    let mut w = weights();
    w.version = 0;
    assert!(matches!(
        reject_of::<Weights>(&encode(&w)),
        Reject::Invalid(_)
    ));
    let r = SampleRequest {
        batch_size: 0,
        max_wait_ms: 0,
        samples_per_insert: None,
        min_policy_version: None,
    };
    assert!(matches!(
        reject_of::<SampleRequest>(&encode(&r)),
        Reject::Invalid(_)
    ));
}

#[test]
fn rejections_are_counted_by_reason() {
    let mut counter = RejectCounter::default();
    let good = encode(&episode(2));
    let mut nan = episode(2);
    nan.actions[0] = f32::NAN;
    let inputs: Vec<Vec<u8>> = vec![good.clone(), b"xx".to_vec(), encode(&nan), good.clone()];
    let mut accepted = 0;
    for bytes in &inputs {
        match decode::<Episode>(bytes, 1 << 20) {
            Ok(_) => accepted += 1,
            Err(reject) => counter.record("test", &reject),
        }
    }
    assert_eq!(accepted, 2);
    assert_eq!(counter.total(), 2);
    assert_eq!(counter.counts().get("not_tap"), Some(&1));
    assert_eq!(counter.counts().get("invalid"), Some(&1));
}

#[test]
fn keys_refuse_wildcards_and_separators() {
    assert!(keys::RunKeys::new("demo-1").is_ok());
    for bad in ["", "a/b", "a*", "$x", "a b", "x?y"] {
        assert!(keys::RunKeys::new(bad).is_err(), "{bad:?}");
    }
    let k = keys::RunKeys::new("demo").unwrap();
    assert_eq!(k.episodes("a1"), "tap/demo/episodes/a1");
    assert_eq!(k.alive(keys::Role::Actor, "a1"), "tap/demo/alive/actor/a1");
    assert_eq!(keys::RunKeys::last_chunk("tap/demo/alive/actor/a1"), "a1");
}

#[test]
fn shards_have_their_own_keys_and_one_shard_is_the_unsharded_layout() {
    use keys::Shard;
    let k = keys::RunKeys::new("demo").unwrap();
    let s: Shard = "2/4".parse().unwrap();
    assert_eq!(
        (s.index(), s.count(), s.to_string()),
        (2, 4, "2/4".to_string())
    );
    for bad in ["4/4", "1/0", "x/2", "1", "1/2/3", "0/257"] {
        assert!(bad.parse::<Shard>().is_err(), "{bad:?}");
    }
    let sharded = k.with_shard(s);
    assert_eq!(sharded.episodes("a1"), "tap/demo/episodes/a1/2-of-4");
    assert_eq!(sharded.episodes_any(), "tap/demo/episodes/*/2-of-4");
    assert_eq!(sharded.sample(), "tap/demo/replay/sample/2-of-4");
    assert_eq!(sharded.ack(), "tap/demo/replay/ack/2-of-4");
    assert_eq!(sharded.stats(), "tap/demo/replay/stats/2-of-4");
    // Weights, liveliness and evaluations are the run's, whatever the shard.
    assert_eq!(sharded.weights(), k.weights());
    assert_eq!(
        sharded.alive(keys::Role::Actor, "a"),
        k.alive(keys::Role::Actor, "a")
    );
    assert_eq!(k.with_shard(Shard::WHOLE), k);
    assert_eq!(
        keys::RunKeys::episode_actor("tap/demo/episodes/a1/2-of-4"),
        Some("a1")
    );
    assert_eq!(
        keys::RunKeys::episode_actor("tap/demo/episodes/a1"),
        Some("a1")
    );
    assert_eq!(keys::RunKeys::episode_actor("tap/demo/weights"), None);
    // The hash is part of the protocol: every process, on any platform, agrees.
    assert_eq!(
        Shard::of_actor("actor-0", 4).index(),
        Shard::of_actor("actor-0", 4).index()
    );
    let spread: std::collections::BTreeSet<u32> = (0..64)
        .map(|i| Shard::of_actor(&format!("actor-{i}"), 4).index())
        .collect();
    assert_eq!(spread.len(), 4, "64 actors reach every one of 4 shards");
    assert_eq!(
        Shard::of_actor("", 4).index(),
        (0xcbf2_9ce4_8422_2325u64 % 4) as u32
    );
    assert_eq!(s.replay_id("replay"), "replay-2-of-4");
}

#[test]
fn spliced_sample_batches_equal_encoded_ones() {
    let episodes = vec![episode(3), episode(16), episode(1)];
    let frames: Vec<Vec<u8>> = episodes.iter().map(encode).collect();
    let refs: Vec<&[u8]> = frames.iter().map(|f| f.as_slice()).collect();
    let spliced = encode_sample_batch(&refs, 300);
    let reply = SampleReply::Batch {
        episodes,
        transitions_inserted: 300,
    };
    assert_eq!(spliced, encode(&reply));
    assert_eq!(
        decode::<SampleReply>(&spliced, MAX_MESSAGE_BYTES).unwrap(),
        reply
    );
}
