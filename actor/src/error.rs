//! Why an actor, the evaluator or an evaluation stopped with an error.

use crate::env::EnvError;

/// What went wrong in acting or evaluating.
#[derive(Debug, thiserror::Error)]
pub enum ActorError {
    /// The run's name cannot stand in a zenoh key.
    #[error("run name: {0}")]
    RunName(String),
    /// The actor's id cannot stand in a zenoh key.
    #[error("actor id: {0}")]
    ActorId(String),
    /// The task could not be made.
    #[error(transparent)]
    Env(#[from] EnvError),
    /// zenoh refused a declaration or a put.
    #[error("{what}: {message}")]
    Zenoh {
        /// What the process was doing.
        what: &'static str,
        /// What zenoh said.
        message: String,
    },
    /// The stepping thread could not be started.
    #[error("starting the stepping thread: {0}")]
    Thread(std::io::Error),
    /// A report could not be encoded as JSON.
    #[error("encoding a report: {0}")]
    Json(serde_json::Error),
    /// An evaluation needs a policy that predicts.
    #[error("the policy makes no predictions to evaluate")]
    NoPredictions,
    /// The evaluation task panicked or was cancelled.
    #[error("the evaluation task: {0}")]
    Task(String),
}

impl From<serde_json::Error> for ActorError {
    fn from(e: serde_json::Error) -> Self {
        Self::Json(e)
    }
}

/// An acting result.
pub type Result<T, E = ActorError> = std::result::Result<T, E>;

/// zenoh failed while the process was doing `what`.
pub(crate) fn zenoh_error(what: &'static str) -> impl Fn(zenoh::Error) -> ActorError {
    move |e| ActorError::Zenoh {
        what,
        message: e.to_string(),
    }
}
