//! The samples-per-insert rate limiter, with Reverb's `SampleToInsertRatio` semantics.
//!
//! With `s` the target samples per insert, `m` the minimum size and `e` the error buffer, let
//! `diff = inserts * s - samples` (episodes, counted since the table was created). Then
//! - sampling `n` episodes is allowed when the table holds at least `m` episodes and
//!   `diff - n >= s * m - e`; otherwise the sampler waits (it never over-samples);
//! - inserting is allowed while the table holds fewer than `m` episodes, or while
//!   `diff + s <= s * m + e`. Inserts arrive by publication, which cannot block, so actors ask
//!   first: the replay *grants* inserts ([`RateLimiter::grantable`]), counting granted-but-unused
//!   ones as if inserted, and holds the request while none is allowed, which is where Reverb's
//!   insert blocks. An episode that arrives without a grant is stored all the same (never
//!   dropped) and counted.
//!
//! Without a ratio (`samples_per_insert = None`) this is Reverb's `MinSize`: sampling needs `m`
//! stored episodes, inserting is always allowed.
//!
//! # Shards
//! A replay split into shards limits the whole: each shard adds the other shards' counters
//! ([`Peers`], from their stats topics) to its own, so `diff`, the stored size and the
//! reserved inserts are sums over the shards and the window is the one a single replay would
//! have. The peers' counters are as old as their last stats (a fraction of a second): a shard
//! may let through what the others sampled or granted in that time, beyond the error buffer.

use serde::{Deserialize, Serialize};
use tap_proto::RateLimiterState;

/// The limiter's configuration.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct RateLimiterConfig {
    /// Target episodes sampled per episode inserted (None: no ratio, only the minimum size).
    pub samples_per_insert: Option<f64>,
    /// Episodes stored before sampling may start.
    pub min_size_to_sample: u64,
    /// Tolerated deviation from the ratio, in sampled episodes.
    pub error_buffer: f64,
}

impl Default for RateLimiterConfig {
    fn default() -> Self {
        Self {
            samples_per_insert: None,
            min_size_to_sample: 1,
            error_buffer: 0.0,
        }
    }
}

impl RateLimiterConfig {
    /// Checks the configuration; the error names the offending field.
    pub fn validate(&self) -> Result<(), String> {
        if let Some(s) = self.samples_per_insert {
            if !(s.is_finite() && s > 0.0) {
                return Err(format!(
                    "samples_per_insert = {s}: must be a positive number"
                ));
            }
            // Reverb's condition: a narrower window can block both sides forever.
            if !(self.error_buffer.is_finite() && self.error_buffer >= s.max(1.0)) {
                return Err(format!(
                    "error_buffer = {}: must be at least max(1, samples_per_insert) = {}",
                    self.error_buffer,
                    s.max(1.0)
                ));
            }
        }
        if self.min_size_to_sample == 0 {
            return Err("min_size_to_sample must be at least 1".into());
        }
        Ok(())
    }
}

/// The other shards' counters, summed (all zero for an unsharded replay).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Peers {
    /// Credit their inserts earned.
    pub credit: f64,
    /// Episodes sampled from them.
    pub samples: u64,
    /// Episodes they store.
    pub stored: u64,
    /// Inserts they granted that have not arrived.
    pub reserved: u64,
    /// Actors asking them for grants.
    pub asking_actors: u64,
}

/// The limiter: its configuration and the counters it compares.
///
/// To let a learner ramp its update-to-data ratio, the ratio can change during a run
/// ([`RateLimiter::set_ratio`]); each insert then earns the ratio in force when it happened
/// (`credit = sum_i s_i`, which is `inserts * s` for a fixed ratio), so a change never
/// re-prices the past. The window is centred on the credit earned by the first `m` inserts.
#[derive(Clone, Debug, PartialEq)]
pub struct RateLimiter {
    config: RateLimiterConfig,
    inserts: u64,
    samples: u64,
    credit: f64,
    centre: Option<f64>,
    peers: Peers,
}

/// The counters a checkpoint keeps.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct LimiterCounters {
    /// Samples counted.
    pub samples: u64,
    /// Credit earned by inserts.
    pub credit: f64,
    /// The window's centre, once the minimum size was reached.
    pub centre: Option<f64>,
    /// The ratio in force.
    pub samples_per_insert: Option<f64>,
}

impl RateLimiter {
    /// A limiter that has seen `inserts` inserts, restored from `saved` counters when there are
    /// any (else as if the configured ratio had always held).
    pub fn new(config: RateLimiterConfig, inserts: u64, saved: Option<LimiterCounters>) -> Self {
        let mut limiter = Self {
            config,
            inserts,
            samples: 0,
            credit: 0.0,
            centre: None,
            peers: Peers::default(),
        };
        match saved {
            Some(c) => {
                limiter.samples = c.samples;
                limiter.credit = c.credit;
                limiter.centre = c.centre;
                if let (Some(s), Some(_)) = (c.samples_per_insert, config.samples_per_insert) {
                    limiter.config.samples_per_insert = Some(s);
                }
            }
            None => {
                let s = config.samples_per_insert.unwrap_or(0.0);
                limiter.credit = inserts as f64 * s;
                if inserts >= config.min_size_to_sample {
                    limiter.centre = Some(config.min_size_to_sample as f64 * s);
                }
            }
        }
        limiter
    }

    /// The configuration (with the ratio in force).
    pub fn config(&self) -> &RateLimiterConfig {
        &self.config
    }

    /// The counters to save.
    pub fn counters(&self) -> LimiterCounters {
        LimiterCounters {
            samples: self.samples,
            credit: self.credit,
            centre: self.centre,
            samples_per_insert: self.config.samples_per_insert,
        }
    }

    /// Changes the ratio for future inserts (ignored without a ratio: `MinSize` stays `MinSize`).
    pub fn set_ratio(&mut self, samples_per_insert: f64) -> Result<(), String> {
        if !(samples_per_insert.is_finite()
            && samples_per_insert > 0.0
            && samples_per_insert <= 1e7)
        {
            return Err(format!(
                "samples_per_insert = {samples_per_insert}: must be in (0, 1e7]"
            ));
        }
        if self.config.samples_per_insert.is_some() {
            self.config.samples_per_insert = Some(samples_per_insert);
        }
        Ok(())
    }

    /// Replaces the other shards' counters.
    pub fn set_peers(&mut self, peers: Peers) {
        self.peers = peers;
    }

    /// The other shards' counters, as their latest stats gave them.
    pub fn peers(&self) -> &Peers {
        &self.peers
    }

    /// This shard's own counters, as its peers add them (`credit`, `samples`).
    pub fn own(&self) -> (f64, u64) {
        (self.credit, self.samples)
    }

    /// Credit earned by every shard's inserts.
    fn all_credit(&self) -> f64 {
        self.credit + self.peers.credit
    }

    /// Episodes sampled from every shard.
    pub fn all_samples(&self) -> u64 {
        self.samples + self.peers.samples
    }

    /// The inserts the window spans at the present ratio, `2 * error_buffer / samples_per_insert`
    /// rounded up, plus one (`None`: no ratio).
    pub fn window_inserts(&self) -> Option<f64> {
        let s = self.config.samples_per_insert?;
        Some((2.0 * self.config.error_buffer / s).ceil() + 1.0)
    }

    /// Position in the window: `credit - centre - samples` over all shards, in
    /// [-error_buffer, error_buffer] when the limiter holds (0 before the minimum size is
    /// reached and nothing was sampled).
    fn relative(&self) -> f64 {
        let credit = self.all_credit();
        credit - self.centre.unwrap_or(credit) - self.all_samples() as f64
    }

    /// Whether `n` episodes may be sampled from a table holding `stored` episodes.
    pub fn can_sample(&self, n: u64, stored: u64) -> bool {
        if stored + self.peers.stored < self.config.min_size_to_sample {
            return false;
        }
        match self.config.samples_per_insert {
            None => true,
            Some(_) => self.relative() - n as f64 >= -self.config.error_buffer,
        }
    }

    /// Whether a batch of `n` could ever be sampled (false: it is wider than the window).
    pub fn can_ever_sample(&self, n: u64) -> bool {
        self.config.samples_per_insert.is_none() || 2.0 * self.config.error_buffer >= n as f64
    }

    /// Whether one more episode may be inserted into a table holding `stored` episodes.
    pub fn can_insert(&self, stored: u64) -> bool {
        self.grantable(stored, 0, 1) != Some(0)
    }

    /// How many of `want` further inserts may be granted now, when `reserved` granted ones have
    /// not arrived yet; `None` when there is no ratio (every insert is allowed).
    pub fn grantable(&self, stored: u64, reserved: u64, want: u64) -> Option<u64> {
        let s = self.config.samples_per_insert?;
        let min = self.config.min_size_to_sample;
        let stored = stored + self.peers.stored;
        let reserved = reserved + self.peers.reserved;
        let credit = self.all_credit();
        let samples = self.all_samples() as f64;
        // The centre, or where it will be once the pending inserts reach the minimum size.
        let centre = self
            .centre
            .unwrap_or(credit + min.saturating_sub(stored) as f64 * s);
        let mut granted = 0;
        while granted < want {
            let before = reserved + granted;
            let below_min = stored + before < min;
            let after = credit + (before + 1) as f64 * s - centre - samples;
            if !(below_min || after <= self.config.error_buffer) {
                break;
            }
            granted += 1;
        }
        Some(granted)
    }

    /// Counts an insert into a table that holds `stored` episodes afterwards.
    pub fn inserted(&mut self, stored: u64) {
        self.inserts += 1;
        self.credit += self.config.samples_per_insert.unwrap_or(0.0);
        let all_stored = stored + self.peers.stored;
        let min = self.config.min_size_to_sample;
        if self.centre.is_none() && all_stored >= min {
            // The credit when the shards together held the minimum size, whichever shard saw
            // it first (a single replay sees it at its own insert: all_stored == min).
            let s = self.config.samples_per_insert.unwrap_or(0.0);
            self.centre = Some(self.all_credit() - (all_stored - min) as f64 * s);
        }
    }

    /// Counts `n` sampled episodes.
    pub fn sampled(&mut self, n: u64) {
        self.samples += n;
    }

    /// Counters `(inserts, samples)`.
    pub fn totals(&self) -> (u64, u64) {
        (self.inserts, self.samples)
    }

    /// The state as the stats report it.
    pub fn state(
        &self,
        stored: u64,
        waiting_samplers: u64,
        reserved_inserts: u64,
        inserts_without_grant: u64,
        asking_actors: u64,
    ) -> RateLimiterState {
        RateLimiterState {
            samples_per_insert: self.config.samples_per_insert,
            min_size_to_sample: self.config.min_size_to_sample,
            error_buffer: self.config.error_buffer,
            diff: self.relative(),
            credit: self.credit,
            samples: self.samples,
            can_sample: self.can_sample(1, stored),
            can_insert: self.grantable(stored, reserved_inserts, 1) != Some(0),
            waiting_samplers,
            reserved_inserts,
            inserts_without_grant,
            asking_actors,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ratio(s: f64, m: u64, e: f64) -> RateLimiter {
        let config = RateLimiterConfig {
            samples_per_insert: Some(s),
            min_size_to_sample: m,
            error_buffer: e,
        };
        config.validate().unwrap();
        RateLimiter::new(config, 0, None)
    }

    #[test]
    fn min_size_gates_sampling_only() {
        let l = RateLimiter::new(
            RateLimiterConfig {
                min_size_to_sample: 3,
                ..Default::default()
            },
            0,
            None,
        );
        assert!(!l.can_sample(1, 2));
        assert!(l.can_sample(100, 3));
        assert!(l.can_insert(1_000_000));
    }

    #[test]
    fn ratio_holds_samples_and_inserts_in_the_window() {
        // 2 samples per insert, min size 2, error buffer 4: window on diff is [0, 8].
        let mut l = ratio(2.0, 2, 4.0);
        for stored in 0..2 {
            assert!(!l.can_sample(1, stored));
            assert!(l.can_insert(stored));
            l.inserted(stored + 1);
        }
        // diff = 4: two more inserts allowed (diff 6, 8), then closed.
        assert!(l.can_insert(2));
        l.inserted(3);
        assert!(l.can_insert(3));
        l.inserted(4);
        assert!(!l.can_insert(4), "diff 8 + 2 > 8");
        // Sampling may take diff down to 0: 8 samples, not 9.
        assert!(l.can_sample(8, 4));
        assert!(!l.can_sample(9, 4));
        l.sampled(8);
        assert!(!l.can_sample(1, 4), "would over-sample");
        assert!(l.can_insert(4));
        l.inserted(5);
        assert!(l.can_sample(2, 5));
        assert_eq!(l.totals(), (5, 8));
        // Reverb's diff 2 * 5 - 8 = 2, relative to the window centre 2 * 2 = 4.
        assert_eq!(l.state(5, 0, 0, 0, 0).diff, -2.0);
    }

    #[test]
    fn shards_limit_the_sum_of_their_counters() {
        // Two shards, 1 sample per insert, min size 4, error buffer 2: the window is the one
        // a single replay would have, whatever shard the episodes went to.
        let mut a = ratio(1.0, 4, 2.0);
        let mut b = ratio(1.0, 4, 2.0);
        let sync = |a: &mut RateLimiter, b: &mut RateLimiter, stored: (u64, u64)| {
            let peer = |l: &RateLimiter, stored: u64| {
                let (credit, samples) = l.own();
                Peers {
                    credit,
                    samples,
                    stored,
                    reserved: 0,
                    asking_actors: 0,
                }
            };
            let (pa, pb) = (peer(a, stored.0), peer(b, stored.1));
            a.set_peers(pb);
            b.set_peers(pa);
        };
        // Three episodes into a, one into b: neither alone holds the minimum size.
        for stored in 1..=3 {
            a.inserted(stored);
        }
        sync(&mut a, &mut b, (3, 0));
        assert!(!b.can_sample(1, 0));
        b.inserted(1);
        sync(&mut a, &mut b, (3, 1));
        assert!(a.can_sample(1, 3) && b.can_sample(1, 1), "4 stored in all");
        // Two more inserts fill the window (relative 2); a third is refused on either shard.
        a.inserted(4);
        sync(&mut a, &mut b, (4, 1));
        b.inserted(2);
        sync(&mut a, &mut b, (4, 2));
        assert!(!a.can_insert(4) && !b.can_insert(2));
        // Samples taken from b open the window for inserts into a.
        assert!(b.can_sample(4, 2) && !b.can_sample(5, 2));
        b.sampled(3);
        sync(&mut a, &mut b, (4, 2));
        assert!(a.can_insert(4));
        assert!(
            !a.can_sample(2, 4),
            "one sample left in the window, counted on b"
        );
        assert_eq!(a.state(4, 0, 0, 0, 0).diff, b.state(2, 0, 0, 0, 0).diff);
    }

    #[test]
    fn grants_count_reserved_inserts() {
        // Window on diff [0, 8], 2 samples per insert, min size 2.
        let mut l = ratio(2.0, 2, 4.0);
        // Empty table: 4 inserts fit (diff 2, 4, 6, 8), the fifth would make 10.
        assert_eq!(l.grantable(0, 0, 10), Some(4));
        assert_eq!(l.grantable(0, 3, 10), Some(1));
        assert_eq!(l.grantable(0, 4, 10), Some(0));
        for stored in 1..=4 {
            l.inserted(stored);
        }
        assert_eq!(l.grantable(4, 0, 10), Some(0));
        l.sampled(4);
        assert_eq!(l.grantable(4, 0, 10), Some(2));
        let unlimited = RateLimiter::new(RateLimiterConfig::default(), 0, None);
        assert_eq!(unlimited.grantable(0, 0, 10), None);
    }

    #[test]
    fn a_new_ratio_prices_only_future_inserts() {
        let mut l = ratio(1.0, 1, 4.0);
        l.inserted(1); // reaches the minimum size: centre 1
        for stored in 2..=5 {
            l.inserted(stored); // relative 4
        }
        assert!(!l.can_insert(5));
        l.sampled(4); // relative 0
        l.set_ratio(4.0).unwrap();
        // The old inserts keep their price: one insert at 4 fits (relative 4), a second would not.
        assert_eq!(l.grantable(5, 0, 10), Some(1));
        l.inserted(6);
        assert!(l.can_sample(8, 6));
        assert!(!l.can_sample(9, 6));
        assert!(l.set_ratio(f64::NAN).is_err());
        let saved = l.counters();
        let restored = RateLimiter::new(*l.config(), 6, Some(saved));
        assert_eq!(restored, l);
    }

    #[test]
    fn batches_wider_than_the_window_are_flagged() {
        let l = ratio(1.0, 1, 1.0);
        assert!(l.can_ever_sample(2));
        assert!(!l.can_ever_sample(3));
    }

    #[test]
    fn bad_configs_name_the_field() {
        let bad = RateLimiterConfig {
            samples_per_insert: Some(4.0),
            min_size_to_sample: 1,
            error_buffer: 2.0,
        };
        assert!(bad.validate().unwrap_err().contains("error_buffer"));
        let bad = RateLimiterConfig {
            samples_per_insert: Some(-1.0),
            ..bad
        };
        assert!(bad.validate().unwrap_err().contains("samples_per_insert"));
        let bad = RateLimiterConfig {
            min_size_to_sample: 0,
            ..Default::default()
        };
        assert!(bad.validate().unwrap_err().contains("min_size_to_sample"));
    }
}
