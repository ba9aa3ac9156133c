//! Network benchmarks of a deployment: how long the learner's weight broadcast takes to reach
//! actors (`tap bench broadcast`), how far the actors' policy lags behind the learner in a
//! running training (`tap bench lag`), and how long a learner's sample query takes against a
//! live replay (`tap bench sample`).

use crate::error::{AnalysisError, Result};
use clap::Args;
use std::path::PathBuf;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use tap_proto::keys::RunKeys;
use tap_proto::{decode, encode, LearnerStatus, Weights, ZenohArgs, MAX_MESSAGE_BYTES};
use tap_run::config::TrainConfig;
use zenoh::qos::{CongestionControl, Priority};

/// Arguments of `tap bench broadcast`.
#[derive(Args, Debug)]
pub struct BroadcastBenchArgs {
    #[command(flatten)]
    zenoh: ZenohArgs,
    /// The training configuration whose network's weights are broadcast.
    #[arg(long, default_value = "configs/circle_square_crossq.toml")]
    config: PathBuf,
    /// Override a configuration field.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    set: Vec<String>,
    /// Subscribing sessions (stand-ins for actors), each decoding what it receives.
    #[arg(long, default_value_t = 4)]
    subscribers: usize,
    /// Broadcasts to time.
    #[arg(long, default_value_t = 50)]
    count: u64,
    /// Pause between broadcasts, in milliseconds.
    #[arg(long, default_value_t = 100)]
    interval_ms: u64,
}

/// Arguments of `tap bench lag`.
#[derive(Args, Debug)]
pub struct LagBenchArgs {
    #[command(flatten)]
    zenoh: ZenohArgs,
    /// The running training's configuration (for its run name).
    #[command(flatten)]
    config: tap_run::config_args::ConfigArgs,
    /// Seconds to watch.
    #[arg(long, default_value_t = 60.0)]
    seconds: f64,
}

/// Arguments of `tap bench sample`.
#[derive(Args, Debug)]
pub struct SampleBenchArgs {
    #[command(flatten)]
    zenoh: ZenohArgs,
    /// The run whose replay is sampled.
    #[arg(long, default_value = "default")]
    run: String,
    /// Episodes per batch.
    #[arg(long, default_value_t = 32)]
    batch: u32,
    /// Seconds to sample.
    #[arg(long, default_value_t = 30.0)]
    seconds: f64,
    /// Pause between queries, in milliseconds (a learner's pace; 0: back to back).
    #[arg(long, default_value_t = 0)]
    interval_ms: u64,
    /// Shards of the replay: batches are drawn across them as the learner draws them.
    #[arg(long, default_value_t = 1)]
    replay_shards: u32,
}

/// The `q` quantile of `sorted` latencies (NaN when empty), for the benchmarks' reports.
pub(crate) fn percentile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let i = ((sorted.len() - 1) as f64 * q).round() as usize;
    sorted[i.min(sorted.len() - 1)]
}

/// The zenoh arguments to use: the given router, or an in-process one on a loopback port.
async fn router_or_local(zenoh: &ZenohArgs) -> Result<(ZenohArgs, Option<zenoh::Session>)> {
    if !zenoh.connect.is_empty() || zenoh.config_file.is_some() {
        return Ok((zenoh.clone(), None));
    }
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .map_err(|e| AnalysisError::Measurement(format!("finding a free loopback port: {e}")))?
        .port();
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let router = ZenohArgs::listen_on(&endpoint)
        .open(tap_proto::net::RENDEZVOUS_MODE)
        .await?;
    Ok((ZenohArgs::connect_to(&endpoint), Some(router)))
}

/// `tap bench broadcast`: weight-broadcast latency, publisher to decoding subscribers.
pub async fn broadcast(args: BroadcastBenchArgs) -> Result<()> {
    let config = TrainConfig::load(&args.config, &args.set)?;
    let env = tap_run::parts::env_spec(&config)?;
    let spec = tap_run::spec::network_spec(&config, &env);
    let vs = tch::nn::VarStore::new(tch::Device::Cpu);
    let _net = tap_net::nn::network::TapNetwork::new(&vs, spec.clone());
    let template = tap_net::nn::network::TapNetwork::export_weights(&vs, &spec, 1);
    let bytes = encode(&template).len();
    let (zenoh, _router) = router_or_local(&args.zenoh).await?;
    let keys = RunKeys::new("bench-broadcast").map_err(AnalysisError::RunName)?;
    let publisher_session = zenoh.open(tap_proto::net::MEMBER_MODE).await?;
    // Arrival times by (subscriber, version), taken after decoding (what an actor pays).
    let arrivals: Arc<Mutex<Vec<(usize, u64, Instant)>>> = Arc::default();
    let mut subscribers = Vec::new();
    for i in 0..args.subscribers.max(1) {
        let session = zenoh.open(tap_proto::net::MEMBER_MODE).await?;
        let arrivals = arrivals.clone();
        let sub = session
            .declare_subscriber(keys.weights())
            .callback(move |sample| {
                if let Ok(w) = decode::<Weights>(&sample.payload().to_bytes(), MAX_MESSAGE_BYTES) {
                    if let Ok(mut a) = arrivals.lock() {
                        a.push((i, w.version, Instant::now()));
                    }
                }
            })
            .await
            .map_err(AnalysisError::zenoh("subscribing to the weights"))?;
        subscribers.push((session, sub));
    }
    let publisher = publisher_session
        .declare_publisher(keys.weights())
        .congestion_control(CongestionControl::Block)
        .priority(Priority::Data)
        .await
        .map_err(AnalysisError::zenoh("declaring the weights publisher"))?;
    // Let the subscriptions reach the router.
    tokio::time::sleep(Duration::from_millis(1000)).await;
    println!(
        "weight broadcast: {} parameters, {bytes} B per message, {} subscribers, {} broadcasts",
        template.tensors.iter().map(|t| t.data.len()).sum::<usize>(),
        args.subscribers.max(1),
        args.count
    );
    let mut sent = Vec::new();
    for version in 1..=args.count {
        let mut w = template.clone();
        w.version = version;
        let payload = encode(&w);
        sent.push((version, Instant::now()));
        publisher
            .put(payload)
            .await
            .map_err(AnalysisError::zenoh("publishing weights"))?;
        tokio::time::sleep(Duration::from_millis(args.interval_ms)).await;
    }
    tokio::time::sleep(Duration::from_millis(1000)).await;
    let arrivals = arrivals
        .lock()
        .map_err(|_| AnalysisError::Measurement("a subscriber panicked".into()))?
        .clone();
    let mut latencies: Vec<f64> = arrivals
        .iter()
        .filter_map(|(_, v, at)| {
            let (_, t0) = sent.iter().find(|(s, _)| s == v)?;
            Some(at.duration_since(*t0).as_secs_f64() * 1e3)
        })
        .collect();
    latencies.sort_by(|a, b| a.total_cmp(b));
    let expected = args.count as usize * args.subscribers.max(1);
    println!(
        "  delivered {} of {expected}; latency publish -> decoded at a subscriber: p50 {:.2} ms, \
         p90 {:.2} ms, p99 {:.2} ms, max {:.2} ms",
        latencies.len(),
        percentile(&latencies, 0.5),
        percentile(&latencies, 0.9),
        percentile(&latencies, 0.99),
        latencies.last().copied().unwrap_or(f64::NAN)
    );
    for (session, sub) in subscribers {
        drop(sub);
        let _ = session.close().await;
    }
    let _ = publisher_session.close().await;
    Ok(())
}

/// `tap bench lag`: how many weights versions a running training's actors trail its learner.
pub async fn lag(args: LagBenchArgs) -> Result<()> {
    let config = args.config.load()?;
    let keys = RunKeys::new(&config.run.name).map_err(AnalysisError::RunName)?;
    let zenoh = args.zenoh.or_local_default();
    let session = zenoh.open(tap_proto::net::MEMBER_MODE).await?;
    let status = session
        .declare_subscriber(keys.learner_status())
        .await
        .map_err(AnalysisError::zenoh("subscribing to the learner's status"))?;
    let started = Instant::now();
    let mut lags: Vec<f64> = Vec::new();
    let mut seconds_behind: Vec<f64> = Vec::new();
    while started.elapsed().as_secs_f64() < args.seconds {
        let Ok(Ok(sample)) =
            tokio::time::timeout(Duration::from_secs(5), status.recv_async()).await
        else {
            continue;
        };
        let Ok(learner) = serde_json::from_slice::<LearnerStatus>(&sample.payload().to_bytes())
        else {
            continue;
        };
        let Ok(Some(stats)) =
            tap_proto::client::stats(&session, &keys, Duration::from_secs(2)).await
        else {
            continue;
        };
        // Versions per second, to turn a lag in versions into seconds.
        let versions_per_s = learner.updates_per_s / config.agent.weights_every.max(1) as f64;
        for actor in stats
            .actors
            .values()
            .filter(|a| a.alive && a.last_policy_version > 0)
        {
            let lag = learner
                .weights_version
                .saturating_sub(actor.last_policy_version) as f64;
            lags.push(lag);
            if versions_per_s > 0.0 {
                seconds_behind.push(lag / versions_per_s);
            }
        }
    }
    let _ = session.close().await;
    if lags.is_empty() {
        return Err(AnalysisError::Measurement(format!(
            "no learner status with acting actors within {} s",
            args.seconds
        )));
    }
    lags.sort_by(|a, b| a.total_cmp(b));
    seconds_behind.sort_by(|a, b| a.total_cmp(b));
    println!(
        "policy-version lag of the actors' latest episodes behind the learner's latest weights \
         ({} samples over {:.0} s): versions p50 {:.0}, p90 {:.0}, max {:.0}; seconds p50 {:.2}, \
         p90 {:.2}",
        lags.len(),
        args.seconds,
        percentile(&lags, 0.5),
        percentile(&lags, 0.9),
        lags.last().copied().unwrap_or(f64::NAN),
        percentile(&seconds_behind, 0.5),
        percentile(&seconds_behind, 0.9)
    );
    Ok(())
}

/// Sample-query latency against a live replay, as a learner sees it (request to decoded
/// batch), with no ratio set so the rate limiter does not hold the queries.
pub async fn sample(args: SampleBenchArgs) -> Result<()> {
    let keys = RunKeys::new(&args.run).map_err(AnalysisError::RunName)?;
    let zenoh = args.zenoh.or_local_default();
    let session = zenoh.open(tap_proto::net::MEMBER_MODE).await?;
    let request = tap_proto::SampleRequest {
        batch_size: args.batch,
        max_wait_ms: 1000,
        samples_per_insert: None,
        min_policy_version: None,
    };
    let slack = Duration::from_secs(5);
    let mut sampler = tap_proto::client::ShardedSampler::new(&keys, args.replay_shards, 0)
        .map_err(AnalysisError::Measurement)?;
    let started = Instant::now();
    let (mut latencies_ms, mut not_ready, mut failed, mut transitions) =
        (Vec::new(), 0u64, 0u64, 0u64);
    while started.elapsed().as_secs_f64() < args.seconds {
        let t = Instant::now();
        match sampler.sample(&session, &request, slack).await {
            Ok(tap_proto::SampleReply::Batch { episodes, .. }) => {
                latencies_ms.push(t.elapsed().as_secs_f64() * 1e3);
                transitions += episodes.iter().map(|e| u64::from(e.steps)).sum::<u64>();
            }
            Ok(tap_proto::SampleReply::NotReady { .. }) => not_ready += 1,
            Err(_) => failed += 1,
        }
        if args.interval_ms > 0 {
            tokio::time::sleep(Duration::from_millis(args.interval_ms)).await;
        }
    }
    let _ = session.close().await;
    if latencies_ms.is_empty() {
        return Err(AnalysisError::Measurement(format!(
            "no batch from the replay of run `{}` within {} s ({not_ready} not ready, {failed} \
             failed)",
            args.run, args.seconds
        )));
    }
    latencies_ms.sort_by(|a, b| a.total_cmp(b));
    println!(
        "sample latency, batches of {} episodes ({} batches, {} transitions, {not_ready} not \
         ready, {failed} failed over {:.0} s): p50 {:.2} ms, p90 {:.2} ms, p99 {:.2} ms, max \
         {:.2} ms",
        args.batch,
        latencies_ms.len(),
        transitions,
        args.seconds,
        percentile(&latencies_ms, 0.5),
        percentile(&latencies_ms, 0.9),
        percentile(&latencies_ms, 0.99),
        latencies_ms.last().copied().unwrap_or(f64::NAN)
    );
    Ok(())
}
