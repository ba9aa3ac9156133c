//! `tap train`: the whole system in one command on the embedded default: a replay server, the
//! learner, the actors and an evaluation actor, each with its own zenoh session, talking over
//! loopback TCP exactly as separate processes would. Ends with an evaluation table.

use super::run_parts::{self, Parts};
use crate::config::TrainConfig;
use anyhow::{Context, Result};
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};
use std::path::PathBuf;
use std::time::Duration;
use tap_proto::keys::RunKeys;
use tap_proto::{LearnerStatus, ReplayStats, ZenohArgs};

/// Arguments of `tap train`.
#[derive(Args, Debug)]
pub struct TrainArgs {
    /// The training configuration (TOML; see configs/).
    #[arg(long, default_value = "configs/circle_square_crossq.toml")]
    config: PathBuf,
    /// Override a configuration field, e.g. `--set task.total_env_steps=20000`.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    set: Vec<String>,
    /// Loopback port of the embedded replay/router (0: any free port).
    #[arg(long, default_value_t = 0)]
    port: u16,
    /// No progress bar (log lines instead).
    #[arg(long)]
    no_progress: bool,
}

pub async fn run(args: TrainArgs) -> Result<()> {
    let config = TrainConfig::load(&args.config, &args.set)?;
    run_parts::set_torch_threads(config.run.torch_threads, run_parts::TorchThreads::Shared);
    let port = if args.port == 0 {
        std::net::TcpListener::bind("127.0.0.1:0")?
            .local_addr()?
            .port()
    } else {
        args.port
    };
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let run_dir = config.run_dir();
    // What only the task can show is wrong with the configuration fails before anything starts.
    run_parts::env_spec(&config)?;
    run_parts::prepare_run_dir(&config)?;
    tracing::info!(run = %config.run.name, dir = %run_dir.display(), %endpoint, "training");

    let mut parts = Parts::start(
        &config,
        &ZenohArgs::listen_on(&endpoint),
        &ZenohArgs::connect_to(&endpoint),
    )
    .await?;
    let watcher = ZenohArgs::connect_to(&endpoint)
        .open(tap_proto::net::MEMBER_MODE)
        .await?;
    let keys = RunKeys::new(&config.run.name).map_err(|e| anyhow::anyhow!(e))?;
    let status_sub = watcher
        .declare_subscriber(keys.learner_status())
        .await
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    let stats_sub = watcher
        .declare_subscriber(keys.stats())
        .await
        .map_err(|e| anyhow::anyhow!("{e}"))?;

    let bar = if args.no_progress {
        ProgressBar::hidden()
    } else {
        ProgressBar::new(config.task.total_env_steps)
    };
    bar.set_style(
        ProgressStyle::with_template(
            "{elapsed_precise} [{bar:30}] {pos}/{len} env steps ({per_sec}) {msg}",
        )
        .unwrap_or_else(|_| ProgressStyle::default_bar())
        .progress_chars("=> "),
    );
    let eval_sub = watcher
        .declare_subscriber(keys.eval())
        .await
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    let mut eval = tap_proto::EvalReport::default();
    let mut status = LearnerStatus::default();
    let mut stats = ReplayStats::default();
    let mut log_tick = tokio::time::interval(Duration::from_secs(10));
    let mut learner = parts.learner.take().context("the learner task")?;
    let signal = super::shutdown_signal();
    tokio::pin!(signal);
    let learner_result = loop {
        tokio::select! {
            r = &mut learner => break r,
            _ = &mut signal => {
                tracing::info!("stopping: the learner checkpoints first");
                parts.stop_learner.send_replace(true);
                break (&mut learner).await;
            }
            Ok(s) = status_sub.recv_async() => {
                if let Ok(s) = serde_json::from_slice::<LearnerStatus>(&s.payload().to_bytes()) {
                    status = s;
                }
            }
            Ok(s) = stats_sub.recv_async() => {
                if let Ok(s) = serde_json::from_slice::<ReplayStats>(&s.payload().to_bytes()) {
                    stats = s;
                }
            }
            Ok(s) = eval_sub.recv_async() => {
                if let Ok(e) = serde_json::from_slice(&s.payload().to_bytes()) {
                    eval = e;
                }
            }
            _ = log_tick.tick() => {
                if args.no_progress {
                    tracing::info!("{}", summary(&status, &stats, &eval));
                }
            }
        }
        bar.set_position(stats.transitions_inserted.min(config.task.total_env_steps));
        bar.set_message(summary(&status, &stats, &eval));
    };
    bar.finish_and_clear();
    let report = learner_result.context("the learner task")??;
    parts.stop_all().await;
    drop(watcher);
    println!(
        "learner: {} updates over {} env steps, weights v{}",
        report.updates, report.env_steps, report.weights_version
    );
    super::eval::evaluate_run(&run_dir, &config, config.eval.episodes as usize)?;
    Ok(())
}

fn summary(status: &LearnerStatus, stats: &ReplayStats, eval: &tap_proto::EvalReport) -> String {
    let m = |k: &str| status.metrics.get(k).copied();
    let acc = |v: Option<f64>| v.map_or("-".into(), |v| format!("{v:.3}"));
    format!(
        "| {:.1} updates/s | {:.0} env steps/s | policy v{} | eval avg/final acc {}/{} (v{}) | train acc {} | pred loss {}",
        status.updates_per_s,
        stats.transitions_per_s,
        status.weights_version,
        acc(eval.avg_accuracy),
        acc(eval.final_accuracy),
        eval.policy_version,
        m("train/accuracy").map_or("-".into(), |v| format!("{v:.3}")),
        m("losses/prediction").map_or("-".into(), |v| format!("{v:.3}")),
    )
}
