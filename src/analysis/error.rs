//! Why an analysis command (a plot, a comparison, a render, a benchmark) stopped.
//!
//! Each variant's message says what the command was doing; the cause, where there is one, is
//! its `source`, so `{:#}` prints the whole chain once.

use std::path::{Path, PathBuf};

/// What went wrong while looking at runs or measuring.
#[derive(Debug, thiserror::Error)]
pub enum AnalysisError {
    /// A training configuration was refused.
    #[error(transparent)]
    Config(#[from] tap_run::config::ConfigError),
    /// A run's roles could not be configured or started.
    #[error(transparent)]
    Run(#[from] tap_run::parts::RunError),
    /// The task could not be made.
    #[error(transparent)]
    Env(#[from] tap_actor::env::EnvError),
    /// A run's network could not be loaded.
    #[error(transparent)]
    Learner(#[from] tap_learner::process::LearnerError),
    /// The in-process replay of a benchmark failed.
    #[error(transparent)]
    Replay(#[from] tap_replay::server::ReplayError),
    /// Episodes could not be batched for the learner.
    #[error(transparent)]
    Batch(#[from] tap_learner::batch::BatchError),
    /// A zenoh session could not be opened.
    #[error(transparent)]
    Net(#[from] tap_proto::net::NetError),
    /// A request to the replay failed.
    #[error(transparent)]
    Client(#[from] tap_proto::client::ClientError),
    /// A file or folder could not be read, created or written.
    #[error("{action} {}", path.display())]
    File {
        /// Reading, creating or writing.
        action: &'static str,
        /// The file or folder.
        path: PathBuf,
        /// What the system said.
        #[source]
        source: std::io::Error,
    },
    /// A reference-curve file is malformed or lacks a series asked for.
    #[error("the reference curves {}", path.display())]
    Reference {
        /// The file.
        path: PathBuf,
        /// What is wrong with it.
        #[source]
        source: crate::reference::ReferenceError,
    },
    /// plotters could not draw a picture.
    #[error("drawing {}: {message}", path.display())]
    Draw {
        /// The picture being drawn.
        path: PathBuf,
        /// What plotters said.
        message: String,
    },
    /// The arguments ask for something the command cannot do; the message says what to give.
    #[error("{0}")]
    Usage(String),
    /// zenoh refused a declaration, a put or a subscription.
    #[error("{what}: {message}")]
    Zenoh {
        /// What the command was doing.
        what: &'static str,
        /// What zenoh said.
        message: String,
    },
    /// A run name cannot stand in a zenoh key.
    #[error("run name: {0}")]
    RunName(String),
    /// The tokio runtime could not be started.
    #[error("starting the tokio runtime")]
    Runtime(#[source] std::io::Error),
    /// A task of the benchmark panicked or was cancelled.
    #[error("a benchmark task")]
    Task(#[from] tokio::task::JoinError),
    /// A benchmark could not measure what it measures; the message says why.
    #[error("{0}")]
    Measurement(String),
}

impl AnalysisError {
    /// `action` on `path` failed with `source`.
    pub fn file(action: &'static str, path: &Path, source: std::io::Error) -> Self {
        Self::File {
            action,
            path: path.to_owned(),
            source,
        }
    }

    /// zenoh failed while the command was doing `what`.
    pub(crate) fn zenoh(what: &'static str) -> impl Fn(zenoh::Error) -> Self {
        move |e| Self::Zenoh {
            what,
            message: e.to_string(),
        }
    }
}

/// An analysis result.
pub type Result<T, E = AnalysisError> = std::result::Result<T, E>;
