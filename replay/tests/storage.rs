//! The episode log survives restarts, torn writes and compaction.

use std::fs::OpenOptions;
use std::io::Write;
use tap_proto::{encode, fixtures};
use tap_replay::storage::{EpisodeLog, LogHeader, ReplayState};
use tap_replay::table::StoredEpisode;

fn stored(actor: &str, id: u64, steps: u32) -> StoredEpisode {
    let episode = fixtures::episode(actor, id, steps);
    let frame = encode(&episode);
    StoredEpisode::new(episode, frame)
}

#[test]
fn appended_episodes_come_back_after_reopening() {
    let dir = tempfile::tempdir().unwrap();
    let (mut log, restored) = EpisodeLog::open(dir.path()).unwrap();
    assert!(restored.episodes.is_empty());
    for id in 0..5 {
        log.append(&stored("a", id, 16).frame).unwrap();
    }
    let state = ReplayState {
        episodes_sampled: 40,
        sample_batches: 5,
        saved_unix_ms: 1,
        limiter: None,
    };
    log.checkpoint(&state).unwrap();
    log.append(&stored("b", 0, 3).frame).unwrap();
    drop(log); // no checkpoint: as after kill -9
    let (log, restored) = EpisodeLog::open(dir.path()).unwrap();
    assert_eq!(restored.episodes.len(), 6);
    assert_eq!(restored.episodes[5], stored("b", 0, 3));
    assert_eq!(restored.state, state);
    assert_eq!(restored.truncated_bytes, 0);
    assert_eq!(log.records(), 6);
}

#[test]
fn a_torn_last_record_is_cut_off() {
    let dir = tempfile::tempdir().unwrap();
    let (mut log, _) = EpisodeLog::open(dir.path()).unwrap();
    log.append(&stored("a", 0, 16).frame).unwrap();
    log.append(&stored("a", 1, 16).frame).unwrap();
    let good_len = log.bytes();
    drop(log);
    // Half a record, as a crash in the middle of an append leaves it.
    let frame = stored("a", 2, 16).frame;
    let mut f = OpenOptions::new()
        .append(true)
        .open(dir.path().join("episodes.log"))
        .unwrap();
    f.write_all(&(frame.len() as u32).to_le_bytes()).unwrap();
    f.write_all(&crc32fast::hash(&frame).to_le_bytes()).unwrap();
    f.write_all(&frame[..frame.len() / 2]).unwrap();
    drop(f);
    let (mut log, restored) = EpisodeLog::open(dir.path()).unwrap();
    assert_eq!(restored.episodes.len(), 2);
    assert!(restored.truncated_bytes > 0);
    assert_eq!(log.bytes(), good_len);
    // Appending continues cleanly after the cut.
    log.append(&stored("a", 3, 16).frame).unwrap();
    drop(log);
    let (_, restored) = EpisodeLog::open(dir.path()).unwrap();
    assert_eq!(restored.episodes.len(), 3);
    assert_eq!(restored.episodes[2], stored("a", 3, 16));
}

#[test]
fn a_flipped_byte_is_detected() {
    let dir = tempfile::tempdir().unwrap();
    let (mut log, _) = EpisodeLog::open(dir.path()).unwrap();
    log.append(&stored("a", 0, 4).frame).unwrap();
    log.append(&stored("a", 1, 4).frame).unwrap();
    drop(log);
    let path = dir.path().join("episodes.log");
    let mut bytes = std::fs::read(&path).unwrap();
    let n = bytes.len();
    bytes[n - 5] ^= 0x40;
    std::fs::write(&path, bytes).unwrap();
    let err = EpisodeLog::open(dir.path())
        .err()
        .expect("damage must be refused");
    assert!(err.to_string().contains("damaged record"), "{err}");
    assert!(err.to_string().contains("1 records before it"), "{err}");
}

#[test]
fn compaction_keeps_live_episodes_and_counts() {
    let dir = tempfile::tempdir().unwrap();
    let (mut log, _) = EpisodeLog::open(dir.path()).unwrap();
    let all: Vec<_> = (0..10).map(|i| stored("a", i, 2)).collect();
    for e in &all {
        log.append(&e.frame).unwrap();
    }
    let mut header = LogHeader {
        base_episodes: 7,
        base_transitions: 14,
        ..LogHeader::default()
    };
    header.base_actors.insert(
        "a".into(),
        tap_replay::storage::ActorCounts {
            episodes: 7,
            transitions: 14,
        },
    );
    log.compact(&header, all[7..].iter()).unwrap();
    log.append(&stored("a", 10, 2).frame).unwrap();
    drop(log);
    let (_, restored) = EpisodeLog::open(dir.path()).unwrap();
    assert_eq!(restored.header, header);
    let ids: Vec<_> = restored.episodes.iter().map(|e| e.frame.clone()).collect();
    let expected: Vec<_> = (7..=10).map(|i| stored("a", i, 2).frame).collect();
    assert_eq!(ids, expected);
}

#[test]
fn foreign_files_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(dir.path().join("episodes.log"), b"hello world, not a log").unwrap();
    let err = EpisodeLog::open(dir.path()).err().expect("must be refused");
    assert!(err.to_string().contains("not a tap episode log"), "{err}");
}
