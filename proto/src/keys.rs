//! Key expressions. Everything of one training run lives under `tap/<run>/`:
//!
//! | key | what travels |
//! | --- | --- |
//! | `tap/<run>/episodes/<actor>` | [`crate::Episode`] puts, one per finished episode |
//! | `tap/<run>/weights` | [`crate::Weights`] puts from the learner |
//! | `tap/<run>/replay/sample` | queryable: [`crate::SampleRequest`] in, [`crate::SampleReply`] out |
//! | `tap/<run>/replay/admit` | queryable: [`crate::AdmitRequest`] in, [`crate::AdmitReply`] out |
//! | `tap/<run>/replay/ack` | queryable: [`crate::AckRequest`] in, [`crate::AckReply`] out |
//! | `tap/<run>/replay/stats` | [`crate::ReplayStats`] as JSON, published and answered on `get` |
//! | `tap/<run>/eval` | [`crate::EvalReport`] JSON from evaluation actors |
//! | `tap/<run>/learner/status` | [`crate::LearnerStatus`] JSON |
//! | `tap/<run>/alive/<role>/<id>` | liveliness tokens of every process |

use std::fmt;

/// The role of a process, as it appears in liveliness keys.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Role {
    /// Steps environments, publishes episodes.
    Actor,
    /// Stores and serves episodes.
    Replay,
    /// Trains and broadcasts weights.
    Learner,
    /// A read-only observer (`tap stats`).
    Observer,
}

impl Role {
    /// The role's name in keys.
    pub fn as_str(self) -> &'static str {
        match self {
            Role::Actor => "actor",
            Role::Replay => "replay",
            Role::Learner => "learner",
            Role::Observer => "observer",
        }
    }
}

/// A name that may stand as one chunk of a key expression.
fn check_chunk(what: &str, s: &str) -> Result<(), String> {
    let ok = !s.is_empty()
        && s.len() <= 64
        && s.chars()
            .all(|c| c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '.'));
    if ok {
        Ok(())
    } else {
        Err(format!(
            "{what} `{s}` must be 1-64 characters of letters, digits, '-', '_' or '.'"
        ))
    }
}

/// The keys of one run.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct RunKeys {
    run: String,
}

impl RunKeys {
    /// Keys for run `run`; the name must be a plain key chunk.
    pub fn new(run: &str) -> Result<Self, String> {
        check_chunk("run name", run)?;
        Ok(Self {
            run: run.to_owned(),
        })
    }

    /// The run name.
    pub fn run(&self) -> &str {
        &self.run
    }

    /// Where actor `actor` publishes its episodes.
    pub fn episodes(&self, actor: &str) -> String {
        format!("tap/{}/episodes/{actor}", self.run)
    }

    /// All actors' episodes.
    pub fn episodes_any(&self) -> String {
        format!("tap/{}/episodes/*", self.run)
    }

    /// The weight broadcast.
    pub fn weights(&self) -> String {
        format!("tap/{}/weights", self.run)
    }

    /// The replay's sampling queryable.
    pub fn sample(&self) -> String {
        format!("tap/{}/replay/sample", self.run)
    }

    /// Evaluation reports (JSON).
    pub fn eval(&self) -> String {
        format!("tap/{}/eval", self.run)
    }

    /// The learner's status (JSON).
    pub fn learner_status(&self) -> String {
        format!("tap/{}/learner/status", self.run)
    }

    /// The replay's insert-admission queryable.
    pub fn admit(&self) -> String {
        format!("tap/{}/replay/admit", self.run)
    }

    /// The replay's delivery-acknowledgement queryable.
    pub fn ack(&self) -> String {
        format!("tap/{}/replay/ack", self.run)
    }

    /// The replay's stats topic (and queryable).
    pub fn stats(&self) -> String {
        format!("tap/{}/replay/stats", self.run)
    }

    /// Liveliness token of one process.
    pub fn alive(&self, role: Role, id: &str) -> String {
        format!("tap/{}/alive/{}/{id}", self.run, role.as_str())
    }

    /// All liveliness tokens of a role.
    pub fn alive_any(&self, role: Role) -> String {
        format!("tap/{}/alive/{}/*", self.run, role.as_str())
    }

    /// The id part of a liveliness or episode key (its last chunk).
    pub fn last_chunk(key: &str) -> &str {
        key.rsplit('/').next().unwrap_or(key)
    }
}

/// The liveliness tokens of every run's replay servers, whatever the run.
pub const LIVE_REPLAYS: &str = "tap/*/alive/replay/*";

/// The run a key of the `tap/<run>/...` space belongs to.
pub fn run_of(key: &str) -> Option<&str> {
    let mut chunks = key.split('/');
    match (chunks.next(), chunks.next()) {
        (Some("tap"), Some(run)) if !run.is_empty() => Some(run),
        _ => None,
    }
}

impl fmt::Display for RunKeys {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "tap/{}", self.run)
    }
}

/// Checks that an actor (or other process) id can stand in a key.
pub fn check_process_id(id: &str) -> Result<(), String> {
    check_chunk("process id", id)
}
