//! The tap learner: TAP-CrossQ / TAP-SAC / TAP-RND updates, reward recomputation, evaluation,
//! weight broadcast and checkpoints, on libtorch through `tch`. The network itself is the
//! `tap-net` crate (`learner/net/`), which actors share for inference.

pub mod agent;
pub mod batch;
pub mod flat;
pub mod metrics;
pub mod optim;
pub mod process;
