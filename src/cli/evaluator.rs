//! `tap evaluator`: the evaluation actor alone, for deployments that run each role in its own
//! process or container. It follows the weight broadcast and publishes an evaluation report
//! (deterministic policy, the evaluation split) on `tap/<run>/eval`, which the learner logs.

use anyhow::Result;
use clap::Args;
use tap_proto::ZenohArgs;
use tap_run::parts as run_parts;

/// Arguments of `tap evaluator`.
#[derive(Args, Debug)]
pub struct EvaluatorArgs {
    #[command(flatten)]
    zenoh: ZenohArgs,
    /// The training configuration (its `[eval]` section sets episodes and interval).
    #[command(flatten)]
    config: tap_run::config_args::ConfigArgs,
}

pub async fn run(args: EvaluatorArgs) -> Result<()> {
    let config = args.config.load()?;
    tap_run::process::set_torch_threads(
        config.run.torch_threads,
        tap_run::process::TorchThreads::Shared,
    );
    let zenoh = args.zenoh.or_local_default();
    let eval = run_parts::evaluator_config(&config);
    let policy = run_parts::eval_policy(&config, eval.envs)?;
    let session = super::open_session(&zenoh, tap_proto::net::MEMBER_MODE, "evaluator").await?;
    let reports =
        tap_actor::evaluator::run(eval, session.clone(), policy, super::shutdown_signal()).await;
    let _ = session.close().await;
    tracing::info!(evaluations = reports?.len(), "evaluator stopped");
    Ok(())
}
