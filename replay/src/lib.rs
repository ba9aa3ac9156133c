//! The tap replay server: whole-episode storage, sampling, a samples-per-insert rate limiter,
//! durability and the stats topic.
//!
//! # Layout
//! - [`table`]: the index of the stored episodes, bounded by transitions, FIFO eviction,
//!   uniform sampling.
//! - [`cache`]: the frames held in memory, a least-recently-used cache bounded in bytes
//!   (`--memory-mb`).
//! - [`rate_limiter`]: Reverb's `SampleToInsertRatio` / `MinSize` semantics.
//! - [`fair_share`]: the limiter's room split equally among the actors asking for it, over all
//!   shards.
//! - [`sequences`]: which numbered episodes of each actor process have arrived (acknowledgements,
//!   resends stored once, gaps).
//! - [`storage`]: the append-only episode log and state file that survive restarts and crashes.
//! - [`server`]: [`server::run`], the process: subscribes to episodes, answers sample queries,
//!   publishes stats, tracks actors' liveliness, checkpoints.
//!
//! # Design
//! Episodes are validated once, on arrival, and kept as their wire frames in the log on disk; the
//! memory holds an index entry per episode and, up to its bound, the frames used lately. A
//! sample reply splices stored frames together, so serving a batch costs a copy of its bytes (and
//! a positioned read of the log for each frame the cache does not hold) and nothing else.

#![deny(missing_docs)]

pub mod cache;
pub mod fair_share;
pub mod rate_limiter;
pub mod sequences;
pub mod server;
pub mod storage;
pub mod table;
