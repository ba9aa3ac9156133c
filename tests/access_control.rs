//! Authentication and access control (deploy/zenoh/router-secure.json5) with real processes on
//! loopback: a `tap router` that requires user/password authentication and enforces the
//! per-role rules, a replay, a learner and an actor each with its role's credentials. The system
//! must train through it (episodes stored, the learner samples and its weights reach the actor,
//! and an actor that joins later),
//! while a session without credentials, or with a wrong password, cannot connect, and a session
//! with another role's credentials can neither publish episodes or weights nor read them, nor
//! sample the replay, nor stand in for the replay's queryables.

mod common;

use common::*;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};
use tap_proto::keys::RunKeys;
use tap_proto::{encode, fixtures, LearnerStatus, Weights, ZenohArgs};
use zenoh::Wait;

const RUN: &str = "it-acl";
const ROLES: [&str; 5] = ["replay", "learner", "evaluator", "actor", "observer"];

/// The router's dictionary and one password file per role, as deploy/make-secrets.sh writes them.
fn write_secrets(dir: &Path) -> PathBuf {
    let secrets = dir.join("secrets");
    std::fs::create_dir_all(&secrets).unwrap();
    let mut users = String::new();
    for (i, role) in ROLES.iter().enumerate() {
        let password = format!("pw-{role}-{i}-{}", std::process::id());
        std::fs::write(secrets.join(role), format!("{password}\n")).unwrap();
        users.push_str(&format!("{role}:{password}\n"));
    }
    std::fs::write(secrets.join("users.txt"), users).unwrap();
    std::fs::write(secrets.join("wrong"), "not-the-password\n").unwrap();
    secrets
}

fn credential_args(secrets: &Path, user: &str, password_file: &str) -> Vec<String> {
    vec![
        "--zenoh-user".into(),
        user.into(),
        "--zenoh-password-file".into(),
        secrets.join(password_file).to_str().unwrap().into(),
    ]
}

/// A session of the test itself, as `user` with the password in `password_file` (or with no
/// credentials); gives up after 3 s instead of waiting for the router forever.
async fn session_as(
    endpoint: &str,
    secrets: &Path,
    credentials: Option<(&str, &str)>,
) -> Result<zenoh::Session, String> {
    let mut args = ZenohArgs::connect_to(endpoint);
    if let Some((user, file)) = credentials {
        args.user = Some(user.into());
        args.password_file = Some(secrets.join(file));
    }
    args.cfg.push("connect/timeout_ms:3000".into());
    args.cfg.push("connect/exit_on_failure:true".into());
    args.open(tap_proto::net::MEMBER_MODE)
        .await
        .map_err(|e| e.to_string())
}

/// Everything `subscriber` receives within `window`.
async fn drain(
    subscriber: &zenoh::pubsub::Subscriber<
        zenoh::handlers::FifoChannelHandler<zenoh::sample::Sample>,
    >,
    window: Duration,
) -> Vec<Vec<u8>> {
    let mut got = Vec::new();
    let deadline = tokio::time::Instant::now() + window;
    while let Ok(Ok(sample)) = tokio::time::timeout_at(deadline, subscriber.recv_async()).await {
        got.push(sample.payload().to_bytes().to_vec());
    }
    got
}

fn weights(version: u64) -> Vec<u8> {
    encode(&Weights {
        version,
        architecture: "acl-test".into(),
        tensors: vec![],
    })
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn only_credentialed_roles_publish_and_read() {
    let dir = tempfile::tempdir().unwrap();
    let secrets = write_secrets(dir.path());
    let endpoint = format!("tcp/127.0.0.1:{}", free_port());
    let router_config = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/deploy/zenoh/router-secure.json5"
    );
    let dictionary = format!(
        "transport/auth/usrpwd/dictionary_file:\"{}\"",
        secrets.join("users.txt").display()
    );
    let mut router = Proc::spawn(
        "router",
        dir.path(),
        &[
            "router",
            "--zenoh-config",
            router_config,
            "--cfg",
            &dictionary,
            "--listen",
            &endpoint,
        ],
    );

    // The system, each role with its own credentials.
    let config = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/configs/circle_square_crossq.toml"
    );
    let runs = dir.path().join("runs");
    let sets = [
        format!("run.name={RUN}"),
        format!("run.dir=\"{}\"", runs.display()),
        "run.device=\"cpu\"".into(),
        "task.learning_starts=200".into(),
        "task.envs_per_actor=4".into(),
        "network.width=16".into(),
        "network.layers=1".into(),
        "network.heads=2".into(),
        "network.mlp_width=16".into(),
        // Out of reach: after its first update the learner broadcasts only to actors that join.
        "agent.weights_every=1000000".into(),
    ];
    let with_sets = |mut args: Vec<String>| {
        for s in &sets {
            args.push("--set".into());
            args.push(s.clone());
        }
        args
    };
    let role = |name: &str, mut args: Vec<String>, user: &str| {
        args.extend(credential_args(&secrets, user, user));
        let args: Vec<&str> = args.iter().map(String::as_str).collect();
        Proc::spawn(name, dir.path(), &args)
    };
    let base = |cmd: &str| -> Vec<String> {
        vec![
            cmd.into(),
            "--connect".into(),
            endpoint.clone(),
            "--config".into(),
            config.into(),
        ]
    };
    let mut replay_args = base("replay");
    replay_args.extend(["--stats-secs".into(), "0.2".into()]);
    let mut replay = role("replay", with_sets(replay_args), "replay");
    let mut learner = role("learner", with_sets(base("learner")), "learner");
    let mut actor_args = base("actor");
    actor_args.extend(["--id".into(), "a1".into()]);
    let mut actor = role("actor", with_sets(actor_args), "actor");
    // An actor without credentials, and one with a wrong password: neither gets in.
    let intruder = |id: &str, credentials: &[String]| {
        let mut args = vec!["actor", "--run", RUN, "--connect", &endpoint, "--id", id];
        args.extend(credentials.iter().map(String::as_str));
        Proc::spawn(id, dir.path(), &args)
    };
    let mut anonymous = intruder("anonymous", &[]);
    let mut wrong_password = intruder("wrong", &credential_args(&secrets, "actor", "wrong"));

    // 1. The system trains through the router: episodes stored, the learner samples and
    //    updates, and its weights reach the actor (later episodes carry a policy version > 0).
    // The router may not be listening yet, or still be busy with the five processes starting
    // beside it (each loading libtorch on 2 cores), past one try's 3-s connect timeout: a
    // refused login fails every try, a slow start only the first ones.
    let observer = {
        let deadline = Instant::now() + Duration::from_secs(30);
        loop {
            match session_as(&endpoint, &secrets, Some(("observer", "observer"))).await {
                Ok(session) => break session,
                Err(e) if Instant::now() < deadline => eprintln!("observer, trying again: {e}"),
                Err(e) => panic!("the observer's credentials are accepted: {e}"),
            }
        }
    };
    let keys = RunKeys::new(RUN).unwrap();
    let status_sub = observer
        .declare_subscriber(keys.learner_status())
        .await
        .unwrap();
    let started = Instant::now();
    let mut last_status: Option<LearnerStatus> = None;
    let mut last_stats = None;
    loop {
        let stats = tap_proto::client::stats(&observer, &keys, Duration::from_secs(1))
            .await
            .ok()
            .flatten();
        if let Ok(Ok(sample)) =
            tokio::time::timeout(Duration::from_millis(300), status_sub.recv_async()).await
        {
            last_status = serde_json::from_slice(&sample.payload().to_bytes()).ok();
        }
        let acted_on_weights = stats
            .as_ref()
            .and_then(|s| s.actors.get("a1"))
            .is_some_and(|a| a.last_policy_version > 0);
        let updated = last_status.as_ref().is_some_and(|s| s.updates > 0);
        if acted_on_weights && updated {
            last_stats = stats;
            break;
        }
        if stats.is_some() {
            last_stats = stats;
        }
        for p in [&mut router, &mut replay, &mut learner, &mut actor] {
            assert!(p.is_running(), "{} exited:\n{}", p.name, p.log_text());
        }
        assert!(
            started.elapsed() < Duration::from_secs(240),
            "no training through the secured router; stats {last_stats:#?}, learner \
             {last_status:?}\nreplay:\n{}\nlearner:\n{}\nactor:\n{}",
            replay.log_text(),
            learner.log_text(),
            actor.log_text()
        );
    }
    let stats = last_stats.expect("stats");
    assert!(stats.episodes_stored > 0);

    // 1b. An actor that joins later acts on the learner's weights at once: the learner watches
    //     the actors' liveliness and sends a new one its last weights again.
    let mut late_args = base("actor");
    late_args.extend(["--id".into(), "a2".into()]);
    let mut late = role("late-actor", with_sets(late_args), "actor");
    let started = Instant::now();
    loop {
        let stats = tap_proto::client::stats(&observer, &keys, Duration::from_secs(1))
            .await
            .ok()
            .flatten();
        let a2 = stats.as_ref().and_then(|s| s.actors.get("a2"));
        if a2.is_some_and(|a| a.episodes > 0 && a.last_policy_version > 0) {
            break;
        }
        assert!(
            late.is_running(),
            "the late actor exited:\n{}",
            late.log_text()
        );
        assert!(
            started.elapsed() < Duration::from_secs(120),
            "the late actor acts without weights: {a2:?}\nlearner:\n{}\nlate actor:\n{}",
            learner.log_text(),
            late.log_text()
        );
        tokio::time::sleep(Duration::from_millis(200)).await;
    }

    // 2. No credentials, or a wrong password: the handshake is refused.
    let refused = session_as(&endpoint, &secrets, None).await;
    assert!(refused.is_err(), "a session without credentials connected");
    let refused = session_as(&endpoint, &secrets, Some(("actor", "wrong"))).await;
    assert!(
        refused.is_err(),
        "a session with a wrong password connected"
    );
    let refused = session_as(&endpoint, &secrets, Some(("mallory", "actor"))).await;
    assert!(refused.is_err(), "an unknown user connected");

    // 3. Reading: the replay's credentials receive the actor's episodes; an observer's or an
    //    actor's subscription to episodes, and an observer's to weights, receive nothing.
    let as_replay = session_as(&endpoint, &secrets, Some(("replay", "replay")))
        .await
        .unwrap();
    let as_actor = session_as(&endpoint, &secrets, Some(("actor", "actor")))
        .await
        .unwrap();
    let replay_reads = as_replay
        .declare_subscriber(keys.episodes_any())
        .await
        .unwrap();
    let observer_reads_episodes = observer
        .declare_subscriber(keys.episodes_any())
        .await
        .unwrap();
    let actor_reads_episodes = as_actor
        .declare_subscriber(keys.episodes_any())
        .await
        .unwrap();
    let observer_reads_weights = observer.declare_subscriber(keys.weights()).await.unwrap();
    let actor_reads_weights = as_actor.declare_subscriber(keys.weights()).await.unwrap();

    // 4. Publishing, from sessions other than the readers (a session's own puts reach its own
    //    subscribers without the router): the learner's weights arrive, an actor's or an
    //    observer's do not; an actor's episodes arrive, an observer's or a learner's do not.
    let publisher = |user: &'static str| {
        let (endpoint, secrets) = (endpoint.clone(), secrets.clone());
        async move {
            session_as(&endpoint, &secrets, Some((user, user)))
                .await
                .unwrap()
        }
    };
    let (pub_actor, pub_observer, pub_learner, pub_replay, pub_evaluator) = (
        publisher("actor").await,
        publisher("observer").await,
        publisher("learner").await,
        publisher("replay").await,
        publisher("evaluator").await,
    );
    tokio::time::sleep(Duration::from_millis(500)).await;
    put(&pub_actor, keys.weights(), weights(1_000_001)).await;
    put(&pub_observer, keys.weights(), weights(1_000_002)).await;
    put(&pub_learner, keys.weights(), weights(1_000_003)).await;
    put(&pub_replay, keys.weights(), weights(1_000_004)).await;
    put(&pub_evaluator, keys.weights(), weights(1_000_005)).await;
    put(
        &pub_observer,
        keys.episodes("intruder-observer"),
        encode(&fixtures::episode("intruder-observer", 0, 16)),
    )
    .await;
    put(
        &pub_learner,
        keys.episodes("intruder-learner"),
        encode(&fixtures::episode("intruder-learner", 0, 16)),
    )
    .await;
    put(
        &pub_actor,
        keys.episodes("second-actor"),
        encode(&fixtures::episode("second-actor", 0, 16)),
    )
    .await;

    let window = Duration::from_secs(4);
    let (replay_got, observer_episodes, actor_episodes, observer_weights, actor_weights) = tokio::join!(
        drain(&replay_reads, window),
        drain(&observer_reads_episodes, window),
        drain(&actor_reads_episodes, window),
        drain(&observer_reads_weights, window),
        drain(&actor_reads_weights, window),
    );
    assert!(
        !replay_got.is_empty(),
        "the replay's credentials received no episodes (positive control)"
    );
    assert!(observer_episodes.is_empty(), "an observer read episodes");
    assert!(
        actor_episodes.is_empty(),
        "an actor read other actors' episodes"
    );
    assert!(observer_weights.is_empty(), "an observer read the weights");
    let versions: Vec<u64> = actor_weights
        .iter()
        .filter_map(|b| tap_proto::decode::<Weights>(b, usize::MAX).ok())
        .map(|w| w.version)
        .collect();
    assert!(
        versions.contains(&1_000_003),
        "the learner's weights did not reach an actor: {versions:?}"
    );
    assert!(
        [1_000_001, 1_000_002, 1_000_004, 1_000_005]
            .iter()
            .all(|v| !versions.contains(v)),
        "weights from a non-learner reached an actor: {versions:?}"
    );

    // 6. Episodes leave the replay only through sampling, and only the learner may sample: an
    //    actor's or an observer's sample query is not delivered.
    let request = tap_proto::SampleRequest {
        batch_size: 1,
        max_wait_ms: 500,
        samples_per_insert: None,
        min_policy_version: None,
    };
    let slack = Duration::from_secs(2);
    assert!(
        tap_proto::client::sample(&pub_learner, &keys, &request, slack)
            .await
            .is_ok(),
        "the learner's sample query is answered (positive control)"
    );
    for (who, session) in [("actor", &as_actor), ("observer", &observer)] {
        let answer = tap_proto::client::sample(session, &keys, &request, slack).await;
        assert!(
            !matches!(answer, Ok(tap_proto::SampleReply::Batch { .. })),
            "an {who} sampled episodes"
        );
    }

    // 7. Only the replay serves the replay's queryables: an actor that declares one to feed
    //    the learner its own batches, or grants, is never asked.
    let mut fakes = Vec::new();
    for key in [keys.sample(), keys.admit(), keys.ack()] {
        let queryable = pub_actor
            .declare_queryable(&key)
            .callback(|query| {
                let _ = query
                    .reply(query.key_expr().clone(), b"FAKE".to_vec())
                    .wait();
            })
            .await
            .unwrap();
        fakes.push(queryable);
    }
    tokio::time::sleep(Duration::from_millis(500)).await;
    let replies = pub_learner
        .get(keys.sample())
        .payload(encode(&request))
        .target(zenoh::query::QueryTarget::All)
        .consolidation(zenoh::query::ConsolidationMode::None)
        .timeout(Duration::from_secs(3))
        .await
        .unwrap();
    let mut answers = Vec::new();
    while let Ok(reply) = replies.recv_async().await {
        if let Ok(sample) = reply.result() {
            answers.push(sample.payload().to_bytes().to_vec());
        }
    }
    assert!(!answers.is_empty(), "the replay answers (positive control)");
    assert!(
        answers.iter().all(|a| a.as_slice() != b"FAKE"),
        "an actor's queryable answered the learner's sample query"
    );
    drop(fakes);

    // 5. What the replay stored: the second actor's episode, nothing of the intruders or of the
    //    refused processes (their puts never reached it, so nothing was even rejected).
    let stats = wait_stats_as(&observer, &keys, Duration::from_secs(20), |s| {
        s.actors.contains_key("second-actor")
    })
    .await;
    for id in [
        "intruder-observer",
        "intruder-learner",
        "anonymous",
        "wrong",
    ] {
        assert!(
            !stats.actors.contains_key(id),
            "the replay stored episodes from `{id}`: {:#?}",
            stats.actors
        );
    }
    assert_eq!(stats.rejected_total, 0, "rejected: {:?}", stats.rejected);
    assert!(anonymous.is_running() && wrong_password.is_running());
    drop(anonymous);
    drop(wrong_password);
    for s in [
        observer,
        as_replay,
        as_actor,
        pub_actor,
        pub_observer,
        pub_learner,
        pub_replay,
        pub_evaluator,
    ] {
        let _ = s.close().await;
    }
    actor.terminate();
    learner.terminate();
    replay.terminate();
    router.terminate();
}

async fn wait_stats_as(
    session: &zenoh::Session,
    keys: &RunKeys,
    timeout: Duration,
    done: impl Fn(&tap_proto::ReplayStats) -> bool,
) -> tap_proto::ReplayStats {
    let started = Instant::now();
    let mut last = None;
    while started.elapsed() < timeout {
        if let Ok(Some(s)) = tap_proto::client::stats(session, keys, Duration::from_secs(1)).await {
            if done(&s) {
                return s;
            }
            last = Some(s);
        }
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
    panic!("timed out; last stats: {last:#?}");
}
