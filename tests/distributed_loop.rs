//! The distributed loop with real processes on loopback: a replay server and two actors; episode
//! contents, `tap stats`, kill -9 of an actor, SIGTERM and restart of the replay.

mod common;

use common::*;
use serde_json::json;
use std::collections::BTreeMap;
use std::time::Duration;
use tap_actor::env::circle_square::CircleSquare;
use tap_actor::env::{Environment, FieldData, Observation, Target};
use tap_proto::keys::RunKeys;
use tap_proto::{Episode, ObsData, SampleReply, SampleRequest, Targets};

const RUN: &str = "it-loop";

fn column(e: &Episode, i: usize) -> &[f32] {
    match &e.observations[i].data {
        ObsData::F32(v) => v,
        ObsData::U8(_) => panic!("f32 column expected"),
    }
}

/// Replays `e` through a local CircleSquare: some object centre must reproduce every
/// observation, and the rewards must be the env's.
fn check_circle_square_episode(e: &Episode) {
    assert_eq!(e.task, "circle-square");
    assert_eq!(e.steps, 16);
    assert_eq!(e.action_dim, 2);
    assert_eq!(e.policy_version, 0, "random actions");
    let names: Vec<_> = e.observations.iter().map(|c| c.name.as_str()).collect();
    assert_eq!(names, ["glimpse", "glimpse_pos", "time_step"]);
    assert_eq!(e.terminated.iter().filter(|&&d| d).count(), 1);
    assert!(e.terminated[15]);
    let Targets::Class {
        num_classes: 2,
        labels,
    } = &e.targets
    else {
        panic!("classification targets expected");
    };
    let label = labels[0];
    assert!(labels.iter().all(|&l| l == label) && label < 2);
    let times = column(e, 2);
    for (t, &v) in times.iter().enumerate() {
        assert!((v - (t as f32 / 8.0 - 1.0)).abs() < 1e-6);
    }
    for t in 0..16 {
        let (x, y) = (f64::from(e.actions[2 * t]), f64::from(e.actions[2 * t + 1]));
        assert!(
            x.abs() <= 1.0 && y.abs() <= 1.0,
            "random actions are in [-1, 1]"
        );
        let expected = -(1e-3 * (x * x + y * y).sqrt()) as f32;
        assert!((e.base_rewards[t] - expected).abs() < 1e-9);
    }
    let pos = column(e, 1);
    let glimpses = column(e, 0);
    let start = [f64::from(pos[0]), f64::from(pos[1])];
    let mut matches = 0;
    for row in 0..28 {
        for col in 0..28 {
            let mut env = CircleSquare::new();
            let mut obs = Observation::zeros(env.spec());
            let spec = json!({"label": label, "row": row, "col": col, "start": start});
            env.reset_to(&spec, &mut obs).unwrap();
            let mut rng = rand_pcg::Pcg64::new(0, 0);
            let mut target = Target::Class(9);
            let mut ok = true;
            for t in 0..=16 {
                if t > 0 {
                    env.step(
                        &mut rng,
                        &e.actions[2 * (t - 1)..2 * t],
                        &mut obs,
                        &mut target,
                    );
                }
                let FieldData::F32(g) = &obs.fields[0] else {
                    unreachable!()
                };
                let FieldData::F32(p) = &obs.fields[1] else {
                    unreachable!()
                };
                let g_ok = g
                    .iter()
                    .zip(&glimpses[t * 25..(t + 1) * 25])
                    .all(|(a, b)| (a - b).abs() < 1e-4);
                let p_ok = (p[0] - pos[2 * t]).abs() < 1e-5 && (p[1] - pos[2 * t + 1]).abs() < 1e-5;
                if !(g_ok && p_ok) {
                    ok = false;
                    break;
                }
            }
            matches += usize::from(ok);
        }
    }
    assert!(
        matches >= 1,
        "no CircleSquare episode reproduces the stored observations"
    );
}

/// `n` episodes sampled from the replay of run `run`.
async fn sample(session: &zenoh::Session, run: &str, n: u32) -> Vec<Episode> {
    let keys = RunKeys::new(run).unwrap();
    let request = SampleRequest {
        batch_size: n,
        max_wait_ms: 2000,
        samples_per_insert: None,
        min_policy_version: None,
    };
    match tap_proto::client::sample(session, &keys, &request, Duration::from_secs(5))
        .await
        .expect("sampling")
    {
        SampleReply::Batch { episodes, .. } => episodes,
        SampleReply::NotReady { reason } => panic!("not ready: {reason}"),
    }
}

fn by_actor(episodes: &[Episode]) -> BTreeMap<String, Vec<u64>> {
    let mut ids: BTreeMap<String, Vec<u64>> = BTreeMap::new();
    for e in episodes {
        ids.entry(e.actor_id.clone())
            .or_default()
            .push(e.episode_id);
    }
    ids
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn replay_and_actors_survive_kills_and_restarts() {
    let dir = tempfile::tempdir().unwrap();
    let endpoint = format!("tcp/127.0.0.1:{}", free_port());
    // Nothing may be evicted, or no actor's ids are a prefix: two unpaced actors of an optimised
    // build on a fast CPU pass the default million transitions within the test.
    let capacity: u64 = 1_000_000_000;
    let capacity_flag = capacity.to_string();
    let keep_all = ["--capacity", capacity_flag.as_str()];
    let replay = start_replay(dir.path(), &endpoint, RUN, &keep_all);
    let a1 = start_actor(
        dir.path(),
        &endpoint,
        RUN,
        "a1",
        &["--envs", "16", "--seed", "1"],
    );
    let a2 = start_actor(
        dir.path(),
        &endpoint,
        RUN,
        "a2",
        &["--envs", "4", "--seed", "2"],
    );

    let both = wait_stats(
        &endpoint,
        RUN,
        Duration::from_secs(60),
        "both actors",
        |s| {
            ["a1", "a2"].iter().all(|id| {
                s.actors
                    .get(*id)
                    .is_some_and(|a| a.alive && a.episodes >= 20)
            })
        },
    );
    assert_eq!(both.rejected_total, 0);
    assert_eq!(both.transitions_stored, 16 * both.episodes_stored);

    // Contents: sampled episodes are real CircleSquare rollouts.
    let session = test_session(&endpoint).await;
    let batch = sample(&session, RUN, 12).await;
    assert_eq!(batch.len(), 12);
    for e in &batch {
        check_circle_square_episode(e);
    }

    // kill -9 one actor mid-run: it is seen leaving, the other keeps inserting.
    a1.kill9();
    let gone = wait_stats(
        &endpoint,
        RUN,
        Duration::from_secs(30),
        "a1 to leave",
        |s| s.actors.get("a1").is_some_and(|a| !a.alive),
    );
    // What a1 sent before it died may still be queued; wait until its count settles.
    let mut a1_count = gone.actors["a1"].episodes;
    loop {
        std::thread::sleep(Duration::from_millis(600));
        let now = stats_once(&endpoint, RUN).expect("stats").actors["a1"].episodes;
        if now == a1_count {
            break;
        }
        a1_count = now;
    }
    let a2_count = stats_once(&endpoint, RUN).expect("stats").actors["a2"].episodes;
    let later = wait_stats(
        &endpoint,
        RUN,
        Duration::from_secs(30),
        "a2 to go on",
        |s| s.actors["a2"].episodes > a2_count + 50,
    );
    assert_eq!(
        later.actors["a1"].episodes, a1_count,
        "a dead actor inserts nothing"
    );
    assert!(later.actors["a2"].alive);

    // Stop the other actor cleanly, then the replay with SIGTERM.
    assert!(a2.terminate().success());
    let settled = wait_stats(
        &endpoint,
        RUN,
        Duration::from_secs(30),
        "a2 to leave",
        |s| s.actors.get("a2").is_some_and(|a| !a.alive),
    );
    drop(session);
    assert!(
        replay.terminate().success(),
        "the replay exits cleanly on SIGTERM"
    );

    // On disk: every episode whole, each actor's ids a gap-free prefix (nothing partial).
    let stored = tap_replay::server::read_stored(&dir.path().join("replay"), capacity).unwrap();
    assert_eq!(stored.len() as u64, settled.episodes_stored);
    for (actor, mut ids) in by_actor(&stored) {
        ids.sort_unstable();
        let expected: Vec<u64> = (0..ids.len() as u64).collect();
        assert_eq!(ids, expected, "{actor}'s episodes are a gap-free prefix");
    }
    assert!(stored.iter().all(|e| e.steps == 16 && e.terminated[15]));

    // Restart from the checkpoint: everything is back.
    let replay = start_replay(dir.path(), &endpoint, RUN, &keep_all);
    let back = wait_stats(
        &endpoint,
        RUN,
        Duration::from_secs(30),
        "the restarted replay",
        |_| true,
    );
    assert_eq!(back.episodes_stored, settled.episodes_stored);
    assert_eq!(back.transitions_stored, settled.transitions_stored);
    assert_eq!(back.episodes_inserted, settled.episodes_inserted);
    assert_eq!(back.storage.restored_episodes, settled.episodes_stored);
    for id in ["a1", "a2"] {
        assert_eq!(
            back.actors[id].episodes, settled.actors[id].episodes,
            "{id}"
        );
    }
    assert!(back.episodes_sampled >= 12, "sampling counters survive too");
    let session = test_session(&endpoint).await;
    for e in sample(&session, RUN, 4).await {
        check_circle_square_episode(&e);
    }
    drop(session);
    assert!(replay.terminate().success());
}

/// A uniform replay killed with SIGKILL while actors publish, with no checkpoint since it
/// started (`--checkpoint-secs` out of reach), comes back from its episode log alone with every
/// episode it had reported stored, each whole, and the same per-actor counts as the log holds.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_replay_killed_mid_run_restores_every_episode_from_its_log() {
    const RUN: &str = "it-kill";
    let dir = tempfile::tempdir().unwrap();
    let endpoint = format!("tcp/127.0.0.1:{}", free_port());
    let no_checkpoint = ["--checkpoint-secs", "3600"];
    let replay = start_replay(dir.path(), &endpoint, RUN, &no_checkpoint);
    let actors: Vec<Proc> = ["a1", "a2"]
        .iter()
        .zip(["1", "2"])
        .map(|(id, seed)| {
            start_actor(
                dir.path(),
                &endpoint,
                RUN,
                id,
                &["--envs", "8", "--seed", seed],
            )
        })
        .collect();
    let seen = wait_stats(
        &endpoint,
        RUN,
        Duration::from_secs(60),
        "60 episodes",
        |s| s.episodes_stored >= 60,
    );
    replay.kill9();

    // What the log holds is at least what the replay had reported stored before it died.
    let on_disk = tap_replay::server::read_stored(&dir.path().join("replay"), 1_000_000).unwrap();
    assert!(
        on_disk.len() as u64 >= seen.episodes_stored,
        "{} episodes on disk, {} reported stored",
        on_disk.len(),
        seen.episodes_stored
    );
    assert!(on_disk.iter().all(|e| e.steps == 16 && e.terminated[15]));
    let counts: BTreeMap<String, u64> = by_actor(&on_disk)
        .into_iter()
        .map(|(actor, ids)| (actor, ids.len() as u64))
        .collect();

    // The actors are stopped first, so that the restarted replay holds the log and nothing else.
    for actor in actors {
        actor.kill9();
    }
    let replay = start_replay(dir.path(), &endpoint, RUN, &no_checkpoint);
    let back = wait_stats(
        &endpoint,
        RUN,
        Duration::from_secs(30),
        "the restarted replay",
        |_| true,
    );
    assert_eq!(back.episodes_stored, on_disk.len() as u64);
    assert_eq!(back.storage.restored_episodes, on_disk.len() as u64);
    assert_eq!(back.transitions_stored, 16 * on_disk.len() as u64);
    for (actor, n) in &counts {
        assert_eq!(back.actors[actor].episodes, *n, "{actor}");
    }
    let session = test_session(&endpoint).await;
    for e in sample(&session, RUN, 8).await {
        check_circle_square_episode(&e);
    }
    drop(session);
    assert!(replay.terminate().success());
}
