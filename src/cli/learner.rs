//! `tap learner`: the learner alone, connecting to a replay server.

use anyhow::Result;
use clap::Args;
use tap_proto::ZenohArgs;
use tap_run::parts as run_parts;

/// Arguments of `tap learner`.
#[derive(Args, Debug)]
pub struct LearnerArgs {
    #[command(flatten)]
    zenoh: ZenohArgs,
    #[command(flatten)]
    config: tap_run::config_args::ConfigArgs,
}

pub async fn run(args: LearnerArgs) -> Result<()> {
    let config = args.config.load()?;
    tap_run::process::set_torch_threads(
        config.run.torch_threads,
        tap_run::process::TorchThreads::Alone,
    );
    // Everything the configuration can get wrong fails before a session is opened.
    let learner = run_parts::learner_config(&config)?;
    run_parts::prepare_run_dir(&config)?;
    let zenoh = args.zenoh.or_local_default();
    let session = super::open_session(&zenoh, tap_proto::net::MEMBER_MODE, "learner").await?;
    let report =
        tap_learner::process::run(learner, session.clone(), super::shutdown_signal()).await;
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
