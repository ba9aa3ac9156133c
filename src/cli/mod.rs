//! Argument parsing and dispatch for every subcommand.

mod actor;
mod deploy;
mod env;
mod eval;
mod evaluator;
mod learner;
mod replay;
mod router;
mod sensor;
mod stats;
mod train;

use tap_analysis::{bench, compare, plot, render};

use anyhow::{Context, Result};
use clap::{Parser, Subcommand};

/// TAP: active tactile perception, trained by a distributed actor-learner system over zenoh.
#[derive(Parser, Debug)]
#[command(name = "tap", version, about)]
pub struct Cli {
    /// More log output (-v: debug, -vv: trace); `RUST_LOG` overrides.
    #[arg(short, long, action = clap::ArgAction::Count, global = true)]
    pub verbose: u8,
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Train on the embedded default: replay, learner, actors and evaluator in one command.
    Train(train::TrainArgs),
    /// Run the learner alone, against a replay server.
    Learner(learner::LearnerArgs),
    /// Evaluate a run's checkpoint on the evaluation split.
    Eval(eval::EvalArgs),
    /// Run a replay server (the run's zenoh router when it listens).
    Replay(replay::ReplayArgs),
    /// Run an actor: step environments, publish episodes, follow the learner's weights.
    Actor(actor::ActorArgs),
    /// Run the evaluation actor alone: deterministic episodes on the evaluation split for
    /// every new weights version, reported to the learner.
    Evaluator(evaluator::EvaluatorArgs),
    /// Show the replay's statistics, live or once.
    Stats(stats::StatsArgs),
    /// Inspect environments and replay recorded rollouts.
    #[command(subcommand)]
    Env(env::EnvCommand),
    /// Run a bare zenoh router (a rendezvous for processes on several hosts).
    Router(router::RouterArgs),
    /// Draw an evaluation episode: the plate from above with the sensor's path, and the
    /// tactile image of every step (PNG).
    Render(render::RenderArgs),
    /// Learning curves from runs' metrics.csv as a PNG.
    Plot(plot::PlotArgs),
    /// Runs side by side: what each trained, its evaluations, wall time; curves as a PNG.
    Compare(compare::CompareArgs),
    /// The simulated GelSight Mini on its own.
    #[command(subcommand)]
    Sensor(sensor::SensorCommand),
    /// Benchmarks (environment steps/s, replay throughput).
    #[command(subcommand)]
    Bench(bench::BenchCommand),
    /// Deployment files: TLS certificates and the router's access rules.
    #[command(subcommand)]
    Deploy(deploy::DeployCommand),
}

/// Logs to stderr; `RUST_LOG` wins over `-v`.
pub fn init_tracing(verbose: u8) {
    let default = match verbose {
        0 => "info,zenoh=warn",
        1 => "debug,zenoh=info",
        _ => "trace",
    };
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new(default));
    tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .init();
}

/// Runs the parsed command.
pub fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Env(cmd) => env::run(cmd),
        Command::Eval(args) => eval::run(args),
        Command::Train(args) => runtime()?.block_on(train::run(args)),
        Command::Learner(args) => runtime()?.block_on(learner::run(args)),
        Command::Bench(cmd) => Ok(bench::run(cmd)?),
        Command::Deploy(cmd) => deploy::run(cmd),
        Command::Sensor(cmd) => sensor::run(cmd),
        Command::Render(args) => Ok(render::run(args)?),
        Command::Plot(args) => Ok(plot::run(args)?),
        Command::Compare(args) => Ok(compare::run(args)?),
        Command::Replay(args) => runtime()?.block_on(replay::run(args)),
        Command::Actor(args) => runtime()?.block_on(actor::run(args)),
        Command::Evaluator(args) => runtime()?.block_on(evaluator::run(args)),
        Command::Stats(args) => runtime()?.block_on(stats::run(args)),
        Command::Router(args) => runtime()?.block_on(router::run(args)),
    }
}

/// The process's one multi-thread runtime (zenoh needs a multi-thread runtime).
fn runtime() -> Result<tokio::runtime::Runtime> {
    tap_run::process::runtime().context("starting the tokio runtime")
}

/// Resolves on SIGINT or SIGTERM.
pub async fn shutdown_signal() {
    use tokio::signal::unix::{signal, SignalKind};
    let term = signal(SignalKind::terminate());
    let int = signal(SignalKind::interrupt());
    match (term, int) {
        (Ok(mut term), Ok(mut int)) => {
            tokio::select! {
                _ = term.recv() => tracing::info!("SIGTERM: shutting down"),
                _ = int.recv() => tracing::info!("SIGINT: shutting down"),
            }
        }
        _ => {
            tracing::warn!("cannot install signal handlers; stop with kill -9 only");
            std::future::pending::<()>().await
        }
    }
}

/// Opens a zenoh session, naming the process role in the error.
async fn open_session(
    args: &tap_proto::ZenohArgs,
    default_mode: &str,
    role: &str,
) -> Result<zenoh::Session> {
    args.open(default_mode)
        .await
        .with_context(|| format!("{role}: opening the zenoh session"))
}

/// A duration flag's value: a positive number of seconds, or an error naming `--{what}`.
pub(crate) fn seconds(what: &str, s: f64) -> anyhow::Result<std::time::Duration> {
    if s.is_finite() && s > 0.0 {
        Ok(std::time::Duration::from_secs_f64(s))
    } else {
        anyhow::bail!("--{what} must be a positive number of seconds, got {s}")
    }
}
