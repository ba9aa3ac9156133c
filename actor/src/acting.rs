//! The actor process: steps N environments, publishes each finished episode once, asks the
//! replay's rate limiter for insert grants, and applies weights the learner broadcasts.
//!
//! # Flow
//! ```text
//! stepping thread ──(bounded channel of finished episodes)──> publisher task ──put(Block)──> replay
//!      ^ latest weights (mailbox)                                   ^ waits for: a live replay
//! weights subscriber ──────────────┘                                  and an insert grant
//! ```
//! The channel is bounded, so when the replay is gone or its rate limiter grants no insert the
//! publisher waits, the channel fills, and stepping pauses: episodes are held, never dropped.
//! Only whole episodes are ever sent, so a killed actor leaves nothing partial behind.
//!
//! # Delivery
//! Every episode sent is numbered and kept until the replay acknowledges it ([`crate::delivery`]);
//! what the replay lacks is sent again (soon when it is a gap, later or to a new replay process
//! when it is the tail). An actor stopping (its episode budget
//! spent, or a signal) steps no more and waits, up to [`ActorConfig::ack_timeout`], until the
//! replay has everything it sent; it says what is missing if that bound runs out.
//!
//! # On-policy pacing
//! A replay feeding an on-policy learner (its `fifo` mode, [`AdmitReply::OnPolicy`]) trains on
//! each policy version's episodes once, so anything acted with an older version is waste: it
//! would cost env steps of the run's budget and be discarded. Against such a replay the actor
//! drops (and counts) episodes older than the version the learner still trains on or than the
//! newest weights it has received, stops stepping while it waits for room in the queue (which
//! holds a full batch then) or, for a while, for weights of that version, and restarts every
//! environment when new weights arrive (their unfinished episodes could only end stale).

use crate::delivery::{Outbox, ACK_EVERY};
use crate::env::{registry, EnvEvent, Split, VectorEnv};
use crate::error::{zenoh_error, ActorError, Result};
use crate::policy::Policy;
use crate::recorder::EpisodeRecorder;
use std::future::Future;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use tap_proto::keys::{Role, RunKeys};
use tap_proto::{
    client, decode, AckRequest, AdmitReply, AdmitRequest, Episode, RejectCounter, Weights,
    MAX_MESSAGE_BYTES,
};
use tokio::sync::mpsc;
use zenoh::qos::{CongestionControl, Priority};
use zenoh::sample::SampleKind;

/// What an actor process does.
#[derive(Clone, Debug)]
pub struct ActorConfig {
    /// Run name (key prefix).
    pub run: String,
    /// This actor's id (unique among the run's actors).
    pub actor_id: String,
    /// Task id.
    pub task: String,
    /// Where the task's objects come from.
    pub objects: crate::objects::ObjectsConfig,
    /// Environments stepped together.
    pub num_envs: usize,
    /// Seed of the environments' and the random policy's streams.
    pub seed: u64,
    /// Stop after publishing this many episodes (None: run until shut down).
    pub max_episodes: Option<u64>,
    /// Finished episodes held while the replay is away or the insert gate is closed, before
    /// stepping pauses.
    pub backlog: usize,
    /// Ask the replay's rate limiter before inserting (off: publish as fast as stepping goes).
    pub follow_rate_limiter: bool,
    /// How long a stopping actor waits for the replay to acknowledge what it sent.
    pub ack_timeout: Duration,
    /// Shards of the replay (1: unsharded); the actor sends to the one its id hashes to.
    pub replay_shards: u32,
}

/// Whether the replay whose liveliness token is `token` stores the episodes of shard `shard`:
/// any replay when unsharded, else the one whose id ends in the shard's chunk (shards are
/// named `<id>-<i>-of-<n>`, see `tap_proto::keys::Shard::replay_id`).
fn serves_shard(token: &str, shard: tap_proto::keys::Shard) -> bool {
    shard.count() == 1 || RunKeys::last_chunk(token).ends_with(&format!("-{}", shard.chunk()))
}

/// Counters an actor reports when it stops.
#[derive(Clone, Debug, Default)]
pub struct ActorReport {
    /// Environment steps taken (auto-reset calls excluded).
    pub env_steps: u64,
    /// Episodes published: sent and acknowledged by the replay.
    pub episodes_published: u64,
    /// Episodes sent that the replay had not acknowledged when the actor stopped.
    pub episodes_unacknowledged: u64,
    /// Sends of an episode after its first (the replay stores it once).
    pub episodes_resent: u64,
    /// Finished episodes never sent: still waiting for the replay or its rate limiter when the
    /// actor stopped.
    pub episodes_unsent: u64,
    /// Weights received and applied.
    pub weights_applied: u64,
    /// Weights received that the policy could not use.
    pub weights_refused: u64,
    /// Rejected incoming messages.
    pub rejected: u64,
    /// Episodes dropped unsent: acted with a policy an on-policy learner no longer trains on.
    pub episodes_dropped_stale: u64,
}

/// A default actor id: host name and process id, restricted to key-safe characters.
pub fn default_actor_id() -> String {
    let host = std::fs::read_to_string("/etc/hostname")
        .ok()
        .or_else(|| std::env::var("HOSTNAME").ok())
        .unwrap_or_else(|| "host".into());
    let host: String = host
        .trim()
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || c == '-' {
                c
            } else {
                '-'
            }
        })
        .take(40)
        .collect();
    format!("{host}-{}", std::process::id())
}

/// State shared between the zenoh callbacks, the stepping thread and the publisher.
#[derive(Default)]
struct Shared {
    weights: Mutex<Option<Weights>>,
    replay_alive: AtomicBool,
    /// Counts appearances of a replay token: grants of an earlier replay process are void.
    replay_epoch: AtomicU64,
    stop: AtomicBool,
    env_steps: AtomicU64,
    weights_applied: AtomicU64,
    weights_refused: AtomicU64,
    rejects: Mutex<RejectCounter>,
    /// The newest weights version received (applied or still in the mailbox).
    weights_received: AtomicU64,
    /// On-policy pacing (the module's doc): the replay said it feeds an on-policy learner.
    on_policy: AtomicBool,
    /// The oldest policy version that learner still trains on, as the replay last said.
    keep_from_version: AtomicU64,
    /// Admission replies that said it (each one refreshes it).
    keep_replies: AtomicU64,
    /// The publisher holds an episode of a useful policy and waits for room in the queue.
    awaiting_room: AtomicBool,
    episodes_dropped_stale: AtomicU64,
}

impl Shared {
    /// On-policy pacing: weights newer than the episode's have arrived, so its learner has
    /// trained on that version's batch already.
    fn superseded(&self, episode: &Episode) -> bool {
        self.on_policy.load(Ordering::SeqCst)
            && episode.policy_version < self.weights_received.load(Ordering::SeqCst)
    }
}

/// How long stepping waits for weights of the version the replay keeps, after the replay last
/// said which it keeps, before it acts anyway: the admission of what it acts then says it again
/// (a restarted replay or learner may have moved it back), so waiting forever could wait for
/// weights that never come. An iteration longer than this costs one round of episodes per wait.
const WEIGHTS_WAIT: Duration = Duration::from_secs(2);

/// On-policy pacing on the stepping side: whether acting now would only make episodes the
/// publisher drops.
#[derive(Default)]
struct OnPolicyWait {
    /// Since when stepping waits for newer weights, and the admission replies seen by then.
    weights: Option<(Instant, u64)>,
}

impl OnPolicyWait {
    /// True while the publisher waits for room in the queue, or while the applied policy is
    /// older than the version the replay keeps, for up to [`WEIGHTS_WAIT`] after the replay
    /// last said so. Always false against an off-policy replay.
    fn holds(&mut self, shared: &Shared, applied_version: u64) -> bool {
        if !shared.on_policy.load(Ordering::SeqCst) {
            return false;
        }
        if shared.awaiting_room.load(Ordering::SeqCst) {
            return true;
        }
        if applied_version >= shared.keep_from_version.load(Ordering::SeqCst) {
            self.weights = None;
            return false;
        }
        let replies = shared.keep_replies.load(Ordering::SeqCst);
        let (since, seen) = self.weights.get_or_insert((Instant::now(), replies));
        if *seen != replies {
            // The replay has just said it again: wait afresh.
            (*since, *seen) = (Instant::now(), replies);
        }
        since.elapsed() < WEIGHTS_WAIT
    }

    /// New weights: any wait starts over.
    fn weights_applied(&mut self) {
        self.weights = None;
    }
}

/// What the publisher does with the episode it holds.
enum Held {
    Publish,
    DropStale,
    ShutDown,
}

/// Runs the actor until `shutdown` resolves or `max_episodes` are published.
pub async fn run(
    config: ActorConfig,
    session: zenoh::Session,
    policy: Box<dyn Policy>,
    shutdown: impl Future<Output = ()>,
) -> Result<ActorReport> {
    tap_proto::keys::check_process_id(&config.actor_id).map_err(ActorError::ActorId)?;
    let shard = tap_proto::keys::Shard::of_actor(&config.actor_id, config.replay_shards);
    if shard.count() > 1 {
        tracing::info!(actor = %config.actor_id, %shard, "sending to replay shard");
    }
    // Episodes, admission and acknowledgements go to this actor's shard.
    let keys = RunKeys::new(&config.run)
        .map_err(ActorError::RunName)?
        .with_shard(shard);
    let envs = (0..config.num_envs.max(1))
        .map(|_| registry::make_with(&config.task, Split::Train, &config.objects))
        .collect::<Result<Vec<_>, _>>()?;
    let vec_env = VectorEnv::new(envs, config.seed)?;

    let shared = Arc::new(Shared::default());

    let replay_watch = {
        let shared = shared.clone();
        let live = Arc::new(Mutex::new(std::collections::BTreeSet::<String>::new()));
        session
            .liveliness()
            .declare_subscriber(keys.alive_any(Role::Replay))
            .history(true)
            .callback(move |sample| {
                let Ok(mut live) = live.lock() else { return };
                let key = sample.key_expr().as_str().to_owned();
                // A sharded replay: only this actor's shard stores its episodes.
                if !serves_shard(&key, shard) {
                    return;
                }
                match sample.kind() {
                    SampleKind::Put => {
                        shared.replay_epoch.fetch_add(1, Ordering::SeqCst);
                        live.insert(key)
                    }
                    SampleKind::Delete => live.remove(&key),
                };
                shared
                    .replay_alive
                    .store(!live.is_empty(), Ordering::SeqCst);
            })
            .await
            .map_err(zenoh_error("watching the replay's liveliness"))?
    };

    let weights_topic = keys.weights();
    let weights_sub = {
        let shared = shared.clone();
        let topic = weights_topic.clone();
        session
            .declare_subscriber(&weights_topic)
            .callback(move |sample| {
                let bytes = sample.payload().to_bytes();
                match decode::<Weights>(&bytes, MAX_MESSAGE_BYTES) {
                    Ok(w) => {
                        shared
                            .weights_received
                            .fetch_max(w.version, Ordering::SeqCst);
                        if let Ok(mut slot) = shared.weights.lock() {
                            // Only the newest matters; an older one arriving late is ignored.
                            if slot.as_ref().is_none_or(|old| old.version < w.version) {
                                *slot = Some(w);
                            }
                        }
                    }
                    Err(reject) => {
                        if let Ok(mut r) = shared.rejects.lock() {
                            r.record(&topic, &reject);
                        }
                    }
                }
            })
            .await
            .map_err(zenoh_error("subscribing to weights"))?
    };

    // Announced once the weights subscriber exists: the learner answers a new token with its
    // last weights, which must find the subscriber.
    let _token = session
        .liveliness()
        .declare_token(keys.alive(Role::Actor, &config.actor_id))
        .await
        .map_err(zenoh_error("declaring the liveliness token"))?;

    let publisher = session
        .declare_publisher(keys.episodes(&config.actor_id))
        .congestion_control(CongestionControl::Block)
        .priority(Priority::Data)
        .await
        .map_err(zenoh_error("declaring the episode publisher"))?;

    let (tx, mut rx) = mpsc::channel::<Episode>(config.backlog.max(1));
    let stepping = {
        let shared = shared.clone();
        let config = config.clone();
        std::thread::Builder::new()
            .name("tap-actor-envs".into())
            .spawn(move || step_loop(vec_env, policy, &config, &shared, tx))
            .map_err(ActorError::Thread)?
    };

    tracing::info!(
        actor = %config.actor_id, task = %config.task, envs = config.num_envs,
        "actor started; waiting for a replay server"
    );
    let mut outbox = Outbox::new(rand::random());
    let mut announced_wait = false;
    let mut grants = Grants::new(u64::MAX, !config.follow_rate_limiter);
    tokio::pin!(shutdown);
    let mut log_tick = tokio::time::interval(Duration::from_secs(10));
    let mut ack_tick = tokio::time::interval(ACK_EVERY);
    ack_tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    let started = Instant::now();
    loop {
        let mut episode = tokio::select! {
            _ = &mut shutdown => break,
            _ = ack_tick.tick() => {
                let epoch = shared.replay_epoch.load(Ordering::SeqCst);
                deliver(&session, &keys, &config.actor_id, &mut outbox, &publisher, epoch).await?;
                continue;
            }
            _ = log_tick.tick() => {
                let steps = shared.env_steps.load(Ordering::Relaxed);
                tracing::info!(
                    env_steps = steps,
                    episodes = outbox.delivered(),
                    unacknowledged = outbox.unacknowledged(),
                    dropped_stale = shared.episodes_dropped_stale.load(Ordering::Relaxed),
                    steps_per_s = steps as f64 / started.elapsed().as_secs_f64().max(1e-9),
                    "actor progress"
                );
                continue;
            }
            // A full outbox takes nothing new until acknowledgements make room.
            episode = rx.recv(), if !outbox.is_full() => match episode {
                Some(e) => e,
                None => break,
            },
        };
        // Hold the episode until a replay is alive and has granted an insert.
        let held = loop {
            let epoch = shared.replay_epoch.load(Ordering::SeqCst);
            if epoch != grants.epoch {
                grants = Grants::new(epoch, !config.follow_rate_limiter);
            }
            if shared.superseded(&episode) {
                break Held::DropStale;
            }
            let alive = shared.replay_alive.load(Ordering::SeqCst);
            if alive && (grants.unlimited || grants.credits > 0) {
                break Held::Publish;
            }
            if !announced_wait {
                // A missing replay is news; the rate limiter holding an episode is the normal
                // pace of training and would log once per episode.
                if alive {
                    tracing::debug!("holding episodes until the replay's rate limiter admits them");
                } else {
                    tracing::info!("holding episodes until a replay server is alive");
                }
                announced_wait = true;
            }
            if !alive {
                tokio::select! {
                    _ = &mut shutdown => break Held::ShutDown,
                    _ = tokio::time::sleep(Duration::from_millis(20)) => {}
                }
                continue;
            }
            // The replay answers at once while the queue has room; while it holds the request,
            // a full batch of this policy's episodes is waiting and more acting is waste.
            shared
                .awaiting_room
                .store(shared.on_policy.load(Ordering::SeqCst), Ordering::SeqCst);
            let request = AdmitRequest {
                actor_id: config.actor_id.clone(),
                episodes: (1 + rx.len()).min(64) as u32,
                policy_version: episode.policy_version,
                max_wait_ms: 1000,
            };
            let answer = tokio::select! {
                _ = &mut shutdown => break Held::ShutDown,
                a = client::admit(&session, &keys, &request, Duration::from_secs(2)) => a,
            };
            match answer {
                Ok(AdmitReply::Unlimited) => grants.unlimited = true,
                Ok(AdmitReply::Granted(n)) => grants.credits = u64::from(n),
                Ok(AdmitReply::OnPolicy {
                    granted,
                    min_policy_version,
                }) => {
                    grants.credits = u64::from(granted);
                    shared
                        .keep_from_version
                        .store(min_policy_version, Ordering::SeqCst);
                    shared.keep_replies.fetch_add(1, Ordering::SeqCst);
                    shared.on_policy.store(true, Ordering::SeqCst);
                    if episode.policy_version < min_policy_version {
                        break Held::DropStale;
                    }
                }
                Err(e) => {
                    tracing::debug!("asking for insert grants: {e}");
                    tokio::time::sleep(Duration::from_millis(100)).await;
                }
            }
        };
        shared.awaiting_room.store(false, Ordering::SeqCst);
        announced_wait = false;
        match held {
            Held::Publish => {}
            Held::DropStale => {
                shared
                    .episodes_dropped_stale
                    .fetch_add(1, Ordering::Relaxed);
                continue;
            }
            Held::ShutDown => break,
        }
        grants.credits = grants.credits.saturating_sub(1);
        let epoch = shared.replay_epoch.load(Ordering::SeqCst);
        let frame = outbox.send(&mut episode, Instant::now(), epoch);
        publisher
            .put(frame)
            .await
            .map_err(zenoh_error("publishing an episode"))?;
        if config.max_episodes.is_some_and(|m| outbox.sent() >= m) {
            break;
        }
    }
    shared.stop.store(true, Ordering::SeqCst);
    let unsent = rx.len() as u64;
    drop(rx);
    if stepping.join().is_err() {
        tracing::error!("the stepping thread panicked");
    }
    drain(&session, &keys, &config, &mut outbox, &publisher, &shared).await?;
    drop((weights_sub, replay_watch));
    let rejected = shared.rejects.lock().map(|r| r.total()).unwrap_or(0);
    Ok(ActorReport {
        env_steps: shared.env_steps.load(Ordering::SeqCst),
        episodes_published: outbox.delivered(),
        episodes_unacknowledged: outbox.unacknowledged(),
        episodes_resent: outbox.resent(),
        episodes_unsent: unsent,
        weights_applied: shared.weights_applied.load(Ordering::SeqCst),
        weights_refused: shared.weights_refused.load(Ordering::SeqCst),
        rejected,
        episodes_dropped_stale: shared.episodes_dropped_stale.load(Ordering::SeqCst),
    })
}

/// One round of delivery: asks the replay what it has of this process's episodes, forgets those,
/// and sends again the ones [`Outbox::due`] names; `replay_epoch` counts the replay processes
/// seen so far. A replay that does not answer leaves everything held for the next round.
async fn deliver(
    session: &zenoh::Session,
    keys: &RunKeys,
    actor_id: &str,
    outbox: &mut Outbox,
    publisher: &zenoh::pubsub::Publisher<'_>,
    replay_epoch: u64,
) -> Result<()> {
    if outbox.is_empty() {
        return Ok(());
    }
    let request = AckRequest {
        actor_id: actor_id.to_owned(),
        incarnation: outbox.incarnation(),
    };
    match client::acknowledged(session, keys, &request, Duration::from_secs(1)).await {
        Ok(ack) => {
            outbox.acknowledge(&ack);
        }
        Err(e) => {
            tracing::debug!("asking for acknowledgements: {e}");
            return Ok(());
        }
    }
    let due = outbox.due(Instant::now(), replay_epoch);
    if !due.is_empty() {
        tracing::info!(
            episodes = due.len(),
            missing = %outbox.missing(),
            "sending again what the replay has not acknowledged"
        );
    }
    for frame in due {
        publisher
            .put(frame)
            .await
            .map_err(zenoh_error("publishing an episode again"))?;
    }
    Ok(())
}

/// A stopping actor's last rounds of delivery: until the replay has everything sent, or
/// `config.ack_timeout` has passed (then the log says which episodes it misses).
async fn drain(
    session: &zenoh::Session,
    keys: &RunKeys,
    config: &ActorConfig,
    outbox: &mut Outbox,
    publisher: &zenoh::pubsub::Publisher<'_>,
    shared: &Shared,
) -> Result<()> {
    let deadline = Instant::now() + config.ack_timeout;
    while !outbox.is_empty() && Instant::now() < deadline {
        let epoch = shared.replay_epoch.load(Ordering::SeqCst);
        deliver(session, keys, &config.actor_id, outbox, publisher, epoch).await?;
        if !outbox.is_empty() {
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
    }
    if !outbox.is_empty() {
        tracing::error!(
            sent = outbox.sent(),
            acknowledged = outbox.delivered(),
            missing = %outbox.missing(),
            "stopping with episodes the replay has not acknowledged within {:?}",
            config.ack_timeout
        );
    }
    Ok(())
}

/// Inserts the current replay process has granted this actor.
struct Grants {
    epoch: u64,
    unlimited: bool,
    credits: u64,
}

impl Grants {
    fn new(epoch: u64, unlimited: bool) -> Self {
        Self {
            epoch,
            unlimited,
            credits: 0,
        }
    }
}

/// The CPU-bound part: act, step, record, hand finished episodes over.
fn step_loop(
    mut envs: VectorEnv,
    mut policy: Box<dyn Policy>,
    config: &ActorConfig,
    shared: &Shared,
    tx: mpsc::Sender<Episode>,
) {
    let n = envs.len();
    let spec = envs.spec().clone();
    let pdim = policy.prediction_dim();
    let mut recorders: Vec<_> = (0..n)
        .map(|_| EpisodeRecorder::new(&spec, &config.actor_id, pdim))
        .collect();
    let mut actions = vec![0f32; n * spec.action_dim];
    let mut predictions = vec![0f32; n * pdim];
    let mut next_episode_id = 0u64;
    let mut applied_version = 0u64;
    let mut on_policy_wait = OnPolicyWait::default();
    let mut events = envs.reset().to_vec();
    while !shared.stop.load(Ordering::Relaxed) {
        if let Some(w) = shared.weights.lock().ok().and_then(|mut s| s.take()) {
            if w.version > applied_version {
                match policy.apply_weights(&w) {
                    Ok(()) => {
                        applied_version = w.version;
                        shared.weights_applied.fetch_add(1, Ordering::Relaxed);
                        tracing::debug!(version = w.version, "applied new weights");
                        if shared.on_policy.load(Ordering::SeqCst) {
                            // Unfinished episodes would end with the old version in them.
                            events = envs.reset().to_vec();
                        }
                        on_policy_wait.weights_applied();
                    }
                    Err(e) => {
                        shared.weights_refused.fetch_add(1, Ordering::Relaxed);
                        tracing::warn!(version = w.version, "weights not applied: {e}");
                    }
                }
            }
        }
        if on_policy_wait.holds(shared, applied_version) {
            std::thread::sleep(Duration::from_millis(1));
            continue;
        }
        for (i, event) in events.iter().enumerate() {
            if *event == EnvEvent::Reset {
                policy.begin_episode(i);
                recorders[i].record(event, &[], &[], 0, &envs.observations()[i], 0);
            }
        }
        policy.act(envs.observations(), &mut actions, &mut predictions);
        let raw = policy.raw_actions().filter(|r| r.len() == actions.len());
        let version = policy.version();
        events.clone_from_slice(envs.step(&actions));
        let a = spec.action_dim;
        let mut steps = 0;
        for (i, event) in events.iter().enumerate() {
            if *event == EnvEvent::Reset {
                continue;
            }
            steps += 1;
            if let Some(raw) = raw {
                recorders[i].record_raw_action(&raw[i * a..(i + 1) * a]);
            }
            let finished = recorders[i].record(
                event,
                &actions[i * a..(i + 1) * a],
                &predictions[i * pdim..(i + 1) * pdim],
                version,
                &envs.observations()[i],
                next_episode_id,
            );
            if let Some(episode) = finished {
                next_episode_id += 1;
                if tx.blocking_send(episode).is_err() {
                    return;
                }
            }
        }
        shared.env_steps.fetch_add(steps, Ordering::Relaxed);
    }
}
