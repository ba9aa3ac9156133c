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

/// The limiter: its configuration and the two counters it compares.
#[derive(Clone, Debug, PartialEq)]
pub struct RateLimiter {
    config: RateLimiterConfig,
    inserts: u64,
    samples: u64,
}

impl RateLimiter {
    /// A limiter that has seen `inserts` inserts and `samples` samples (restored counters).
    pub fn new(config: RateLimiterConfig, inserts: u64, samples: u64) -> Self {
        Self {
            config,
            inserts,
            samples,
        }
    }

    /// The configuration.
    pub fn config(&self) -> &RateLimiterConfig {
        &self.config
    }

    fn diff(&self) -> f64 {
        let s = self.config.samples_per_insert.unwrap_or(0.0);
        self.inserts as f64 * s - self.samples as f64
    }

    fn window(&self) -> Option<(f64, f64)> {
        self.config.samples_per_insert.map(|s| {
            let centre = s * self.config.min_size_to_sample as f64;
            (
                centre - self.config.error_buffer,
                centre + self.config.error_buffer,
            )
        })
    }

    /// Whether `n` episodes may be sampled from a table holding `stored` episodes.
    pub fn can_sample(&self, n: u64, stored: u64) -> bool {
        if stored < self.config.min_size_to_sample {
            return false;
        }
        match self.window() {
            None => true,
            Some((min_diff, _)) => self.diff() - n as f64 >= min_diff,
        }
    }

    /// Whether a batch of `n` could ever be sampled (false: it is wider than the window).
    pub fn can_ever_sample(&self, n: u64) -> bool {
        match self.window() {
            Some((min_diff, max_diff)) => max_diff - min_diff >= n as f64,
            None => true,
        }
    }

    /// Whether one more episode may be inserted into a table holding `stored` episodes.
    pub fn can_insert(&self, stored: u64) -> bool {
        self.grantable(stored, 0, 1) != Some(0)
    }

    /// How many of `want` further inserts may be granted now, when `reserved` granted ones have
    /// not arrived yet; `None` when there is no ratio (every insert is allowed).
    pub fn grantable(&self, stored: u64, reserved: u64, want: u64) -> Option<u64> {
        let s = self.config.samples_per_insert?;
        let (_, max_diff) = self.window()?;
        let mut granted = 0;
        while granted < want {
            let before = reserved + granted;
            let below_min = stored + before < self.config.min_size_to_sample;
            if !(below_min || self.diff() + (before + 1) as f64 * s <= max_diff) {
                break;
            }
            granted += 1;
        }
        Some(granted)
    }

    /// Counts an insert.
    pub fn inserted(&mut self) {
        self.inserts += 1;
    }

    /// Counts `n` sampled episodes.
    pub fn sampled(&mut self, n: u64) {
        self.samples += n;
    }

    /// Counters `(inserts, samples)`.
    pub fn counters(&self) -> (u64, u64) {
        (self.inserts, self.samples)
    }

    /// The state as the stats report it.
    pub fn state(
        &self,
        stored: u64,
        waiting_samplers: u64,
        reserved_inserts: u64,
        inserts_without_grant: u64,
    ) -> RateLimiterState {
        RateLimiterState {
            samples_per_insert: self.config.samples_per_insert,
            min_size_to_sample: self.config.min_size_to_sample,
            error_buffer: self.config.error_buffer,
            diff: self.diff(),
            can_sample: self.can_sample(1, stored),
            can_insert: self.grantable(stored, reserved_inserts, 1) != Some(0),
            waiting_samplers,
            reserved_inserts,
            inserts_without_grant,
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
        RateLimiter::new(config, 0, 0)
    }

    #[test]
    fn min_size_gates_sampling_only() {
        let l = RateLimiter::new(
            RateLimiterConfig {
                min_size_to_sample: 3,
                ..Default::default()
            },
            0,
            0,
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
            l.inserted();
        }
        // diff = 4: two more inserts allowed (diff 6, 8), then closed.
        assert!(l.can_insert(2));
        l.inserted();
        assert!(l.can_insert(3));
        l.inserted();
        assert!(!l.can_insert(4), "diff 8 + 2 > 8");
        // Sampling may take diff down to 0: 8 samples, not 9.
        assert!(l.can_sample(8, 4));
        assert!(!l.can_sample(9, 4));
        l.sampled(8);
        assert!(!l.can_sample(1, 4), "would over-sample");
        assert!(l.can_insert(4));
        l.inserted();
        assert!(l.can_sample(2, 5));
        assert_eq!(l.counters(), (5, 8));
        assert_eq!(l.state(5, 0, 0, 0).diff, 2.0);
    }

    #[test]
    fn grants_count_reserved_inserts() {
        // Window on diff [0, 8], 2 samples per insert, min size 2.
        let mut l = ratio(2.0, 2, 4.0);
        // Empty table: 4 inserts fit (diff 2, 4, 6, 8), the fifth would make 10.
        assert_eq!(l.grantable(0, 0, 10), Some(4));
        assert_eq!(l.grantable(0, 3, 10), Some(1));
        assert_eq!(l.grantable(0, 4, 10), Some(0));
        for _ in 0..4 {
            l.inserted();
        }
        assert_eq!(l.grantable(4, 0, 10), Some(0));
        l.sampled(4);
        assert_eq!(l.grantable(4, 0, 10), Some(2));
        let unlimited = RateLimiter::new(RateLimiterConfig::default(), 0, 0);
        assert_eq!(unlimited.grantable(0, 0, 10), None);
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
