//! `tap compare`: runs side by side — one table of what each trained (task, system, env
//! steps, updates, wall time) and how well (its final evaluation, in accuracy or, on a pose
//! task, in cm and degrees; and the best and last values of each chosen metric during
//! training), optionally as CSV, and their learning curves in one PNG.
//! Runs of one task and system (seeds) also get their evaluations' mean and spread.
//!
//! Everything is read from the run folders `tap train` / `tap learner` write: `config.toml`,
//! `metrics.csv` and, when `tap eval` or the end of training wrote it, `eval.json`. With
//! `--reference`, published curves (the official implementation's, `docs/reference/`) are read
//! off at each run's env steps, so a run stopped early still compares at the budget it reached.

use crate::error::{AnalysisError, Result};
use crate::reference::ReferenceCurve;
use clap::Args;
use std::path::{Path, PathBuf};

/// Arguments of `tap compare`.
#[derive(Args, Debug)]
pub struct CompareArgs {
    /// Run folders.
    #[arg(required = true)]
    runs: Vec<PathBuf>,
    /// A learning-curve metric of the table's best/last columns and of the plot; repeat it for
    /// several (each gets its own pair of columns).
    #[arg(long = "metric", default_value = "eval/final_accuracy")]
    metrics: Vec<String>,
    /// Also draw the learning curves of each `--metric` (and `train/accuracy`) into this PNG.
    #[arg(long)]
    out: Option<PathBuf>,
    /// Also write the table as CSV here.
    #[arg(long)]
    csv: Option<PathBuf>,
    /// Moving-average window (points) of the plotted curves.
    #[arg(long, default_value_t = 10)]
    smooth: usize,
    /// Published curves: tabulated at each run's env steps, and drawn dashed in the plot.
    #[command(flatten)]
    reference: crate::plot::ReferenceArgs,
}

/// One run's row.
#[derive(Debug, Default, PartialEq)]
struct Row {
    run: String,
    task: String,
    system: String,
    env_steps: f64,
    updates: f64,
    wall_s: f64,
    eval_avg: Option<f64>,
    eval_final: Option<f64>,
    /// The final evaluation's share of correct-class probabilities above 1/K: the official
    /// curves' accuracy (`docs/reference/official-implementation.md`).
    eval_final_above_chance: Option<f64>,
    /// Pose tasks: the final evaluation's position error in m, averaged over its steps and at
    /// its last step (the official curves' `eval_avg_lin` / `eval_final_lin`).
    eval_position_error_m: Option<(f64, f64)>,
    /// Pose tasks: the final evaluation's yaw error in rad, averaged over its steps and at its
    /// last step (`eval_avg_ang` / `eval_final_ang`).
    eval_angle_error_rad: Option<(f64, f64)>,
    /// Each `--metric`'s best and last value during training.
    curves: Vec<BestLast>,
}

/// A metric's best value during training (the lowest for an error or a loss, else the highest)
/// and its last.
#[derive(Debug, Default, PartialEq, Clone, Copy)]
struct BestLast {
    best: Option<f64>,
    last: Option<f64>,
}

/// Errors and losses improve downwards, accuracies and returns upwards.
fn lower_is_better(metric: &str) -> bool {
    ["error", "loss", "mse"]
        .iter()
        .any(|word| metric.contains(word))
}

fn best_last(csv: &str, metric: &str) -> BestLast {
    let curve = crate::plot::series(csv, metric);
    let values = curve.iter().map(|p| p.1);
    BestLast {
        best: if lower_is_better(metric) {
            values.reduce(f64::min)
        } else {
            values.reduce(f64::max)
        },
        last: curve.last().map(|p| p.1),
    }
}

/// A per-step curve's mean over the steps and its last value.
fn avg_and_last(per_step: &[f64]) -> Option<(f64, f64)> {
    let last = *per_step.last()?;
    Some((per_step.iter().sum::<f64>() / per_step.len() as f64, last))
}

fn read_row(run: &Path, metrics: &[String]) -> Result<Row> {
    let folder = tap_proto::RunDir::new(run);
    let config = tap_run::config::TrainConfig::load(&folder.config(), &[])?;
    let metrics_path = folder.metrics_csv();
    let csv = std::fs::read_to_string(&metrics_path)
        .map_err(|e| AnalysisError::file("reading", &metrics_path, e))?;
    // The last row carries the run's latest wall time, env steps and updates.
    let (wall_s, env_steps, updates) = crate::plot::rows(&csv)
        .last()
        .map_or((0.0, 0.0, 0.0), |r| (r.wall_s, r.env_steps, r.updates));
    let eval: Option<tap_proto::EvalReport> = std::fs::read_to_string(folder.eval_json())
        .ok()
        .and_then(|t| serde_json::from_str(&t).ok());
    Ok(Row {
        run: run.display().to_string(),
        task: config.task.id.clone(),
        system: system_name(&config),
        wall_s,
        env_steps,
        updates,
        eval_avg: eval.as_ref().and_then(|e| e.avg_accuracy),
        eval_final: eval.as_ref().and_then(|e| e.final_accuracy),
        eval_final_above_chance: eval.as_ref().and_then(|e| e.final_above_chance),
        eval_position_error_m: eval
            .as_ref()
            .and_then(|e| avg_and_last(&e.per_step_position_error_m)),
        eval_angle_error_rad: eval
            .as_ref()
            .and_then(|e| avg_and_last(&e.per_step_angle_error_rad)),
        curves: metrics.iter().map(|m| best_last(&csv, m)).collect(),
    })
}

/// The paper's name for what a run trains: TAP-CrossQ, TAP-SAC, TAP-RND (each `-LSTM` with the
/// LSTM backbone), PPO-TAP, PPO-LSTM, HAM.
fn system_name(config: &tap_run::config::TrainConfig) -> String {
    use tap_learner::agent::Algorithm;
    let lstm = config.network.backbone == tap_run::config::BackboneKind::Lstm;
    let tap = |name: &str| format!("TAP-{name}{}", if lstm { "-LSTM" } else { "" });
    match config.agent.algorithm {
        Algorithm::CrossQ => tap("CrossQ"),
        Algorithm::Sac => tap("SAC"),
        Algorithm::Rnd => tap("RND"),
        Algorithm::Ppo if lstm => "PPO-LSTM".into(),
        Algorithm::Ppo => "PPO-TAP".into(),
        Algorithm::Ham => "HAM".into(),
    }
}

fn cell(v: Option<f64>) -> String {
    v.map_or_else(|| "-".into(), |v| format!("{v:.3}"))
}

fn wall(seconds: f64) -> String {
    let minutes = (seconds / 60.0).round() as u64;
    format!("{}h{:02}", minutes / 60, minutes % 60)
}

/// `tap compare`: the runs side by side as a table (and CSV, and a PNG of the curves).
pub fn run(args: CompareArgs) -> Result<()> {
    let rows = args
        .runs
        .iter()
        .map(|r| read_row(r, &args.metrics))
        .collect::<Result<Vec<_>>>()?;
    let references = args.reference.load()?;
    for line in table(&rows, args.metrics.len()) {
        println!("{line}");
    }
    println!(
        "(eval avg / final: the run's final evaluation, eval.json, argmax accuracy; final >1/K: \
         its share of correct-class probabilities above 1/K, the official curves' accuracy; \
         best / last: {} during training, best the lowest for errors and losses)",
        args.metrics
            .iter()
            .map(|m| format!("`{m}`"))
            .collect::<Vec<_>>()
            .join(", then ")
    );
    for line in pose_lines(&rows) {
        println!("{line}");
    }
    for line in seed_lines(&rows) {
        println!("{line}");
    }
    for line in reference_lines(&rows, &references) {
        println!("{line}");
    }
    if let Some(path) = &args.csv {
        std::fs::write(path, csv(&rows, &args.metrics))
            .map_err(|e| AnalysisError::file("writing", path, e))?;
        println!("wrote {}", path.display());
    }
    if let Some(out) = &args.out {
        let mut metrics = args.metrics.clone();
        if !metrics.iter().any(|m| m == "train/accuracy") {
            metrics.insert(0, "train/accuracy".into());
        }
        let curves = crate::plot::run_curves(&args.runs, &metrics, args.smooth)?;
        crate::plot::draw(
            &curves,
            &references,
            crate::plot::Axes::default(),
            (900, 520),
            out,
        )?;
    }
    Ok(())
}

/// The table's lines: a header, then a row per run, with a best/last pair for each of the
/// `pairs` metrics.
fn table(rows: &[Row], pairs: usize) -> Vec<String> {
    let width = rows.iter().map(|r| r.run.len()).max().unwrap_or(3).max(3);
    let mut header = format!(
        "{:<width$}  {:<14} {:<15} {:>9} {:>9} {:>6}  {:>8} {:>10} {:>10}",
        "run",
        "task",
        "system",
        "env steps",
        "updates",
        "wall",
        "eval avg",
        "eval final",
        "final >1/K"
    );
    for _ in 0..pairs {
        header.push_str(&format!("  {:>8} {:>8}", "best", "last"));
    }
    let mut lines = vec![header];
    for r in rows {
        let mut line = format!(
            "{:<width$}  {:<14} {:<15} {:>9.0} {:>9.0} {:>6}  {:>8} {:>10} {:>10}",
            r.run,
            r.task,
            r.system,
            r.env_steps,
            r.updates,
            wall(r.wall_s),
            cell(r.eval_avg),
            cell(r.eval_final),
            cell(r.eval_final_above_chance)
        );
        for c in &r.curves {
            line.push_str(&format!("  {:>8} {:>8}", cell(c.best), cell(c.last)));
        }
        lines.push(line);
    }
    lines
}

/// For each run of a pose task, its final evaluation's errors in the units the paper reports.
fn pose_lines(rows: &[Row]) -> Vec<String> {
    rows.iter()
        .filter_map(|r| {
            let (position_avg, position_final) = r.eval_position_error_m?;
            let (angle_avg, angle_final) = r.eval_angle_error_rad?;
            Some(format!(
                "{}: final evaluation, position error avg {:.2} cm / final {:.2} cm, yaw error \
                 avg {:.1} / final {:.1} degrees",
                r.run,
                position_avg * 100.0,
                position_final * 100.0,
                angle_avg.to_degrees(),
                angle_final.to_degrees()
            ))
        })
        .collect()
}

/// The table as CSV: the first metric's pair is `best,last`, each further one's
/// `best:<metric>,last:<metric>`.
fn csv(rows: &[Row], metrics: &[String]) -> String {
    let mut out = String::from(
        "run,task,system,env_steps,updates,wall_s,eval_avg_accuracy,eval_final_accuracy,\
         eval_final_above_chance,eval_avg_position_error_m,eval_final_position_error_m,\
         eval_avg_angle_error_rad,eval_final_angle_error_rad",
    );
    for (i, metric) in metrics.iter().enumerate() {
        if i == 0 {
            out.push_str(",best,last");
        } else {
            out.push_str(&format!(",best:{metric},last:{metric}"));
        }
    }
    out.push('\n');
    let opt = |v: Option<f64>| v.map(|v| v.to_string()).unwrap_or_default();
    for r in rows {
        let fields = [
            r.run.clone(),
            r.task.clone(),
            r.system.clone(),
            r.env_steps.to_string(),
            r.updates.to_string(),
            r.wall_s.to_string(),
            opt(r.eval_avg),
            opt(r.eval_final),
            opt(r.eval_final_above_chance),
            opt(r.eval_position_error_m.map(|p| p.0)),
            opt(r.eval_position_error_m.map(|p| p.1)),
            opt(r.eval_angle_error_rad.map(|p| p.0)),
            opt(r.eval_angle_error_rad.map(|p| p.1)),
        ];
        out.push_str(&fields.join(","));
        for c in &r.curves {
            out.push_str(&format!(",{},{}", opt(c.best), opt(c.last)));
        }
        out.push('\n');
    }
    out
}

/// Runs of one task and system taken together, as seeds of one configuration: how many, the env
/// steps they reached, and the mean and sample standard deviation of their final evaluations
/// (`eval.json`). Only groups of two or more runs with evaluations get a line.
fn seed_lines(rows: &[Row]) -> Vec<String> {
    let mut groups: std::collections::BTreeMap<(&str, &str), Vec<&Row>> = Default::default();
    for r in rows {
        groups.entry((&r.task, &r.system)).or_default().push(r);
    }
    let mut lines = Vec::new();
    for ((task, system), group) in groups {
        // The runs with a final evaluation, and only they, make the line.
        let evaluated: Vec<&Row> = group
            .into_iter()
            .filter(|r| r.eval_avg.is_some() && r.eval_final.is_some())
            .collect();
        let avg: Vec<f64> = evaluated.iter().filter_map(|r| r.eval_avg).collect();
        let last: Vec<f64> = evaluated.iter().filter_map(|r| r.eval_final).collect();
        let (Some((avg_mean, avg_std)), Some((final_mean, final_std))) =
            (mean_std(&avg), mean_std(&last))
        else {
            continue;
        };
        let steps = evaluated.iter().map(|r| r.env_steps);
        let (low, high) = steps.fold((f64::INFINITY, 0.0f64), |(l, h), s| (l.min(s), h.max(s)));
        lines.push(format!(
            "{system} on {task}, {} runs at {low:.0}-{high:.0} env steps: eval avg \
             {avg_mean:.3} +- {avg_std:.3}, final {final_mean:.3} +- {final_std:.3} \
             (mean +- sample std over the runs)",
            evaluated.len()
        ));
    }
    lines
}

/// Mean and sample standard deviation (n - 1), for two values or more.
fn mean_std(values: &[f64]) -> Option<(f64, f64)> {
    if values.len() < 2 {
        return None;
    }
    let n = values.len() as f64;
    let mean = values.iter().sum::<f64>() / n;
    let variance = values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1.0);
    Some((mean, variance.sqrt()))
}

/// For each run, each reference curve's mean +- std at the env steps the run reached.
fn reference_lines(rows: &[Row], references: &[ReferenceCurve]) -> Vec<String> {
    let mut lines = Vec::new();
    for r in rows {
        for reference in references {
            let value = reference.at(r.env_steps).map_or_else(
                || "outside the reference's range".to_string(),
                |(mean, std)| format!("{mean:.3} +- {std:.3}"),
            );
            lines.push(format!(
                "{}: reference {} at {:.0} env steps: {value}",
                r.run, reference.name, r.env_steps
            ));
        }
    }
    lines
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A run folder as `tap train` and `tap eval` leave it, in `temp`.
    fn run_folder(
        temp: &tempfile::TempDir,
        config: &str,
        metrics_csv: &str,
        report: &tap_proto::EvalReport,
    ) -> PathBuf {
        let dir = temp.path().join("run");
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::write(dir.join("config.toml"), config).unwrap();
        std::fs::write(dir.join("metrics.csv"), metrics_csv).unwrap();
        std::fs::write(dir.join("eval.json"), serde_json::to_vec(report).unwrap()).unwrap();
        dir
    }

    #[test]
    fn a_row_from_a_run_folder() {
        let temp = tempfile::tempdir().unwrap();
        let report = tap_proto::EvalReport {
            avg_accuracy: Some(0.55),
            final_accuracy: Some(0.6),
            final_above_chance: Some(0.7),
            ..Default::default()
        };
        let metrics_csv = "wall_s,env_steps,updates,name,value\n\
             10,100,5,eval/final_accuracy,0.5\n\
             10,100,5,eval/avg_loss,0.9\n\
             20,200,9,eval/final_accuracy,0.75\n\
             20,200,9,eval/avg_loss,0.4\n\
             30,300,14,train/accuracy,0.6\n\
             40,400,20,eval/final_accuracy,0.625\n\
             40,400,20,eval/avg_loss,0.5\n";
        let config = include_str!("../../configs/circle_square_sac.toml");
        let dir = run_folder(&temp, config, metrics_csv, &report);
        let metrics = ["eval/final_accuracy".to_string(), "eval/avg_loss".into()];
        let row = read_row(&dir, &metrics).unwrap();
        assert_eq!(
            (row.task.as_str(), row.system.as_str()),
            ("circle-square", "TAP-SAC")
        );
        assert_eq!(
            (row.wall_s, row.env_steps, row.updates),
            (40.0, 400.0, 20.0)
        );
        assert_eq!(
            row.curves,
            [
                BestLast {
                    best: Some(0.75),
                    last: Some(0.625)
                },
                BestLast {
                    best: Some(0.4),
                    last: Some(0.5)
                }
            ],
            "an accuracy's best is its highest, a loss's its lowest"
        );
        assert_eq!((row.eval_avg, row.eval_final), (Some(0.55), Some(0.6)));
        assert_eq!(row.eval_final_above_chance, Some(0.7));
        assert_eq!(
            (row.eval_position_error_m, row.eval_angle_error_rad),
            (None, None),
            "a classification run has no pose errors"
        );
        assert_eq!(wall(3.0 * 3600.0 + 5.0 * 60.0), "3h05");
        std::fs::remove_dir_all(&dir).unwrap();
        assert!(
            read_row(&dir, &metrics).is_err(),
            "a missing run is an error"
        );
    }

    #[test]
    fn a_pose_run_reports_its_errors_in_cm_and_degrees_and_each_metric_gets_columns() {
        let temp = tempfile::tempdir().unwrap();
        let metrics_csv = "wall_s,env_steps,updates,name,value\n\
             10,100,5,eval/final_position_error_m,0.06\n\
             10,100,5,eval/final_angle_error_rad,1.5\n\
             20,200,9,eval/final_position_error_m,0.045\n\
             20,200,9,eval/final_angle_error_rad,1.6\n";
        let report = tap_proto::EvalReport {
            per_step_position_error_m: vec![0.06, 0.04, 0.05],
            per_step_angle_error_rad: vec![1.0, 2.0, std::f64::consts::FRAC_PI_2],
            ..Default::default()
        };
        let config = include_str!("../../configs/toolbox_crossq.toml");
        let dir = run_folder(&temp, config, metrics_csv, &report);
        let metrics = [
            "eval/final_position_error_m".to_string(),
            "eval/final_angle_error_rad".into(),
        ];
        let row = read_row(&dir, &metrics).unwrap();
        assert_eq!(row.system, "TAP-CrossQ");
        let (position_avg, position_final) = row.eval_position_error_m.unwrap();
        assert!((position_avg - 0.05).abs() < 1e-12 && position_final == 0.05);
        let rows = [row];
        assert_eq!(
            pose_lines(&rows),
            [format!(
                "{}: final evaluation, position error avg 5.00 cm / final 5.00 cm, yaw error \
                 avg {:.1} / final 90.0 degrees",
                dir.display(),
                ((3.0 + std::f64::consts::FRAC_PI_2) / 3.0).to_degrees()
            )]
        );
        let table = table(&rows, metrics.len());
        assert_eq!(table.len(), 2);
        assert_eq!(table[0].matches("best").count(), 2, "{}", table[0]);
        let cells: Vec<&str> = table[1].split_whitespace().collect();
        assert_eq!(
            cells[cells.len() - 4..],
            ["0.045", "0.045", "1.500", "1.600"],
            "the lowest position error is its best, the lowest yaw error too: {}",
            table[1]
        );
        let csv = csv(&rows, &metrics);
        let mut lines = csv.lines();
        assert!(lines.next().unwrap().ends_with(
            "eval_final_angle_error_rad,best,last,best:eval/final_angle_error_rad,last:eval/final_angle_error_rad"
        ));
        let fields: Vec<&str> = lines.next().unwrap().split(',').collect();
        assert_eq!(fields.len(), 17);
        assert_eq!(&fields[13..], ["0.045", "0.045", "1.5", "1.6"]);
        assert_eq!(fields[10], "0.05");
    }

    #[test]
    fn references_are_read_off_at_each_runs_env_steps() {
        let reference = crate::reference::parse(
            "method,curve,env_steps,mean,std\ncrossq,train_final,0,0.5,0.1\ncrossq,train_final,1000,0.9,0.1\n",
        )
        .unwrap();
        let row = |run: &str, env_steps: f64| Row {
            run: run.into(),
            env_steps,
            ..Default::default()
        };
        let lines = reference_lines(&[row("a", 250.0), row("b", 2000.0)], &reference);
        assert_eq!(
            lines,
            [
                "a: reference crossq/train_final at 250 env steps: 0.600 +- 0.100",
                "b: reference crossq/train_final at 2000 env steps: outside the reference's range"
            ]
        );
    }

    #[test]
    fn seeds_of_one_system_get_their_mean_and_spread() {
        let row = |system: &str, avg: f64, last: f64, env_steps: f64| Row {
            task: "circle-square".into(),
            system: system.into(),
            env_steps,
            eval_avg: Some(avg),
            eval_final: Some(last),
            ..Default::default()
        };
        let rows = [
            row("TAP-CrossQ", 0.8, 0.9, 60_100.0),
            row("TAP-CrossQ", 0.7, 0.8, 60_300.0),
            row("TAP-SAC", 0.5, 0.5, 1_000.0),
            row("TAP-CrossQ", 0.9, 0.75, 60_200.0),
        ];
        assert_eq!(
            seed_lines(&rows),
            [
                "TAP-CrossQ on circle-square, 3 runs at 60100-60300 env steps: eval avg \
                 0.800 +- 0.100, final 0.817 +- 0.076 (mean +- sample std over the runs)"
            ]
        );
        assert_eq!(mean_std(&[0.5]), None, "one run has no spread");
    }

    #[test]
    fn systems_are_named_as_in_the_paper() {
        let name =
            |text: &str| system_name(&tap_run::config::TrainConfig::parse(text, &[]).unwrap());
        let cases = [
            (include_str!("../../configs/circle_square_ham.toml"), "HAM"),
            (
                include_str!("../../configs/circle_square_ppo.toml"),
                "PPO-TAP",
            ),
            (
                include_str!("../../configs/circle_square_ppo_lstm.toml"),
                "PPO-LSTM",
            ),
            (
                include_str!("../../configs/circle_square_crossq_lstm.toml"),
                "TAP-CrossQ-LSTM",
            ),
            (
                include_str!("../../configs/circle_square_rnd.toml"),
                "TAP-RND",
            ),
        ];
        for (text, expected) in cases {
            assert_eq!(name(text), expected);
        }
    }
}
