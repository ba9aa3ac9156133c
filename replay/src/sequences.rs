//! Which episodes of each actor process the replay has received.
//!
//! Actors number the episodes they publish (`Episode::episode_id`, from 0 per process,
//! `Episode::incarnation`) and keep each one until the replay acknowledges it. The replay keeps,
//! per process, the prefix it has whole and the numbers it has above it (around a gap): that
//! answers the actor's [`AckRequest`](tap_proto::AckRequest), tells a resend from a new episode,
//! and counts the gaps `tap stats` shows. The state is small (a counter plus the numbers around a
//! gap) and survives restarts: the log's header carries it for compacted-away episodes, and the
//! records in the log add theirs back at restore.

use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, BTreeSet};
use tap_proto::validate::MAX_ACK_BEYOND;
use tap_proto::AckReply;

/// One actor process's episodes as received.
#[derive(Clone, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Sequence {
    /// Episodes `0..whole` have all been received.
    pub whole: u64,
    /// Numbers above `whole` received (episodes that arrived after a gap).
    pub beyond: BTreeSet<u64>,
}

impl Sequence {
    /// Whether episode `seq` has been received.
    pub fn has(&self, seq: u64) -> bool {
        seq < self.whole || self.beyond.contains(&seq)
    }

    /// Records episode `seq`; false if it had been received already.
    pub fn mark(&mut self, seq: u64) -> bool {
        if self.has(seq) {
            return false;
        }
        if seq == self.whole {
            self.whole += 1;
            while self.beyond.remove(&self.whole) {
                self.whole += 1;
            }
        } else {
            self.beyond.insert(seq);
        }
        true
    }

    /// Numbers below the highest received that have not arrived.
    pub fn gaps(&self) -> u64 {
        match self.beyond.last() {
            Some(&top) => top + 1 - self.whole - self.beyond.len() as u64,
            None => 0,
        }
    }

    /// The acknowledgement of what has arrived: an actor resends what lies beyond the listed
    /// numbers as if missing (the replay drops the copies).
    pub fn ack(&self) -> AckReply {
        AckReply {
            received: self.whole,
            beyond: self.beyond.iter().copied().take(MAX_ACK_BEYOND).collect(),
        }
    }
}

/// Every actor process's [`Sequence`], by actor id and incarnation.
#[derive(Clone, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Sequences {
    by_actor: BTreeMap<String, BTreeMap<u64, Sequence>>,
}

impl Sequences {
    /// Whether episode `seq` of process `(actor, incarnation)` has been received.
    pub fn has(&self, actor: &str, incarnation: u64, seq: u64) -> bool {
        self.by_actor
            .get(actor)
            .and_then(|p| p.get(&incarnation))
            .is_some_and(|s| s.has(seq))
    }

    /// Records an episode; false if it had been received already.
    pub fn mark(&mut self, actor: &str, incarnation: u64, seq: u64) -> bool {
        // Every insert passes here: no new key string for an actor already known.
        if let Some(processes) = self.by_actor.get_mut(actor) {
            return processes.entry(incarnation).or_default().mark(seq);
        }
        self.by_actor
            .entry(actor.to_owned())
            .or_default()
            .entry(incarnation)
            .or_default()
            .mark(seq)
    }

    /// The acknowledgement for one process (nothing received: all zero).
    pub fn ack(&self, actor: &str, incarnation: u64) -> AckReply {
        self.by_actor
            .get(actor)
            .and_then(|p| p.get(&incarnation))
            .map(Sequence::ack)
            .unwrap_or(AckReply {
                received: 0,
                beyond: Vec::new(),
            })
    }

    /// An actor id's missing episodes (summed over its processes) and its processes seen.
    pub fn summary(&self, actor: &str) -> (u64, u64) {
        self.by_actor.get(actor).map_or((0, 0), |p| {
            (p.values().map(Sequence::gaps).sum(), p.len() as u64)
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_whole_prefix_grows_over_filled_gaps_and_resends_are_refused() {
        let mut s = Sequence::default();
        assert!(s.mark(0));
        assert!(s.mark(2));
        assert!(s.mark(4));
        assert_eq!((s.whole, s.gaps()), (1, 2));
        assert_eq!(s.ack().beyond, [2, 4]);
        assert!(!s.mark(0) && !s.mark(2), "resends");
        assert!(s.mark(1));
        assert_eq!((s.whole, s.gaps()), (3, 1));
        assert!(s.mark(3));
        assert_eq!((s.whole, s.gaps(), s.beyond.len()), (5, 0, 0));
        assert_eq!(s.ack().received, 5);
    }

    #[test]
    fn processes_of_one_actor_id_are_counted_apart() {
        let mut all = Sequences::default();
        assert!(all.mark("a", 1, 0));
        assert!(all.mark("a", 2, 0), "a restarted process starts again at 0");
        assert!(all.mark("a", 2, 3));
        assert!(!all.mark("a", 1, 0));
        assert!(all.has("a", 2, 3) && !all.has("a", 2, 1) && !all.has("b", 1, 0));
        assert_eq!(all.summary("a"), (2, 2));
        assert_eq!(all.ack("a", 2).received, 1);
        assert_eq!(all.ack("b", 7).received, 0);
        let json = serde_json::to_string(&all).unwrap();
        assert_eq!(serde_json::from_str::<Sequences>(&json).unwrap(), all);
    }
}
