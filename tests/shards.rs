//! A replay split into shards, with real processes through a router: each shard stores the
//! episodes of the actors that hash to it and nothing else, `tap stats` shows the shards and
//! their sum, the learner's sampler draws across them in proportion to their sizes, the rate
//! limiter limits the sum, and a shard that dies stops only its share and restores like a
//! single replay does.

mod common;

use common::*;
use std::collections::BTreeMap;
use std::path::Path;
use std::time::{Duration, Instant};
use tap_proto::client::ShardedSampler;
use tap_proto::keys::{RunKeys, Shard};
use tap_proto::{ReplayStats, SampleReply, SampleRequest};

/// Shard `shard` of `run`, connecting to the router at `endpoint`.
fn shard_behind(dir: &Path, endpoint: &str, run: &str, shard: Shard, extra: &[&str]) -> Proc {
    let storage = dir.join(format!("shard-{}", shard.index()));
    let spec = shard.to_string();
    let mut args = vec![
        "replay",
        "--run",
        run,
        "--connect",
        endpoint,
        "--dir",
        storage.to_str().expect("utf-8 path"),
        "--shard",
        &spec,
        "--checkpoint-secs",
        "0.5",
    ];
    if !extra.contains(&"--stats-secs") {
        args.extend_from_slice(&["--stats-secs", "0.2"]);
    }
    args.extend_from_slice(extra);
    Proc::spawn(&format!("replay-{}", shard.index()), dir, &args)
}

/// Actor ids, `per_shard[i]` of them hashing to shard `i` of `per_shard.len()`.
fn ids_for(prefix: &str, per_shard: &[usize]) -> Vec<String> {
    let count = per_shard.len() as u32;
    let mut left = per_shard.to_vec();
    let mut ids = Vec::new();
    for i in 0.. {
        if left.iter().all(|&n| n == 0) {
            break;
        }
        let id = format!("{prefix}{i}");
        let shard = Shard::of_actor(&id, count).index() as usize;
        if left[shard] > 0 {
            left[shard] -= 1;
            ids.push(id);
        }
    }
    ids
}

/// One shard's own stats, through the test session.
async fn shard_stats(session: &zenoh::Session, keys: &RunKeys, shard: Shard) -> ReplayStats {
    let keys = keys.with_shard(shard);
    let started = Instant::now();
    loop {
        if let Ok(Some(s)) = tap_proto::client::stats(session, &keys, Duration::from_secs(1)).await
        {
            return s;
        }
        assert!(
            started.elapsed() < Duration::from_secs(30),
            "shard {shard} publishes no stats"
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

fn request(n: u32) -> SampleRequest {
    SampleRequest {
        batch_size: n,
        max_wait_ms: 1000,
        samples_per_insert: None,
        min_policy_version: None,
    }
}

/// A router on a free loopback port and `count` shards of `run` behind it, each with `extra`'s
/// flags: the endpoint, and the processes (the router first).
fn router_and_shards(dir: &Path, run: &str, count: u32, extra: &[&str]) -> (String, Vec<Proc>) {
    let endpoint = format!("tcp/127.0.0.1:{}", free_port());
    let mut procs = vec![Proc::spawn(
        "router",
        dir,
        &["router", "--listen", &endpoint],
    )];
    let shards = Shard::all(count).expect("a valid shard count");
    procs.extend(
        shards
            .iter()
            .map(|&s| shard_behind(dir, &endpoint, run, s, extra)),
    );
    (endpoint, procs)
}

/// An actor for each of `ids`, each sending to its own of `count` shards.
fn actors_on_shards(
    dir: &Path,
    endpoint: &str,
    run: &str,
    ids: &[String],
    count: u32,
) -> Vec<Proc> {
    let count = count.to_string();
    ids.iter()
        .map(|id| start_actor(dir, endpoint, run, id, &["--replay-shards", &count]))
        .collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn shards_store_their_actors_and_batches_are_uniform_over_all() {
    const RUN: &str = "it-shards";
    let dir = tempfile::tempdir().unwrap();
    let (endpoint, _servers) = router_and_shards(dir.path(), RUN, 3, &[]);
    // 1, 2 and 3 actors: a uniform batch is 1/6, 2/6 and 3/6 from the shards, not a third each.
    let ids = ids_for("sh-a", &[1, 2, 3]);
    let budget = 300u64;
    let actors: Vec<Proc> = ids
        .iter()
        .enumerate()
        .map(|(i, id)| {
            let (seed, max) = (i.to_string(), budget.to_string());
            start_actor(
                dir.path(),
                &endpoint,
                RUN,
                id,
                &[
                    "--replay-shards",
                    "3",
                    "--max-episodes",
                    &max,
                    "--envs",
                    "2",
                    "--seed",
                    &seed,
                ],
            )
        })
        .collect();
    for actor in actors {
        let name = actor.name.clone();
        let log = exits_cleanly(actor, Duration::from_secs(180));
        assert_eq!(
            logged_number(&log, "actor stopped", "episodes"),
            Some(budget),
            "{name}'s own count:\n{log}"
        );
    }

    // `tap stats` sums the shards: exactly what the actors sent, no gap.
    let sum = wait_stats(&endpoint, RUN, Duration::from_secs(30), "the sum", |s| {
        s.episodes_inserted == budget * ids.len() as u64
            && s.shard
                .as_deref()
                .is_some_and(|l| l.split(',').count() == 3)
    });
    for id in &ids {
        let a = &sum.actors[id];
        assert_eq!((a.episodes, a.seq_gaps), (budget, 0), "{id}");
    }

    // Each shard holds exactly its actors' episodes.
    let session = test_session(&endpoint).await;
    let keys = RunKeys::new(RUN).unwrap();
    for shard in Shard::all(3).unwrap() {
        let s = shard_stats(&session, &keys, shard).await;
        let holding: Vec<&String> = s
            .actors
            .iter()
            .filter(|(_, a)| a.episodes > 0)
            .map(|(id, _)| id)
            .collect();
        let expected: Vec<&String> = ids
            .iter()
            .filter(|id| Shard::of_actor(id, 3) == shard)
            .collect();
        assert_eq!(holding, expected, "shard {shard}");
        assert_eq!(s.episodes_stored, budget * expected.len() as u64);
    }

    // The learner's sampler: batches uniform over all 1,800 episodes.
    let mut sampler = ShardedSampler::new(&keys, 3, 7).unwrap();
    let mut from_shard: BTreeMap<u32, u64> = BTreeMap::new();
    let mut drawn = 0u64;
    while drawn < 6_000 {
        match sampler
            .sample(&session, &request(30), Duration::from_secs(5))
            .await
            .unwrap()
        {
            SampleReply::Batch {
                episodes,
                transitions_inserted,
            } => {
                assert_eq!(episodes.len(), 30);
                assert_eq!(transitions_inserted, sum.transitions_inserted);
                for e in episodes {
                    *from_shard
                        .entry(Shard::of_actor(&e.actor_id, 3).index())
                        .or_default() += 1;
                    drawn += 1;
                }
            }
            SampleReply::NotReady { reason } => panic!("not ready: {reason}"),
        }
    }
    for (shard, n) in &from_shard {
        let share = *n as f64 / drawn as f64;
        let expected = (*shard + 1) as f64 / 6.0;
        assert!(
            (share - expected).abs() < 0.03,
            "shard {shard}: {share:.3} of the samples, {expected:.3} of the episodes"
        );
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_rate_limiter_counts_the_sum_of_the_shards() {
    const RUN: &str = "it-shards-limit";
    let dir = tempfile::tempdir().unwrap();
    // Stats every 20 ms: a shard's view of its peers is that old, and what fast actors insert
    // in that time is what the sum can overshoot by.
    let limiter = [
        "--samples-per-insert",
        "1",
        "--min-size",
        "150",
        "--error-buffer",
        "30",
        "--stats-secs",
        "0.02",
    ];
    let (endpoint, _servers) = router_and_shards(dir.path(), RUN, 3, &limiter);
    let ids = ids_for("lim-a", &[1, 1, 1]);
    let _actors = actors_on_shards(dir.path(), &endpoint, RUN, &ids, 3);
    // Inserts stop where one replay would stop them: the minimum size plus the error buffer
    // over all shards, not per shard (which would be three times that).
    let settled = |what: &str| -> ReplayStats {
        let mut last = 0;
        let started = Instant::now();
        loop {
            std::thread::sleep(Duration::from_secs(3));
            let s = stats_once(&endpoint, RUN).expect("stats");
            if s.episodes_inserted > 0 && s.episodes_inserted == last {
                return s;
            }
            last = s.episodes_inserted;
            assert!(
                started.elapsed() < Duration::from_secs(90),
                "{what}: {s:#?}"
            );
        }
    };
    let s = settled("inserts to stop");
    // Each shard may grant, beyond the sum, what its peers inserted since their last stats
    // (20 ms of full-speed actors); shards that limited only themselves would let three times
    // the window in.
    let single = 150 + 30;
    assert!(
        (single..2 * single).contains(&s.episodes_inserted),
        "{} inserted over 3 shards, one replay stops at {single}",
        s.episodes_inserted
    );
    // Sampling 60 from the shards lets about 60 more in, wherever they are sampled from.
    let session = test_session(&endpoint).await;
    let keys = RunKeys::new(RUN).unwrap();
    let mut sampler = ShardedSampler::new(&keys, 3, 1).unwrap();
    let mut sampled = 0;
    while sampled < 60 {
        if let SampleReply::Batch { episodes, .. } = sampler
            .sample(&session, &request(10), Duration::from_secs(5))
            .await
            .unwrap()
        {
            sampled += episodes.len() as u64;
        }
    }
    // However they were spread over the shards, the samples opened the window of the sum:
    // inserts refill it to where one replay would hold them (inserted - sampled at the top of
    // the window), not to three windows.
    let after = settled("inserts to stop again");
    let held = after.episodes_inserted - after.episodes_sampled;
    assert!(after.episodes_sampled >= 60);
    assert!(
        (single - 10..2 * single).contains(&held),
        "inserted {} - sampled {} = {held} over 3 shards, one replay holds {single}",
        after.episodes_inserted,
        after.episodes_sampled
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_dead_shard_stops_only_its_share_and_restores() {
    const RUN: &str = "it-shards-dead";
    let dir = tempfile::tempdir().unwrap();
    let endpoint = format!("tcp/127.0.0.1:{}", free_port());
    let _router = Proc::spawn("router", dir.path(), &["router", "--listen", &endpoint]);
    let shards = Shard::all(2).unwrap();
    let _first = shard_behind(dir.path(), &endpoint, RUN, shards[0], &[]);
    let second = shard_behind(dir.path(), &endpoint, RUN, shards[1], &[]);
    // ids[0] sends to shard 0, ids[1] to shard 1.
    let mut ids = ids_for("dead-a", &[1, 1]);
    ids.sort_by_key(|id| Shard::of_actor(id, 2));
    let actors: Vec<Proc> = ids
        .iter()
        .map(|id| {
            start_actor(
                dir.path(),
                &endpoint,
                RUN,
                id,
                &["--replay-shards", "2", "--envs", "2"],
            )
        })
        .collect();
    let session = test_session(&endpoint).await;
    let keys = RunKeys::new(RUN).unwrap();
    wait_stats(
        &endpoint,
        RUN,
        Duration::from_secs(60),
        "both shards",
        |s| {
            ids.iter()
                .all(|id| s.actors.get(id).is_some_and(|a| a.episodes >= 200))
        },
    );
    second.kill9();
    // The learner's sampler goes on from the shard that is up, and its actor goes on too.
    let mut sampler = ShardedSampler::new(&keys, 2, 3).unwrap();
    let started = Instant::now();
    let mut batches = 0;
    while batches < 20 {
        assert!(
            started.elapsed() < Duration::from_secs(30),
            "no batches with one shard down"
        );
        if let SampleReply::Batch { episodes, .. } = sampler
            .sample(&session, &request(8), Duration::from_secs(2))
            .await
            .unwrap()
        {
            assert!(episodes.iter().all(|e| e.actor_id == ids[0]));
            batches += 1;
        }
    }
    let before = shard_stats(&session, &keys, shards[0])
        .await
        .episodes_inserted;
    tokio::time::sleep(Duration::from_secs(2)).await;
    let s = shard_stats(&session, &keys, shards[0]).await;
    assert!(
        s.episodes_inserted > before,
        "the live shard's actor stopped"
    );

    // Restarted, the shard restores what it had and takes what its actor held meanwhile.
    let _second = shard_behind(dir.path(), &endpoint, RUN, shards[1], &[]);
    let s = shard_stats(&session, &keys, shards[1]).await;
    assert!(s.storage.restored_episodes >= 200, "{:?}", s.storage);
    for actor in actors {
        actor.signal("TERM");
        let name = actor.name.clone();
        let log = exits_cleanly(actor, Duration::from_secs(60));
        let published = logged_number(&log, "actor stopped", "episodes").expect("closing count");
        let shard = Shard::of_actor(&name, 2);
        let stats = wait_stats(&endpoint, RUN, Duration::from_secs(20), &name, |s| {
            s.actors.get(&name).is_some_and(|a| a.episodes == published)
        });
        assert_eq!(stats.actors[&name].seq_gaps, 0, "{name} on shard {shard}");
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_actor_gets_its_share_of_the_inserts_whichever_shard_it_sends_to() {
    const RUN: &str = "it-shards-fair";
    let dir = tempfile::tempdir().unwrap();
    // A narrow window (8 episodes past the ratio), so that the room a batch's samples open is
    // a few episodes, and every actor is always waiting for some.
    let limiter = [
        "--samples-per-insert",
        "1",
        "--min-size",
        "24",
        "--error-buffer",
        "8",
    ];
    let (endpoint, _servers) = router_and_shards(dir.path(), RUN, 2, &limiter);
    // Two actors send to shard 0 and one to shard 1. The shard a batch is drawn from sees the
    // room it opens at once and the other one a stats message later; each must get a third.
    let ids = ids_for("fair-a", &[2, 1]);
    let _actors = actors_on_shards(dir.path(), &endpoint, RUN, &ids, 2);
    let session = test_session(&endpoint).await;
    let keys = RunKeys::new(RUN).unwrap();
    let at_start = wait_stats(
        &endpoint,
        RUN,
        Duration::from_secs(60),
        "every actor alive, the minimum size stored and inserts held",
        |s| {
            ids.iter()
                .all(|id| s.actors.get(id).is_some_and(|a| a.alive))
                && s.episodes_stored >= 24
                && !s.rate_limiter.can_insert
        },
    );
    let mut sampler = ShardedSampler::new(&keys, 2, 5).unwrap();
    let mut sampled = 0;
    let started = Instant::now();
    while sampled < 600 {
        assert!(
            started.elapsed() < Duration::from_secs(90),
            "{sampled} episodes sampled in 90 s"
        );
        if let SampleReply::Batch { episodes, .. } = sampler
            .sample(&session, &request(4), Duration::from_secs(5))
            .await
            .unwrap()
        {
            sampled += episodes.len() as u64;
        }
    }
    let at_end = stats_once(&endpoint, RUN).expect("stats");
    let gained: BTreeMap<&str, u64> = ids
        .iter()
        .map(|id| {
            let episodes = |s: &ReplayStats| s.actors.get(id).map_or(0, |a| a.episodes);
            (id.as_str(), episodes(&at_end) - episodes(&at_start))
        })
        .collect();
    let total: u64 = gained.values().sum();
    assert!(total >= 500, "{total} inserts for {sampled} samples");
    // An equal share is a third each. Given to whoever asked first, the room went to the lone
    // actor of shard 1 at twice the others' rate (half of it), or to shard 0's.
    for (id, &n) in &gained {
        assert!(
            4 * n >= total && 12 * n <= 5 * total,
            "{id} (shard {}) inserted {n} of {total}: {gained:?}",
            Shard::of_actor(id, 2)
        );
    }
}
