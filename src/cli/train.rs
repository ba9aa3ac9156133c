//! `tap train`: the whole system in one command on the embedded default: a replay server, the
//! learner, the actors and an evaluation actor, each with its own zenoh session, talking over
//! loopback TCP exactly as separate processes would. Ends with an evaluation table.

use anyhow::{Context, Result};
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};
use std::path::PathBuf;
use std::time::Duration;
use tap_proto::keys::RunKeys;
use tap_proto::{LearnerStatus, ReplayStats, ZenohArgs};
use tap_run::config::TrainConfig;
use tap_run::parts::{self as run_parts, Parts};

/// Arguments of `tap train`.
#[derive(Args, Debug)]
pub struct TrainArgs {
    /// The training configuration (TOML; see configs/).
    #[arg(
        long,
        env = "TAP_CONFIG",
        default_value = "configs/circle_square_crossq.toml"
    )]
    config: PathBuf,
    #[command(flatten)]
    overrides: tap_run::config_args::Overrides,
    #[command(flatten)]
    objects: tap_run::config_args::ObjectsArg,
    /// Loopback port of the embedded replay/router (0: any free port).
    #[arg(long, default_value_t = 0)]
    port: u16,
    /// No progress bar (log lines instead).
    #[arg(long)]
    no_progress: bool,
}

pub async fn run(args: TrainArgs) -> Result<()> {
    let mut config = TrainConfig::load(&args.config, &args.overrides.set)?;
    config.task.objects = args.objects.resolve(Some(&config.task.objects));
    tap_run::process::set_torch_threads(
        config.run.torch_threads,
        tap_run::process::TorchThreads::Shared,
    );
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
    tracing::info!(run = %config.run.name, dir = %run_dir.root().display(), %endpoint, "training");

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

    let stop_at = config.task.stop_at();
    let bar = if args.no_progress {
        ProgressBar::hidden()
    } else {
        ProgressBar::new(stop_at)
    };
    bar.set_style(
        ProgressStyle::with_template(
            "{elapsed_precise} [{bar:20}] {human_pos}/{human_len} env steps {wide_msg}",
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
        bar.set_position(stats.transitions_inserted.min(stop_at));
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

/// One line on the run's state, short enough for the progress bar on an 80-column terminal
/// (`{wide_msg}` cuts it to the width that is left). The latest evaluation is its average and
/// final accuracy or, on a pose task, its final position and yaw errors.
fn summary(status: &LearnerStatus, stats: &ReplayStats, eval: &tap_proto::EvalReport) -> String {
    let m = |k: &str| status.metrics.get(k).copied();
    let value = |v: Option<f64>| v.map_or("-".into(), |v| format!("{v:.2}"));
    let evaluation = match (
        eval.per_step_position_error_m.last(),
        eval.per_step_angle_error_rad.last(),
    ) {
        (Some(position_m), Some(angle_rad)) => format!(
            "eval {:.1} cm/{:.0} deg",
            position_m * 100.0,
            angle_rad.to_degrees()
        ),
        _ => format!(
            "eval {}/{} | train acc {}",
            value(eval.avg_accuracy),
            value(eval.final_accuracy),
            value(m("train/accuracy"))
        ),
    };
    format!(
        "| {:.1} upd/s | {:.0} steps/s | v{} | {evaluation} | loss {}",
        status.updates_per_s,
        stats.transitions_per_s,
        status.weights_version,
        value(m("losses/prediction")),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_progress_line_is_short_and_rounded() {
        let mut status = LearnerStatus {
            updates_per_s: 37.619_123,
            weights_version: 12_345,
            ..LearnerStatus::default()
        };
        status.metrics.insert("train/accuracy".into(), 0.876_543_21);
        status
            .metrics
            .insert("losses/prediction".into(), 0.512_345_6);
        let stats = ReplayStats {
            transitions_per_s: 1_234.567_8,
            ..ReplayStats::default()
        };
        let eval = tap_proto::EvalReport {
            avg_accuracy: Some(0.812_345),
            final_accuracy: Some(0.934_567),
            ..tap_proto::EvalReport::default()
        };
        let line = summary(&status, &stats, &eval);
        assert_eq!(
            line,
            "| 37.6 upd/s | 1235 steps/s | v12345 | eval 0.81/0.93 | train acc 0.88 | loss 0.51"
        );
        // With the bar's elapsed time, bar and counts, an 80-column terminal holds the rest.
        assert!(line.len() <= 90, "{} columns", line.len());
        let pose = tap_proto::EvalReport {
            per_step_position_error_m: vec![0.061, 0.044_9],
            per_step_angle_error_rad: vec![1.2, 1.522],
            ..tap_proto::EvalReport::default()
        };
        assert_eq!(
            summary(&status, &stats, &pose),
            "| 37.6 upd/s | 1235 steps/s | v12345 | eval 4.5 cm/87 deg | loss 0.51",
            "a pose task shows its final errors, not accuracies it has not"
        );
    }
}
