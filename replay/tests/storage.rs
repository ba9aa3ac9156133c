//! The episode log survives restarts, torn writes and compaction.

use std::fs::OpenOptions;
use std::io::Write;
use tap_proto::{encode, fixtures};
use tap_replay::storage::{EpisodeLog, LogHeader, ReplayState};

/// The frame of fixture episode `id` of `actor`.
fn frame(actor: &str, id: u64, steps: u32) -> Vec<u8> {
    encode(&fixtures::episode(actor, id, steps))
}

/// The frames the index entries point at, read back from the log.
fn frames(restored: &tap_replay::storage::Restored) -> Vec<Vec<u8>> {
    restored
        .episodes
        .iter()
        .map(|e| e.location.read().unwrap())
        .collect()
}

#[test]
fn appended_episodes_come_back_after_reopening() {
    let dir = tempfile::tempdir().unwrap();
    let (mut log, restored) = EpisodeLog::open(dir.path()).unwrap();
    assert!(restored.episodes.is_empty());
    for id in 0..5 {
        log.append(&frame("a", id, 16)).unwrap();
    }
    let state = ReplayState {
        episodes_sampled: 40,
        sample_batches: 5,
        saved_unix_ms: 1,
        limiter: None,
    };
    log.checkpoint(&state).unwrap();
    log.append(&frame("b", 0, 3)).unwrap();
    drop(log); // no checkpoint: as after kill -9
    let (log, restored) = EpisodeLog::open(dir.path()).unwrap();
    assert_eq!(restored.episodes.len(), 6);
    let last = &restored.episodes[5];
    assert_eq!((&*last.actor_id, last.seq, last.steps), ("b", 0, 3));
    assert_eq!(frames(&restored)[5], frame("b", 0, 3));
    assert_eq!(frames(&restored)[4], frame("a", 4, 16));
    assert_eq!(restored.state, state);
    assert_eq!(restored.truncated_bytes, 0);
    assert_eq!(log.records(), 6);
}

#[test]
fn a_torn_last_record_is_cut_off() {
    let dir = tempfile::tempdir().unwrap();
    let (mut log, _) = EpisodeLog::open(dir.path()).unwrap();
    log.append(&frame("a", 0, 16)).unwrap();
    log.append(&frame("a", 1, 16)).unwrap();
    let good_len = log.bytes();
    drop(log);
    // Half a record, as a crash in the middle of an append leaves it.
    let torn = frame("a", 2, 16);
    let mut f = OpenOptions::new()
        .append(true)
        .open(dir.path().join("episodes.log"))
        .unwrap();
    f.write_all(&(torn.len() as u32).to_le_bytes()).unwrap();
    f.write_all(&crc32fast::hash(&torn).to_le_bytes()).unwrap();
    f.write_all(&torn[..torn.len() / 2]).unwrap();
    drop(f);
    let (mut log, restored) = EpisodeLog::open(dir.path()).unwrap();
    assert_eq!(restored.episodes.len(), 2);
    assert!(restored.truncated_bytes > 0);
    assert_eq!(log.bytes(), good_len);
    // Appending continues cleanly after the cut.
    log.append(&frame("a", 3, 16)).unwrap();
    drop(log);
    let (_, restored) = EpisodeLog::open(dir.path()).unwrap();
    assert_eq!(restored.episodes.len(), 3);
    assert_eq!(frames(&restored)[2], frame("a", 3, 16));
}

#[test]
fn a_flipped_byte_is_detected() {
    let dir = tempfile::tempdir().unwrap();
    let (mut log, _) = EpisodeLog::open(dir.path()).unwrap();
    log.append(&frame("a", 0, 4)).unwrap();
    log.append(&frame("a", 1, 4)).unwrap();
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
    let all: Vec<_> = (0..10)
        .map(|i| log.append(&frame("a", i, 2)).unwrap())
        .collect();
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
    let moved = log.compact(&header, all[7..].iter()).unwrap();
    let read = |locations: &[tap_replay::storage::Location]| -> Vec<Vec<u8>> {
        locations.iter().map(|l| l.read().unwrap()).collect()
    };
    let expected: Vec<_> = (7..10).map(|i| frame("a", i, 2)).collect();
    assert_eq!(
        read(&moved),
        expected,
        "where compaction says the kept records are"
    );
    assert!(moved[0].offset() < all[7].offset());
    // A location into the replaced file (a sample in flight) still reads its frame.
    assert_eq!(all[2].read().unwrap(), frame("a", 2, 2));
    log.append(&frame("a", 10, 2)).unwrap();
    drop(log);
    let (_, restored) = EpisodeLog::open(dir.path()).unwrap();
    assert_eq!(restored.header, header);
    let expected: Vec<_> = (7..=10).map(|i| frame("a", i, 2)).collect();
    assert_eq!(frames(&restored), expected);
}

#[test]
fn foreign_files_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(dir.path().join("episodes.log"), b"hello world, not a log").unwrap();
    let err = EpisodeLog::open(dir.path()).err().expect("must be refused");
    assert!(err.to_string().contains("not a tap episode log"), "{err}");
}

#[test]
fn a_record_changed_after_it_was_written_is_not_served() {
    let dir = tempfile::tempdir().unwrap();
    let (mut log, _) = EpisodeLog::open(dir.path()).unwrap();
    let first = log.append(&frame("a", 0, 4)).unwrap();
    let second = log.append(&frame("a", 1, 4)).unwrap();
    // Flip a byte inside the first frame on disk, under the open log.
    let f = OpenOptions::new()
        .write(true)
        .open(dir.path().join("episodes.log"))
        .unwrap();
    use std::os::unix::fs::FileExt;
    let at = first.offset() + 8 + first.frame_len() as u64 / 2;
    let original = std::fs::read(dir.path().join("episodes.log")).unwrap()[at as usize];
    f.write_all_at(&[original ^ 0x10], at).unwrap();
    let err = first
        .read()
        .expect_err("a changed record must not be served");
    assert!(err.to_string().contains("changed on disk"), "{err}");
    assert_eq!(second.read().unwrap(), frame("a", 1, 4));
}
