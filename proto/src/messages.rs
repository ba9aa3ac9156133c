//! The messages, as plain data. Layout rules (shapes, lengths) are checked in [`crate::validate`].

use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

/// One observation field of an episode, stored column-wise: `steps + 1` rows of `shape` values.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ObsColumn {
    /// Field name, e.g. `glimpse`; columns are kept in the environment's fixed key order.
    pub name: String,
    /// Shape of one row (one step's value), e.g. `[5, 5, 1]`; `[]` or `[1]` for a scalar.
    pub shape: Vec<u32>,
    /// `(steps + 1) * prod(shape)` values, row-major, step-major.
    pub data: ObsData,
}

/// The element type of an observation column. Images are stored as u8 to keep the replay small.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub enum ObsData {
    /// Real-valued observations (positions, small float images, the time step).
    F32(Vec<f32>),
    /// 8-bit images (tactile images, scaled by 255).
    U8(Vec<u8>),
}

impl ObsData {
    /// Number of stored values.
    pub fn len(&self) -> usize {
        match self {
            ObsData::F32(v) => v.len(),
            ObsData::U8(v) => v.len(),
        }
    }

    /// Whether no value is stored.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// The prediction targets of an episode, one per transition.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub enum Targets {
    /// Class labels in `0..num_classes`; the loss is cross-entropy.
    Class {
        /// Number of classes of the task.
        num_classes: u32,
        /// One label per transition.
        labels: Vec<u32>,
    },
    /// Real-valued targets; the loss is mean squared error.
    Regression {
        /// Values per transition.
        dim: u32,
        /// `steps * dim` values.
        values: Vec<f32>,
    },
}

/// A whole episode, as an actor publishes it once it has finished.
///
/// Time indices: observations `o_0..o_T` (T + 1 rows); transition `t` in `0..T` is the action
/// `a_t` taken after `o_t`, its base reward, the target the prediction made with it is scored
/// against, and whether the episode terminated with it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Episode {
    /// The publishing actor's id (unique per actor process).
    pub actor_id: String,
    /// Sequence number of this episode among those its actor process published, from 0 and
    /// without gaps: the replay acknowledges the contiguous prefix it has ([`AckReply`]) and
    /// stores a resent episode once.
    pub episode_id: u64,
    /// Drawn at random when the actor process starts: an actor restarted under the same id
    /// numbers its episodes from 0 again, and `(actor_id, incarnation, episode_id)` still names
    /// each episode once.
    pub incarnation: u64,
    /// Version of the weights the actor acted with (0: no learned weights, e.g. random actions).
    pub policy_version: u64,
    /// Task id, e.g. `circle-square`.
    pub task: String,
    /// Number of transitions T.
    pub steps: u32,
    /// Observation columns, each with T + 1 rows.
    pub observations: Vec<ObsColumn>,
    /// Values per action.
    pub action_dim: u32,
    /// `T * action_dim` control actions, as given to the environment.
    pub actions: Vec<f32>,
    /// The pre-squash samples `u` of a stochastic tanh-Gaussian policy (`actions = tanh(u)`),
    /// `T * action_dim` of them, or empty. On-policy learners need them: `atanh` of a saturated
    /// action (`tanh(u)` rounds to 1 in f32 for |u| > 9) cannot give its log-probability back.
    pub raw_actions: Vec<f32>,
    /// The environment's base reward per transition (the motion penalty; the prediction loss is
    /// recomputed by the learner with its current predictor).
    pub base_rewards: Vec<f32>,
    /// The prediction targets, one per transition.
    pub targets: Targets,
    /// Terminal flag per transition; only the last may be set.
    pub terminated: Vec<bool>,
    /// Values per prediction the actor made (0 when it made none).
    pub prediction_dim: u32,
    /// `T * prediction_dim` predictions the actor made (logits or regression values).
    pub predictions: Vec<f32>,
}

impl Episode {
    /// Number of transitions.
    pub fn transitions(&self) -> u64 {
        u64::from(self.steps)
    }
}

/// One named parameter tensor.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct NamedTensor {
    /// Hierarchical parameter name, e.g. `backbone/layer0/attn/q/weight`.
    pub name: String,
    /// Tensor shape.
    pub shape: Vec<u32>,
    /// `prod(shape)` values, row-major.
    pub data: Vec<f32>,
}

/// A versioned set of policy parameters, broadcast by the learner.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Weights {
    /// Monotonically increasing version (1 for the first broadcast).
    pub version: u64,
    /// Identifies the network architecture and its sizes; actors refuse weights they cannot load.
    pub architecture: String,
    /// The parameters.
    pub tensors: Vec<NamedTensor>,
}

/// A learner's request for a batch of whole episodes.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SampleRequest {
    /// Number of episodes, sampled uniformly with replacement.
    pub batch_size: u32,
    /// How long the replay may hold the request while the rate limiter blocks sampling.
    pub max_wait_ms: u32,
    /// The samples-per-insert ratio the rate limiter should apply to future inserts (a
    /// learner ramping its update-to-data ratio); `None` leaves it as it is.
    pub samples_per_insert: Option<f64>,
    /// On-policy sampling (a replay in the `fifo` mode only): the oldest episodes acted with
    /// this policy version or a newer one, each handed out once; older ones are discarded.
    pub min_policy_version: Option<u64>,
}

/// The replay's answer to a [`SampleRequest`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub enum SampleReply {
    /// The sampled episodes.
    Batch {
        /// `batch_size` episodes.
        episodes: Vec<Episode>,
        /// Transitions inserted into the table so far (all time), for update-to-data accounting.
        transitions_inserted: u64,
    },
    /// Sampling was not possible within `max_wait_ms`; try again.
    NotReady {
        /// Why, in words (e.g. the rate limiter's state).
        reason: String,
    },
}

/// Replay statistics, published as JSON on the stats topic once a second.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct ReplayStats {
    /// Protocol version of the publishing replay.
    pub protocol_version: u16,
    /// Run name.
    pub run: String,
    /// Wall-clock time of the snapshot (milliseconds since the Unix epoch).
    pub time_unix_ms: u64,
    /// Seconds since this replay process started.
    pub uptime_s: f64,
    /// Which shard this replay is (`i/n`), when the replay is split into shards.
    #[serde(default)]
    pub shard: Option<String>,
    /// Episodes currently stored.
    pub episodes_stored: u64,
    /// Transitions currently stored.
    pub transitions_stored: u64,
    /// Capacity in transitions (FIFO eviction beyond it).
    pub capacity_transitions: u64,
    /// Episodes ever inserted (restored ones included).
    pub episodes_inserted: u64,
    /// Transitions ever inserted (restored ones included).
    pub transitions_inserted: u64,
    /// Episodes evicted by the capacity bound.
    pub episodes_evicted: u64,
    /// Episodes ever sampled.
    pub episodes_sampled: u64,
    /// Sample requests answered with a batch.
    pub sample_batches: u64,
    /// Episodes inserted per second over the last stats period.
    pub inserts_per_s: f64,
    /// Episodes sampled per second over the last stats period.
    pub samples_per_s: f64,
    /// Transitions (env steps) inserted per second over the last stats period.
    pub transitions_per_s: f64,
    /// How batches are drawn: `uniform` (with replacement, off-policy) or `fifo` (each episode
    /// once, oldest first, only from the requested policy version on: on-policy).
    #[serde(default)]
    pub sampling: String,
    /// Episodes dropped unsampled by the `fifo` mode because an older policy acted them.
    #[serde(default)]
    pub episodes_discarded_stale: u64,
    /// Episodes received that the replay could not store (the disk refused them); they are
    /// not acknowledged, so their actors send them again.
    #[serde(default)]
    pub insert_failures: u64,
    /// Per-actor counters, by actor id.
    pub actors: BTreeMap<String, ActorStats>,
    /// Rejected messages, by reason (see [`crate::Reject::label`]).
    pub rejected: BTreeMap<String, u64>,
    /// Total rejected messages.
    pub rejected_total: u64,
    /// The rate limiter's configuration and state.
    pub rate_limiter: RateLimiterState,
    /// The durable storage's state.
    pub storage: StorageState,
}

impl ReplayStats {
    /// The stats of a replay split into shards, from each shard's (any order): counts, rates
    /// and memory summed, actors and rejections merged, the rate limiter's state of the
    /// shard that published last (its `diff` is over all shards already). `shard` lists the
    /// shards summed (`0/4,1/4,...`). A whole (unsharded) replay's stats alone are their own
    /// sum.
    pub fn sum(shards: &[ReplayStats]) -> ReplayStats {
        if let [whole] = shards {
            if whole.shard.is_none() {
                return whole.clone();
            }
        }
        let mut parts: Vec<&ReplayStats> = shards.iter().collect();
        parts.sort_by(|a, b| a.shard.cmp(&b.shard));
        let Some(&latest) = parts.iter().max_by_key(|s| s.time_unix_ms) else {
            return ReplayStats::default();
        };
        let mut total = ReplayStats {
            protocol_version: latest.protocol_version,
            run: latest.run.clone(),
            time_unix_ms: latest.time_unix_ms,
            uptime_s: parts.iter().map(|s| s.uptime_s).fold(0.0, f64::max),
            shard: Some(
                parts
                    .iter()
                    .map(|s| s.shard.clone().unwrap_or_else(|| "whole".into()))
                    .collect::<Vec<_>>()
                    .join(","),
            ),
            sampling: latest.sampling.clone(),
            rate_limiter: RateLimiterState {
                credit: 0.0,
                samples: 0,
                reserved_inserts: 0,
                inserts_without_grant: 0,
                waiting_samplers: 0,
                asking_actors: 0,
                ..latest.rate_limiter.clone()
            },
            ..ReplayStats::default()
        };
        let dirs: Vec<&str> = parts.iter().map(|s| s.storage.dir.as_str()).collect();
        total.storage.dir = dirs.join(", ");
        for s in parts {
            total.episodes_stored += s.episodes_stored;
            total.transitions_stored += s.transitions_stored;
            total.capacity_transitions = total
                .capacity_transitions
                .saturating_add(s.capacity_transitions);
            total.episodes_inserted += s.episodes_inserted;
            total.transitions_inserted += s.transitions_inserted;
            total.episodes_evicted += s.episodes_evicted;
            total.episodes_sampled += s.episodes_sampled;
            total.sample_batches += s.sample_batches;
            total.inserts_per_s += s.inserts_per_s;
            total.samples_per_s += s.samples_per_s;
            total.transitions_per_s += s.transitions_per_s;
            total.episodes_discarded_stale += s.episodes_discarded_stale;
            total.insert_failures += s.insert_failures;
            total.rejected_total += s.rejected_total;
            for (reason, n) in &s.rejected {
                *total.rejected.entry(reason.clone()).or_default() += n;
            }
            // Every shard sees every actor's liveliness; only its own shard has its episodes.
            for (id, a) in &s.actors {
                let t = total.actors.entry(id.clone()).or_default();
                t.alive |= a.alive;
                t.episodes += a.episodes;
                t.transitions += a.transitions;
                t.seq_gaps += a.seq_gaps;
                t.duplicates += a.duplicates;
                t.incarnations += a.incarnations;
                if a.last_insert_unix_ms >= t.last_insert_unix_ms {
                    t.last_insert_unix_ms = a.last_insert_unix_ms;
                    t.last_policy_version = a.last_policy_version;
                }
            }
            let (t, m) = (&mut total.storage, &s.storage);
            t.restored_episodes += m.restored_episodes;
            t.log_bytes += m.log_bytes;
            t.last_checkpoint_unix_ms = t.last_checkpoint_unix_ms.max(m.last_checkpoint_unix_ms);
            t.memory += &m.memory;
            let (t, l) = (&mut total.rate_limiter, &s.rate_limiter);
            t.credit += l.credit;
            t.samples += l.samples;
            t.reserved_inserts += l.reserved_inserts;
            t.inserts_without_grant += l.inserts_without_grant;
            t.waiting_samplers += l.waiting_samplers;
            t.asking_actors += l.asking_actors;
        }
        total
    }
}

/// What the replay knows of one actor.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct ActorStats {
    /// Whether the actor's liveliness token is currently present.
    pub alive: bool,
    /// Episodes stored from this actor (all time, restored ones included).
    pub episodes: u64,
    /// Transitions stored from this actor.
    pub transitions: u64,
    /// Policy version of its latest episode.
    pub last_policy_version: u64,
    /// Time of its latest episode (ms since the Unix epoch; 0 if none since start).
    pub last_insert_unix_ms: u64,
    /// Episodes missing from its sequences now: numbers below the highest received that have
    /// not arrived (yet; a resend fills them), summed over its processes.
    #[serde(default)]
    pub seq_gaps: u64,
    /// Episodes received a second time (resends of what had arrived) and not stored again,
    /// since this replay process started.
    #[serde(default)]
    pub duplicates: u64,
    /// Processes (incarnations) seen under this actor id.
    #[serde(default)]
    pub incarnations: u64,
}

/// A samples-per-insert rate limiter's state (Reverb's `SampleToInsertRatio` semantics).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct RateLimiterState {
    /// Target episodes sampled per episode inserted (`None`: sampling is only gated by size).
    pub samples_per_insert: Option<f64>,
    /// Episodes that must be stored before any sampling.
    pub min_size_to_sample: u64,
    /// Tolerated deviation from the ratio, in samples.
    pub error_buffer: f64,
    /// `inserts * samples_per_insert - samples`, counted since the limiter started (over all
    /// shards of a sharded replay).
    pub diff: f64,
    /// Credit this replay's own inserts earned (`inserts * samples_per_insert` at a fixed
    /// ratio): what the other shards of a sharded replay add to theirs.
    #[serde(default)]
    pub credit: f64,
    /// Episodes sampled from this replay.
    #[serde(default)]
    pub samples: u64,
    /// Whether a one-episode sample would be allowed now.
    pub can_sample: bool,
    /// Whether one more insert would be allowed now (actors pause while it is false).
    pub can_insert: bool,
    /// Inserts granted to actors and not yet used.
    pub reserved_inserts: u64,
    /// Episodes that arrived without a grant while a ratio was set (stored all the same).
    pub inserts_without_grant: u64,
    /// Sample requests currently waiting on the limiter.
    pub waiting_samplers: u64,
    /// Actors that asked this replay for insert grants in the last few seconds: the replay
    /// shares the window's room equally among them and the other shards' (summed over the
    /// shards of a sharded replay).
    #[serde(default)]
    pub asking_actors: u64,
}

/// The replay's durable storage.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct StorageState {
    /// Folder holding the episode log and the state file.
    pub dir: String,
    /// Episodes back in the table from disk at start-up.
    pub restored_episodes: u64,
    /// Bytes in the episode log.
    pub log_bytes: u64,
    /// Last time the state file was written (ms since the Unix epoch).
    pub last_checkpoint_unix_ms: u64,
    /// What the replay holds in memory.
    #[serde(default)]
    pub memory: MemoryState,
}

/// The replay's memory: an index entry per stored episode, and the frames used lately up to a
/// bound; every other frame is read from the episode log when sampled.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct MemoryState {
    /// Bytes of frames the cache may hold (`--memory-mb`).
    pub cache_limit_bytes: u64,
    /// Bytes of frames it holds.
    pub cache_bytes: u64,
    /// Episodes whose frames it holds.
    pub cache_episodes: u64,
    /// Bytes of the index (an entry per stored episode).
    pub index_bytes: u64,
    /// Sampled frames found in the cache, since start.
    pub cache_hits: u64,
    /// Sampled frames read from the log instead, since start.
    pub cache_misses: u64,
    /// Bytes read from the log for them.
    pub log_read_bytes: u64,
    /// The process's resident memory (`VmRSS`; 0 where the system does not say).
    pub resident_bytes: u64,
}

/// Several processes' memory together (the shards of one replay).
impl std::ops::AddAssign<&MemoryState> for MemoryState {
    fn add_assign(&mut self, m: &MemoryState) {
        self.cache_limit_bytes += m.cache_limit_bytes;
        self.cache_bytes += m.cache_bytes;
        self.cache_episodes += m.cache_episodes;
        self.index_bytes += m.index_bytes;
        self.cache_hits += m.cache_hits;
        self.cache_misses += m.cache_misses;
        self.log_read_bytes += m.log_read_bytes;
        self.resident_bytes += m.resident_bytes;
    }
}

impl MemoryState {
    /// Hits over hits and misses (1 before any sample).
    pub fn hit_rate(&self) -> f64 {
        let total = self.cache_hits + self.cache_misses;
        if total == 0 {
            1.0
        } else {
            self.cache_hits as f64 / total as f64
        }
    }
}

/// An actor's request for permission to insert episodes (the rate limiter's insert side).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct AdmitRequest {
    /// The asking actor (its reservations are tied to its liveliness).
    pub actor_id: String,
    /// Episodes it wants to publish.
    pub episodes: u32,
    /// The oldest policy version among them (a replay in the `fifo` mode grants nothing to
    /// episodes its learner will not train on).
    pub policy_version: u64,
    /// How long the replay may hold the request while no insert is allowed.
    pub max_wait_ms: u32,
}

/// The replay's answer to an [`AdmitRequest`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub enum AdmitReply {
    /// The replay has no samples-per-insert ratio: publish freely.
    Unlimited,
    /// This many inserts are reserved for the actor (0: none allowed within the wait).
    Granted(u32),
    /// The replay feeds an on-policy learner (its `fifo` mode): it keeps only episodes acted
    /// with `min_policy_version` or a newer policy (the version the learner last asked for, or
    /// the next one once it took its batch), so an actor drops older ones instead of sending
    /// them, and stops acting while its policy is older (its next episodes would be dropped too).
    OnPolicy {
        /// Inserts reserved for the actor (0: the queue holds a full batch).
        granted: u32,
        /// The oldest policy version the learner will still train on.
        min_policy_version: u64,
    },
}

/// An actor's question: how many of its episodes has the replay received?
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct AckRequest {
    /// The asking actor.
    pub actor_id: String,
    /// Its process's [`Episode::incarnation`].
    pub incarnation: u64,
}

/// The replay's answer to an [`AckRequest`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct AckReply {
    /// Episodes `0..received` of that actor process have reached the replay's log (or were
    /// discarded there as stale by the `fifo` mode); an actor resends from here.
    pub received: u64,
    /// Numbers above `received` the replay also has (episodes that arrived after a gap),
    /// ascending, at most [`crate::validate::MAX_ACK_BEYOND`] of them.
    pub beyond: Vec<u64>,
}

/// The result of evaluating a policy on a task's evaluation split (JSON on `tap/<run>/eval`).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct EvalReport {
    /// Task id.
    pub task: String,
    /// Weights version evaluated.
    pub policy_version: u64,
    /// Episodes evaluated.
    pub episodes: u64,
    /// Classification: accuracy averaged over all steps.
    pub avg_accuracy: Option<f64>,
    /// Classification: accuracy of the prediction made with the last action.
    pub final_accuracy: Option<f64>,
    /// Classification: accuracy per step.
    pub per_step_accuracy: Vec<f64>,
    /// Classification: mean probability of the correct label per step (the paper's Fig. 5).
    pub per_step_correct_prob: Vec<f64>,
    /// Classification: the share of episodes whose correct label has a probability above 1/K,
    /// averaged over all steps. This is what ap-gym 0.5.0, the version the official
    /// implementation pins, logs as `accuracy`, and so what the official curves plot
    /// (`docs/reference/official-implementation.md`, "Accuracy in the official curves"). For
    /// K = 2 it equals the argmax accuracy, and for K > 2 it is at least that.
    #[serde(default)]
    pub avg_above_chance: Option<f64>,
    /// Classification: [`EvalReport::avg_above_chance`] at the last step.
    #[serde(default)]
    pub final_above_chance: Option<f64>,
    /// Classification: [`EvalReport::avg_above_chance`] per step (the official `eval_acc_vec`).
    #[serde(default)]
    pub per_step_above_chance: Vec<f64>,
    /// Mean prediction loss (cross-entropy or MSE) over all steps.
    pub avg_loss: f64,
    /// Regression: mean squared error per step.
    pub per_step_mse: Vec<f64>,
    /// Pose tasks (Toolbox): mean distance between predicted and true position per step (m).
    #[serde(default)]
    pub per_step_position_error_m: Vec<f64>,
    /// Pose tasks (Toolbox): mean absolute angle between predicted and true yaw per step (rad).
    #[serde(default)]
    pub per_step_angle_error_rad: Vec<f64>,
    /// Mean return of the base reward (the motion penalty) per episode.
    pub avg_base_return: f64,
}

/// The learner's progress, published as JSON on `tap/<run>/learner/status` after every batch of
/// updates (what `tap train`'s progress bar shows).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct LearnerStatus {
    /// Critic updates so far.
    pub updates: u64,
    /// Env steps the replay has received.
    pub env_steps: u64,
    /// Updates per second over the last period.
    pub updates_per_s: f64,
    /// Latest weights version broadcast.
    pub weights_version: u64,
    /// Latest training metrics (averages since the previous status).
    pub metrics: std::collections::BTreeMap<String, f64>,
    /// Whether the learner has reached its step budget.
    pub finished: bool,
    /// Messages the learner refused so far: evaluation reports that do not parse.
    #[serde(default)]
    pub rejected: u64,
}
