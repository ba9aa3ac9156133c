//! The tap learner: the network, TAP-CrossQ / TAP-SAC / TAP-RND updates, reward recomputation,
//! evaluation, weight broadcast and checkpoints, on libtorch through `tch`.
//!
//! # Layout
//! - [`device`]: choosing where tensors live (`--device auto|cpu|cuda[:N]`).
//! - [`nn`]: network building blocks (normalisation layers, the tanh-Gaussian policy head).
pub mod device;
pub mod nn;
