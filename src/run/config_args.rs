//! The `--config` / `--set` pair of every command that trains, serves or watches a run, with
//! their environment variables (`TAP_CONFIG`, `TAP_SET`; docker-compose.yml passes both), in
//! one place.

use crate::config::{ConfigError, TrainConfig};
use clap::Args;
use std::path::PathBuf;
use tap_actor::objects::ObjectsConfig;

/// A training configuration the command needs.
#[derive(Args, Debug, Clone)]
pub struct ConfigArgs {
    /// The training configuration (TOML; see configs/).
    #[arg(long, env = "TAP_CONFIG")]
    pub config: PathBuf,
    /// The `--set` overrides.
    #[command(flatten)]
    pub overrides: Overrides,
}

/// A training configuration the command may take (what it takes from it, its help says).
#[derive(Args, Debug, Clone)]
pub struct OptionalConfigArgs {
    /// A training configuration (TOML; see configs/).
    #[arg(long, env = "TAP_CONFIG")]
    pub config: Option<PathBuf>,
    /// The `--set` overrides.
    #[command(flatten)]
    pub overrides: Overrides,
}

/// Field overrides of a configuration.
#[derive(Args, Debug, Clone, Default)]
pub struct Overrides {
    /// Override a configuration field, e.g. `--set task.total_env_steps=20000` (`TAP_SET`:
    /// several, separated by `;`).
    #[arg(
        long = "set",
        value_name = "KEY=VALUE",
        env = "TAP_SET",
        value_delimiter = ';'
    )]
    pub set: Vec<String>,
}

impl ConfigArgs {
    /// The configuration with its overrides applied and checked.
    pub fn load(&self) -> Result<TrainConfig, ConfigError> {
        TrainConfig::load(&self.config, &self.overrides.set)
    }
}

impl OptionalConfigArgs {
    /// The configuration, if one was named; overrides without one are an error, not ignored.
    pub fn load(&self) -> Result<Option<TrainConfig>, ConfigError> {
        match &self.config {
            Some(path) => Ok(Some(TrainConfig::load(path, &self.overrides.set)?)),
            None if self.overrides.set.iter().any(|s| !s.trim().is_empty()) => {
                Err(ConfigError::OverridesWithoutConfig)
            }
            None => Ok(None),
        }
    }
}

/// `--objects PATH`: the task's objects from meshes, as `task.objects.source` (the flag wins).
#[derive(Args, Debug, Clone, Default)]
pub struct ObjectsArg {
    /// The task's objects as meshes: a folder of a Hugging Face dataset's parquet files, a
    /// manifest CSV (`file,label,split`), a folder holding `manifest.csv`, or one mesh file
    /// (OBJ, STL, PLY); sets `task.objects.source`.
    #[arg(long, value_name = "PATH")]
    pub objects: Option<PathBuf>,
}

impl ObjectsArg {
    /// `base` (a configuration's `task.objects`, or the procedural default) with the flag's
    /// source, made absolute so that the run folder's config names it from anywhere.
    pub fn resolve(&self, base: Option<&ObjectsConfig>) -> ObjectsConfig {
        let mut objects = base.cloned().unwrap_or_else(ObjectsConfig::procedural);
        if let Some(path) = &self.objects {
            objects.source = Some(std::path::absolute(path).unwrap_or_else(|_| path.clone()));
        }
        objects
    }
}
