//! The index of the stored episodes, bounded by transitions, with FIFO eviction and uniform
//! sampling.
//!
//! An entry is what sampling, eviction and the counters need of an episode, and where its
//! validated wire frame lies in the episode log; the frames themselves stay on disk and in the
//! byte-bounded [`cache`](crate::cache), so the table's memory is a few dozen bytes per episode
//! whatever the episodes' size. Sampling splices frames into a reply without decoding them (see
//! `tap_proto::encode_sample_batch`).

use crate::storage::Location;
use rand::Rng;
use std::collections::VecDeque;
use std::sync::Arc;

/// One stored episode: its index entry.
#[derive(Clone, Debug)]
pub struct StoredEpisode {
    /// Where its validated `Episode` frame lies in the log.
    pub location: Location,
    /// Its number in this table, from 0 in the order of insertion (the cache's key: it does not
    /// change when compaction moves the frame).
    pub record: u64,
    /// The publishing actor (one allocation per actor, shared by its entries).
    pub actor_id: Arc<str>,
    /// Its process ([`tap_proto::Episode::incarnation`]).
    pub incarnation: u64,
    /// The episode's number within that process ([`tap_proto::Episode::episode_id`]).
    pub seq: u64,
    /// Its transitions.
    pub steps: u64,
    /// The weights version the actor acted with.
    pub policy_version: u64,
}

impl StoredEpisode {
    /// What the table keeps of `episode`, validated and logged at `location` (the table numbers
    /// it when it is inserted).
    pub fn new(episode: tap_proto::Episode, location: Location) -> Self {
        Self {
            steps: episode.transitions(),
            incarnation: episode.incarnation,
            seq: episode.episode_id,
            actor_id: episode.actor_id.into(),
            policy_version: episode.policy_version,
            record: 0,
            location,
        }
    }

    /// Memory one entry takes in the table (the entry, its reference count and its slot), for
    /// the stats.
    pub const INDEX_BYTES: u64 = (std::mem::size_of::<Self>() + 16 + 8) as u64;
}

/// What [`Table::take_oldest`] took out of the table.
#[derive(Debug, Default)]
pub struct Taken {
    /// The batch, oldest first; empty when fewer than asked for were fresh.
    pub batch: Vec<Arc<StoredEpisode>>,
    /// Episodes discarded because an older policy acted them.
    pub stale: Vec<Arc<StoredEpisode>>,
}

/// The episodes currently stored, oldest first.
#[derive(Debug)]
pub struct Table {
    episodes: VecDeque<Arc<StoredEpisode>>,
    transitions: u64,
    capacity: u64,
    next_record: u64,
}

impl Table {
    /// An empty table holding at most `capacity` transitions (at least one episode is kept).
    pub fn new(capacity: u64) -> Self {
        Self {
            episodes: VecDeque::new(),
            transitions: 0,
            capacity,
            next_record: 0,
        }
    }

    /// Episodes stored.
    pub fn len(&self) -> u64 {
        self.episodes.len() as u64
    }

    /// Whether no episode is stored.
    pub fn is_empty(&self) -> bool {
        self.episodes.is_empty()
    }

    /// Transitions stored.
    pub fn transitions(&self) -> u64 {
        self.transitions
    }

    /// Capacity in transitions.
    pub fn capacity(&self) -> u64 {
        self.capacity
    }

    /// Stores `episode` under the next record number (returned with the evicted), evicting the
    /// oldest episodes beyond capacity.
    pub fn insert(&mut self, mut episode: StoredEpisode) -> (u64, Vec<Arc<StoredEpisode>>) {
        episode.record = self.next_record;
        self.next_record += 1;
        let record = episode.record;
        self.transitions += episode.steps;
        self.episodes.push_back(Arc::new(episode));
        let mut evicted = Vec::new();
        while self.transitions > self.capacity && self.episodes.len() > 1 {
            if let Some(old) = self.episodes.pop_front() {
                self.transitions -= old.steps;
                evicted.push(old);
            }
        }
        (record, evicted)
    }

    /// Points the entries, oldest first, at where compaction moved their frames.
    pub fn relocate(&mut self, locations: Vec<Location>) {
        debug_assert_eq!(locations.len(), self.episodes.len());
        for (entry, location) in self.episodes.iter_mut().zip(locations) {
            let mut moved = StoredEpisode::clone(entry);
            moved.location = location;
            *entry = Arc::new(moved);
        }
    }

    /// `n` episodes drawn uniformly with replacement (empty if the table is).
    pub fn sample(&self, n: usize, rng: &mut impl Rng) -> Vec<Arc<StoredEpisode>> {
        if self.episodes.is_empty() {
            return Vec::new();
        }
        (0..n)
            .map(|_| self.episodes[rng.gen_range(0..self.episodes.len())].clone())
            .collect()
    }

    /// On-policy sampling: first discards every episode acted with a policy older than
    /// `min_version`, then, if at least `n` remain, removes and returns the `n` oldest. Each
    /// episode is thus handed out at most once.
    pub fn take_oldest(&mut self, n: usize, min_version: u64) -> Taken {
        let mut taken = Taken::default();
        if self.episodes.iter().any(|e| e.policy_version < min_version) {
            let (fresh, stale): (VecDeque<_>, VecDeque<_>) = self
                .episodes
                .drain(..)
                .partition(|e| e.policy_version >= min_version);
            self.episodes = fresh;
            taken.stale = stale.into();
        }
        if n > 0 && self.episodes.len() >= n {
            taken.batch = self.episodes.drain(..n).collect();
        }
        self.transitions = self.episodes.iter().map(|e| e.steps).sum();
        taken
    }

    /// The stored episodes, oldest first.
    pub fn iter(&self) -> impl Iterator<Item = &Arc<StoredEpisode>> {
        self.episodes.iter()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand_pcg::Pcg64;

    fn ep(id: u8, steps: u64) -> StoredEpisode {
        versioned(id, steps, 0)
    }

    fn versioned(id: u8, steps: u64, policy_version: u64) -> StoredEpisode {
        StoredEpisode {
            location: Location::unreadable(),
            record: 0,
            actor_id: "a".into(),
            incarnation: 1,
            seq: u64::from(id),
            steps,
            policy_version,
        }
    }

    #[test]
    fn takes_fresh_episodes_oldest_first_and_once() {
        let mut t = Table::new(1000);
        for (id, version) in [(1, 1), (2, 2), (3, 1), (4, 2), (5, 3)] {
            t.insert(versioned(id, 10, version));
        }
        let taken = t.take_oldest(2, 2);
        let ids = |v: &[Arc<StoredEpisode>]| v.iter().map(|e| e.seq).collect::<Vec<_>>();
        assert_eq!(ids(&taken.stale), [1, 3]);
        assert_eq!(ids(&taken.batch), [2, 4]);
        assert_eq!((t.len(), t.transitions()), (1, 10));
        // Fewer than asked for: nothing is taken, nothing lost.
        let taken = t.take_oldest(2, 2);
        assert!(taken.batch.is_empty() && taken.stale.is_empty());
        assert_eq!(t.len(), 1);
        let taken = t.take_oldest(1, 3);
        assert_eq!(ids(&taken.batch), [5]);
        assert!(t.is_empty());
        assert_eq!(t.transitions(), 0);
    }

    #[test]
    fn evicts_oldest_beyond_capacity() {
        let mut t = Table::new(40);
        assert!(t.insert(ep(1, 16)).1.is_empty());
        assert!(t.insert(ep(2, 16)).1.is_empty());
        let (record, evicted) = t.insert(ep(3, 16));
        assert_eq!(record, 2);
        assert_eq!(evicted.len(), 1);
        assert_eq!(evicted[0].seq, 1);
        assert_eq!((t.len(), t.transitions()), (2, 32));
        // An episode larger than the capacity is still kept, alone.
        let (_, evicted) = t.insert(ep(4, 100));
        assert_eq!(evicted.len(), 2);
        assert_eq!((t.len(), t.transitions()), (1, 100));
    }

    #[test]
    fn samples_uniformly() {
        let mut t = Table::new(1000);
        for i in 0..4 {
            t.insert(ep(i, 1));
        }
        let mut rng = Pcg64::new(3, 5);
        let mut counts = [0usize; 4];
        for e in t.sample(40_000, &mut rng) {
            counts[e.seq as usize] += 1;
        }
        for c in counts {
            assert!((9_000..11_000).contains(&c), "{counts:?}");
        }
        assert!(Table::new(10).sample(3, &mut rng).is_empty());
    }
}
