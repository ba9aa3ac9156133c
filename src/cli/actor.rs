//! `tap actor`.

use anyhow::Result;
use clap::Args;
use tap_actor::acting::{self, ActorConfig};
use tap_actor::env::registry;
use tap_actor::env::Split;
use tap_actor::policy::RandomPolicy;
use tap_proto::ZenohArgs;

/// Arguments of `tap actor`.
#[derive(Args, Debug)]
pub struct ActorArgs {
    #[command(flatten)]
    zenoh: ZenohArgs,
    /// Run name.
    #[arg(long, default_value = "default")]
    run: String,
    /// Task id (see `tap env list`).
    #[arg(long, default_value = "circle-square")]
    task: String,
    /// Environments stepped together (default: the config's `task.envs_per_actor`, else 4).
    #[arg(long)]
    envs: Option<usize>,
    /// Seed of the environments and the random policy.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// This actor's id (default: host name and process id).
    #[arg(long)]
    id: Option<String>,
    /// Stop after publishing this many episodes.
    #[arg(long)]
    max_episodes: Option<u64>,
    /// Finished episodes held while the replay is away or its insert gate is closed; the
    /// environments pause when it is full (default: two per environment). Every held episode
    /// is one the learner's policy has moved on from by the time it is stored: with 256 held
    /// under a learner's rate limiter, stored episodes were ~100 s behind the policy
    /// (`tap bench lag`), so keep it small unless the replay is expected to be away.
    #[arg(long)]
    backlog: Option<usize>,
    /// Publish even while the replay's rate limiter closes its insert gate.
    #[arg(long)]
    ignore_rate_limiter: bool,
    /// How long a stopping actor waits for the replay to acknowledge the episodes it sent; it
    /// exits with an error naming the missing ones if the replay has not got them by then.
    #[arg(long, default_value_t = 15.0)]
    ack_timeout_secs: f64,
    /// Shards of the replay (default: the config's `replay.shards`, else 1): episodes go to the
    /// shard this actor's id hashes to.
    #[arg(long, env = "TAP_REPLAY_SHARDS")]
    replay_shards: Option<u32>,
    /// With `--config`: act with its network (random until the learner's first weights
    /// arrive); its run name and task replace --run and --task.
    #[command(flatten)]
    config: tap_run::config_args::OptionalConfigArgs,
    #[command(flatten)]
    objects: tap_run::config_args::ObjectsArg,
}

pub async fn run(args: ActorArgs) -> Result<()> {
    let zenoh = args.zenoh.or_local_default();
    let train = args.config.load()?;
    tap_run::process::set_torch_threads(
        train.as_ref().map_or(0, |t| t.run.torch_threads),
        tap_run::process::TorchThreads::Shared,
    );
    let (run, task) = match &train {
        Some(t) => (t.run.name.clone(), t.task.id.clone()),
        None => (args.run, args.task),
    };
    let envs = args
        .envs
        .or(train.as_ref().map(|t| t.task.envs_per_actor))
        .unwrap_or(4);
    let objects = args
        .objects
        .resolve(train.as_ref().map(|t| &t.task.objects));
    let spec = registry::make_with(&task, Split::Train, &objects)?
        .spec()
        .clone();
    let config = ActorConfig {
        run,
        actor_id: args.id.unwrap_or_else(acting::default_actor_id),
        task,
        objects,
        num_envs: envs,
        seed: args.seed,
        max_episodes: args.max_episodes,
        backlog: args.backlog.unwrap_or(2 * envs),
        follow_rate_limiter: !args.ignore_rate_limiter,
        ack_timeout: super::seconds("ack-timeout-secs", args.ack_timeout_secs)?,
        replay_shards: args
            .replay_shards
            .or(train.as_ref().map(|t| t.replay.shards))
            .unwrap_or(1),
    };
    // A configuration the task refuses fails before a session is opened.
    let policy: Box<dyn tap_actor::policy::Policy> = match &train {
        Some(t) => tap_run::parts::actor_policy(t, envs, args.seed)?,
        None => Box::new(RandomPolicy::new(&spec, args.seed)),
    };
    let session = super::open_session(&zenoh, tap_proto::net::MEMBER_MODE, "actor").await?;
    let report = acting::run(config, session.clone(), policy, super::shutdown_signal()).await;
    let _ = session.close().await;
    let report = report?;
    tracing::info!(
        env_steps = report.env_steps,
        episodes = report.episodes_published,
        unacknowledged = report.episodes_unacknowledged,
        resent = report.episodes_resent,
        unsent = report.episodes_unsent,
        weights_applied = report.weights_applied,
        weights_refused = report.weights_refused,
        rejected = report.rejected,
        dropped_stale = report.episodes_dropped_stale,
        "actor stopped"
    );
    if report.episodes_unacknowledged > 0 {
        anyhow::bail!(
            "the replay has not acknowledged {} of the {} episodes sent",
            report.episodes_unacknowledged,
            report.episodes_published + report.episodes_unacknowledged
        );
    }
    Ok(())
}
