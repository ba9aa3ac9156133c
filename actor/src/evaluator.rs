//! The evaluation actor: follows the weight broadcast and, at most every `every` and once per
//! weights version, plays evaluation episodes with the deterministic policy, publishing each
//! [`EvalReport`] as JSON on `tap/<run>/eval`. Its episodes never reach the replay.

use crate::error::{zenoh_error, ActorError, Result};
use crate::evaluation::evaluate;
use crate::policy::Policy;
use std::future::Future;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use tap_proto::keys::{Role, RunKeys};
use tap_proto::{decode, EvalReport, Weights, MAX_MESSAGE_BYTES};

/// What the evaluator does.
#[derive(Clone, Debug)]
pub struct EvaluatorConfig {
    /// Run name.
    pub run: String,
    /// Task id.
    pub task: String,
    /// Where the task's objects come from.
    pub objects: crate::objects::ObjectsConfig,
    /// Environments stepped together (the policy must act for this many).
    pub envs: usize,
    /// Episodes per evaluation.
    pub episodes: usize,
    /// Least time between evaluations.
    pub every: Duration,
    /// Seed of the evaluation episodes (the same episodes every time).
    pub seed: u64,
}

/// Runs until `shutdown`; returns the reports it published.
pub async fn run(
    config: EvaluatorConfig,
    session: zenoh::Session,
    mut policy: Box<dyn Policy>,
    shutdown: impl Future<Output = ()>,
) -> Result<Vec<EvalReport>> {
    let keys = RunKeys::new(&config.run).map_err(ActorError::RunName)?;
    let _token = session
        .liveliness()
        .declare_token(keys.alive(Role::Observer, "evaluator"))
        .await
        .map_err(zenoh_error("declaring the liveliness token"))?;
    let latest: Arc<Mutex<Option<Weights>>> = Arc::default();
    let _weights = {
        let latest = latest.clone();
        session
            .declare_subscriber(keys.weights())
            .callback(move |sample| {
                if let Ok(w) = decode::<Weights>(&sample.payload().to_bytes(), MAX_MESSAGE_BYTES) {
                    if let Ok(mut slot) = latest.lock() {
                        if slot.as_ref().is_none_or(|old| old.version < w.version) {
                            *slot = Some(w);
                        }
                    }
                }
            })
            .await
            .map_err(zenoh_error("subscribing to weights"))?
    };
    let publisher = session
        .declare_publisher(keys.eval())
        .await
        .map_err(zenoh_error("declaring the eval publisher"))?;
    let mut reports = Vec::new();
    let mut last: Option<Instant> = None;
    tokio::pin!(shutdown);
    loop {
        tokio::select! {
            _ = &mut shutdown => break,
            _ = tokio::time::sleep(Duration::from_millis(100)) => {}
        }
        if last.is_some_and(|t| t.elapsed() < config.every) {
            continue;
        }
        let Some(weights) = latest.lock().ok().and_then(|mut s| s.take()) else {
            continue;
        };
        if weights.version <= policy.version() {
            continue;
        }
        if let Err(e) = policy.apply_weights(&weights) {
            tracing::warn!("evaluator: weights v{} not applied: {e}", weights.version);
            continue;
        }
        let cfg = config.clone();
        let (returned, result) = tokio::task::spawn_blocking(move || {
            let result = evaluate(
                policy.as_mut(),
                &cfg.task,
                &cfg.objects,
                cfg.envs,
                cfg.episodes,
                cfg.seed,
            );
            (policy, result)
        })
        .await
        .map_err(|e| ActorError::Task(e.to_string()))?;
        policy = returned;
        let (report, _) = result?;
        last = Some(Instant::now());
        tracing::info!(
            version = report.policy_version,
            avg_accuracy = ?report.avg_accuracy,
            final_accuracy = ?report.final_accuracy,
            "evaluation"
        );
        publisher
            .put(serde_json::to_vec(&report)?)
            .await
            .map_err(zenoh_error("publishing an evaluation"))?;
        reports.push(report);
    }
    Ok(reports)
}
