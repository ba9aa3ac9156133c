//! Running a tap training: the configuration, the role configurations it maps to, the roles of
//! one run started in one process, and its closing evaluation.
//!
//! # Layout
//! - [`config`]: [`TrainConfig`], one TOML file per task x algorithm (`configs/`), read with
//!   `--set section.key=value` overrides and checked field by field. Its sections are the
//!   roles' own configuration types where one role owns them (`[agent]` is
//!   [`tap_learner::agent::AgentConfig`]).
//! - [`spec`]: the network a configuration and a task make ([`spec::network_spec`]), the one
//!   definition that the learner, the actors and evaluation share.
//! - [`parts`]: each role's configuration ([`parts::replay_config`], [`parts::learner_config`],
//!   ...) and [`Parts`], every role of a run in one process, each on its own zenoh session
//!   (what `tap train` runs).
//! - [`evaluation`]: a checkpoint evaluated on the evaluation split.
//! - [`deploy_tls`]: a TLS deployment's certificates and router configuration.
//!
//! The run folder's layout is [`tap_proto::RunDir`]'s.

#![deny(missing_docs)]

pub mod config;
pub mod config_args;
pub mod deploy_tls;
pub mod evaluation;
pub mod parts;
pub mod process;
pub mod spec;

pub use config::TrainConfig;
pub use parts::Parts;
pub use tap_proto::RunDir;
