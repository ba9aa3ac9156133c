//! The learner process: samples whole-episode batches from the replay, paces its updates to the
//! UTD schedule, broadcasts versioned weights, logs metrics, checkpoints and resumes.
//!
//! Pacing is the replay's rate limiter's job (Reverb's design): every sample request carries the
//! samples-per-insert ratio of the UTD schedule at the current progress `p` (env steps seen /
//! `total_env_steps`), `ratio = utd(p) * steps_per_episode * batch_episodes`, which the replay
//! applies to the inserts that follow; the learner updates on every batch it is given and the
//! limiter holds actors and learner to the schedule. The replay's minimum size is the
//! `learning_starts` env steps; the first weights go out with the first update, so actors act at
//! random before (`docs/reference/official-implementation.md`, "Agent": 5,000 random-action steps).

use crate::agent::{Agent, AgentConfig};
use crate::batch::EpisodeBatch;
pub use crate::checkpoint::load_network;
use crate::checkpoint::{
    load_checkpoint, read_published_version, save_checkpoint, write_published_version, Progress,
};
use crate::metrics::MetricsLog;
use crate::update_thread::UpdateThread;
use std::collections::BTreeMap;
use std::future::Future;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};
use tap_net::nn::network::{NetworkSpec, TapNetwork};
use tap_proto::keys::{Role, RunKeys};
use tap_proto::{client, encode, EvalReport, LearnerStatus, RunDir, SampleReply, SampleRequest};
use tch::Device;
use zenoh::bytes::ZBytes;
use zenoh::qos::CongestionControl;
use zenoh::sample::SampleKind;

/// Why the learner stopped with an error.
#[derive(Debug, thiserror::Error)]
pub enum LearnerError {
    /// The run's name cannot stand in a zenoh key.
    #[error("run name: {0}")]
    RunName(String),
    /// A setting is out of range; the message names it.
    #[error("{0}")]
    Config(String),
    /// zenoh refused a declaration or a put.
    #[error("{what}: {message}")]
    Zenoh {
        /// What the learner was doing.
        what: &'static str,
        /// What zenoh said.
        message: String,
    },
    /// A file of the run folder could not be read or written.
    #[error("{action} {}: {message}", path.display())]
    File {
        /// Reading, writing, creating, loading.
        action: &'static str,
        /// The file or folder.
        path: PathBuf,
        /// What went wrong.
        message: String,
    },
    /// The run folder holds no checkpoint to load.
    #[error("no checkpoint under {}", .0.display())]
    NoCheckpoint(PathBuf),
    /// The metrics files could not be written.
    #[error("writing the metrics: {0}")]
    Metrics(std::io::Error),
    /// The OS refused the update thread.
    #[error("starting the update thread: {0}")]
    UpdateThread(std::io::Error),
}

impl From<std::io::Error> for LearnerError {
    /// The learner's only I/O that `?` passes on unnamed: writing its metrics.
    fn from(e: std::io::Error) -> Self {
        Self::Metrics(e)
    }
}

/// A learner result.
pub type Result<T, E = LearnerError> = std::result::Result<T, E>;

impl LearnerError {
    /// `action` on `path` failed with `e`.
    pub(crate) fn file(action: &'static str, path: &Path, e: impl std::fmt::Display) -> Self {
        Self::File {
            action,
            path: path.to_owned(),
            message: e.to_string(),
        }
    }
}

/// zenoh failed while the learner was doing `what`.
fn zenoh_error(what: &'static str) -> impl Fn(zenoh::Error) -> LearnerError {
    move |e| LearnerError::Zenoh {
        what,
        message: e.to_string(),
    }
}

/// How the learner runs.
#[derive(Clone, Debug)]
pub struct LearnerConfig {
    /// Run name.
    pub run: String,
    /// The run folder: checkpoints and metrics.
    pub dir: RunDir,
    /// The network.
    pub spec: NetworkSpec,
    /// The update's hyperparameters and the learner's schedule (batch size, UTD, broadcast
    /// and checkpoint periods).
    pub agent: AgentConfig,
    /// Device.
    pub device: Device,
    /// Seed.
    pub seed: u64,
    /// Env steps before learning starts (the replay's minimum size enforces it; the learner
    /// also skips batches before it).
    pub learning_starts: u64,
    /// Transitions per episode (for the samples-per-insert ratio).
    pub steps_per_episode: u64,
    /// Env steps the schedules run over.
    pub total_env_steps: u64,
    /// Env steps at which this learner stops (at most `total_env_steps`; the run resumes from
    /// the checkpoint it leaves).
    pub stop_at_env_steps: u64,
    /// Shards of the replay (1: unsharded); batches are drawn across them in proportion to
    /// their sizes.
    pub replay_shards: u32,
    /// How often the update metrics, averaged since the last row, go to `metrics.csv` and
    /// TensorBoard, and the status goes out (zero: after every update).
    pub metrics_every: Duration,
    /// libtorch intra-op threads of the update thread (zero: the process's count;
    /// [`UpdateThread::spawn`]).
    pub update_threads: usize,
}

/// What the learner did.
#[derive(Clone, Debug, Default)]
pub struct LearnerReport {
    /// Critic updates, all time (resumed ones included).
    pub updates: u64,
    /// Env steps seen.
    pub env_steps: u64,
    /// Latest weights version.
    pub weights_version: u64,
    /// Latest evaluation received.
    pub last_eval: Option<EvalReport>,
}

/// The update metrics since the last row of the log: their sums, and when and at which update
/// the window opened, for the row's averages and update rate.
struct MetricsWindow {
    sums: BTreeMap<&'static str, (f64, u64)>,
    since: Instant,
    updates_at_start: u64,
}

impl MetricsWindow {
    fn new(updates: u64) -> Self {
        Self {
            sums: BTreeMap::new(),
            since: Instant::now(),
            updates_at_start: updates,
        }
    }

    fn add(&mut self, m: &crate::agent::Metrics) {
        for (k, v) in m {
            let e = self.sums.entry(k).or_default();
            e.0 += v;
            e.1 += 1;
        }
    }

    fn elapsed(&self) -> Duration {
        self.since.elapsed()
    }

    fn is_empty(&self) -> bool {
        self.sums.is_empty()
    }

    /// Writes the window's averages and its update rate over `length` as one row of the log at
    /// `updates`, opens the next window, and returns the row and the rate for the status.
    fn write_row(
        &mut self,
        log: &mut MetricsLog,
        env_steps: u64,
        updates: u64,
        length: Duration,
    ) -> Result<(BTreeMap<String, f64>, f64)> {
        let updates_per_s =
            (updates - self.updates_at_start) as f64 / length.as_secs_f64().max(1e-9);
        let mut metrics: BTreeMap<String, f64> = std::mem::take(&mut self.sums)
            .into_iter()
            .map(|(k, (s, n))| (k.to_owned(), s / n.max(1) as f64))
            .collect();
        metrics.insert("charts/updates_per_s".into(), updates_per_s);
        for (k, v) in &metrics {
            log.write(env_steps, updates, k, *v)?;
        }
        log.flush()?;
        *self = Self::new(updates);
        Ok((metrics, updates_per_s))
    }
}

/// Runs the learner until its env-step budget is spent or `shutdown` resolves.
pub async fn run(
    config: LearnerConfig,
    session: zenoh::Session,
    shutdown: impl Future<Output = ()>,
) -> Result<LearnerReport> {
    let keys = RunKeys::new(&config.run).map_err(LearnerError::RunName)?;
    let agent = {
        let (spec, agent_config, device, seed) = (
            config.spec.clone(),
            config.agent.clone(),
            config.device,
            config.seed as i64,
        );
        UpdateThread::spawn(config.update_threads, move || {
            Agent::new(spec, agent_config, device, seed)
        })
        .map_err(LearnerError::UpdateThread)?
    };
    let dir = config.dir.clone();
    let (restored, updates_at_start) = agent
        .run(move |agent| load_checkpoint(&dir, agent).map(|p| (p, agent.updates())))
        .await?;
    let mut progress = match restored {
        Some(p) => {
            tracing::info!(
                updates = updates_at_start,
                env_steps = p.env_steps,
                "resumed from checkpoint"
            );
            p
        }
        None => Progress::default(),
    };
    let published = read_published_version(&config.dir)?;
    if published > progress.weights_version {
        tracing::info!(
            checkpoint = progress.weights_version,
            published,
            "weights versions go on above the last broadcast"
        );
        progress.weights_version = published;
    }
    let mut log = MetricsLog::open(&config.dir)?;
    let _token = session
        .liveliness()
        .declare_token(keys.alive(Role::Learner, "learner"))
        .await
        .map_err(zenoh_error("declaring the liveliness token"))?;
    let weights_pub = session
        .declare_publisher(keys.weights())
        .congestion_control(CongestionControl::Block)
        .await
        .map_err(zenoh_error("declaring the weights publisher"))?;
    let status_pub = session
        .declare_publisher(keys.learner_status())
        .await
        .map_err(zenoh_error("declaring the status publisher"))?;
    let evals = session
        .declare_subscriber(keys.eval())
        .await
        .map_err(zenoh_error("subscribing to evaluations"))?;
    // An actor that joins holds no weights: it gets the last broadcast again, at once, rather
    // than acting at random until the next one (up to `weights_every` updates away; for an
    // on-policy learner waiting on its episodes, never). The same version: the other actors
    // hold it already and ignore it.
    let actor_joined = Arc::new(AtomicBool::new(false));
    let _actor_watch = {
        let joined = actor_joined.clone();
        session
            .liveliness()
            .declare_subscriber(keys.alive_any(Role::Actor))
            .callback(move |sample| {
                if sample.kind() == SampleKind::Put {
                    joined.store(true, Ordering::SeqCst);
                }
            })
            .await
            .map_err(zenoh_error("watching the actors' liveliness"))?
    };
    let mut last_broadcast = Broadcast::new(weights_pub);
    let mut last_eval = None;
    // Evaluation reports that did not parse (the status says how many).
    let mut rejected = 0u64;
    let slack = Duration::from_secs(5);
    let utd = config.agent.utd();
    let ratio = |env_steps: u64| {
        let p = (env_steps as f64 / config.total_env_steps as f64).min(1.0);
        utd.samples_per_insert(p, config.steps_per_episode, config.agent.batch_episodes)
    };
    let mut sampler = client::ShardedSampler::new(&keys, config.replay_shards, config.seed)
        .map_err(|e| LearnerError::Config(format!("replay_shards: {e}")))?;
    let mut window = MetricsWindow::new(updates_at_start);
    let mut updates = updates_at_start;
    let mut updates_per_s = 0.0;
    tokio::pin!(shutdown);
    let on_policy = config.agent.algorithm.is_on_policy();
    if progress.weights_version > 0 || on_policy {
        // After a restart actors may hold older weights: send the restored ones at once. An
        // on-policy learner also starts by publishing, so its first batch is its own policy's.
        let weights = next_weights(&agent, &config, &mut progress).await?;
        last_broadcast.put(weights).await?;
    }
    let stop_at = config.stop_at_env_steps.min(config.total_env_steps);
    while progress.env_steps < stop_at {
        if actor_joined.swap(false, Ordering::SeqCst) {
            last_broadcast.repeat().await?;
        }
        // Off-policy: the UTD schedule's ratio; on-policy: episodes of the latest weights.
        let request = SampleRequest {
            batch_size: config.agent.batch_episodes,
            max_wait_ms: 1000,
            samples_per_insert: (!on_policy).then(|| ratio(progress.env_steps)),
            min_policy_version: on_policy.then_some(progress.weights_version),
        };
        let asked = Instant::now();
        let reply = tokio::select! {
            _ = &mut shutdown => break,
            r = sampler.sample(&session, &request, slack) => r,
        };
        let sample_ms = asked.elapsed().as_secs_f64() * 1e3;
        let episodes = match reply {
            Ok(SampleReply::Batch {
                episodes,
                transitions_inserted,
            }) => {
                progress.env_steps = progress.env_steps.max(transitions_inserted);
                episodes
            }
            Ok(SampleReply::NotReady { .. }) => continue,
            Err(e) => {
                tracing::debug!("sampling: {e}");
                tokio::time::sleep(Duration::from_millis(200)).await;
                continue;
            }
        };
        if progress.env_steps < config.learning_starts {
            continue;
        }
        let p = (progress.env_steps as f64 / config.total_env_steps as f64).min(1.0);
        // Batching and the update both run on the update thread, whose libtorch team they
        // share (a batch of 512 episodes is copied with parallel operators too).
        let started = Instant::now();
        let updated = agent
            .run(move |agent| {
                let batch = EpisodeBatch::from_episodes(&episodes, agent.vs.device())
                    .and_then(|b| b.check_fits(agent.net.spec()).map(|()| b))?;
                let metrics = agent.update(&batch, p);
                let oldest = batch.policy_versions.iter().copied().min().unwrap_or(0);
                Ok::<_, crate::batch::BatchError>((metrics, agent.updates(), oldest))
            })
            .await;
        let (mut metrics, oldest) = match updated {
            Ok((metrics, n, oldest)) => {
                updates = n;
                (metrics, oldest)
            }
            Err(e) => {
                tracing::warn!("skipping a batch the network cannot take: {e}");
                continue;
            }
        };
        // Where the learner's time goes: waiting for the replay (the rate limiter's pace, or
        // the round trip) and batching and computing the update.
        metrics.insert("timing/update_ms", started.elapsed().as_secs_f64() * 1e3);
        metrics.insert("timing/sample_ms", sample_ms);
        // How many weight versions the batch's oldest episode lags behind what the learner
        // had published when it asked (0 throughout for an on-policy learner).
        metrics.insert(
            "charts/batch_policy_lag",
            progress.weights_version.saturating_sub(oldest) as f64,
        );
        window.add(&metrics);
        if progress.weights_version == 0
            || on_policy
            || updates.is_multiple_of(config.agent.weights_every)
        {
            let weights = next_weights(&agent, &config, &mut progress).await?;
            last_broadcast.put(weights).await?;
        }
        if updates.is_multiple_of(config.agent.checkpoint_every) {
            // A checkpoint the disk refuses leaves the previous one; training goes on and the
            // next period tries again (the closing checkpoint's failure ends the run in error).
            if let Err(e) = checkpoint(&agent, &config, &progress).await {
                tracing::error!(updates, "checkpoint failed, the previous one stays: {e}");
            }
        }
        while let Ok(Some(sample)) = evals.try_recv() {
            match serde_json::from_slice::<EvalReport>(&sample.payload().to_bytes()) {
                Ok(report) => {
                    write_eval(&mut log, progress.env_steps, updates, &report)?;
                    last_eval = Some(report);
                }
                Err(e) => {
                    rejected += 1;
                    tracing::warn!(topic = %keys.eval(), "rejected an evaluation report: {e}");
                }
            }
        }
        if window.elapsed() >= config.metrics_every {
            let metrics;
            (metrics, updates_per_s) =
                window.write_row(&mut log, progress.env_steps, updates, window.elapsed())?;
            let status = LearnerStatus {
                updates,
                env_steps: progress.env_steps,
                updates_per_s,
                weights_version: progress.weights_version,
                metrics,
                finished: false,
                rejected,
            };
            // Best effort, like the put: a status that does not serialise is not sent.
            if let Ok(bytes) = serde_json::to_vec(&status) {
                let _ = status_pub.put(bytes).await;
            }
        }
    }
    // The rate of the last row is over the updates alone, not the closing checkpoints.
    let last_window = window.elapsed();
    checkpoint(&agent, &config, &progress).await?;
    // Final weights, so evaluation sees the last update.
    let weights = next_weights(&agent, &config, &mut progress).await?;
    last_broadcast.put(weights).await?;
    checkpoint(&agent, &config, &progress).await?;
    let finished = progress.env_steps >= config.total_env_steps;
    // The updates since the last row get theirs too: a run shorter than one period would
    // otherwise leave no metrics at all.
    let metrics = if window.is_empty() {
        BTreeMap::new()
    } else {
        let metrics;
        (metrics, updates_per_s) =
            window.write_row(&mut log, progress.env_steps, updates, last_window)?;
        metrics
    };
    let status = LearnerStatus {
        updates,
        env_steps: progress.env_steps,
        updates_per_s,
        weights_version: progress.weights_version,
        metrics,
        finished,
        rejected,
    };
    if let Ok(bytes) = serde_json::to_vec(&status) {
        let _ = status_pub.put(bytes).await;
    }
    log.flush()?;
    Ok(LearnerReport {
        updates,
        env_steps: progress.env_steps,
        weights_version: progress.weights_version,
        last_eval,
    })
}

/// The next weights version, recorded ([`write_published_version`]) and encoded for the
/// broadcast on the update thread.
async fn next_weights(
    agent: &UpdateThread,
    config: &LearnerConfig,
    progress: &mut Progress,
) -> Result<Vec<u8>> {
    progress.weights_version += 1;
    write_published_version(&config.dir, progress.weights_version)?;
    let version = progress.weights_version;
    Ok(agent
        .run(move |agent| {
            encode(&TapNetwork::export_weights(
                &agent.vs,
                agent.net.spec(),
                version,
            ))
        })
        .await)
}

/// Saves a checkpoint of the agent and `progress`, on the update thread.
async fn checkpoint(
    agent: &UpdateThread,
    config: &LearnerConfig,
    progress: &Progress,
) -> Result<()> {
    let (dir, progress) = (config.dir.clone(), progress.clone());
    agent
        .run(move |agent| save_checkpoint(&dir, agent, &progress))
        .await
}

/// The weights publisher and what it sent last (a cheap, shared copy), for actors that join.
struct Broadcast<'a> {
    publisher: zenoh::pubsub::Publisher<'a>,
    last: Option<ZBytes>,
}

impl<'a> Broadcast<'a> {
    fn new(publisher: zenoh::pubsub::Publisher<'a>) -> Self {
        Self {
            publisher,
            last: None,
        }
    }

    async fn put(&mut self, weights: Vec<u8>) -> Result<()> {
        let bytes = ZBytes::from(weights);
        self.last = Some(bytes.clone());
        self.send(bytes).await
    }

    /// Sends the last weights again (nothing before the first).
    async fn repeat(&self) -> Result<()> {
        match &self.last {
            Some(bytes) => self.send(bytes.clone()).await,
            None => Ok(()),
        }
    }

    async fn send(&self, bytes: ZBytes) -> Result<()> {
        self.publisher
            .put(bytes)
            .await
            .map_err(zenoh_error("publishing weights"))
    }
}

/// Writes an evaluation report into the metrics.
pub fn write_eval(
    log: &mut MetricsLog,
    env_steps: u64,
    updates: u64,
    r: &EvalReport,
) -> Result<()> {
    // Classification: the argmax accuracy, and the official curves' (a correct-label
    // probability above 1/K).
    let accuracies = [
        ("eval/avg_accuracy", r.avg_accuracy),
        ("eval/final_accuracy", r.final_accuracy),
        ("eval/avg_above_chance", r.avg_above_chance),
        ("eval/final_above_chance", r.final_above_chance),
    ];
    for (name, value) in accuracies {
        if let Some(v) = value {
            log.write(env_steps, updates, name, v)?;
        }
    }
    log.write(env_steps, updates, "eval/avg_loss", r.avg_loss)?;
    // Pose tasks: the errors the official Toolbox curves report (`eval_{final,avg}_{lin,ang}`).
    let pose_errors = [
        ("position_error_m", &r.per_step_position_error_m),
        ("angle_error_rad", &r.per_step_angle_error_rad),
    ];
    for (name, per_step) in pose_errors {
        if let Some(last) = per_step.last() {
            let avg = per_step.iter().sum::<f64>() / per_step.len() as f64;
            log.write(env_steps, updates, &format!("eval/avg_{name}"), avg)?;
            log.write(env_steps, updates, &format!("eval/final_{name}"), *last)?;
        }
    }
    log.write(
        env_steps,
        updates,
        "eval/policy_version",
        r.policy_version as f64,
    )?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_pose_evaluation_writes_its_errors_and_a_classification_its_accuracies() {
        let dir = tempfile::tempdir().unwrap();
        let run = tap_proto::RunDir::new(dir.path());
        let mut log = MetricsLog::open(&run).unwrap();
        let pose = EvalReport {
            per_step_position_error_m: vec![0.05, 0.03, 0.01],
            per_step_angle_error_rad: vec![1.5, 0.5, 0.25],
            ..EvalReport::default()
        };
        write_eval(&mut log, 640, 7, &pose).unwrap();
        let digits = EvalReport {
            avg_accuracy: Some(0.75),
            final_accuracy: Some(0.875),
            avg_above_chance: Some(0.8),
            final_above_chance: Some(0.9375),
            ..EvalReport::default()
        };
        write_eval(&mut log, 1280, 9, &digits).unwrap();
        log.flush().unwrap();
        let csv = std::fs::read_to_string(run.metrics_csv()).unwrap();
        let value = |name: &str| -> Vec<(u64, f64)> {
            csv.lines()
                .filter_map(|l| {
                    let c: Vec<&str> = l.split(',').collect();
                    (c[3] == name).then(|| (c[1].parse().unwrap(), c[4].parse().unwrap()))
                })
                .collect()
        };
        assert_eq!(value("eval/final_position_error_m"), [(640, 0.01)]);
        assert_eq!(value("eval/final_angle_error_rad"), [(640, 0.25)]);
        let avg = value("eval/avg_position_error_m");
        assert_eq!(avg.len(), 1);
        assert!((avg[0].1 - 0.03).abs() < 1e-12);
        assert!((value("eval/avg_angle_error_rad")[0].1 - 0.75).abs() < 1e-12);
        assert_eq!(value("eval/final_accuracy"), [(1280, 0.875)]);
        assert!(value("eval/final_accuracy").iter().all(|p| p.0 != 640));
        assert_eq!(value("eval/avg_above_chance"), [(1280, 0.8)]);
        assert_eq!(value("eval/final_above_chance"), [(1280, 0.9375)]);
    }
}
