//! Equal shares of the rate limiter's room for the actors that ask for inserts.
//!
//! The limiter says how many inserts the window has room for ([`crate::rate_limiter`]); given to
//! whoever asks first, up to the 64 an actor asks for at a time, that room is not shared fairly,
//! and across the shards of a replay the unfairness feeds on itself: the learner samples a shard
//! in proportion to its size, the sampled shard sees the room it opened at once and the others
//! only at its next stats (up to 100 ms later), so its own actors take the room, its table grows,
//! and it is sampled more. One three-actor run ended with 901, 146 and 6 inserts.
//!
//! So each sampled episode, on whichever shard, opens `1 / samples_per_insert` inserts that are
//! split equally among the actors asking on every shard: each shard credits its own asking
//! actors their parts (`opened / asking`, with `asking` counted over all shards from the stats),
//! and grants an actor what its credit holds, rounded up (so a credit goes down to -1 at worst),
//! never more than the limiter's room. A shard learns of the others' samples late but never
//! misses them, so over time every asking actor gets the same number of inserts, whichever shard
//! it sends to.
//! - Before the first sample, the window's first fill goes to whoever asks.
//! - An actor counts as asking for [`ASKING_WINDOW`] after its latest request; one that stops
//!   asking (it left, or publishes without asking) hands its credit to this shard's other asking
//!   actors.
//! - A credit holds at most the window's room, so an actor the room never reaches (the others
//!   took more than their parts before a shard heard of them) is owed a bounded amount.
//! - Room nobody is credited with (the window's first fill cut short by the first sample, room
//!   left by the last asking actor of a shard, parts counted for actors a stale stats message
//!   still reported) would otherwise stay unused. Where no other shard's actor asks, this shard
//!   knows it is nobody's and hands it out in equal parts with the credits; where one does, it
//!   may be that actor's part on its way, so only a shard that has granted nothing for
//!   [`STARVED_AFTER`] hands it out.

use std::collections::BTreeMap;
use std::time::{Duration, Instant};

/// An actor counts as asking for grants this long after its latest admission request; a waiting
/// actor asks again at least every second.
pub const ASKING_WINDOW: Duration = Duration::from_secs(2);

/// A shard that has granted nothing for this long gives free room to asking actors whatever
/// their credit (several of the 100 ms stats periods in which the credits catch up).
pub const STARVED_AFTER: Duration = Duration::from_millis(500);

/// One asking actor's account.
#[derive(Clone, Copy, Debug, PartialEq)]
struct Asker {
    /// Inserts opened for it and not yet granted.
    credit: f64,
    /// Its latest request.
    asked: Instant,
}

/// The credits of one shard's asking actors.
#[derive(Clone, Debug)]
pub struct FairShares {
    askers: BTreeMap<String, Asker>,
    /// Episodes sampled over all shards when the credits were last fed (None: no sample yet).
    seen_samples: Option<u64>,
    last_grant: Instant,
}

impl FairShares {
    /// No actor asking yet, at `now`.
    pub fn new(now: Instant) -> Self {
        Self {
            askers: BTreeMap::new(),
            seen_samples: None,
            last_grant: now,
        }
    }

    /// Actors on this shard asking at `now`.
    pub fn asking(&self, now: Instant) -> u64 {
        let asking = self.askers.values();
        asking.filter(|a| now - a.asked < ASKING_WINDOW).count() as u64
    }

    /// Notes that `actor` asks at `now`, and drops the actors that stopped asking.
    pub fn ask(&mut self, actor: &str, now: Instant) {
        match self.askers.get_mut(actor) {
            Some(asker) => asker.asked = now,
            None => {
                let asker = Asker {
                    credit: 0.0,
                    asked: now,
                };
                self.askers.insert(actor.to_owned(), asker);
            }
        }
        let mut left = 0.0;
        self.askers.retain(|_, a| {
            let asking = now - a.asked < ASKING_WINDOW;
            if !asking {
                left += a.credit.max(0.0);
            }
            asking
        });
        self.hand_on(left);
    }

    /// Drops `actor` (false: it was not asking); its credit goes to this shard's other asking
    /// actors in equal parts.
    pub fn leave(&mut self, actor: &str) -> bool {
        let Some(left) = self.askers.remove(actor) else {
            return false;
        };
        self.hand_on(left.credit.max(0.0));
        true
    }

    /// Shares `credit`, left by actors that stopped asking, equally among the others.
    fn hand_on(&mut self, credit: f64) {
        if credit > 0.0 && !self.askers.is_empty() {
            let part = credit / self.askers.len() as f64;
            for a in self.askers.values_mut() {
                a.credit += part;
            }
        }
    }

    /// Credits the inserts opened by the episodes sampled since the last call: `samples` over
    /// all shards, at `samples_per_insert`, shared with `others` actors asking on the other
    /// shards; a credit holds at most `cap` inserts.
    pub fn open(&mut self, samples: u64, samples_per_insert: f64, others: u64, cap: f64) {
        if samples == 0 {
            return;
        }
        let seen = self.seen_samples.get_or_insert(0);
        // Fewer than before: a shard restarted with older counters; count from here.
        let new = samples.saturating_sub(*seen);
        *seen = samples;
        let actors = self.askers.len() as u64 + others;
        if new == 0 || self.askers.is_empty() {
            return;
        }
        let part = new as f64 / samples_per_insert / actors as f64;
        for a in self.askers.values_mut() {
            a.credit = (a.credit + part).min(cap);
        }
    }

    /// How many of `want` inserts `actor` (which has asked) gets at `now`, when the limiter has
    /// room for `free` more (counted up to at least `want` times the asking actors) and `others`
    /// actors ask on the other shards. What it gets is taken from its credit, and, with no
    /// actor asking elsewhere, from an equal part of the room nobody is credited with.
    pub fn grant(&mut self, actor: &str, free: u64, want: u64, others: u64, now: Instant) -> u64 {
        let starved = now - self.last_grant >= STARVED_AFTER;
        let local = self.askers.len() as u64;
        let credited: f64 = self.askers.values().map(|a| a.credit.max(0.0)).sum();
        let Some(asker) = self.askers.get_mut(actor) else {
            return 0;
        };
        let granted = if self.seen_samples.is_none() {
            free.min(want)
        } else {
            let from_credit = if asker.credit > 0.0 {
                (asker.credit.ceil() as u64).min(free).min(want)
            } else {
                0
            };
            asker.credit -= from_credit as f64;
            // Room nobody is credited with (the window's first fill cut short by the first
            // sample, or what the last asking actor of a shard left): where no other shard's
            // actor asks, it is nobody's; where one does, it may be that actor's part on its way
            // to its shard, so only a starved shard hands it out.
            let unclaimed = if others == 0 || starved {
                free.saturating_sub(credited.ceil() as u64)
            } else {
                0
            };
            let more = unclaimed.div_ceil((local + others).max(1));
            from_credit + more.min(free - from_credit).min(want - from_credit)
        };
        if granted > 0 {
            self.last_grant = now;
        }
        granted
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const CAP: f64 = 100.0;

    #[test]
    fn before_any_sample_whoever_asks_gets_the_room() {
        let now = Instant::now();
        let mut shares = FairShares::new(now);
        shares.ask("a", now);
        shares.ask("b", now);
        shares.open(0, 1.0, 0, CAP);
        assert_eq!(shares.grant("a", 32, 64, 0, now), 32);
        assert_eq!(shares.grant("b", 8, 4, 0, now), 4);
    }

    #[test]
    fn the_opened_room_is_split_equally_over_every_shards_asking_actors() {
        let now = Instant::now();
        let mut shares = FairShares::new(now);
        shares.ask("a", now);
        shares.ask("b", now);
        // 12 episodes sampled at 2 samples per insert open 6 inserts; with one actor asking on
        // another shard, 2 are a's, 2 are b's and 2 are that shard's.
        shares.open(12, 2.0, 1, CAP);
        assert_eq!(shares.asking(now), 2);
        assert_eq!(shares.grant("a", 6, 64, 1, now), 2);
        assert_eq!(shares.grant("a", 4, 64, 1, now), 0, "a's part is used");
        assert_eq!(shares.grant("b", 4, 64, 1, now), 2);
        // Never more than the limiter's room, and the rest stays owed.
        shares.open(24, 2.0, 1, CAP);
        assert_eq!(shares.grant("a", 1, 64, 1, now), 1);
        assert_eq!(shares.grant("a", 5, 64, 1, now), 1);
        // A part rounds up: a third of an insert each gives each asker one.
        shares.open(25, 1.0, 1, CAP);
        assert_eq!(
            shares.grant("b", 5, 64, 1, now),
            3,
            "b's 2 owed and a third, rounded up"
        );
        assert_eq!(shares.grant("b", 5, 64, 1, now), 0);
    }

    #[test]
    fn samples_seen_late_are_credited_all_the_same_and_credits_are_capped() {
        let now = Instant::now();
        let mut shares = FairShares::new(now);
        shares.ask("a", now);
        // One actor asks on the other shard, whose 40 samples reach this one in two stats
        // messages: a's half of each.
        shares.open(4, 1.0, 1, CAP);
        shares.open(24, 1.0, 1, CAP);
        shares.open(44, 1.0, 1, CAP);
        assert_eq!(shares.grant("a", 64, 64, 1, now), 22);
        // A shard that restarted with older counters is counted from where it is.
        shares.open(10, 1.0, 1, CAP);
        shares.open(13, 1.0, 1, 2.0);
        shares.open(19, 1.0, 1, 2.0);
        assert_eq!(shares.grant("a", 64, 64, 1, now), 2, "capped at 2, not 4.5");
    }

    #[test]
    fn an_actor_that_stops_asking_leaves_its_credit_to_the_others() {
        let start = Instant::now();
        let mut shares = FairShares::new(start);
        for id in ["a", "b", "c"] {
            shares.ask(id, start);
        }
        shares.open(6, 1.0, 0, CAP);
        let later = start + ASKING_WINDOW / 2;
        shares.ask("a", later);
        shares.ask("b", later);
        // c asked last at the start: gone by now, its 2 split between a and b.
        let now = start + ASKING_WINDOW;
        shares.ask("a", now);
        assert_eq!(shares.asking(now), 2);
        assert_eq!(shares.grant("a", 6, 64, 0, now), 3);
        assert!(shares.leave("b") && !shares.leave("b"));
        assert_eq!(shares.asking(now), 1);
        assert_eq!(shares.grant("b", 64, 64, 0, now), 0, "b left");
    }

    #[test]
    fn room_nobody_is_credited_with_is_shared_where_no_other_shard_asks() {
        let now = Instant::now();
        let mut shares = FairShares::new(now);
        shares.ask("a", now);
        shares.ask("b", now);
        shares.open(4, 1.0, 0, CAP);
        // 10 free, 4 credited (2 each): a gets its 2 and half of the other 6.
        assert_eq!(shares.grant("a", 10, 64, 0, now), 5);
        assert_eq!(
            shares.grant("b", 5, 64, 0, now),
            4,
            "its 2 and half of 3, rounded up"
        );
        // With an actor asking on another shard, the uncredited room may be its own.
        shares.open(8, 1.0, 1, CAP);
        assert_eq!(
            shares.grant("a", 10, 64, 1, now),
            2,
            "4 opened, a third of it"
        );
    }

    #[test]
    fn a_starved_shard_gives_free_room_whatever_the_credit() {
        let start = Instant::now();
        let mut shares = FairShares::new(start);
        shares.ask("a", start);
        shares.ask("b", start);
        // A third of 4 each, with one actor asking on another shard; each gets 2, rounded up.
        shares.open(4, 1.0, 1, CAP);
        assert_eq!(shares.grant("a", 4, 64, 1, start), 2);
        assert_eq!(shares.grant("b", 2, 64, 1, start), 2);
        // Room that nobody here is credited with: nothing until the shard has starved.
        let soon = start + STARVED_AFTER / 2;
        assert_eq!(shares.grant("a", 6, 64, 1, soon), 0);
        let starved = start + STARVED_AFTER;
        assert_eq!(
            shares.grant("a", 6, 64, 1, starved),
            2,
            "a third of the free room"
        );
        assert_eq!(
            shares.grant("b", 4, 64, 1, starved),
            0,
            "a grant ended the starving"
        );
    }
}
