//! The replay process.
//!
//! # Keys (see `tap_proto::keys`)
//! - subscribes to `tap/<run>/episodes/*`: each put is one whole episode, validated, appended to
//!   the log, then stored; the key's last chunk must equal the episode's `actor_id`; a resend of
//!   an episode already received is counted and dropped;
//! - answers `tap/<run>/replay/admit` queries (an `AdmitRequest`) with an `AdmitReply`: insert
//!   grants from the rate limiter, held while none is allowed;
//! - answers `tap/<run>/replay/ack` queries (an `AckRequest`) with an `AckReply`: which of an
//!   actor process's numbered episodes have reached the log (see [`crate::sequences`]);
//! - answers `tap/<run>/replay/sample` queries (a `SampleRequest` payload) with a `SampleReply`,
//!   holding a query up to its `max_wait_ms` while the rate limiter blocks sampling;
//! - publishes `ReplayStats` JSON on `tap/<run>/replay/stats` every `stats_every` (and at once
//!   when the insert gate flips), and answers `get`s on that key with the latest snapshot;
//! - watches `tap/<run>/alive/actor/*` and holds `tap/<run>/alive/replay/<id>`.
//!
//! A shard (`ReplayConfig::shard`) does the same under its shard's keys (see
//! `tap_proto::keys`): it stores the episodes of the actors that hash to it, and follows the
//! other shards' stats so that its rate limiter limits the sum (see
//! [`crate::rate_limiter`]).

use crate::cache::FrameCache;
use crate::fair_share::FairShares;
use crate::rate_limiter::{Peers, RateLimiter, RateLimiterConfig};
use crate::sequences::Sequences;
use crate::storage::{ActorCounts, EpisodeLog, LogHeader, ReplayState, StorageError};
use crate::table::{StoredEpisode, Table};
use bytes::Bytes;
use rand_pcg::Pcg64;
use std::collections::{BTreeMap, HashSet};
use std::future::Future;
use std::path::PathBuf;
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};
use tap_proto::keys::{Role, RunKeys, Shard};
use tap_proto::{
    decode, encode, encode_sample_batch, AckRequest, ActorStats, AdmitReply, AdmitRequest, Episode,
    MemoryState, RejectCounter, ReplayStats, SampleReply, SampleRequest, StorageState,
    PROTOCOL_VERSION,
};
use tokio::sync::Notify;
use zenoh::sample::SampleKind;

/// Longest a sample query is held, whatever it asks for (zenoh's default query timeout is 10 s).
pub const MAX_SAMPLE_WAIT: Duration = Duration::from_secs(5);

/// Unused insert grants expire after this long.
const RESERVATION_TIMEOUT: Duration = Duration::from_secs(30);

/// Episodes received but not yet stored, before back-pressure reaches the actors.
const EPISODE_QUEUE: usize = 256;

/// Why the replay server stopped, or refused to start.
#[derive(Debug, thiserror::Error)]
pub enum ReplayError {
    /// A setting is out of range; the message names it.
    #[error("{0}")]
    Config(String),
    /// The episode log or the state could not be read or written.
    #[error("opening the replay storage in {}: {error}", dir.display())]
    Storage {
        /// The storage folder.
        dir: std::path::PathBuf,
        /// What went wrong.
        error: StorageError,
    },
    /// The open episode log could not be appended to, compacted or checkpointed.
    #[error("the episode log: {0}")]
    Log(StorageError),
    /// zenoh refused a declaration.
    #[error("{what}: {message}")]
    Zenoh {
        /// What the replay was doing.
        what: String,
        /// What zenoh said.
        message: String,
    },
    /// A stored episode does not decode.
    #[error("a stored episode: {0}")]
    Decode(String),
    /// The final checkpoint's task failed.
    #[error("the checkpoint task: {0}")]
    Task(String),
}

impl From<StorageError> for ReplayError {
    fn from(e: StorageError) -> Self {
        Self::Log(e)
    }
}

/// A replay result.
pub type Result<T, E = ReplayError> = std::result::Result<T, E>;

/// How a replay server runs.
#[derive(Clone, Debug)]
pub struct ReplayConfig {
    /// Run name.
    pub run: String,
    /// This server's id (its liveliness token).
    pub id: String,
    /// Folder of the episode log and state file.
    pub dir: PathBuf,
    /// Transitions stored before FIFO eviction.
    pub capacity_transitions: u64,
    /// Bytes of episode frames held in memory (the cache); the rest are read from the log.
    pub memory_bytes: u64,
    /// The rate limiter.
    pub rate_limiter: RateLimiterConfig,
    /// Checkpoint period (fsync of the log + state file).
    pub checkpoint_every: Duration,
    /// Stats period.
    pub stats_every: Duration,
    /// Largest episode message accepted.
    pub max_message_bytes: usize,
    /// Seed of the sampler.
    pub seed: u64,
    /// How batches are drawn.
    pub sampling: Sampling,
    /// Which shard of a sharded replay this server is (`None`: the whole replay).
    pub shard: Option<Shard>,
}

impl ReplayConfig {
    /// The keys this server serves (its shard's, when sharded).
    pub fn keys(&self) -> Result<RunKeys> {
        let keys = RunKeys::new(&self.run).map_err(|e| ReplayError::Config(format!("run: {e}")))?;
        Ok(keys.with_shard(self.shard.unwrap_or(Shard::WHOLE)))
    }
}

/// How the replay draws batches.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Sampling {
    /// Uniformly with replacement from everything stored, under the rate limiter
    /// (off-policy learners: SAC, CrossQ).
    #[default]
    Uniform,
    /// Each episode once, oldest first, only episodes of the policy version the request
    /// names or newer; older ones are discarded (on-policy learners: PPO, HAM). A batch
    /// waits for enough fresh episodes; the rate limiter, if any, counts every episode leaving
    /// the queue (taken or discarded) as sampled, so a ratio of 1 bounds the queue's length.
    Fifo,
}

impl Sampling {
    /// The name in configs, flags and the stats.
    pub fn as_str(self) -> &'static str {
        match self {
            Sampling::Uniform => "uniform",
            Sampling::Fifo => "fifo",
        }
    }
}

impl std::str::FromStr for Sampling {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "uniform" => Ok(Sampling::Uniform),
            "fifo" => Ok(Sampling::Fifo),
            other => Err(format!("`{other}` is not a sampling mode (uniform, fifo)")),
        }
    }
}

impl ReplayConfig {
    /// Checks the configuration; errors name the field.
    pub fn validate(&self) -> Result<()> {
        RunKeys::new(&self.run).map_err(|e| ReplayError::Config(format!("run: {e}")))?;
        tap_proto::keys::check_process_id(&self.id)
            .map_err(|e| ReplayError::Config(format!("id: {e}")))?;
        if self.capacity_transitions == 0 {
            return Err(ReplayError::Config(
                "capacity_transitions must be at least 1".into(),
            ));
        }
        self.rate_limiter
            .validate()
            .map_err(|e| ReplayError::Config(format!("rate_limiter: {e}")))?;
        Ok(())
    }
}

fn now_ms() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_millis() as u64)
        .unwrap_or(0)
}

/// Everything the tasks share, behind one lock (each critical section is short).
struct Core {
    table: Table,
    /// Frames held in memory.
    cache: FrameCache,
    /// One name per actor, shared by its index entries.
    actor_names: HashSet<Arc<str>>,
    /// Episodes the `fifo` mode discarded because an older policy acted them.
    episodes_discarded_stale: u64,
    /// The `fifo` mode: the oldest policy version its learner will still train on, which
    /// admission replies tell the actors (they drop older episodes rather than send them).
    keep_from_version: u64,
    limiter: RateLimiter,
    log: EpisodeLog,
    /// Counters of episodes compacted out of the log plus those evicted since (for the header).
    dropped: LogHeader,
    /// Log records no longer in the table.
    dead_records: u64,
    episodes_inserted: u64,
    transitions_inserted: u64,
    episodes_evicted: u64,
    state: ReplayState,
    actors: BTreeMap<String, ActorStats>,
    /// Which numbered episodes of each actor process have arrived.
    sequences: Sequences,
    /// Episodes the log refused to take (not acknowledged, so resent).
    insert_failures: u64,
    rejects: RejectCounter,
    /// The other shards' limiter counters, by their stats key.
    peers: BTreeMap<String, Peers>,
    rng: Pcg64,
    waiting_samplers: u64,
    /// Inserts granted per actor and not yet used, with the time of the latest grant.
    reservations: BTreeMap<String, (u64, Instant)>,
    /// The asking actors' shares of the limiter's room.
    shares: FairShares,
    inserts_without_grant: u64,
    restored_episodes: u64,
    last_checkpoint_ms: u64,
    rate_window: (Instant, u64, u64, u64),
    rates: (f64, f64, f64),
}

impl Core {
    fn restore(config: &ReplayConfig) -> Result<Self> {
        let (log, restored) =
            EpisodeLog::open(&config.dir).map_err(|error| ReplayError::Storage {
                dir: config.dir.clone(),
                error,
            })?;
        let mut table = Table::new(config.capacity_transitions);
        let mut actors: BTreeMap<String, ActorStats> = restored
            .header
            .base_actors
            .iter()
            .map(|(id, c)| {
                (
                    id.clone(),
                    ActorStats {
                        episodes: c.episodes,
                        transitions: c.transitions,
                        ..ActorStats::default()
                    },
                )
            })
            .collect();
        let mut dropped = restored.header.clone();
        let mut sequences = restored.header.sequences.clone();
        let mut dead_records = 0;
        let restored_episodes = restored.episodes.len() as u64;
        let mut transitions = restored.header.base_transitions;
        let mut actor_names = HashSet::new();
        for mut episode in restored.episodes {
            episode.actor_id = intern(&mut actor_names, &episode.actor_id);
            sequences.mark(&episode.actor_id, episode.incarnation, episode.seq);
            let a = actors.entry(episode.actor_id.to_string()).or_default();
            a.episodes += 1;
            a.transitions += episode.steps;
            transitions += episode.steps;
            for old in table.insert(episode).1 {
                dead_records += 1;
                count_dropped(&mut dropped, &old);
            }
        }
        let episodes_inserted = restored.header.base_episodes + restored_episodes;
        let table_len_restored = table.len();
        let limiter = match config.sampling {
            Sampling::Uniform => RateLimiter::new(
                config.rate_limiter,
                episodes_inserted,
                restored.state.limiter,
            ),
            // The queue's bound is on what it holds now. Counters from the last checkpoint miss
            // the takes since, and would keep actors out of a queue the learner cannot take a
            // batch from: both sides would wait forever.
            Sampling::Fifo => RateLimiter::new(config.rate_limiter, table.len(), None),
        };
        if restored_episodes > 0 {
            tracing::info!(
                episodes = restored_episodes,
                stored = table.len(),
                transitions = table.transitions(),
                "restored the replay from disk"
            );
        }
        Ok(Self {
            table,
            cache: FrameCache::new(config.memory_bytes),
            actor_names,
            episodes_discarded_stale: 0,
            keep_from_version: 0,
            limiter,
            log,
            episodes_evicted: dropped.base_episodes,
            dropped,
            dead_records,
            episodes_inserted,
            transitions_inserted: transitions,
            state: restored.state,
            actors,
            sequences,
            insert_failures: 0,
            rejects: RejectCounter::default(),
            peers: BTreeMap::new(),
            rng: Pcg64::new(0x007e_91a7_u128 ^ u128::from(config.seed), 0x5a3),
            waiting_samplers: 0,
            reservations: BTreeMap::new(),
            shares: FairShares::new(Instant::now()),
            inserts_without_grant: 0,
            restored_episodes: table_len_restored,
            last_checkpoint_ms: 0,
            rate_window: (Instant::now(), episodes_inserted, 0, transitions),
            rates: (0.0, 0.0, 0.0),
        })
    }

    /// The `fifo` mode's batch: `n` episodes of policy `min_version` or newer, oldest first,
    /// leaving the table (and, at the next compaction, the log) as evicted ones do.
    fn take_fifo(&mut self, n: usize, min_version: u64) -> Option<Vec<Arc<StoredEpisode>>> {
        let taken = self.table.take_oldest(n, min_version);
        self.episodes_discarded_stale += taken.stale.len() as u64;
        // The learner asks for the version it has just published; once it has its batch it
        // trains and publishes a newer one, so that version is stale for the episodes still to
        // come. (From the request, not the batch: episodes restored from disk may carry a
        // dead learner's newer versions.)
        self.keep_from_version = min_version + u64::from(!taken.batch.is_empty());
        // Every episode leaving the queue counts as a sample, so a ratio of 1 bounds the queue
        // to the error buffer: actors wait instead of acting with a policy about to change.
        self.limiter
            .sampled((taken.stale.len() + taken.batch.len()) as u64);
        for old in taken.stale.iter().chain(&taken.batch) {
            self.dead_records += 1;
            count_dropped(&mut self.dropped, old);
        }
        for old in &taken.stale {
            self.cache.remove(old.record);
        }
        // Each episode once, across crashes too: a taken episode left in the log would come
        // back at restart as fresh. The queue is one batch long, so the rewrite is small.
        if self.dead_records > 0 {
            if let Err(e) = self.compact_log() {
                tracing::error!("compacting the episode log after a take failed: {e:#}");
            }
        }
        (!taken.batch.is_empty()).then_some(taken.batch)
    }

    fn reserved(&self) -> u64 {
        self.reservations.values().map(|(n, _)| n).sum()
    }

    fn limiter_state(&self) -> tap_proto::RateLimiterState {
        self.limiter.state(
            self.table.len(),
            self.waiting_samplers,
            self.reserved(),
            self.inserts_without_grant,
            self.shares.asking(Instant::now()),
        )
    }

    /// Grants `actor` up to `want` inserts, at most its share of the room among the actors
    /// asking on every shard (None: no ratio, inserts are free).
    fn grant(&mut self, actor: &str, want: u64) -> Option<u64> {
        // A grant unused for this long belongs to an actor that is gone or stuck.
        self.reservations
            .retain(|_, (_, since)| since.elapsed() < RESERVATION_TIMEOUT);
        let now = Instant::now();
        self.shares.ask(actor, now);
        let samples_per_insert = self.limiter.config().samples_per_insert?;
        let window = self.limiter.window_inserts()?;
        let others = self.limiter.peers().asking_actors;
        let samples = self.limiter.all_samples();
        self.shares
            .open(samples, samples_per_insert, others, window);
        let actors = self.shares.asking(now) + others;
        let free = self.limiter.grantable(
            self.table.len(),
            self.reserved(),
            want.saturating_mul(actors.max(1)),
        )?;
        let granted = self.shares.grant(actor, free, want, others, now);
        if granted > 0 {
            let entry = self
                .reservations
                .entry(actor.to_owned())
                .or_insert((0, Instant::now()));
            *entry = (entry.0 + granted, Instant::now());
        }
        Some(granted)
    }

    /// Stores one validated episode, arrived as `frame`: log first, then the index and the
    /// cache. A resend of an episode already received is counted against its actor and dropped
    /// (`Ok(false)`).
    fn insert(&mut self, episode: Episode, frame: Vec<u8>) -> Result<bool> {
        if self
            .sequences
            .has(&episode.actor_id, episode.incarnation, episode.episode_id)
        {
            self.actors
                .entry(episode.actor_id.clone())
                .or_default()
                .duplicates += 1;
            return Ok(false);
        }
        let location = match self.log.append(&frame) {
            Ok(location) => location,
            Err(e) => {
                self.insert_failures += 1;
                return Err(e.into());
            }
        };
        let mut stored = StoredEpisode::new(episode, location);
        stored.actor_id = intern(&mut self.actor_names, &stored.actor_id);
        self.sequences
            .mark(&stored.actor_id, stored.incarnation, stored.seq);
        if self.limiter.config().samples_per_insert.is_some() {
            match self.reservations.get_mut(&*stored.actor_id) {
                Some((n, _)) if *n > 0 => *n -= 1,
                _ => self.inserts_without_grant += 1,
            }
        }
        let actor = self.actors.entry(stored.actor_id.to_string()).or_default();
        actor.episodes += 1;
        actor.transitions += stored.steps;
        actor.last_policy_version = stored.policy_version;
        actor.last_insert_unix_ms = now_ms();
        self.episodes_inserted += 1;
        self.transitions_inserted += stored.steps;
        self.limiter.inserted(self.table.len() + 1);
        let (record, evicted) = self.table.insert(stored);
        self.cache.put(record, Bytes::from(frame));
        for old in evicted {
            self.dead_records += 1;
            self.episodes_evicted += 1;
            count_dropped(&mut self.dropped, &old);
            self.cache.remove(old.record);
        }
        // Compact once the log holds more dead episodes than live ones. The episode is stored
        // whether or not that succeeds (a full disk keeps the longer log until it has room).
        if self.dead_records > self.table.len().max(64) {
            if let Err(e) = self.compact_log() {
                tracing::warn!("compacting the episode log failed, kept as it is: {e:#}");
            }
        }
        Ok(true)
    }

    /// Rewrites the log with only the table's episodes (the header keeps the all-time counts).
    fn compact_log(&mut self) -> Result<()> {
        // The new header stands for every episode received so far; the records kept after it
        // mark theirs again at restore, which changes nothing.
        self.dropped.sequences.clone_from(&self.sequences);
        let moved = self
            .log
            .compact(&self.dropped, self.table.iter().map(|e| &e.location))?;
        self.table.relocate(moved);
        tracing::debug!(
            dropped = self.dead_records,
            kept = self.table.len(),
            "compacted the episode log"
        );
        self.dead_records = 0;
        Ok(())
    }

    fn checkpoint(&mut self) -> Result<()> {
        self.state.saved_unix_ms = now_ms();
        self.state.limiter = Some(self.limiter.counters());
        self.log.checkpoint(&self.state)?;
        self.last_checkpoint_ms = self.state.saved_unix_ms;
        Ok(())
    }

    fn memory(&self) -> MemoryState {
        let cache = self.cache.state();
        MemoryState {
            cache_limit_bytes: cache.limit,
            cache_bytes: cache.bytes,
            cache_episodes: cache.frames,
            index_bytes: self.table.len() * StoredEpisode::INDEX_BYTES,
            cache_hits: cache.hits,
            cache_misses: cache.misses,
            log_read_bytes: cache.read_bytes,
            resident_bytes: resident_bytes().unwrap_or(0),
        }
    }

    fn stats(&mut self, config: &ReplayConfig, started: Instant) -> ReplayStats {
        let (run, dir) = (config.run.as_str(), config.dir.display().to_string());
        let (t0, inserts0, samples0, transitions0) = self.rate_window;
        let dt = t0.elapsed().as_secs_f64();
        if dt >= 0.5 {
            self.rates = (
                (self.episodes_inserted - inserts0) as f64 / dt,
                (self.state.episodes_sampled - samples0) as f64 / dt,
                (self.transitions_inserted - transitions0) as f64 / dt,
            );
            self.rate_window = (
                Instant::now(),
                self.episodes_inserted,
                self.state.episodes_sampled,
                self.transitions_inserted,
            );
        }
        ReplayStats {
            protocol_version: PROTOCOL_VERSION,
            run: run.to_owned(),
            time_unix_ms: now_ms(),
            uptime_s: started.elapsed().as_secs_f64(),
            shard: config.shard.map(|s| s.to_string()),
            episodes_stored: self.table.len(),
            transitions_stored: self.table.transitions(),
            capacity_transitions: self.table.capacity(),
            episodes_inserted: self.episodes_inserted,
            transitions_inserted: self.transitions_inserted,
            episodes_evicted: self.episodes_evicted,
            sampling: config.sampling.as_str().to_owned(),
            episodes_discarded_stale: self.episodes_discarded_stale,
            episodes_sampled: self.state.episodes_sampled,
            sample_batches: self.state.sample_batches,
            inserts_per_s: self.rates.0,
            samples_per_s: self.rates.1,
            transitions_per_s: self.rates.2,
            insert_failures: self.insert_failures,
            actors: self
                .actors
                .iter()
                .map(|(id, a)| {
                    let (seq_gaps, incarnations) = self.sequences.summary(id);
                    let a = ActorStats {
                        seq_gaps,
                        incarnations,
                        ..a.clone()
                    };
                    (id.clone(), a)
                })
                .collect(),
            rejected: self.rejects.counts().clone(),
            rejected_total: self.rejects.total(),
            rate_limiter: self.limiter_state(),
            storage: StorageState {
                dir,
                restored_episodes: self.restored_episodes,
                log_bytes: self.log.bytes(),
                last_checkpoint_unix_ms: self.last_checkpoint_ms,
                memory: self.memory(),
            },
        }
    }
}

/// This process's resident memory, from `/proc/self/status` (Linux).
pub fn resident_bytes() -> Option<u64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmRSS:"))?;
    let kb: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb * 1024)
}

/// The one shared copy of actor name `id`.
fn intern(names: &mut HashSet<Arc<str>>, id: &str) -> Arc<str> {
    if let Some(name) = names.get(id) {
        return name.clone();
    }
    let name: Arc<str> = id.into();
    names.insert(name.clone());
    name
}

fn count_dropped(header: &mut LogHeader, old: &StoredEpisode) {
    header.base_episodes += 1;
    header.base_transitions += old.steps;
    let c: &mut ActorCounts = header
        .base_actors
        .entry(old.actor_id.to_string())
        .or_default();
    c.episodes += 1;
    c.transitions += old.steps;
}

/// The shared state plus what the tasks need to talk about it.
struct Shared {
    core: Mutex<Core>,
    inserted: Notify,
    config: ReplayConfig,
    started: Instant,
    latest_stats: Mutex<Vec<u8>>,
    /// Signalled when sampling or a released grant makes room for inserts.
    room: Notify,
}

impl Shared {
    fn core(&self) -> MutexGuard<'_, Core> {
        // A panic while holding the lock is a bug; keep serving what is there.
        self.core.lock().unwrap_or_else(|p| p.into_inner())
    }

    fn snapshot(&self) -> ReplayStats {
        self.core().stats(&self.config, self.started)
    }

    fn reject(&self, topic: &str, reject: &tap_proto::Reject) {
        self.core().rejects.record(topic, reject);
    }

    /// Takes another shard's stats (published on `key`) into the rate limiter's sums.
    fn peer_stats(&self, key: &str, payload: &[u8]) {
        let Some(own) = self.config.shard else {
            return;
        };
        let from = RunKeys::last_chunk(key);
        if from == own.chunk() {
            return;
        }
        let peer = match serde_json::from_slice::<ReplayStats>(payload) {
            Ok(stats) => stats,
            Err(e) => {
                let reject = tap_proto::Reject::Invalid(format!("stats: {e}"));
                return self.reject(key, &reject);
            }
        };
        // Only the shards of this split: another split of the same run is a mistake, and
        // counting it would limit against episodes this learner never samples.
        let same_split = peer
            .shard
            .as_deref()
            .and_then(|s| s.parse::<Shard>().ok())
            .is_some_and(|s| s.count() == own.count() && s.chunk() == from);
        if !same_split {
            let reject = tap_proto::Reject::Invalid(format!(
                "stats of shard {:?} on `{key}`, not one of {} shards",
                peer.shard,
                own.count()
            ));
            return self.reject(key, &reject);
        }
        let counters = Peers {
            credit: peer.rate_limiter.credit,
            samples: peer.rate_limiter.samples,
            stored: peer.episodes_stored,
            reserved: peer.rate_limiter.reserved_inserts,
            asking_actors: peer.rate_limiter.asking_actors,
        };
        let mut core = self.core();
        core.peers.insert(from.to_owned(), counters);
        let sum = core.peers.values().fold(Peers::default(), |a, p| Peers {
            credit: a.credit + p.credit,
            samples: a.samples + p.samples,
            stored: a.stored + p.stored,
            reserved: a.reserved + p.reserved,
            asking_actors: a.asking_actors + p.asking_actors,
        });
        core.limiter.set_peers(sum);
        drop(core);
        // The sums moved: waiting samplers and admissions look again.
        self.inserted.notify_waiters();
        self.room.notify_waiters();
    }

    /// Validates and stores one episode put on `key`.
    fn handle_episode(&self, key: &str, payload: Vec<u8>) {
        let episode: Episode = match decode(&payload, self.config.max_message_bytes) {
            Ok(e) => e,
            Err(reject) => return self.reject(key, &reject),
        };
        if RunKeys::episode_actor(key) != Some(episode.actor_id.as_str()) {
            let reject = tap_proto::Reject::Invalid(format!(
                "episode of actor `{}` published on `{key}`",
                episode.actor_id
            ));
            return self.reject(key, &reject);
        }
        if let Some(shard) = self.config.shard {
            let owner = Shard::of_actor(&episode.actor_id, shard.count());
            if owner != shard {
                let reject = tap_proto::Reject::Invalid(format!(
                    "actor `{}` belongs to shard {owner}, not {shard}",
                    episode.actor_id
                ));
                return self.reject(key, &reject);
            }
        }
        match self.core().insert(episode, payload) {
            Ok(true) => self.inserted.notify_waiters(),
            Ok(false) => {}
            // The disk refused it: the episode is neither stored nor acknowledged, so its actor
            // sends it again.
            Err(e) => tracing::error!("storing an episode failed, not acknowledged: {e:#}"),
        }
    }

    /// The frames of `batch`, in order: from the cache, the others read from the log off the
    /// async threads (and then cached). `taken`: the episodes have left the table (the `fifo`
    /// mode), so their frames leave the cache rather than stay for another sample.
    async fn frames(
        &self,
        batch: &[Arc<StoredEpisode>],
        taken: bool,
    ) -> Result<Vec<Bytes>, String> {
        let mut frames: Vec<Option<Bytes>> = {
            let mut core = self.core();
            batch
                .iter()
                .map(|e| {
                    if taken {
                        core.cache.take(e.record)
                    } else {
                        core.cache.get(e.record)
                    }
                })
                .collect()
        };
        let missing: Vec<(usize, crate::storage::Location)> = frames
            .iter()
            .enumerate()
            .filter(|(_, frame)| frame.is_none())
            .map(|(i, _)| (i, batch[i].location.clone()))
            .collect();
        if !missing.is_empty() {
            let read = tokio::task::spawn_blocking(move || {
                missing
                    .into_iter()
                    .map(|(i, location)| location.read().map(|frame| (i, Bytes::from(frame))))
                    .collect::<Result<Vec<_>, _>>()
            })
            .await
            .map_err(|e| format!("the log-reading task: {e}"))?
            .map_err(|e| e.to_string())?;
            let mut core = self.core();
            for (i, frame) in read {
                core.cache.count_read(frame.len() as u64);
                if !taken {
                    core.cache.put(batch[i].record, frame.clone());
                }
                frames[i] = Some(frame);
            }
        }
        Ok(frames.into_iter().flatten().collect())
    }

    /// The reply carrying `batch`, or why it could not be read.
    async fn reply_with(
        &self,
        batch: &[Arc<StoredEpisode>],
        transitions_inserted: u64,
        taken: bool,
    ) -> Vec<u8> {
        match self.frames(batch, taken).await {
            Ok(frames) => {
                let frames: Vec<&[u8]> = frames.iter().map(|f| &f[..]).collect();
                encode_sample_batch(&frames, transitions_inserted)
            }
            Err(e) => {
                tracing::error!("reading sampled episodes from the log failed: {e}");
                encode(&SampleReply::NotReady {
                    reason: format!("reading the episode log: {e}"),
                })
            }
        }
    }

    /// Serves one on-policy request: waits up to the request's deadline for `batch_size` fresh
    /// episodes.
    async fn sample_fifo(&self, request: SampleRequest) -> Vec<u8> {
        let n = request.batch_size as usize;
        let min_version = request.min_policy_version.unwrap_or(0);
        let wait = Duration::from_millis(u64::from(request.max_wait_ms)).min(MAX_SAMPLE_WAIT);
        let deadline = tokio::time::Instant::now() + wait;
        loop {
            let notified = self.inserted.notified();
            tokio::pin!(notified);
            notified.as_mut().enable();
            let taken = {
                let mut core = self.core();
                core.take_fifo(n, min_version).map(|batch| {
                    core.state.episodes_sampled += batch.len() as u64;
                    core.state.sample_batches += 1;
                    (batch, core.transitions_inserted)
                })
            };
            // A take, or the stale episodes it discarded, made room, and the request or the
            // take moved the version to keep: waiting admissions hear it now, not at their
            // deadline.
            self.room.notify_waiters();
            if let Some((batch, transitions)) = taken {
                return self.reply_with(&batch, transitions, true).await;
            }
            if tokio::time::timeout_at(deadline, notified).await.is_err() {
                let core = self.core();
                return encode(&SampleReply::NotReady {
                    reason: format!(
                        "fifo: {} fresh episodes (policy version >= {min_version}) of {n}",
                        core.table.len()
                    ),
                });
            }
        }
    }

    /// Serves one sample request, waiting on the limiter up to the request's deadline.
    async fn sample(&self, request: SampleRequest) -> Vec<u8> {
        if self.config.sampling == Sampling::Fifo {
            return self.sample_fifo(request).await;
        }
        if request.min_policy_version.is_some() {
            return encode(&SampleReply::NotReady {
                reason: "min_policy_version needs a replay in the fifo sampling mode".into(),
            });
        }
        let n = u64::from(request.batch_size);
        if let Some(ratio) = request.samples_per_insert {
            // The learner's UTD schedule sets the ratio for the inserts to come.
            if let Err(e) = self.core().limiter.set_ratio(ratio) {
                return encode(&SampleReply::NotReady { reason: e });
            }
        }
        let wait = Duration::from_millis(u64::from(request.max_wait_ms)).min(MAX_SAMPLE_WAIT);
        let deadline = tokio::time::Instant::now() + wait;
        let mut counted_wait = false;
        let reply = loop {
            let notified = self.inserted.notified();
            tokio::pin!(notified);
            notified.as_mut().enable();
            let drawn = {
                let mut core = self.core();
                if !core.limiter.can_ever_sample(n) {
                    break encode(&SampleReply::NotReady {
                        reason: format!(
                            "a batch of {n} exceeds the rate limiter's window (2 x error_buffer)"
                        ),
                    });
                }
                let stored = core.table.len();
                if core.limiter.can_sample(n, stored) {
                    let Core { table, rng, .. } = &mut *core;
                    let batch = table.sample(n as usize, rng);
                    core.limiter.sampled(n);
                    core.state.episodes_sampled += n;
                    core.state.sample_batches += 1;
                    if counted_wait {
                        core.waiting_samplers -= 1;
                    }
                    Some((batch, core.transitions_inserted))
                } else {
                    if !counted_wait {
                        core.waiting_samplers += 1;
                        counted_wait = true;
                    }
                    None
                }
            };
            if let Some((batch, transitions)) = drawn {
                self.room.notify_waiters();
                return self.reply_with(&batch, transitions, false).await;
            }
            if tokio::time::timeout_at(deadline, notified).await.is_err() {
                let core = self.core();
                let state = core.limiter_state();
                break encode(&SampleReply::NotReady {
                    reason: format!(
                        "rate limiter: {} episodes stored (min {}), diff {:.1}",
                        core.table.len(),
                        state.min_size_to_sample,
                        state.diff
                    ),
                });
            }
        };
        if counted_wait {
            self.core().waiting_samplers -= 1;
        }
        reply
    }
}

impl Shared {
    /// Answers one admission request, holding it while no insert may be granted.
    async fn admit(&self, request: AdmitRequest) -> AdmitReply {
        let wait = Duration::from_millis(u64::from(request.max_wait_ms)).min(MAX_SAMPLE_WAIT);
        let deadline = tokio::time::Instant::now() + wait;
        let fifo = self.config.sampling == Sampling::Fifo;
        let reply = |granted: u64, keep_from_version: u64| {
            let granted = u32::try_from(granted).unwrap_or(u32::MAX);
            if fifo {
                AdmitReply::OnPolicy {
                    granted,
                    min_policy_version: keep_from_version,
                }
            } else {
                AdmitReply::Granted(granted)
            }
        };
        loop {
            let room = self.room.notified();
            tokio::pin!(room);
            room.as_mut().enable();
            {
                let mut core = self.core();
                let keep = core.keep_from_version;
                if fifo && request.policy_version < keep {
                    // The actor holds episodes the learner will not train on: no grant.
                    return reply(0, keep);
                }
                match core.grant(&request.actor_id, u64::from(request.episodes)) {
                    // No ratio: the queue is unbounded, but the actors still need the version.
                    None if fifo => return reply(u64::from(request.episodes), keep),
                    None => return AdmitReply::Unlimited,
                    Some(0) => {}
                    Some(n) => return reply(n, keep),
                }
            }
            if tokio::time::timeout_at(deadline, room).await.is_err() {
                let keep = self.core().keep_from_version;
                return reply(0, keep);
            }
        }
    }

    /// Drops an actor's unused grants (it left) and lets waiting actors have the room.
    fn release(&self, actor: &str) {
        let mut core = self.core();
        let asked = core.shares.leave(actor);
        let held = core.reservations.remove(actor).is_some();
        drop(core);
        // Fewer actors share the room, and its grants are free again.
        if asked || held {
            self.room.notify_waiters();
        }
    }
}

/// Declares a queryable on `key` whose queries carry a `Req`: each query is decoded on its own
/// task and answered with what `handle` returns; a request that does not decode is counted and
/// answered with an error. Replies travel with the query's congestion control (clients ask Block).
async fn serve_requests<Req, F, Fut>(
    session: &zenoh::Session,
    key: String,
    shared: &Arc<Shared>,
    handle: F,
) -> Result<zenoh::query::Queryable<()>>
where
    Req: tap_proto::WireMessage + Send + 'static,
    F: Fn(Arc<Shared>, Req) -> Fut + Send + Sync + 'static,
    Fut: Future<Output = Vec<u8>> + Send + 'static,
{
    let shared = shared.clone();
    let runtime = tokio::runtime::Handle::current();
    let topic = key.clone();
    let handle = Arc::new(handle);
    session
        .declare_queryable(&key)
        .callback(move |query| {
            let (shared, topic, handle) = (shared.clone(), topic.clone(), handle.clone());
            runtime.spawn(async move {
                let request = match query.payload() {
                    Some(bytes) => decode::<Req>(&bytes.to_bytes(), 1 << 16),
                    None => Err(tap_proto::Reject::NotTap),
                };
                let reply = match request {
                    Ok(request) => handle(shared, request).await,
                    Err(reject) => {
                        shared.reject(&topic, &reject);
                        let _ = query.reply_err(reject.to_string()).await;
                        return;
                    }
                };
                if let Err(e) = query.reply(query.key_expr().clone(), reply).await {
                    tracing::warn!(topic, "sending a reply failed: {e}");
                }
            });
        })
        .await
        .map_err(|e| ReplayError::Zenoh {
            what: format!("declaring the queryable on {key}"),
            message: e.to_string(),
        })
}

/// Runs the replay server until `shutdown` resolves, then writes a final checkpoint.
pub async fn run(
    config: ReplayConfig,
    session: zenoh::Session,
    shutdown: impl Future<Output = ()>,
) -> Result<()> {
    config.validate()?;
    let keys = config.keys()?;
    let core = Core::restore(&config)?;
    let shared = Arc::new(Shared {
        core: Mutex::new(core),
        inserted: Notify::new(),
        config: config.clone(),
        started: Instant::now(),
        latest_stats: Mutex::new(Vec::new()),
        room: Notify::new(),
    });
    let zerr = |what: &'static str| {
        move |e: zenoh::Error| ReplayError::Zenoh {
            what: what.to_owned(),
            message: e.to_string(),
        }
    };
    let runtime = tokio::runtime::Handle::current();

    // Episodes queue in a bounded FIFO; when the disk falls behind, zenoh blocks the link the
    // episodes arrive on, and the actors' blocking puts wait: back-pressure, never a drop.
    let episodes = session
        .declare_subscriber(keys.episodes_any())
        .with(zenoh::handlers::FifoChannel::new(EPISODE_QUEUE))
        .await
        .map_err(zerr("subscribing to episodes"))?;
    let inserter = {
        let shared = shared.clone();
        let episodes = episodes.handler().clone();
        tokio::task::spawn_blocking(move || {
            while let Ok(sample) = episodes.recv() {
                let key = sample.key_expr().as_str().to_owned();
                shared.handle_episode(&key, sample.payload().to_bytes().into_owned());
            }
        })
    };

    let _sampler = serve_requests(
        &session,
        keys.sample(),
        &shared,
        |shared, request| async move { shared.sample(request).await },
    )
    .await?;
    let _admitter = serve_requests(
        &session,
        keys.admit(),
        &shared,
        |shared, request| async move { encode(&shared.admit(request).await) },
    )
    .await?;
    let _acknowledger = serve_requests(
        &session,
        keys.ack(),
        &shared,
        |shared, request: AckRequest| async move {
            encode(
                &shared
                    .core()
                    .sequences
                    .ack(&request.actor_id, request.incarnation),
            )
        },
    )
    .await?;

    let stats_publisher = session
        .declare_publisher(keys.stats())
        .await
        .map_err(zerr("declaring the stats publisher"))?;
    let _stats_queryable = {
        let shared = shared.clone();
        let runtime = runtime.clone();
        session
            .declare_queryable(keys.stats())
            .callback(move |query| {
                let latest = shared
                    .latest_stats
                    .lock()
                    .map(|s| s.clone())
                    .unwrap_or_default();
                runtime.spawn(async move {
                    let _ = query.reply(query.key_expr().clone(), latest).await;
                });
            })
            .await
            .map_err(zerr("declaring the stats queryable"))?
    };

    // A shard follows the others' stats: its rate limiter limits the sum.
    let _peer_watch = match config.shard {
        Some(_) => {
            let shared = shared.clone();
            Some(
                session
                    .declare_subscriber(keys.stats_all())
                    .callback(move |sample| {
                        shared.peer_stats(sample.key_expr().as_str(), &sample.payload().to_bytes());
                    })
                    .await
                    .map_err(zerr("following the other shards' stats"))?,
            )
        }
        None => None,
    };

    let _actor_watch = {
        let shared = shared.clone();
        session
            .liveliness()
            .declare_subscriber(keys.alive_any(Role::Actor))
            .history(true)
            .callback(move |sample| {
                let id = RunKeys::last_chunk(sample.key_expr().as_str()).to_owned();
                let alive = sample.kind() == SampleKind::Put;
                tracing::info!(actor = %id, alive, "actor liveliness changed");
                shared.core().actors.entry(id.clone()).or_default().alive = alive;
                if !alive {
                    shared.release(&id);
                }
            })
            .await
            .map_err(zerr("watching actors"))?
    };

    // The token goes last: actors publish only once everything above is ready.
    let _token = session
        .liveliness()
        .declare_token(keys.alive(Role::Replay, &config.id))
        .await
        .map_err(zerr("declaring the liveliness token"))?;
    tracing::info!(
        run = %config.run, dir = %config.dir.display(),
        capacity = config.capacity_transitions,
        shard = %config.shard.map_or("whole".to_owned(), |s| s.to_string()),
        "replay server ready"
    );

    // Shards publish at least ten times a second: their peers' limiters count on it.
    let stats_every = match config.shard {
        Some(_) => config.stats_every.min(Duration::from_millis(100)),
        None => config.stats_every,
    };
    let mut stats_tick = tokio::time::interval(stats_every);
    let mut checkpoint_tick = tokio::time::interval(config.checkpoint_every);
    checkpoint_tick.tick().await;
    tokio::pin!(shutdown);
    loop {
        tokio::select! {
            _ = &mut shutdown => break,
            _ = stats_tick.tick() => {}
            _ = checkpoint_tick.tick() => {
                let shared = shared.clone();
                let result = tokio::task::spawn_blocking(move || shared.core().checkpoint()).await;
                match result {
                    Ok(Ok(())) => {}
                    Ok(Err(e)) => tracing::error!("checkpoint failed: {e:#}"),
                    Err(e) => tracing::error!("checkpoint task failed: {e}"),
                }
                continue;
            }
        }
        let json = match serde_json::to_vec(&shared.snapshot()) {
            Ok(json) => json,
            Err(e) => {
                tracing::error!("encoding stats: {e}");
                continue;
            }
        };
        if let Ok(mut latest) = shared.latest_stats.lock() {
            latest.clone_from(&json);
        }
        if let Err(e) = stats_publisher.put(json).await {
            tracing::warn!("publishing stats failed: {e}");
        }
    }

    tracing::info!("replay shutting down: final checkpoint");
    // Undeclaring closes the FIFO; episodes already received are stored before the checkpoint.
    if let Err(e) = episodes.undeclare().await {
        tracing::warn!("undeclaring the episode subscriber: {e}");
    }
    let _ = inserter.await;
    let final_shared = shared.clone();
    tokio::task::spawn_blocking(move || final_shared.core().checkpoint())
        .await
        .map_err(|e| ReplayError::Task(e.to_string()))??;
    let stats = shared.snapshot();
    tracing::info!(
        episodes = stats.episodes_stored,
        transitions = stats.transitions_stored,
        "replay stopped"
    );
    Ok(())
}

/// Restores storage in `dir` without serving (for `tap replay --inspect` and tests): the
/// episodes in the table, oldest first.
pub fn read_stored(dir: &std::path::Path, capacity_transitions: u64) -> Result<Vec<Episode>> {
    let (_log, restored) = EpisodeLog::open(dir).map_err(|error| ReplayError::Storage {
        dir: dir.to_owned(),
        error,
    })?;
    let mut table = Table::new(capacity_transitions);
    for episode in restored.episodes {
        table.insert(episode);
    }
    table
        .iter()
        .map(|e| {
            let frame = e.location.read()?;
            decode::<Episode>(&frame, usize::MAX).map_err(|r| ReplayError::Decode(r.to_string()))
        })
        .collect()
}
