//! The frames the replay keeps in memory: a least-recently-used cache bounded in bytes.
//!
//! Every stored episode's frame is in the episode log; this cache holds the ones used lately
//! (those just inserted, and those just sampled), up to `--memory-mb`, so that a replay holds
//! a run of any size in the memory its configuration gives it. A cache at least as large as the
//! table serves every sample from memory; a smaller one serves the rest with positioned reads
//! of the log (the page cache in between). Under uniform sampling the hit rate is about the
//! cached share of the table.

use bytes::Bytes;
use lru::LruCache;

/// Frames by record number (see [`crate::table::StoredEpisode::record`]).
#[derive(Debug)]
pub struct FrameCache {
    frames: LruCache<u64, Bytes>,
    bytes: u64,
    limit: u64,
    hits: u64,
    misses: u64,
    read_bytes: u64,
}

/// What [`FrameCache::state`] reports.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct CacheState {
    /// Bytes of the frames held.
    pub bytes: u64,
    /// The bound.
    pub limit: u64,
    /// Frames held.
    pub frames: u64,
    /// Frames found in the cache.
    pub hits: u64,
    /// Frames read from the log instead.
    pub misses: u64,
    /// Bytes read from the log.
    pub read_bytes: u64,
}

impl FrameCache {
    /// An empty cache holding at most `limit` bytes of frames (0: none, every read goes to disk).
    pub fn new(limit: u64) -> Self {
        Self {
            frames: LruCache::unbounded(),
            bytes: 0,
            limit,
            hits: 0,
            misses: 0,
            read_bytes: 0,
        }
    }

    /// The frame of `record`, if held (it becomes the most recently used); counts a hit or a
    /// miss.
    pub fn get(&mut self, record: u64) -> Option<Bytes> {
        match self.frames.get(&record) {
            Some(frame) => {
                self.hits += 1;
                Some(frame.clone())
            }
            None => {
                self.misses += 1;
                None
            }
        }
    }

    /// Removes and returns the frame of `record`, if held (its episode leaves the table with
    /// it); counts a hit or a miss.
    pub fn take(&mut self, record: u64) -> Option<Bytes> {
        match self.frames.pop(&record) {
            Some(frame) => {
                self.hits += 1;
                self.bytes -= frame.len() as u64;
                Some(frame)
            }
            None => {
                self.misses += 1;
                None
            }
        }
    }

    /// Counts `bytes` read from the log on a miss.
    pub fn count_read(&mut self, bytes: u64) {
        self.read_bytes += bytes;
    }

    /// Holds `frame` as `record`'s, dropping the least recently used frames beyond the bound; a
    /// frame larger than the whole bound is not held.
    pub fn put(&mut self, record: u64, frame: Bytes) {
        let len = frame.len() as u64;
        if len > self.limit {
            return;
        }
        if let Some(old) = self.frames.put(record, frame) {
            self.bytes -= old.len() as u64;
        }
        self.bytes += len;
        while self.bytes > self.limit {
            match self.frames.pop_lru() {
                Some((_, old)) => self.bytes -= old.len() as u64,
                None => break,
            }
        }
    }

    /// Forgets `record` (its episode left the table).
    pub fn remove(&mut self, record: u64) {
        if let Some(old) = self.frames.pop(&record) {
            self.bytes -= old.len() as u64;
        }
    }

    /// Sizes and counters.
    pub fn state(&self) -> CacheState {
        CacheState {
            bytes: self.bytes,
            limit: self.limit,
            frames: self.frames.len() as u64,
            hits: self.hits,
            misses: self.misses,
            read_bytes: self.read_bytes,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame(len: usize) -> Bytes {
        Bytes::from(vec![7u8; len])
    }

    #[test]
    fn stays_within_its_bound_dropping_the_least_recently_used() {
        let mut cache = FrameCache::new(250);
        cache.put(0, frame(100));
        cache.put(1, frame(100));
        assert!(cache.get(0).is_some()); // 0 is now the most recently used
        cache.put(2, frame(100));
        let state = cache.state();
        assert_eq!((state.frames, state.bytes), (2, 200));
        assert!(cache.get(1).is_none(), "1 was the least recently used");
        assert!(cache.get(0).is_some() && cache.get(2).is_some());
        assert_eq!((cache.state().hits, cache.state().misses), (3, 1));
        cache.remove(0);
        assert_eq!(cache.state().bytes, 100);
        // Larger than the bound: not held, nothing else dropped for it.
        cache.put(3, frame(251));
        assert!(cache.get(3).is_none());
        assert_eq!(cache.state().bytes, 100);
    }

    #[test]
    fn a_zero_bound_holds_nothing() {
        let mut cache = FrameCache::new(0);
        cache.put(0, frame(1));
        assert!(cache.get(0).is_none());
        assert_eq!(cache.state().bytes, 0);
    }
}
