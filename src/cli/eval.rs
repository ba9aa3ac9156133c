//! `tap eval`: evaluates a run's checkpoint on the task's evaluation split with the run's
//! `eval.policy` (deterministic unless set; `--stochastic` samples the actions): average and
//! final accuracy (or errors), per-step accuracy and correct-label probability (the paper's
//! Fig. 5), as a table and as CSV.

use super::run_parts;
use crate::config::TrainConfig;
use crate::spec::{agent_config, network_spec};
use anyhow::{Context, Result};
use clap::Args;
use std::io::Write;
use std::path::{Path, PathBuf};
use tap_net::nn::network::TapNetwork;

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
    let config_path = args.checkpoint.join("config.toml");
    let mut config = TrainConfig::load(&config_path, &[])?;
    if args.stochastic {
        config.eval.policy = tap_actor::network_policy::ActionMode::Stochastic;
    }
    let episodes = args.episodes.unwrap_or(config.eval.episodes as usize);
    evaluate_run(&args.checkpoint, &config, episodes)
}

/// Evaluates the checkpoint in `run_dir`, prints the table and writes `run_dir/eval.csv`.
pub fn evaluate_run(run_dir: &Path, config: &TrainConfig, episodes: usize) -> Result<()> {
    let env = run_parts::env_spec(config)?;
    let spec = network_spec(config, &env);
    let agent = tap_learner::process::load_network(
        run_dir,
        &spec,
        &agent_config(config),
        tch::Device::Cpu,
    )?;
    let counters = std::fs::read_to_string(run_dir.join("checkpoint").join("progress.json"))
        .ok()
        .and_then(|t| serde_json::from_str::<serde_json::Value>(&t).ok());
    let version = counters
        .as_ref()
        .and_then(|c| c["weights_version"].as_u64())
        .unwrap_or(1)
        .max(1);
    let weights = TapNetwork::export_weights(&agent.vs, &spec, version);
    let envs = 16.min(episodes.max(1));
    let mut policy = run_parts::eval_policy(config, envs)?;
    policy
        .apply_weights(&weights)
        .map_err(|e| anyhow::anyhow!(e))?;
    let seed = run_parts::evaluator_config(config).seed;
    let (report, _) =
        tap_actor::evaluation::evaluate(policy.as_mut(), &config.task.id, envs, episodes, seed)?;
    println!(
        "evaluation of {} ({} episodes, weights v{}, {} updates)",
        run_dir.display(),
        report.episodes,
        report.policy_version,
        agent.updates()
    );
    if let (Some(avg), Some(fin)) = (report.avg_accuracy, report.final_accuracy) {
        println!(
            "  average accuracy {avg:.4}   final accuracy {fin:.4}   mean loss {:.4}",
            report.avg_loss
        );
        println!("  {:>4}  {:>9}  {:>12}", "step", "accuracy", "p(correct)");
        for (t, (a, p)) in report
            .per_step_accuracy
            .iter()
            .zip(&report.per_step_correct_prob)
            .enumerate()
        {
            println!("  {:>4}  {:>9.4}  {:>12.4}", t + 1, a, p);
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
    let csv_path = run_dir.join("eval.csv");
    let mut csv = std::fs::File::create(&csv_path)
        .with_context(|| format!("writing {}", csv_path.display()))?;
    writeln!(
        csv,
        "step,accuracy,correct_prob,mse,position_error_m,angle_error_rad"
    )?;
    let steps = report
        .per_step_accuracy
        .len()
        .max(report.per_step_mse.len());
    for t in 0..steps {
        let get = |v: &Vec<f64>| v.get(t).map_or(String::new(), |x| x.to_string());
        writeln!(
            csv,
            "{},{},{},{},{},{}",
            t + 1,
            get(&report.per_step_accuracy),
            get(&report.per_step_correct_prob),
            get(&report.per_step_mse),
            get(&report.per_step_position_error_m),
            get(&report.per_step_angle_error_rad)
        )?;
    }
    std::fs::write(
        run_dir.join("eval.json"),
        serde_json::to_vec_pretty(&report)?,
    )?;
    println!("  written to {}", csv_path.display());
    Ok(())
}
