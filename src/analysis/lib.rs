//! Looking at tap runs, apart from the product's runtime path: learning curves as PNG
//! ([`plot`]), runs side by side and against the official curves ([`compare`],
//! [`reference`]), evaluation episodes drawn ([`render`]), PNG files ([`png`]), and the
//! benchmarks that the project's numbers come from ([`bench`], [`bench_net`],
//! [`bench_replay`], [`perception`], on [`random_episodes`]).
//! Their errors are [`error::AnalysisError`].
//!
//! Each command module has its `clap` arguments and a `run` that the `tap` binary dispatches to.

#![deny(missing_docs)]

pub mod bench;
pub mod bench_net;
pub mod bench_replay;
pub mod compare;
pub mod error;
pub mod heap;
pub mod matmul_rate;
pub mod op_count;
pub mod perception;
pub mod plot;
pub mod png;
pub mod random_episodes;
pub mod reference;
pub mod render;

/// A multi-thread tokio runtime (zenoh needs one) for the benchmarks that talk over zenoh.
fn runtime() -> error::Result<tokio::runtime::Runtime> {
    tap_run::process::runtime().map_err(error::AnalysisError::Runtime)
}
