//! A replay whose memory is bounded by `--memory-mb`, not by its capacity, through a real
//! process: the frames beyond the cache are read back from the episode log, every sampled
//! episode is the one that was published, sampling stays uniform over all of them (not only the
//! cached ones), the cache stays within its bound, resident memory stays flat while the log grows
//! far past it, and eviction, compaction, a kill -9 restart and the `fifo` mode behave as with
//! everything in memory.

mod common;

use common::*;
use std::collections::BTreeSet;
use std::time::Duration;
use tap_proto::keys::RunKeys;
use tap_proto::{encode, fixtures, Episode, ReplayStats, SampleReply, SampleRequest};

const STEPS: u32 = 64;

async fn publish(session: &zenoh::Session, keys: &RunKeys, ids: std::ops::Range<u64>) {
    publish_steps(session, keys, ids, STEPS).await;
}

/// Fixture episodes `ids` of actor `a1`, `steps` long each.
async fn publish_steps(
    session: &zenoh::Session,
    keys: &RunKeys,
    ids: std::ops::Range<u64>,
    steps: u32,
) {
    for id in ids {
        put(
            session,
            keys.episodes("a1"),
            encode(&fixtures::episode("a1", id, steps)),
        )
        .await;
    }
}

/// `batches` batches of `n`, each episode checked against the fixture it was made from; the ids
/// seen.
async fn sample_checked(
    session: &zenoh::Session,
    keys: &RunKeys,
    batches: usize,
    n: u32,
    fifo: bool,
) -> Vec<u64> {
    let request = SampleRequest {
        batch_size: n,
        max_wait_ms: 2000,
        samples_per_insert: None,
        min_policy_version: fifo.then_some(0),
    };
    let mut seen = Vec::new();
    for _ in 0..batches {
        let reply = tap_proto::client::sample(session, keys, &request, Duration::from_secs(10))
            .await
            .expect("the replay answers");
        let SampleReply::Batch { episodes, .. } = reply else {
            panic!("no batch: {reply:?}");
        };
        assert_eq!(episodes.len(), n as usize);
        for e in episodes {
            let expected: Episode = fixtures::episode("a1", e.episode_id, STEPS);
            assert_eq!(e, expected, "episode {} came back changed", e.episode_id);
            seen.push(e.episode_id);
        }
    }
    seen
}

fn stored(endpoint: &str, run: &str, n: u64) -> ReplayStats {
    wait_stats(
        endpoint,
        run,
        Duration::from_secs(60),
        "the episodes",
        |s| s.episodes_inserted >= n,
    )
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_replay_larger_than_its_memory_serves_every_episode_from_its_log() {
    const RUN: &str = "it-memory";
    let dir = tempfile::tempdir().unwrap();
    let endpoint = format!("tcp/127.0.0.1:{}", free_port());
    let (replay, session) = ready_replay(dir.path(), &endpoint, RUN, &["--memory-mb", "1"]).await;
    let keys = RunKeys::new(RUN).unwrap();
    let frame_bytes = encode(&fixtures::episode("a1", 0, STEPS)).len() as u64;
    let n = 2000;
    assert!(
        n * frame_bytes > 8 << 20,
        "the table must be several times the cache"
    );
    publish(&session, &keys, 0..n).await;
    let s = stored(&endpoint, RUN, n);
    let m = &s.storage.memory;
    assert_eq!(m.cache_limit_bytes, 1 << 20);
    assert!(m.cache_bytes <= 1 << 20, "{m:?}");
    assert!(m.cache_episodes > 0 && m.cache_episodes < n / 4, "{m:?}");
    assert!(m.index_bytes > 0 && m.index_bytes < n * 256, "{m:?}");

    let seen = sample_checked(&session, &keys, 200, 16, false).await;
    // Uniform over all 2000, not over the ~100 cached: the first half (long out of the cache)
    // is sampled about as often as the second.
    let old = seen.iter().filter(|&&id| id < n / 2).count() as f64 / seen.len() as f64;
    assert!((0.4..0.6).contains(&old), "share of old episodes {old}");
    assert!(seen.iter().collect::<BTreeSet<_>>().len() > 1000);
    let s = stats_once(&endpoint, RUN).expect("stats");
    let m = &s.storage.memory;
    assert!(m.cache_misses > m.cache_hits, "{m:?}");
    assert!(m.log_read_bytes >= m.cache_misses * frame_bytes, "{m:?}");
    assert!(m.cache_bytes <= 1 << 20, "{m:?}");

    // kill -9 and restart: the index comes back from the log, the cache empty.
    replay.kill9();
    let _replay = start_replay(dir.path(), &endpoint, RUN, &["--memory-mb", "1"]);
    let s = stored(&endpoint, RUN, n);
    assert_eq!(s.episodes_stored, n);
    assert_eq!(s.storage.memory.cache_episodes, 0);
    let seen = sample_checked(&session, &keys, 50, 16, false).await;
    assert!(seen.iter().collect::<BTreeSet<_>>().len() > 300);
    let m = stats_once(&endpoint, RUN).expect("stats").storage.memory;
    assert!(m.cache_misses > 0 && m.cache_bytes <= 1 << 20, "{m:?}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn eviction_and_compaction_move_frames_that_are_still_served() {
    const RUN: &str = "it-memory-evict";
    let dir = tempfile::tempdir().unwrap();
    let endpoint = format!("tcp/127.0.0.1:{}", free_port());
    // 100 episodes fit; 600 are published, so the log is compacted several times while nothing
    // but the log holds most frames (no cache at all).
    let capacity = (100 * STEPS).to_string();
    let args = ["--memory-mb", "0", "--capacity", capacity.as_str()];
    let (replay, session) = ready_replay(dir.path(), &endpoint, RUN, &args).await;
    let keys = RunKeys::new(RUN).unwrap();
    for round in 0..6 {
        publish(&session, &keys, round * 100..(round + 1) * 100).await;
        let s = stored(&endpoint, RUN, (round + 1) * 100);
        assert_eq!(s.episodes_stored, 100);
        let seen = sample_checked(&session, &keys, 20, 8, false).await;
        assert!(
            seen.iter().all(|&id| id >= round * 100),
            "an evicted episode was sampled in round {round}: {seen:?}"
        );
    }
    let s = stats_once(&endpoint, RUN).expect("stats");
    assert_eq!(s.storage.memory.cache_hits, 0);
    assert_eq!(s.storage.memory.cache_bytes, 0);
    // The log was compacted: it holds about the 100 live episodes, not all 600.
    let frame_bytes = encode(&fixtures::episode("a1", 0, STEPS)).len() as u64;
    assert!(s.storage.log_bytes < 400 * frame_bytes, "{:?}", s.storage);
    // The replaced files are closed once no entry points into them, so their disk space comes
    // back: the replay holds no deleted log open.
    let fds = std::fs::read_dir(format!("/proc/{}/fd", replay.pid())).unwrap();
    let deleted: Vec<_> = fds
        .filter_map(|fd| std::fs::read_link(fd.ok()?.path()).ok())
        .filter(|target| target.to_string_lossy().contains("(deleted)"))
        .collect();
    assert!(deleted.is_empty(), "replaced logs still open: {deleted:?}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_fifo_mode_hands_out_each_episode_once_from_the_log() {
    const RUN: &str = "it-memory-fifo";
    let dir = tempfile::tempdir().unwrap();
    let endpoint = format!("tcp/127.0.0.1:{}", free_port());
    let args = ["--memory-mb", "0", "--sampling", "fifo"];
    let (_replay, session) = ready_replay(dir.path(), &endpoint, RUN, &args).await;
    let keys = RunKeys::new(RUN).unwrap();
    publish(&session, &keys, 0..40).await;
    stored(&endpoint, RUN, 40);
    let seen = sample_checked(&session, &keys, 5, 8, true).await;
    assert_eq!(seen, (0..40).collect::<Vec<_>>(), "oldest first, each once");
    // The stats go out on a period, so the first snapshot may predate the last batch.
    let s = wait_stats(
        &endpoint,
        RUN,
        Duration::from_secs(30),
        "every episode handed out",
        |s| s.episodes_stored == 0,
    );
    assert_eq!(s.storage.memory.cache_misses, 40);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn resident_memory_stays_flat_while_the_log_grows_past_the_cache() {
    const RUN: &str = "it-memory-flat";
    // Tactile-sized episodes (~115 kB each), ~340 MB of them through a 4 MiB cache.
    const LONG: u32 = 1024;
    let dir = tempfile::tempdir().unwrap();
    let endpoint = format!("tcp/127.0.0.1:{}", free_port());
    let (_replay, session) = ready_replay(
        dir.path(),
        &endpoint,
        RUN,
        &["--memory-mb", "4", "--capacity", "100000000"],
    )
    .await;
    let keys = RunKeys::new(RUN).unwrap();
    let frame_bytes = encode(&fixtures::episode("a1", 0, LONG)).len() as u64;
    let n = 3000u64;
    let idle = stored(&endpoint, RUN, 0).storage.memory.resident_bytes;
    // The first half warms up what every replay holds (zenoh's buffers, the cache, the
    // allocator's arenas: measured, they stop growing after ~1,000 such episodes); from there
    // on only the index may grow (104 bytes an episode).
    //
    // The episodes go out in paced chunks, as actors' do. Unpaced, a replay that falls behind
    // (2 cores shared with the other tests) fills its episode queue (256 of these episodes,
    // ~29 MB) in whichever half it falls behind in, and the process keeps its peak heap
    // (`keep_freed_memory`): a bounded peak that says nothing about the log.
    const CHUNK: u64 = 128;
    let publish_paced = |ids: std::ops::Range<u64>| {
        let (session, keys, endpoint) = (&session, &keys, &endpoint);
        async move {
            for start in ids.clone().step_by(CHUNK as usize) {
                let end = (start + CHUNK).min(ids.end);
                publish_steps(session, keys, start..end, LONG).await;
                stored(endpoint, RUN, end);
            }
        }
    };
    publish_paced(0..n / 2).await;
    let early = stored(&endpoint, RUN, n / 2).storage.memory.resident_bytes;
    publish_paced(n / 2..n).await;
    let s = stored(&endpoint, RUN, n);
    let late = s.storage.memory.resident_bytes;
    let added = (n - n / 2) * frame_bytes;
    let grown = late.saturating_sub(early);
    eprintln!(
        "resident {} MiB idle, {} MiB after {} episodes, {} MiB after {n} ({} MiB of frames added)",
        idle >> 20,
        early >> 20,
        n / 2,
        late >> 20,
        added >> 20
    );
    assert!(early > 0, "the replay reports no resident memory");
    assert!(added > 150 << 20, "the log must grow well past the cache");
    assert!(
        grown < added / 8,
        "resident memory grew {} MiB while {} MiB of frames went to the log: {:?}",
        grown >> 20,
        added >> 20,
        s.storage.memory
    );
    assert!(
        s.storage.memory.cache_bytes <= 4 << 20,
        "{:?}",
        s.storage.memory
    );
}
