//! `tap learner`: the learner alone, connecting to a replay server.

use super::run_parts;
use crate::config::TrainConfig;
use anyhow::Result;
use clap::Args;
use std::path::PathBuf;
use tap_proto::ZenohArgs;

/// Arguments of `tap learner`.
#[derive(Args, Debug)]
pub struct LearnerArgs {
    #[command(flatten)]
    zenoh: ZenohArgs,
    /// The training configuration.
    #[arg(long, env = "TAP_CONFIG")]
    config: PathBuf,
    /// Override a configuration field (`TAP_SET`: several, separated by `;`).
    #[arg(
        long = "set",
        value_name = "KEY=VALUE",
        env = "TAP_SET",
        value_delimiter = ';'
    )]
    set: Vec<String>,
}

pub async fn run(args: LearnerArgs) -> Result<()> {
    let config = TrainConfig::load(&args.config, &args.set)?;
    run_parts::prepare_run_dir(&config)?;
    let mut zenoh = args.zenoh;
    if zenoh.connect.is_empty() && zenoh.config_file.is_none() {
        zenoh.connect.push("tcp/127.0.0.1:7447".into());
    }
    let session = super::open_session(&zenoh, tap_proto::net::MEMBER_MODE, "learner").await?;
    let report = tap_learner::process::run(
        run_parts::learner_config(&config)?,
        session.clone(),
        super::shutdown_signal(),
    )
    .await;
    let _ = session.close().await;
    let report = report?;
    tracing::info!(
        updates = report.updates,
        env_steps = report.env_steps,
        weights = report.weights_version,
        "learner stopped"
    );
    Ok(())
}
