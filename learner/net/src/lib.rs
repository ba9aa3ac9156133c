//! The TAP network, defined once: the learner trains it, actors run it for inference.
//!
//! # Layout
//! - [`device`]: choosing where tensors live (`--device auto|cpu|cuda[:N]`).
//! - [`host`]: the values of CPU tensors as Rust slices, for hand-written element-wise loops.
//! - [`nn`]: the building blocks (normalisation layers, the tanh-Gaussian head, the causal
//!   transformer, the ViT, the critics) and [`nn::network::TapNetwork`], which assembles them.

#![deny(missing_docs)]
pub mod device;
pub mod host;
pub mod nn;
#[cfg(test)]
mod test_process;
