//! The training configuration: one TOML file per task x algorithm (`configs/`), overridable
//! field by field with `--set section.key=value`. Unknown fields and bad values are one clear
//! error that names the field.

use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use tap_actor::network_policy::ActionMode;
use tap_actor::objects::ObjectsConfig;
use tap_learner::agent::{AgentConfig, Algorithm, LrSchedule};
use tap_net::nn::glimpse::GlimpseConfig;
pub use tap_net::nn::network::BackboneKind;
use tap_net::nn::policy_head::PolicyKind;
use tap_proto::RunDir;

/// Why a training configuration was refused; each names the file, the override or the field.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// The file could not be read.
    #[error("reading the config {}", path.display())]
    Read {
        /// The file.
        path: PathBuf,
        /// What the system said.
        #[source]
        source: std::io::Error,
    },
    /// Something in the file (or in an override of it) is wrong.
    #[error("config {}", path.display())]
    InFile {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        #[source]
        source: Box<ConfigError>,
    },
    /// The text is not TOML, or does not fit the sections (an unknown or misspelt field, a
    /// value of the wrong type); the message names the field.
    #[error("{0}")]
    Toml(String),
    /// A `--set` override cannot be applied.
    #[error("--set {assignment}: {message}")]
    Override {
        /// The override as given.
        assignment: String,
        /// Why.
        message: String,
    },
    /// `--set` overrides were given without a configuration to apply them to.
    #[error("--set (or TAP_SET) needs --config (or TAP_CONFIG)")]
    OverridesWithoutConfig,
    /// A value is out of its range.
    #[error("{field}: {message}")]
    Field {
        /// The field, `section.key`.
        field: String,
        /// Why.
        message: String,
    },
}

impl ConfigError {
    fn field(field: &str, message: impl Into<String>) -> Self {
        Self::Field {
            field: field.to_owned(),
            message: message.into(),
        }
    }
}

/// Everything a training run needs.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainConfig {
    /// Naming, seeding, placement.
    pub run: RunSection,
    /// The task and the acting budget.
    pub task: TaskSection,
    /// The learning algorithm and the learner's schedule.
    pub agent: AgentConfig,
    /// The network's sizes.
    #[serde(default)]
    pub network: NetworkSection,
    /// The replay server.
    #[serde(default)]
    pub replay: ReplaySection,
    /// Evaluation.
    #[serde(default)]
    pub eval: EvalSection,
}

/// `[run]`
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RunSection {
    /// Run name (key prefix `tap/<name>/`, folder `<dir>/<name>`).
    pub name: String,
    /// Parent folder of run folders.
    #[serde(default = "default_dir")]
    pub dir: PathBuf,
    /// Seed of everything random.
    #[serde(default)]
    pub seed: u64,
    /// Learner device: auto, cpu, cuda or cuda:N.
    #[serde(default = "default_device")]
    pub device: String,
    /// libtorch's intra-op threads in this process; 0 chooses: `OMP_NUM_THREADS` if set, else
    /// one where the process shares the machine with other roles (`tap train`, actors,
    /// evaluators) and libtorch's default (every core) for `tap learner`.
    #[serde(default)]
    pub torch_threads: usize,
    /// libtorch's intra-op threads for the learner's updates alone, on the learner's own
    /// thread; 0 takes `torch_threads`' choice, or one with `agent.parallel_critics` or
    /// `agent.parallel_backbone` (whose second thread then has a core of its own). In `tap train` this gives the updates the
    /// cores that the actors leave idle without giving the actors' inference more threads.
    #[serde(default)]
    pub learner_threads: usize,
    /// Seconds between the learner's rows of update metrics (each the average since the row
    /// before) in `metrics.csv` and TensorBoard, and between its status messages; 0 writes a
    /// row after every update. The run's last updates get a row when it stops.
    #[serde(default = "default_metrics_every_s")]
    pub metrics_every_s: f64,
}

/// `[task]`
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TaskSection {
    /// Task id.
    pub id: String,
    /// Environment steps (over all actors) to train for: the length the schedules (learning
    /// rate, UTD ramp) run over.
    pub total_env_steps: u64,
    /// Env steps at which this invocation stops, checkpointed and resumable, while the schedules
    /// still run over `total_env_steps`: a 250k-step schedule trained to 60k, say, and later on
    /// with a larger value (or none). Unset: `total_env_steps`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub stop_at_env_steps: Option<u64>,
    /// Actor processes `tap train` starts.
    #[serde(default = "one")]
    pub actors: usize,
    /// Environments per actor.
    #[serde(default = "four")]
    pub envs_per_actor: usize,
    /// Random-action steps before learning starts (and before weights are broadcast).
    #[serde(default = "default_learning_starts")]
    pub learning_starts: u64,
    /// Where the task's objects come from (`objects = "PATH"`, or a `[task.objects]` table;
    /// `--objects PATH` sets `source`):
    /// TactileMNIST's digits, Starstruck's scenes and Toolbox's wrench as meshes, else the
    /// procedural ones.
    #[serde(
        default = "ObjectsConfig::procedural",
        deserialize_with = "tap_actor::objects::deserialize_objects"
    )]
    pub objects: ObjectsConfig,
}

/// `[network]`
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NetworkSection {
    /// Transformer width.
    pub width: i64,
    /// Transformer blocks.
    pub layers: i64,
    /// Attention heads.
    pub heads: i64,
    /// MLP width.
    pub mlp_width: i64,
    /// Dropout.
    pub dropout: f64,
    /// A LayerNorm on the backbone's output. Off by default, as in the official implementation
    /// (its heads see the raw residual stream, ~10x unit scale after `Dense * sqrt(128)`): a
    /// faithful re-implementation learns CircleSquare with CrossQ from 26k env steps without it
    /// and stays at chance through 50k with it (`docs/design-decisions.md`).
    #[serde(default)]
    pub final_layer_norm: bool,
    /// The sequence model: `transformer` (TAP) or `lstm` (TAP-*-LSTM; the fields above then
    /// only set the dropout of a tactile task's ViT).
    #[serde(default)]
    pub backbone: BackboneKind,
    /// LSTM state width (`backbone = "lstm"`; the official LSTM config's 64, HAM's 256).
    #[serde(default = "default_lstm_width")]
    pub lstm_width: i64,
    /// Widths of the ReLU layers embedding each step before the LSTM.
    #[serde(default = "default_lstm_embedding")]
    pub lstm_embedding: Vec<i64>,
    /// HAM's glimpse network between the observation and the backbone (`[network.glimpse]`).
    #[serde(default)]
    pub glimpse: Option<GlimpseConfig>,
    /// The actor head's distribution: `tanh_gaussian` (TAP) or `clipped_gaussian` (HAM's
    /// location policy: a tanh-bounded mean, a sigmoid-bounded std, clipped actions).
    #[serde(default)]
    pub policy: PolicyKind,
}

fn default_lstm_width() -> i64 {
    64
}

fn default_lstm_embedding() -> Vec<i64> {
    vec![64, 64]
}

impl Default for NetworkSection {
    /// The paper's transformer (tap-net's defaults) and the official LSTM.
    fn default() -> Self {
        let t = tap_net::nn::transformer::TransformerConfig::default();
        Self {
            width: t.width,
            layers: t.layers,
            heads: t.heads,
            mlp_width: t.mlp_width,
            dropout: t.dropout,
            final_layer_norm: t.final_layer_norm,
            backbone: BackboneKind::Transformer,
            lstm_width: default_lstm_width(),
            lstm_embedding: default_lstm_embedding(),
            glimpse: None,
            policy: PolicyKind::TanhGaussian,
        }
    }
}

/// `[replay]`
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ReplaySection {
    /// Transitions stored (the paper's runs never overwrite).
    pub capacity: u64,
    /// MiB of episode frames the replay holds in memory; the others are read from its log on
    /// disk when sampled.
    #[serde(default = "default_replay_memory_mb")]
    pub memory_mb: u64,
    /// Replay servers the episodes are spread over (`tap replay --shard i/n`, one process per
    /// shard); actors send to the shard their id hashes to, the learner samples them all.
    #[serde(default = "default_replay_shards")]
    pub shards: u32,
}

fn default_replay_shards() -> u32 {
    1
}

/// The replay's default frame cache: a CircleSquare run's whole table, and about a tenth of a
/// tactile run's (the paper's budgets store 16 to 32 GB, `docs/results.md`).
pub const DEFAULT_REPLAY_MEMORY_MB: u64 = 2048;

fn default_replay_memory_mb() -> u64 {
    DEFAULT_REPLAY_MEMORY_MB
}

impl Default for ReplaySection {
    fn default() -> Self {
        Self {
            capacity: 10_000_000,
            memory_mb: DEFAULT_REPLAY_MEMORY_MB,
            shards: 1,
        }
    }
}

/// `[eval]`
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EvalSection {
    /// Episodes per evaluation.
    pub episodes: u32,
    /// Seconds between evaluations during training (at most one per weights version).
    pub every_s: f64,
    /// How the evaluation policy acts: `deterministic` (the distribution's mode) or
    /// `stochastic` (sampled actions, as the official code's evaluation environment acts; its
    /// published curves are of the sampling training policy).
    #[serde(default)]
    pub policy: ActionMode,
}

impl Default for EvalSection {
    fn default() -> Self {
        Self {
            episodes: 128,
            every_s: 30.0,
            policy: ActionMode::Deterministic,
        }
    }
}

fn default_metrics_every_s() -> f64 {
    1.0
}
fn default_dir() -> PathBuf {
    PathBuf::from("runs")
}
fn default_device() -> String {
    "auto".into()
}
fn one() -> usize {
    1
}
fn four() -> usize {
    4
}

impl TaskSection {
    /// The env steps at which this invocation stops: `stop_at_env_steps`, else the schedule's end.
    pub fn stop_at(&self) -> u64 {
        self.stop_at_env_steps.unwrap_or(self.total_env_steps)
    }
}

fn default_learning_starts() -> u64 {
    5000
}

/// Parses `key.path=value` and writes it into `doc`; `value` is TOML (a bare word is a string).
fn apply_override(doc: &mut toml::Value, assignment: &str) -> Result<(), ConfigError> {
    let refuse = |message: String| ConfigError::Override {
        assignment: assignment.to_owned(),
        message,
    };
    let (path, raw) = assignment
        .split_once('=')
        .ok_or_else(|| refuse("expected section.key=value".into()))?;
    let value: toml::Value = toml::from_str::<toml::Table>(&format!("v = {raw}"))
        .map(|mut t| t.remove("v").unwrap_or(toml::Value::String(raw.into())))
        .unwrap_or_else(|_| toml::Value::String(raw.to_owned()));
    let mut node = doc;
    let keys: Vec<&str> = path.trim().split('.').collect();
    for (i, key) in keys.iter().enumerate() {
        let table = node
            .as_table_mut()
            .ok_or_else(|| refuse(format!("`{}` is not a section", keys[..i].join("."))))?;
        if i + 1 == keys.len() {
            table.insert((*key).to_owned(), value);
            return Ok(());
        }
        node = table
            .entry((*key).to_owned())
            .or_insert_with(|| toml::Value::Table(Default::default()));
    }
    Err(refuse("empty key".into()))
}

impl TrainConfig {
    /// Reads `path`, applies `overrides`, checks the values.
    pub fn load(path: &Path, overrides: &[String]) -> Result<Self, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read {
            path: path.to_owned(),
            source,
        })?;
        Self::parse(&text, overrides).map_err(|e| ConfigError::InFile {
            path: path.to_owned(),
            source: Box::new(e),
        })
    }

    /// Parses TOML text, applies `overrides`, checks the values.
    pub fn parse(text: &str, overrides: &[String]) -> Result<Self, ConfigError> {
        let mut doc: toml::Value =
            toml::from_str(text).map_err(|e| ConfigError::Toml(e.to_string()))?;
        // Blank entries come from an empty or `;`-terminated `TAP_SET`.
        for o in overrides.iter().filter(|o| !o.trim().is_empty()) {
            apply_override(&mut doc, o.trim())?;
        }
        let config: TrainConfig = doc
            .try_into()
            .map_err(|e: toml::de::Error| ConfigError::Toml(e.to_string()))?;
        config.validate()?;
        Ok(config)
    }

    /// Range checks; the error names the field.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let a = &self.agent;
        let glimpse_ok = self
            .network
            .glimpse
            .as_ref()
            .is_none_or(|g| g.reading >= 1 && g.location >= 1 && !g.location_fields.is_empty());
        let stop_ok = self
            .task
            .stop_at_env_steps
            .is_none_or(|s| (1..=self.task.total_env_steps).contains(&s));
        let checks: [(&str, bool); 20] = [
            (
                "run.metrics_every_s",
                std::time::Duration::try_from_secs_f64(self.run.metrics_every_s).is_ok(),
            ),
            (
                "eval.every_s",
                std::time::Duration::try_from_secs_f64(self.eval.every_s).is_ok(),
            ),
            (
                "replay.shards",
                (1..=tap_proto::keys::MAX_SHARDS).contains(&self.replay.shards),
            ),
            ("agent.gamma", (0.0..=1.0).contains(&a.gamma)),
            (
                "agent.lr_actor",
                a.lr_actor >= 0.0 && a.lr_actor.is_finite(),
            ),
            (
                "agent.lr_critic",
                a.lr_critic >= 0.0 && a.lr_critic.is_finite(),
            ),
            (
                "agent.lr_alpha",
                a.lr_alpha >= 0.0 && a.lr_alpha.is_finite(),
            ),
            ("agent.tau", (0.0..=1.0).contains(&a.tau)),
            (
                "agent.max_grad_norm",
                a.max_grad_norm.is_none_or(|m| m > 0.0 && m.is_finite()),
            ),
            ("agent.batch_episodes", a.batch_episodes >= 1),
            ("agent.utd_end", a.utd_end > 0.0 && a.utd_start > 0.0),
            ("agent.utd_ramp", (0.0..=1.0).contains(&a.utd_ramp)),
            ("agent.weights_every", a.weights_every >= 1),
            ("task.total_env_steps", self.task.total_env_steps >= 1),
            ("task.stop_at_env_steps", stop_ok),
            (
                "task.actors",
                self.task.actors >= 1 && self.task.envs_per_actor >= 1,
            ),
            (
                "network.heads",
                self.network.heads >= 1 && self.network.width % self.network.heads == 0,
            ),
            ("network.lstm_width", self.network.lstm_width >= 1),
            (
                "network.lstm_embedding",
                self.network.lstm_embedding.iter().all(|&w| w >= 1),
            ),
            ("network.glimpse", glimpse_ok),
        ];
        if let Some((field, _)) = checks.iter().find(|(_, ok)| !ok) {
            return Err(ConfigError::field(field, "value out of range"));
        }
        match a.lr_schedule {
            LrSchedule::WarmupCosine { warmup } if !(0.0..1.0).contains(&warmup) => {
                return Err(ConfigError::field(
                    "agent.lr_schedule.warmup_cosine.warmup",
                    "must be in [0, 1)",
                ));
            }
            LrSchedule::Exponential { final_value }
                if final_value.is_nan() || final_value <= 0.0 =>
            {
                return Err(ConfigError::field(
                    "agent.lr_schedule.exponential.final_value",
                    "must be positive",
                ));
            }
            LrSchedule::Linear { final_value }
                if !(final_value >= 0.0 && final_value.is_finite()) =>
            {
                return Err(ConfigError::field(
                    "agent.lr_schedule.linear.final_value",
                    "must be finite and at least 0",
                ));
            }
            _ => {}
        }
        if a.algorithm == Algorithm::Ham && !(0.0..1.0).contains(&a.ham.momentum) {
            return Err(ConfigError::field(
                "agent.ham.momentum",
                "must be in [0, 1)",
            ));
        }
        tap_proto::keys::RunKeys::new(&self.run.name)
            .map_err(|e| ConfigError::field("run.name", e))?;
        Ok(())
    }

    /// The run's folder.
    pub fn run_dir(&self) -> RunDir {
        RunDir::of(&self.run.dir, &self.run.name)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    use tap_learner::agent::CriticNorm;

    const CROSSQ: &str = include_str!("../../configs/circle_square_crossq.toml");

    #[test]
    fn overrides_and_clear_errors() {
        let c = TrainConfig::parse(
            CROSSQ,
            &[
                "task.total_env_steps=1000".into(),
                "agent.algorithm=sac".into(),
                "run.name=x".into(),
            ],
        )
        .unwrap();
        assert_eq!(c.task.total_env_steps, 1000);
        assert_eq!(c.agent.algorithm, Algorithm::Sac);
        assert_eq!(c.run.name, "x");
        let err = TrainConfig::parse(CROSSQ, &["agent.gama=0.9".into()]).unwrap_err();
        assert!(format!("{err:#}").contains("gama"), "{err:#}");
        let err = TrainConfig::parse(CROSSQ, &["agent.gamma=2".into()]).unwrap_err();
        assert!(format!("{err:#}").contains("agent.gamma"), "{err:#}");
        let err = TrainConfig::parse(CROSSQ, &["agent.algorithm=dqn".into()]).unwrap_err();
        assert!(format!("{err:#}").contains("dqn"), "{err:#}");
        let err = TrainConfig::parse(CROSSQ, &["nonsense".into()]).unwrap_err();
        assert!(format!("{err:#}").contains("section.key=value"), "{err:#}");
    }

    /// `set` on the CrossQ config is refused with an error naming `field`.
    fn assert_refused(set: &str, field: &str) {
        let err = TrainConfig::parse(CROSSQ, &[set.to_owned()]).unwrap_err();
        assert!(format!("{err:#}").contains(field), "{set}: {err:#}");
    }

    #[test]
    fn periods_are_durations() {
        let c = TrainConfig::parse(CROSSQ, &[]).unwrap();
        assert_eq!(c.run.metrics_every_s, 1.0);
        let c = TrainConfig::parse(CROSSQ, &["run.metrics_every_s=0".into()]).unwrap();
        assert_eq!(c.run.metrics_every_s, 0.0);
        for bad in ["-1", "nan", "inf", "1e300"] {
            assert_refused(&format!("run.metrics_every_s={bad}"), "run.metrics_every_s");
            assert_refused(&format!("eval.every_s={bad}"), "eval.every_s");
        }
    }

    #[test]
    fn the_official_lstm_critics_and_clipping_are_fields() {
        let tuned = include_str!("../../configs/circle_square_crossq_lstm_tuned.toml");
        let c = TrainConfig::parse(tuned, &[]).unwrap();
        assert_eq!(c.agent.critic_norm, CriticNorm::LayerNorm);
        assert_eq!(c.agent.critic_input_norm, Some(CriticNorm::BatchNorm));
        assert_eq!(c.agent.max_grad_norm, Some(0.10003437013029032));
        let plain = TrainConfig::parse(CROSSQ, &[]).unwrap();
        assert_eq!(
            (plain.agent.critic_input_norm, plain.agent.max_grad_norm),
            (None, None)
        );
        let set = TrainConfig::parse(CROSSQ, &["agent.critic_norm=none".into()]).unwrap();
        assert_eq!(set.agent.critic_norm, CriticNorm::None);
        assert_refused("agent.max_grad_norm=0", "agent.max_grad_norm");
        assert_refused("agent.max_grad_norm=-1", "agent.max_grad_norm");
        assert_refused("agent.max_grad_norm=inf", "agent.max_grad_norm");
        assert_refused("agent.critic_input_norm=group_norm", "group_norm");
    }

    #[test]
    fn a_run_stops_early_only_inside_its_schedule() {
        let c = TrainConfig::parse(CROSSQ, &[]).unwrap();
        assert_eq!(c.task.stop_at_env_steps, None);
        let c = TrainConfig::parse(CROSSQ, &["task.stop_at_env_steps=60000".into()]).unwrap();
        assert_eq!(c.task.stop_at_env_steps, Some(60_000));
        assert_eq!(c.task.stop_at(), 60_000);
        assert_eq!(
            TrainConfig::parse(CROSSQ, &[]).unwrap().task.stop_at(),
            250_000
        );
        for beyond in ["0", "250001"] {
            assert_refused(
                &format!("task.stop_at_env_steps={beyond}"),
                "task.stop_at_env_steps",
            );
        }
    }

    #[test]
    fn a_linear_learning_rate_runs_from_the_rate_to_its_final_value() {
        let c = TrainConfig::parse(
            CROSSQ,
            &["agent.lr_schedule={ linear = { final_value = 1e-4 } }".into()],
        )
        .unwrap();
        assert_eq!(c.agent.lr(1e-3, 0.0), 1e-3);
        assert!((c.agent.lr(1e-3, 0.5) - 5.5e-4).abs() < 1e-15);
        assert!((c.agent.lr(1e-3, 1.0) - 1e-4).abs() < 1e-15);
        assert!(
            (c.agent.lr(1e-3, 2.0) - 1e-4).abs() < 1e-15,
            "it stays at the end"
        );
        for bad in ["-1e-6", "nan"] {
            assert_refused(
                &format!("agent.lr_schedule={{ linear = {{ final_value = {bad} }} }}"),
                "agent.lr_schedule.linear.final_value",
            );
        }
    }

    #[test]
    fn task_objects_are_a_path_or_a_table_with_named_fields() {
        let c = TrainConfig::parse(CROSSQ, &[]).unwrap();
        assert_eq!(c.task.objects, ObjectsConfig::procedural());
        let c = TrainConfig::parse(CROSSQ, &["task.objects=\"/data/mnist3d\"".into()]).unwrap();
        assert_eq!(c.task.objects.source, Some(PathBuf::from("/data/mnist3d")));
        assert_eq!(
            c.task.objects.cache_mb,
            ObjectsConfig::procedural().cache_mb
        );
        let c = TrainConfig::parse(
            CROSSQ,
            &[
                "task.objects.source=\"/data/mnist3d\"".into(),
                "task.objects.eval_split=\"holdout\"".into(),
            ],
        )
        .unwrap();
        assert_eq!(c.task.objects.source, Some(PathBuf::from("/data/mnist3d")));
        assert_eq!(c.task.objects.eval_split, "holdout");
        // A table round-trips through the run folder's config.toml.
        let back = TrainConfig::parse(&toml::to_string_pretty(&c).unwrap(), &[]).unwrap();
        assert_eq!(back.task.objects, c.task.objects);
        let err = TrainConfig::parse(CROSSQ, &["task.objects.sourse=\"/x\"".into()]).unwrap_err();
        assert!(format!("{err:#}").contains("sourse"), "{err:#}");
        let err = TrainConfig::parse(CROSSQ, &["task.objects=3".into()]).unwrap_err();
        assert!(format!("{err:#}").contains("a path or a table"), "{err:#}");
    }

    #[test]
    fn the_evaluation_policy_is_deterministic_unless_asked_to_sample() {
        let c = TrainConfig::parse(CROSSQ, &[]).unwrap();
        assert_eq!(c.eval.policy, ActionMode::Deterministic);
        assert!(!c.network.final_layer_norm, "the official layout");
        let c = TrainConfig::parse(CROSSQ, &["eval.policy=\"stochastic\"".into()]).unwrap();
        assert_eq!(c.eval.policy, ActionMode::Stochastic);
        let err = TrainConfig::parse(CROSSQ, &["eval.policy=\"greedy\"".into()]).unwrap_err();
        assert!(format!("{err:#}").contains("greedy"), "{err:#}");
    }

    #[test]
    fn blank_overrides_from_an_empty_tap_set_are_ignored() {
        // `TAP_SET=` and `TAP_SET='a=1;'` (docker-compose.yml passes it through) split into
        // blank entries; they change nothing, the others apply.
        let plain = TrainConfig::parse(CROSSQ, &[]).unwrap();
        assert_eq!(TrainConfig::parse(CROSSQ, &["".into()]).unwrap(), plain);
        let c = TrainConfig::parse(CROSSQ, &[" run.name=y ".into(), " ".into()]).unwrap();
        assert_eq!(c.run.name, "y");
    }
}
