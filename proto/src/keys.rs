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
//!
//! A replay split into shards (`tap replay --shard i/n`, n > 1) serves each shard under its own
//! keys, the shard as a last chunk `<i>-of-<n>`: actor `a` publishes on
//! `tap/<run>/episodes/a/<i>-of-<n>` for the shard [`Shard::of_actor`] gives it, and asks that
//! shard's `replay/admit/<i>-of-<n>` and `replay/ack/<i>-of-<n>`; the learner samples every
//! shard's `replay/sample/<i>-of-<n>`; each shard publishes `replay/stats/<i>-of-<n>`. One
//! shard (n = 1) is the unsharded layout above.

use std::fmt;
use std::str::FromStr;

/// Most shards a replay may be split into.
pub const MAX_SHARDS: u32 = 256;

/// One shard of a replay split `count` ways (`i/n` on the command line).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct Shard {
    index: u32,
    count: u32,
}

impl Shard {
    /// Shard `index` of `count` (`index < count <= MAX_SHARDS`).
    pub fn new(index: u32, count: u32) -> Result<Self, String> {
        if count == 0 || count > MAX_SHARDS {
            return Err(format!("{count} shards: must be 1 to {MAX_SHARDS}"));
        }
        if index >= count {
            return Err(format!(
                "shard {index} of {count}: the index runs from 0 to {}",
                count - 1
            ));
        }
        Ok(Self { index, count })
    }

    /// The only shard of an unsharded replay.
    pub const WHOLE: Shard = Shard { index: 0, count: 1 };

    /// The shard that stores actor `actor_id`'s episodes among `count`: FNV-1a of the id, so
    /// every process computes the same one, whatever its platform or version.
    pub fn of_actor(actor_id: &str, count: u32) -> Self {
        let count = count.clamp(1, MAX_SHARDS);
        let mut hash: u64 = 0xcbf2_9ce4_8422_2325;
        for byte in actor_id.bytes() {
            hash ^= u64::from(byte);
            hash = hash.wrapping_mul(0x0100_0000_01b3);
        }
        Self {
            index: (hash % u64::from(count)) as u32,
            count,
        }
    }

    /// Its index.
    pub fn index(self) -> u32 {
        self.index
    }

    /// How many shards there are.
    pub fn count(self) -> u32 {
        self.count
    }

    /// Every shard of a replay split `count` ways.
    pub fn all(count: u32) -> Result<Vec<Shard>, String> {
        (0..count).map(|i| Shard::new(i, count)).collect()
    }

    /// The id of this shard's replay process: `base` with the shard's chunk appended
    /// (`replay-2-of-4`), which is how actors tell their shard's liveliness token from the
    /// others'.
    pub fn replay_id(self, base: &str) -> String {
        format!("{base}-{}", self.chunk())
    }

    /// The key chunk that names it (`2-of-4`).
    pub fn chunk(self) -> String {
        format!("{}-of-{}", self.index, self.count)
    }
}

impl fmt::Display for Shard {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}/{}", self.index, self.count)
    }
}

impl FromStr for Shard {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        let parse = |part: Option<&str>| part.and_then(|p| p.trim().parse::<u32>().ok());
        let mut parts = s.split('/');
        match (parse(parts.next()), parse(parts.next()), parts.next()) {
            (Some(index), Some(count), None) => Shard::new(index, count),
            _ => Err(format!(
                "`{s}` is not a shard: write i/n, e.g. 0/4 for the first of four"
            )),
        }
    }
}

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
    /// The replay shard these keys address (`None`: an unsharded replay).
    shard: Option<Shard>,
}

impl RunKeys {
    /// Keys for run `run`; the name must be a plain key chunk.
    pub fn new(run: &str) -> Result<Self, String> {
        check_chunk("run name", run)?;
        Ok(Self {
            run: run.to_owned(),
            shard: None,
        })
    }

    /// The same run's keys addressing replay shard `shard` (one shard of one is the unsharded
    /// layout).
    pub fn with_shard(&self, shard: Shard) -> Self {
        Self {
            run: self.run.clone(),
            shard: (shard.count() > 1).then_some(shard),
        }
    }

    /// The replay shard these keys address, if sharded.
    pub fn shard(&self) -> Option<Shard> {
        self.shard
    }

    /// `base`, with the shard's chunk appended when sharded.
    fn sharded(&self, base: String) -> String {
        match self.shard {
            Some(shard) => format!("{base}/{}", shard.chunk()),
            None => base,
        }
    }

    /// The run name.
    pub fn run(&self) -> &str {
        &self.run
    }

    /// Where actor `actor` publishes its episodes.
    pub fn episodes(&self, actor: &str) -> String {
        self.sharded(format!("tap/{}/episodes/{actor}", self.run))
    }

    /// All actors' episodes (of this shard).
    pub fn episodes_any(&self) -> String {
        self.sharded(format!("tap/{}/episodes/*", self.run))
    }

    /// The actor an episode key names (the chunk after `episodes`).
    pub fn episode_actor(key: &str) -> Option<&str> {
        let mut chunks = key.split('/');
        match (chunks.next(), chunks.next(), chunks.next()) {
            (Some("tap"), Some(_), Some("episodes")) => chunks.next(),
            _ => None,
        }
    }

    /// The weight broadcast.
    pub fn weights(&self) -> String {
        format!("tap/{}/weights", self.run)
    }

    /// The replay's sampling queryable.
    pub fn sample(&self) -> String {
        self.sharded(format!("tap/{}/replay/sample", self.run))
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
        self.sharded(format!("tap/{}/replay/admit", self.run))
    }

    /// The replay's delivery-acknowledgement queryable.
    pub fn ack(&self) -> String {
        self.sharded(format!("tap/{}/replay/ack", self.run))
    }

    /// The replay's stats topic (and queryable).
    pub fn stats(&self) -> String {
        self.sharded(format!("tap/{}/replay/stats", self.run))
    }

    /// Every shard's stats topic, and an unsharded replay's.
    pub fn stats_all(&self) -> String {
        format!("tap/{}/replay/stats/**", self.run)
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
