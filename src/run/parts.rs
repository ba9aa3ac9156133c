//! Building each role of a training run from its configuration, shared by `tap train` (all
//! roles in one process, each with its own zenoh session) and the one-role subcommands.

use crate::config::{ConfigError, TrainConfig};
use crate::spec::network_spec;
use std::path::PathBuf;
use std::time::Duration;
use tap_actor::acting::{self, ActorConfig};
use tap_actor::env::EnvError;
use tap_actor::env::{registry, EnvSpec, Split};
use tap_actor::error::ActorError;
use tap_actor::evaluator::{self, EvaluatorConfig};
use tap_actor::network_policy::{ActionMode, NetworkPolicy};
use tap_actor::policy::{Policy, RandomPolicy};
use tap_learner::agent::{AgentConfig, Algorithm};
use tap_learner::process::{LearnerConfig, LearnerError, LearnerReport};
use tap_proto::ZenohArgs;
use tap_replay::rate_limiter::RateLimiterConfig;
use tap_replay::server::{ReplayConfig, ReplayError};
use tokio::sync::watch;
use tokio::task::JoinHandle;

/// Why a run's roles could not be configured or started.
#[derive(Debug, thiserror::Error)]
pub enum RunError {
    /// The configuration is wrong.
    #[error(transparent)]
    Config(#[from] ConfigError),
    /// The task could not be made.
    #[error(transparent)]
    Env(#[from] EnvError),
    /// `run.device` names no device.
    #[error("run.device: {0}")]
    Device(String),
    /// A file of the run folder could not be written.
    #[error("{action} {}: {message}", path.display())]
    File {
        /// Creating or writing.
        action: &'static str,
        /// The file or folder.
        path: PathBuf,
        /// What went wrong.
        message: String,
    },
    /// A zenoh session could not be opened.
    #[error("opening a zenoh session: {0}")]
    Session(String),
    /// The learner failed.
    #[error(transparent)]
    Learner(#[from] LearnerError),
    /// An actor, the evaluator or an evaluation failed.
    #[error(transparent)]
    Actor(#[from] ActorError),
    /// The replay failed.
    #[error(transparent)]
    Replay(#[from] ReplayError),
    /// Weights could not be applied to a policy.
    #[error("applying weights: {0}")]
    Weights(String),
}

impl RunError {
    /// `action` on `path` failed with `e`.
    pub(crate) fn file(
        action: &'static str,
        path: &std::path::Path,
        e: impl std::fmt::Display,
    ) -> Self {
        Self::File {
            action,
            path: path.to_owned(),
            message: e.to_string(),
        }
    }
}

/// A result of configuring or running a training.
pub type Result<T, E = RunError> = std::result::Result<T, E>;

/// The task's spec.
pub fn env_spec(config: &TrainConfig) -> Result<EnvSpec> {
    // Loads (and checks) the task's objects too, so a bad object stops the run before it starts.
    let spec = registry::make_with(&config.task.id, Split::Train, &config.task.objects)?
        .spec()
        .clone();
    crate::spec::check_against_task(config, &spec)?;
    Ok(spec)
}

/// Creates the run folder and writes the resolved configuration into it (what `tap eval` reads).
pub fn prepare_run_dir(config: &TrainConfig) -> Result<()> {
    let dir = config.run_dir();
    std::fs::create_dir_all(dir.root()).map_err(|e| RunError::file("creating", dir.root(), e))?;
    let path = dir.config();
    let text = toml::to_string_pretty(config).map_err(|e| RunError::file("writing", &path, e))?;
    std::fs::write(&path, text).map_err(|e| RunError::file("writing", &path, e))?;
    Ok(())
}

/// The replay server of a run: a samples-per-insert limiter whose ratio the learner's UTD
/// schedule moves, a minimum size of `learning_starts` env steps, and an error buffer of two
/// rounds of episodes from every environment at the final ratio.
pub fn replay_config(config: &TrainConfig) -> Result<ReplayConfig> {
    let env = env_spec(config)?;
    let a = &config.agent;
    let (utd, steps) = (a.utd(), u64::from(env.step_limit));
    let final_ratio = utd.peak() * (steps * u64::from(a.batch_episodes)) as f64;
    let envs = (config.task.actors * config.task.envs_per_actor) as f64;
    let rate_limiter = RateLimiterConfig {
        samples_per_insert: Some(utd.samples_per_insert(0.0, steps, a.batch_episodes)),
        min_size_to_sample: config
            .task
            .learning_starts
            .div_ceil(u64::from(env.step_limit))
            .max(1),
        error_buffer: final_ratio * (2.0 * envs).max(2.0) + f64::from(a.batch_episodes),
    };
    // On-policy learners take each fresh episode once; the queue holds one batch, beyond which
    // actors wait for the learner (whatever they would act meanwhile, the policy's next
    // version makes stale).
    let (sampling, rate_limiter) = if a.algorithm.is_on_policy() {
        let queue = RateLimiterConfig {
            samples_per_insert: Some(1.0),
            min_size_to_sample: 1,
            error_buffer: f64::from(a.batch_episodes),
        };
        (tap_replay::server::Sampling::Fifo, queue)
    } else {
        (tap_replay::server::Sampling::Uniform, rate_limiter)
    };
    Ok(ReplayConfig {
        run: config.run.name.clone(),
        id: "replay".into(),
        dir: config.run_dir().replay(),
        capacity_transitions: config.replay.capacity,
        memory_bytes: config.replay.memory_mb << 20,
        rate_limiter,
        checkpoint_every: Duration::from_secs(10),
        stats_every: Duration::from_secs(1),
        max_message_bytes: 64 << 20,
        seed: config.run.seed,
        sampling,
        shard: None,
    })
}

/// The replay servers of a run: the whole replay, or one per shard (`replay.shards`), each
/// with its own id and storage folder.
pub fn shard_configs(config: &TrainConfig) -> Result<Vec<ReplayConfig>> {
    let whole = replay_config(config)?;
    let count = config.replay.shards;
    if count <= 1 {
        return Ok(vec![whole]);
    }
    let shards = tap_proto::keys::Shard::all(count).map_err(|e| {
        RunError::Config(ConfigError::Field {
            field: "replay.shards".into(),
            message: e,
        })
    })?;
    Ok(shards
        .into_iter()
        .map(|shard| ReplayConfig {
            id: shard.replay_id("replay"),
            dir: whole.dir.join(format!("shard-{}", shard.chunk())),
            shard: Some(shard),
            ..whole.clone()
        })
        .collect())
}

/// The learner of a run.
pub fn learner_config(config: &TrainConfig) -> Result<LearnerConfig> {
    let env = env_spec(config)?;
    Ok(LearnerConfig {
        run: config.run.name.clone(),
        dir: config.run_dir(),
        spec: network_spec(config, &env),
        agent: AgentConfig {
            blind_guess_loss: env.prediction.blind_guess_loss(),
            ..config.agent.clone()
        },
        device: tap_net::device::parse_device(&config.run.device)
            .map_err(|e| RunError::Device(e.to_string()))?,
        seed: config.run.seed,
        learning_starts: config.task.learning_starts,
        steps_per_episode: u64::from(env.step_limit),
        total_env_steps: config.task.total_env_steps,
        stop_at_env_steps: config.task.stop_at(),
        replay_shards: config.replay.shards,
        metrics_every: std::time::Duration::from_secs_f64(config.run.metrics_every_s),
        update_threads: match config.run.learner_threads {
            0 if config.agent.second_thread() => 1,
            threads => threads,
        },
    })
}

/// The acting policy of actor `index`: the network sampling its actions (random until weights
/// arrive), or uniform random actions for TAP-RND.
pub fn actor_policy(config: &TrainConfig, envs: usize, seed: u64) -> Result<Box<dyn Policy>> {
    policy(config, envs, ActionMode::Stochastic, seed)
}

/// The network acting in `mode`, except for TAP-RND, which acts at random in training and in
/// evaluation alike (its actor head is never trained: acting with it would make the
/// random-action baseline a policy of untrained weights).
fn policy(
    config: &TrainConfig,
    envs: usize,
    mode: ActionMode,
    seed: u64,
) -> Result<Box<dyn Policy>> {
    let env = env_spec(config)?;
    Ok(match config.agent.algorithm {
        Algorithm::Rnd => Box::new(RandomWithPredictions::new(config, &env, envs, seed)),
        Algorithm::CrossQ | Algorithm::Sac | Algorithm::Ppo | Algorithm::Ham => {
            Box::new(NetworkPolicy::new(
                network_spec(config, &env),
                envs,
                mode,
                tch::Device::Cpu,
                seed,
            ))
        }
    })
}

/// TAP-RND's actor: random actions, but the network still predicts at every step (so its
/// accuracy during training is reported like the others').
struct RandomWithPredictions {
    net: NetworkPolicy,
    random: RandomPolicy,
}

impl RandomWithPredictions {
    fn new(config: &TrainConfig, env: &EnvSpec, envs: usize, seed: u64) -> Self {
        Self {
            net: NetworkPolicy::new(
                network_spec(config, env),
                envs,
                ActionMode::Deterministic,
                tch::Device::Cpu,
                seed,
            ),
            random: RandomPolicy::with_seed(seed),
        }
    }
}

impl Policy for RandomWithPredictions {
    fn version(&self) -> u64 {
        self.net.version()
    }
    fn prediction_dim(&self) -> usize {
        self.net.prediction_dim()
    }
    fn begin_episode(&mut self, env: usize) {
        self.net.begin_episode(env);
    }
    fn act(
        &mut self,
        obs: &[tap_actor::env::Observation],
        actions: &mut [f32],
        predictions: &mut [f32],
    ) {
        self.net.act(obs, actions, predictions);
        self.random.act(obs, actions, &mut []);
    }
    fn apply_weights(&mut self, weights: &tap_proto::Weights) -> Result<(), String> {
        self.net.apply_weights(weights)
    }
}

/// The evaluation policy (`eval.policy`: the distribution's mode, or sampled actions; random
/// actions for TAP-RND).
pub fn eval_policy(config: &TrainConfig, envs: usize) -> Result<Box<dyn Policy>> {
    policy(config, envs, config.eval.policy, config.run.seed)
}

/// The evaluator of a run.
pub fn evaluator_config(config: &TrainConfig) -> EvaluatorConfig {
    EvaluatorConfig {
        run: config.run.name.clone(),
        task: config.task.id.clone(),
        objects: config.task.objects.clone(),
        envs: 16,
        episodes: config.eval.episodes as usize,
        every: Duration::from_secs_f64(config.eval.every_s.max(0.0)),
        seed: config.run.seed ^ 0xe7a1,
    }
}

/// Resolves once `rx` carries `true`.
pub async fn stopped(mut rx: watch::Receiver<bool>) {
    let _ = rx.wait_for(|&stop| stop).await;
}

/// Every role of a run, running as tasks.
pub struct Parts {
    /// The learner (its end ends the run); taken by the caller to wait on it.
    pub learner: Option<JoinHandle<Result<LearnerReport, LearnerError>>>,
    /// Stops the learner early (it checkpoints first).
    pub stop_learner: watch::Sender<bool>,
    stop_rest: watch::Sender<bool>,
    stop_replay: watch::Sender<bool>,
    actors: Vec<JoinHandle<Result<acting::ActorReport, ActorError>>>,
    evaluator: JoinHandle<Result<Vec<tap_proto::EvalReport>, ActorError>>,
    replays: Vec<JoinHandle<Result<(), ReplayError>>>,
    sessions: Vec<zenoh::Session>,
}

impl Parts {
    /// Starts replay (listening as `rendezvous`), learner, actors and evaluator (connecting as
    /// `member`), each on its own zenoh session.
    pub async fn start(
        config: &TrainConfig,
        rendezvous: &ZenohArgs,
        member: &ZenohArgs,
    ) -> Result<Self> {
        let (stop_rest, rest_rx) = watch::channel(false);
        let (stop_replay, replay_rx) = watch::channel(false);
        let (stop_learner, learner_rx) = watch::channel(false);
        let open = |args: &ZenohArgs, mode: &'static str| {
            let args = args.clone();
            async move {
                args.open(mode)
                    .await
                    .map_err(|e| RunError::Session(e.to_string()))
            }
        };
        let mut sessions = Vec::new();
        let mut replays = Vec::new();
        for (i, replay) in shard_configs(config)?.into_iter().enumerate() {
            // The first replay is the rendezvous; the other shards join it.
            let session = match i {
                0 => open(rendezvous, tap_proto::net::RENDEZVOUS_MODE).await?,
                _ => open(member, tap_proto::net::MEMBER_MODE).await?,
            };
            replays.push(tokio::spawn(tap_replay::server::run(
                replay,
                session.clone(),
                stopped(replay_rx.clone()),
            )));
            sessions.push(session);
        }
        let mut actors = Vec::new();
        for i in 0..config.task.actors {
            let session = open(member, tap_proto::net::MEMBER_MODE).await?;
            let envs = config.task.envs_per_actor;
            let seed = config.run.seed.wrapping_mul(1000).wrapping_add(i as u64);
            let actor = ActorConfig {
                run: config.run.name.clone(),
                actor_id: format!("actor-{i}"),
                task: config.task.id.clone(),
                objects: config.task.objects.clone(),
                num_envs: envs,
                seed,
                max_episodes: None,
                // Small: held episodes are stale by the time the rate limiter admits them.
                backlog: 2 * envs,
                follow_rate_limiter: true,
                // The actors stop before the replay, so their last episodes are acknowledged
                // within milliseconds; the bound only matters if the replay has failed.
                ack_timeout: Duration::from_secs(5),
                replay_shards: config.replay.shards,
            };
            let policy = actor_policy(config, envs, seed)?;
            actors.push(tokio::spawn(acting::run(
                actor,
                session.clone(),
                policy,
                stopped(rest_rx.clone()),
            )));
            sessions.push(session);
        }
        let session = open(member, tap_proto::net::MEMBER_MODE).await?;
        let eval_config = evaluator_config(config);
        let evaluator = tokio::spawn(evaluator::run(
            eval_config.clone(),
            session.clone(),
            eval_policy(config, eval_config.envs)?,
            stopped(rest_rx.clone()),
        ));
        sessions.push(session);
        let session = open(member, tap_proto::net::MEMBER_MODE).await?;
        let learner = tokio::spawn(tap_learner::process::run(
            learner_config(config)?,
            session.clone(),
            stopped(learner_rx),
        ));
        sessions.push(session);
        Ok(Self {
            learner: Some(learner),
            stop_learner,
            stop_rest,
            stop_replay,
            actors,
            evaluator,
            replays,
            sessions,
        })
    }

    /// Stops actors and evaluator, then the replay once the actors' last episodes are in (after
    /// the learner has ended), and closes the sessions.
    pub async fn stop_all(self) {
        self.stop_rest.send_replace(true);
        for a in self.actors {
            match a.await {
                Ok(Ok(r)) => tracing::info!(
                    env_steps = r.env_steps,
                    episodes = r.episodes_published,
                    unacknowledged = r.episodes_unacknowledged,
                    dropped_stale = r.episodes_dropped_stale,
                    "actor stopped"
                ),
                Ok(Err(e)) => tracing::error!("actor: {e:#}"),
                Err(e) => tracing::error!("actor task: {e}"),
            }
        }
        if let Ok(Err(e)) = self.evaluator.await {
            tracing::error!("evaluator: {e:#}");
        }
        self.stop_replay.send_replace(true);
        for replay in self.replays {
            if let Ok(Err(e)) = replay.await {
                tracing::error!("replay: {e:#}");
            }
        }
        for s in self.sessions {
            let _ = s.close().await;
        }
    }
}

#[cfg(test)]
mod tests {
    /// Two episodes' first actions from the same observation, after real weights arrived.
    fn first_actions_twice(config_text: &str) -> (Vec<f32>, Vec<f32>) {
        let config = crate::config::TrainConfig::parse(config_text, &[]).unwrap();
        let env = super::env_spec(&config).unwrap();
        let spec = crate::spec::network_spec(&config, &env);
        let vs = tch::nn::VarStore::new(tch::Device::Cpu);
        let _net = tap_net::nn::network::TapNetwork::new(&vs, spec.clone());
        let weights = tap_net::nn::network::TapNetwork::export_weights(&vs, &spec, 1);
        let mut policy = super::eval_policy(&config, 1).unwrap();
        policy.apply_weights(&weights).unwrap();
        let mut task = tap_actor::env::registry::make(&config.task.id, super::Split::Eval).unwrap();
        let mut obs = tap_actor::env::Observation::zeros(&env);
        task.reset(&mut rand_pcg::Pcg64::new(3, 3), &mut obs);
        let dims = env.action_dim;
        let mut predictions = vec![0.0; policy.prediction_dim()];
        let mut act = || {
            let mut actions = vec![0.0; dims];
            policy.begin_episode(0);
            policy.act(std::slice::from_ref(&obs), &mut actions, &mut predictions);
            actions
        };
        (act(), act())
    }

    /// ap-gym's `LossFn.normalized` (lower bound 0): `loss * scale + offset` with
    /// `scale = 1 / (blind - lower)`, `offset = -lower * scale`.
    fn reference_normalized(loss: f64, blind: f64) -> f64 {
        let lower = 0.0;
        let scale = 1.0 / (blind - lower);
        loss * scale - lower * scale
    }

    /// The blind-guess loss of each task as the pinned packages compute it: `ln K` for
    /// `CrossEntropyLossFn(K)`; for Toolbox, `mean(target_std^2)` with `target_std = 2 b /
    /// sqrt(12)`, `b = 1 + 1e-3 * sqrt(64) * norm.ppf(0.9999) / 0.15`.
    fn reference_blind_guess(task: &str) -> f64 {
        match task {
            "circle-square" => 2f64.ln(),
            "tactile-mnist" | "tactile-mnist-depth" => 10f64.ln(),
            "starstruck" | "starstruck-depth" => 3f64.ln(),
            "toolbox" | "toolbox-depth" => {
                let b = 1.0 + 1e-3 * 64f64.sqrt() * 3.719_016_485_455_68 / 0.15;
                (2.0 * b / 12f64.sqrt()).powi(2)
            }
            other => panic!("no reference loss for {other}"),
        }
    }

    #[test]
    fn a_second_learner_thread_gives_the_update_thread_one_libtorch_thread_unless_set() {
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../../configs/circle_square_crossq.toml");
        let threads = |sets: &[&str]| {
            let sets: Vec<String> = sets.iter().map(|s| s.to_string()).collect();
            let config = crate::config::TrainConfig::load(&path, &sets).unwrap();
            super::learner_config(&config).unwrap().update_threads
        };
        assert_eq!(
            threads(&[]),
            1,
            "the shipped config runs its critics and backbone on two threads"
        );
        let off = [
            "agent.parallel_critics=false",
            "agent.parallel_backbone=false",
        ];
        assert_eq!(threads(&off), 0);
        assert_eq!(threads(&off[..1]), 1, "the backbone's halves alone");
        assert_eq!(threads(&off[1..]), 1, "the critics alone");
        assert_eq!(threads(&["run.learner_threads=2"]), 2);
    }

    #[test]
    fn every_shipped_config_scales_its_loss_as_the_reference_does() {
        use tap_learner::agent::prediction_loss;
        use tap_learner::batch::BatchTargets;
        use tch::{Kind, Tensor};
        let configs = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs");
        let mut tasks = std::collections::BTreeSet::new();
        for entry in std::fs::read_dir(&configs).unwrap() {
            let path = entry.unwrap().path();
            let config = crate::config::TrainConfig::load(&path, &[]).unwrap();
            let lc = super::learner_config(&config).unwrap();
            let blind = reference_blind_guess(&config.task.id);
            assert!(lc.agent.normalize_loss, "{}", path.display());
            assert!(
                (lc.agent.loss_divisor() - blind).abs() < 1e-9,
                "{}: {} vs {blind}",
                path.display(),
                lc.agent.loss_divisor()
            );
            tasks.insert(config.task.id.clone());
            let raw =
                crate::config::TrainConfig::load(&path, &["agent.normalize_loss=false".into()])
                    .unwrap();
            assert_eq!(
                super::learner_config(&raw).unwrap().agent.loss_divisor(),
                1.0
            );
        }
        assert_eq!(tasks.len(), 4, "{tasks:?}");

        // The losses themselves, against the reference's formula computed here in f64.
        tch::manual_seed(3);
        for (task, k) in [
            ("circle-square", 2),
            ("starstruck", 3),
            ("tactile-mnist", 10),
        ] {
            let logits = Tensor::randn([2, 3, k], (Kind::Float, tch::Device::Cpu)) * 2.0;
            let labels = Tensor::randint(k, [2, 3], (Kind::Int64, tch::Device::Cpu));
            let blind = reference_blind_guess(task);
            let ours =
                prediction_loss(&logits, &BatchTargets::Class(labels.shallow_clone()), blind);
            for (b, t) in (0..2).flat_map(|b| (0..3).map(move |t| (b, t))) {
                let z: Vec<f64> = (0..k).map(|j| logits.double_value(&[b, t, j])).collect();
                let y = labels.int64_value(&[b, t]) as usize;
                let log_sum = z.iter().map(|v| v.exp()).sum::<f64>().ln();
                let expected = reference_normalized(log_sum - z[y], blind);
                let got = ours.double_value(&[b, t]);
                assert!((got - expected).abs() < 1e-5, "{task}: {got} vs {expected}");
            }
        }
        let pred = Tensor::randn([2, 3, 4], (Kind::Float, tch::Device::Cpu));
        let target = Tensor::randn([2, 3, 4], (Kind::Float, tch::Device::Cpu));
        let blind = reference_blind_guess("toolbox");
        assert!((blind - 0.4787).abs() < 1e-3, "MSE x {:.3}", 1.0 / blind);
        let ours = prediction_loss(&pred, &BatchTargets::Values(target.shallow_clone()), blind);
        for (b, t) in (0..2).flat_map(|b| (0..3).map(move |t| (b, t))) {
            let mse = (0..4)
                .map(|j| (pred.double_value(&[b, t, j]) - target.double_value(&[b, t, j])).powi(2))
                .sum::<f64>()
                / 4.0;
            let got = ours.double_value(&[b, t]);
            assert!((got - reference_normalized(mse, blind)).abs() < 1e-5);
        }
    }

    #[test]
    fn rnd_evaluates_with_random_actions_the_others_with_their_policy() {
        let (a, b) = first_actions_twice(include_str!("../../configs/circle_square_rnd.toml"));
        assert_ne!(a, b, "TAP-RND acts at random in evaluation");
        let (a, b) = first_actions_twice(include_str!("../../configs/circle_square_sac.toml"));
        assert_eq!(a, b, "SAC's deterministic evaluation policy");
    }
}
