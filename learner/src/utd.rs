//! The update-to-data (UTD) schedule: critic updates per env step, ramped linearly from
//! `start` to `end` over the first `ramp` of training (the official CrossQ: 0.25 -> 3.5 over
//! 45%; SAC: 0.25 -> 1.5 over 40%). The learner paces itself through the replay's rate limiter,
//! so the schedule is also what every sample request tells the replay:
//! ```text
//! samples_per_insert(p) = utd(p) x steps_per_episode x batch_episodes
//! ```
//! episodes sampled per episode inserted (an episode brings `steps_per_episode` env steps, each
//! worth `utd(p)` updates of `batch_episodes` episodes).

use crate::optim::linear_ramp;

/// UTD at the start, after the ramp, and the ramp's fraction of training.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct UtdSchedule {
    /// Updates per env step at the start.
    pub start: f64,
    /// Updates per env step after the ramp.
    pub end: f64,
    /// Fraction of training over which it ramps.
    pub ramp: f64,
}

impl UtdSchedule {
    /// Updates per env step at training progress `progress` in [0, 1].
    pub fn utd(&self, progress: f64) -> f64 {
        linear_ramp(self.start, self.end, self.ramp, progress)
    }

    /// The largest UTD of the schedule.
    pub fn peak(&self) -> f64 {
        self.start.max(self.end)
    }

    /// The replay's samples-per-insert ratio at `progress`.
    pub fn samples_per_insert(
        &self,
        progress: f64,
        steps_per_episode: u64,
        batch_episodes: u32,
    ) -> f64 {
        self.utd(progress) * (steps_per_episode * u64::from(batch_episodes)) as f64
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn crossq_ramps_from_a_quarter_to_three_and_a_half_over_45_percent() {
        let crossq = UtdSchedule {
            start: 0.25,
            end: 3.5,
            ramp: 0.45,
        };
        assert_eq!(crossq.utd(0.0), 0.25);
        assert!((crossq.utd(0.225) - 1.875).abs() < 1e-12);
        assert_eq!(crossq.utd(0.45), 3.5);
        assert_eq!(crossq.utd(1.0), 3.5);
        assert_eq!(crossq.peak(), 3.5);
        // 16-step episodes, batches of 8: 128 episodes sampled per episode at UTD 1.
        assert_eq!(crossq.samples_per_insert(1.0, 16, 8), 3.5 * 128.0);
    }
}
