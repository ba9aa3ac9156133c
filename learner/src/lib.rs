//! The tap learner: TAP-CrossQ / TAP-SAC / TAP-RND updates, reward recomputation, evaluation,
//! weight broadcast and checkpoints, on libtorch through `tch`. The network itself is the
//! `tap-net` crate (`learner/net/`), which actors share for inference. `on_policy` holds the
//! PPO and HAM objectives of the comparison systems; `flops` counts an update's matrix products.

#![deny(missing_docs)]

pub mod agent;
pub mod batch;
pub mod checkpoint;
pub mod flat;
pub mod flops;
pub mod metrics;
pub mod on_policy;
pub mod optim;
pub mod process;
pub mod update_thread;
pub mod utd;
