//! tap actors: the environments, the acting loop, episode publishing and weight updates.
//!
//! # Layout
//! - [`env`]: the [`env::Environment`] trait every task implements, [`env::VectorEnv`] (batched
//!   stepping with next-step auto-reset), the task registry, and the tasks themselves.
//! - [`policy`]: the [`policy::Policy`] interface the acting loop queries, and the uniform-random
//!   policy used until learned weights exist.
//! - [`network_policy`]: the TAP network (`tap-net`) as a policy, with incremental inference.
//! - [`sensor`]: the GelSight Mini: touch model (height fields under the footprint) and Taxim's
//!   optical model with the real calibration.
//! - [`data`]: the datasets behind the tactile tasks (MNIST) and where they live.
//! - [`objects`]: the tactile tasks' objects from mesh files, baked into height fields.
//! - [`recorder`]: turns a stream of steps into whole [`tap_proto::Episode`]s.
//! - [`acting`]: the actor process: steps N environments, publishes each finished episode once,
//!   follows the replay's rate-limiter gate, applies weights broadcast by the learner.
//! - [`delivery`]: numbered episodes kept until the replay acknowledges them, and resent when it
//!   does not.
//!
//! # Design
//! Environment stepping is CPU-bound and runs on its own thread; zenoh I/O runs on the process's
//! tokio runtime. The two meet at bounded channels, so a slow network pauses stepping instead of
//! losing episodes.

#![deny(missing_docs)]

pub mod acting;
pub mod data;
mod decoder_panic;
pub mod delivery;
pub mod env;
pub mod error;
pub mod evaluation;
pub mod evaluator;
pub mod network_policy;
pub mod objects;
pub mod policy;
pub mod recorder;
pub mod sensor;
