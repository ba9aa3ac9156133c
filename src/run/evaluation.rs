//! Evaluating a run's checkpoint on the task's evaluation split: `tap eval` and the closing
//! evaluation of `tap train`. The report goes to the run folder as `eval.json` and, per step,
//! `eval.csv`.

use crate::config::TrainConfig;
use crate::parts::{env_spec, eval_policy, evaluator_config, Result, RunError};
use crate::spec::network_spec;
use tap_net::nn::network::TapNetwork;
use tap_proto::{EvalReport, RunDir};

/// An evaluation of a checkpoint.
pub struct CheckpointEvaluation {
    /// What the episodes scored.
    pub report: EvalReport,
    /// Critic updates the checkpoint had made.
    pub updates: u64,
}

/// Evaluates the checkpoint in `run` over `episodes` episodes with `config`'s evaluation policy.
pub fn evaluate_checkpoint(
    run: &RunDir,
    config: &TrainConfig,
    episodes: usize,
) -> Result<CheckpointEvaluation> {
    let env = env_spec(config)?;
    let spec = network_spec(config, &env);
    let agent = tap_learner::process::load_network(run, &spec, &config.agent, tch::Device::Cpu)?;
    let counters = std::fs::read_to_string(run.progress())
        .ok()
        .and_then(|t| serde_json::from_str::<serde_json::Value>(&t).ok());
    let version = counters
        .as_ref()
        .and_then(|c| c["weights_version"].as_u64())
        .unwrap_or(1)
        .max(1);
    let weights = TapNetwork::export_weights(&agent.vs, &spec, version);
    let envs = 16.min(episodes.max(1));
    let mut policy = eval_policy(config, envs)?;
    policy.apply_weights(&weights).map_err(RunError::Weights)?;
    let seed = evaluator_config(config).seed;
    let (report, _) = tap_actor::evaluation::evaluate(
        policy.as_mut(),
        &config.task.id,
        &config.task.objects,
        envs,
        episodes,
        seed,
    )?;
    Ok(CheckpointEvaluation {
        report,
        updates: agent.updates(),
    })
}

/// One row of `eval.csv`: a step's numbers (empty where the task has none).
#[derive(serde::Serialize)]
struct StepRow {
    step: usize,
    accuracy: Option<f64>,
    correct_prob: Option<f64>,
    above_chance: Option<f64>,
    mse: Option<f64>,
    position_error_m: Option<f64>,
    angle_error_rad: Option<f64>,
}

/// Writes `eval.json` and `eval.csv` into the run folder.
pub fn write_report(run: &RunDir, report: &EvalReport) -> Result<()> {
    let path = run.eval_csv();
    let mut csv = csv::Writer::from_path(&path).map_err(|e| RunError::file("writing", &path, e))?;
    let steps = report
        .per_step_accuracy
        .len()
        .max(report.per_step_mse.len());
    for t in 0..steps {
        csv.serialize(StepRow {
            step: t + 1,
            accuracy: report.per_step_accuracy.get(t).copied(),
            correct_prob: report.per_step_correct_prob.get(t).copied(),
            above_chance: report.per_step_above_chance.get(t).copied(),
            mse: report.per_step_mse.get(t).copied(),
            position_error_m: report.per_step_position_error_m.get(t).copied(),
            angle_error_rad: report.per_step_angle_error_rad.get(t).copied(),
        })
        .map_err(|e| RunError::file("writing", &path, e))?;
    }
    csv.flush()
        .map_err(|e| RunError::file("writing", &path, e))?;
    let path = run.eval_json();
    serde_json::to_vec_pretty(report)
        .map_err(|e| e.to_string())
        .and_then(|json| std::fs::write(&path, json).map_err(|e| e.to_string()))
        .map_err(|e| RunError::file("writing", &path, e))?;
    Ok(())
}
