//! `tap replay`.

use anyhow::Result;
use clap::Args;
use std::path::PathBuf;
use tap_proto::ZenohArgs;
use tap_replay::rate_limiter::RateLimiterConfig;
use tap_replay::server::{self, ReplayConfig};

/// Arguments of `tap replay`.
#[derive(Args, Debug)]
pub struct ReplayArgs {
    #[command(flatten)]
    zenoh: ZenohArgs,
    /// Run name: every key of the run lives under `tap/<run>/`.
    #[arg(long, default_value = "default")]
    run: String,
    /// Storage folder (default: runs/<run>/replay, a shard's under it).
    #[arg(long)]
    dir: Option<PathBuf>,
    /// Transitions kept before the oldest episodes are evicted.
    #[arg(long, default_value_t = 1_000_000)]
    capacity: u64,
    /// MiB of episode frames held in memory; the others stay in the log on disk and are read
    /// back when sampled (default: the config's `replay.memory_mb`, else 2048).
    #[arg(long)]
    memory_mb: Option<u64>,
    /// Target episodes sampled per episode inserted (unset: no ratio, only --min-size).
    #[arg(long)]
    samples_per_insert: Option<f64>,
    /// Episodes stored before sampling may start.
    #[arg(long, default_value_t = 1)]
    min_size: u64,
    /// Tolerated deviation from the ratio, in sampled episodes (default: 10 x max(1, ratio)).
    #[arg(long)]
    error_buffer: Option<f64>,
    /// Seconds between checkpoints (log fsync + state file).
    #[arg(long, default_value_t = 10.0)]
    checkpoint_secs: f64,
    /// Seconds between stats publications.
    #[arg(long, default_value_t = 1.0)]
    stats_secs: f64,
    /// Largest episode message accepted, in bytes.
    #[arg(long, default_value_t = 64 << 20)]
    max_message_bytes: usize,
    /// Sampler seed.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// This server's id (default: `replay`); a shard's gets `-<i>-of-<n>` appended.
    #[arg(long)]
    id: Option<String>,
    /// Serve shard `i` of `n` (`0/4` is the first of four): store the episodes of the actors
    /// whose ids hash to it, under the shard's keys; the rate limiter counts all shards
    /// (default: the whole replay; with `--config`, `replay.shards` must be `n`).
    #[arg(long, env = "TAP_SHARD")]
    shard: Option<tap_proto::keys::Shard>,
    /// How batches are drawn: `uniform` (with replacement, off-policy) or `fifo` (each episode
    /// once, oldest first, only from the policy version a request names: on-policy); default:
    /// uniform, or what `--config`'s algorithm needs.
    #[arg(long)]
    sampling: Option<tap_replay::server::Sampling>,
    /// With `--config`: the run name, capacity, rate limiter and sampling mode come from it
    /// exactly as `tap train` sets them (the learner's UTD schedule then moves the ratio);
    /// `--dir` and `--id` still apply, the other sizing flags are ignored.
    #[command(flatten)]
    config: tap_run::config_args::OptionalConfigArgs,
}

/// The replay's configuration: from the training configuration when one is named, else from
/// the flags.
fn replay_config(args: &ReplayArgs) -> Result<ReplayConfig> {
    if let Some(train) = args.config.load()? {
        let mut config = tap_run::parts::replay_config(&train)?;
        config.id = replay_id(args);
        config.shard = shard(args, train.replay.shards)?;
        config.dir = storage_dir(args, config.dir, config.shard);
        if let Some(mb) = args.memory_mb {
            config.memory_bytes = mb << 20;
        }
        config.checkpoint_every = super::seconds("checkpoint-secs", args.checkpoint_secs)?;
        config.stats_every = super::seconds("stats-secs", args.stats_secs)?;
        config.max_message_bytes = args.max_message_bytes;
        if let Some(sampling) = args.sampling {
            config.sampling = sampling;
        }
        return Ok(config);
    }
    let ratio = args.samples_per_insert;
    let shard = shard(args, args.shard.map_or(1, |s| s.count()))?;
    let run_dir = tap_proto::RunDir::of(std::path::Path::new("runs"), &args.run).replay();
    Ok(ReplayConfig {
        dir: storage_dir(args, run_dir, shard),
        run: args.run.clone(),
        id: replay_id(args),
        capacity_transitions: args.capacity,
        memory_bytes: args
            .memory_mb
            .unwrap_or(tap_run::config::DEFAULT_REPLAY_MEMORY_MB)
            << 20,
        rate_limiter: RateLimiterConfig {
            samples_per_insert: ratio,
            min_size_to_sample: args.min_size,
            error_buffer: args
                .error_buffer
                .unwrap_or_else(|| 10.0 * ratio.unwrap_or(1.0).max(1.0)),
        },
        checkpoint_every: super::seconds("checkpoint-secs", args.checkpoint_secs)?,
        stats_every: super::seconds("stats-secs", args.stats_secs)?,
        max_message_bytes: args.max_message_bytes,
        seed: args.seed,
        sampling: args.sampling.unwrap_or_default(),
        shard,
    })
}

/// The shard to serve (`None`: the whole replay), checked against the shards the
/// configuration splits the replay into.
fn shard(args: &ReplayArgs, configured: u32) -> Result<Option<tap_proto::keys::Shard>> {
    match args.shard {
        Some(shard) if shard.count() != configured => anyhow::bail!(
            "--shard {shard}: the configuration's replay.shards is {configured}, so the actors \
             and the learner expect {configured} shards"
        ),
        Some(shard) if shard.count() > 1 => Ok(Some(shard)),
        Some(_) => Ok(None),
        None if configured > 1 => anyhow::bail!(
            "replay.shards is {configured}: start one replay per shard with --shard i/{configured}"
        ),
        None => Ok(None),
    }
}

/// The storage folder: `--dir`, else the run's replay folder (a shard's own under it).
fn storage_dir(
    args: &ReplayArgs,
    run_dir: PathBuf,
    shard: Option<tap_proto::keys::Shard>,
) -> PathBuf {
    match (&args.dir, shard) {
        (Some(dir), _) => dir.clone(),
        (None, Some(shard)) => run_dir.join(format!("shard-{}", shard.chunk())),
        (None, None) => run_dir,
    }
}

/// The server's id: the flag's, else one naming its shard.
fn replay_id(args: &ReplayArgs) -> String {
    let base = args.id.as_deref().unwrap_or("replay");
    match args.shard {
        Some(shard) if shard.count() > 1 => shard.replay_id(base),
        _ => base.to_owned(),
    }
}

pub async fn run(args: ReplayArgs) -> Result<()> {
    let config = replay_config(&args)?;
    config.validate()?;
    let mut zenoh = args.zenoh;
    if zenoh.listen.is_empty() && zenoh.connect.is_empty() && zenoh.config_file.is_none() {
        zenoh.listen.push(tap_proto::net::DEFAULT_ENDPOINT.into());
    }
    // The rendezvous when it listens; a member of someone else's (`tap router`) when it connects.
    let mode = if zenoh.listen.is_empty() {
        tap_proto::net::MEMBER_MODE
    } else {
        tap_proto::net::RENDEZVOUS_MODE
    };
    let session = super::open_session(&zenoh, mode, "replay").await?;
    let result = server::run(config, session.clone(), super::shutdown_signal()).await;
    let _ = session.close().await;
    Ok(result?)
}
