//! `tap eval`: evaluates a run's checkpoint on the task's evaluation split with the run's
//! `eval.policy` (deterministic unless set; `--stochastic` samples the actions): average and
//! final accuracy (or errors), per-step accuracy and correct-label probability (the paper's
//! Fig. 5), as a table and as CSV.

use anyhow::Result;
use clap::Args;
use std::path::PathBuf;
use tap_proto::RunDir;
use tap_run::config::TrainConfig;
use tap_run::evaluation::{evaluate_checkpoint, write_report};

/// Arguments of `tap eval`.
#[derive(Args, Debug)]
pub struct EvalArgs {
    /// The run folder (holding config.toml and checkpoint/).
    #[arg(long)]
    checkpoint: PathBuf,
    /// Episodes to evaluate (default: the config's eval.episodes).
    #[arg(long)]
    episodes: Option<usize>,
    /// Sample the actions (as the official code's evaluation does) instead of the config's
    /// `eval.policy`.
    #[arg(long)]
    stochastic: bool,
}

pub fn run(args: EvalArgs) -> Result<()> {
    let run = RunDir::new(&args.checkpoint);
    let mut config = TrainConfig::load(&run.config(), &[])?;
    if args.stochastic {
        config.eval.policy = tap_actor::network_policy::ActionMode::Stochastic;
    }
    let episodes = args.episodes.unwrap_or(config.eval.episodes as usize);
    evaluate_run(&run, &config, episodes)
}

/// Evaluates the checkpoint in `run`, prints the table and writes `eval.csv` and `eval.json`.
pub fn evaluate_run(run: &RunDir, config: &TrainConfig, episodes: usize) -> Result<()> {
    let evaluation = evaluate_checkpoint(run, config, episodes)?;
    let report = &evaluation.report;
    println!(
        "evaluation of {} ({} episodes, weights v{}, {} updates)",
        run.root().display(),
        report.episodes,
        report.policy_version,
        evaluation.updates
    );
    if let (Some(avg), Some(fin)) = (report.avg_accuracy, report.final_accuracy) {
        println!(
            "  average accuracy {avg:.4}   final accuracy {fin:.4}   mean loss {:.4}",
            report.avg_loss
        );
        if let (Some(avg), Some(fin)) = (report.avg_above_chance, report.final_above_chance) {
            println!(
                "  above chance, the official curves' accuracy: average {avg:.4}   final {fin:.4}"
            );
        }
        println!(
            "  {:>4}  {:>9}  {:>12}  {:>12}",
            "step", "accuracy", "p(correct)", "above chance"
        );
        for (t, (a, p)) in report
            .per_step_accuracy
            .iter()
            .zip(&report.per_step_correct_prob)
            .enumerate()
        {
            let above = report.per_step_above_chance.get(t).copied();
            let above = above.map_or("-".to_owned(), |v| format!("{v:.4}"));
            println!("  {:>4}  {:>9.4}  {:>12.4}  {:>12}", t + 1, a, p, above);
        }
    } else {
        println!("  mean squared error {:.5}", report.avg_loss);
        if let (Some(pos), Some(ang)) = (
            report.per_step_position_error_m.last(),
            report.per_step_angle_error_rad.last(),
        ) {
            println!(
                "  final position error {:.2} cm   final angle error {:.1} degrees",
                pos * 100.0,
                ang.to_degrees()
            );
        }
    }
    write_report(run, report)?;
    println!("  written to {}", run.eval_csv().display());
    Ok(())
}
