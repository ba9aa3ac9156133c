//! `tap bench`: throughput measurements quoted in the project's notes (never timed tests).

use anyhow::{anyhow, Context, Result};
use clap::{Args, Subcommand};
use rand::Rng;
use rand_pcg::Pcg64;
use std::time::{Duration, Instant};
use tap_actor::env::{registry, Split, VectorEnv};
use tap_proto::keys::RunKeys;
use tap_proto::{encode, SampleReply, SampleRequest, ZenohArgs};

#[derive(Subcommand, Debug)]
pub enum BenchCommand {
    /// Environment steps/s on one thread, random actions, auto-reset included.
    Env(EnvBenchArgs),
    /// Replay insert and sample throughput over loopback zenoh (in-process server and client).
    Replay(ReplayBenchArgs),
}

#[derive(Args, Debug)]
pub struct EnvBenchArgs {
    /// Task id.
    #[arg(long, default_value = "circle-square")]
    task: String,
    /// Batch sizes to measure.
    #[arg(long, value_delimiter = ',', default_value = "1,4,64")]
    envs: Vec<usize>,
    /// Seconds per measurement.
    #[arg(long, default_value_t = 2.0)]
    seconds: f64,
}

#[derive(Args, Debug)]
pub struct ReplayBenchArgs {
    /// Episodes to insert.
    #[arg(long, default_value_t = 20_000)]
    episodes: u64,
    /// Transitions per episode (CircleSquare-shaped episodes).
    #[arg(long, default_value_t = 16)]
    steps: u32,
    /// Episodes per sample batch.
    #[arg(long, default_value_t = 8)]
    batch: u32,
    /// Seconds of sampling.
    #[arg(long, default_value_t = 3.0)]
    seconds: f64,
    /// Loopback port for the in-process replay.
    #[arg(long, default_value_t = 17447)]
    port: u16,
}

pub fn run(cmd: BenchCommand) -> Result<()> {
    match cmd {
        BenchCommand::Env(args) => bench_env(args),
        BenchCommand::Replay(args) => super::runtime()?.block_on(bench_replay(args)),
    }
}

fn bench_env(args: EnvBenchArgs) -> Result<()> {
    println!(
        "task {}: env steps/s on one thread (random actions, auto-reset calls counted)",
        args.task
    );
    for &n in &args.envs {
        let envs = (0..n.max(1))
            .map(|_| registry::make(&args.task, Split::Train))
            .collect::<Result<Vec<_>, _>>()?;
        let mut venv = VectorEnv::new(envs, 1)?;
        let a = venv.spec().action_dim;
        let mut rng = Pcg64::new(9, 9);
        let mut actions = vec![0f32; n * a];
        venv.reset();
        let mut calls = 0u64;
        let started = Instant::now();
        while started.elapsed().as_secs_f64() < args.seconds {
            for _ in 0..64 {
                for x in actions.iter_mut() {
                    *x = rng.gen_range(-1.0..=1.0);
                }
                std::hint::black_box(venv.step(&actions));
            }
            calls += 64;
        }
        let dt = started.elapsed().as_secs_f64();
        println!(
            "  envs {n:>4}: {:>12.0} steps/s ({:.2} us per step)",
            (calls * n as u64) as f64 / dt,
            dt * 1e6 / (calls * n as u64) as f64
        );
    }
    Ok(())
}

async fn bench_replay(args: ReplayBenchArgs) -> Result<()> {
    let dir = tempfile_dir()?;
    let endpoint = format!("tcp/127.0.0.1:{}", args.port);
    let run = "bench";
    let keys = RunKeys::new(run).map_err(|e| anyhow!(e))?;
    let server_session = ZenohArgs::listen_on(&endpoint)
        .open(tap_proto::net::RENDEZVOUS_MODE)
        .await?;
    let config = tap_replay::server::ReplayConfig {
        run: run.into(),
        id: "bench-replay".into(),
        dir: dir.clone(),
        capacity_transitions: u64::MAX,
        rate_limiter: Default::default(),
        checkpoint_every: Duration::from_secs(3600),
        stats_every: Duration::from_secs(1),
        max_message_bytes: 64 << 20,
        seed: 0,
    };
    let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
    let server = tokio::spawn(tap_replay::server::run(config, server_session, async {
        let _ = stop_rx.await;
    }));
    let client = ZenohArgs::connect_to(&endpoint)
        .open(tap_proto::net::MEMBER_MODE)
        .await?;
    let probe = SampleRequest {
        batch_size: 1,
        max_wait_ms: 0,
        samples_per_insert: None,
    };
    let slack = Duration::from_secs(5);
    // Wait until the server answers.
    let started = Instant::now();
    while !matches!(
        tap_proto::client::sample(&client, &keys, &probe, slack).await,
        Ok(SampleReply::NotReady { .. })
    ) {
        if started.elapsed() > Duration::from_secs(20) {
            return Err(anyhow!("the in-process replay did not come up"));
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    let frames: Vec<Vec<u8>> = (0..256)
        .map(|i| encode(&tap_proto::fixtures::episode("bench-actor", i, args.steps)))
        .collect();
    let bytes = frames[0].len();
    let publisher = client
        .declare_publisher(keys.episodes("bench-actor"))
        .congestion_control(zenoh::qos::CongestionControl::Block)
        .await
        .map_err(|e| anyhow!("{e}"))?;
    let expected = args.episodes * u64::from(args.steps);
    let started = Instant::now();
    for i in 0..args.episodes {
        publisher
            .put(frames[(i % 256) as usize].clone())
            .await
            .map_err(|e| anyhow!("{e}"))?;
    }
    let sent = started.elapsed().as_secs_f64();
    loop {
        if let Ok(SampleReply::Batch {
            transitions_inserted,
            ..
        }) = tap_proto::client::sample(&client, &keys, &probe, slack).await
        {
            if transitions_inserted >= expected {
                break;
            }
        }
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
    let stored = started.elapsed().as_secs_f64();
    println!(
        "insert: {} episodes of {} steps ({bytes} B each): {:.0} episodes/s stored \
         ({:.0}/s published), logged to disk",
        args.episodes,
        args.steps,
        args.episodes as f64 / stored,
        args.episodes as f64 / sent
    );
    let request = SampleRequest {
        batch_size: args.batch,
        max_wait_ms: 1000,
        samples_per_insert: None,
    };
    for concurrency in [1usize, 4] {
        let started = Instant::now();
        let mut batches = 0u64;
        while started.elapsed().as_secs_f64() < args.seconds {
            let calls: Vec<_> = (0..concurrency)
                .map(|_| {
                    let (client, keys, request) = (client.clone(), keys.clone(), request.clone());
                    tokio::spawn(async move {
                        tap_proto::client::sample(&client, &keys, &request, slack).await
                    })
                })
                .collect();
            for call in calls {
                match call.await?.context("sampling")? {
                    SampleReply::Batch { episodes, .. } => {
                        assert_eq!(episodes.len(), args.batch as usize);
                        batches += 1;
                    }
                    SampleReply::NotReady { reason } => return Err(anyhow!(reason)),
                }
            }
        }
        let dt = started.elapsed().as_secs_f64();
        println!(
            "sample: batches of {} episodes, {concurrency} request(s) in flight: {:.0} batches/s \
             ({:.0} episodes/s, {:.2} ms per batch, decoded and validated)",
            args.batch,
            batches as f64 / dt,
            (batches * u64::from(args.batch)) as f64 / dt,
            dt * 1e3 / batches as f64
        );
    }
    let _ = stop_tx.send(());
    server.await??;
    let _ = std::fs::remove_dir_all(&dir);
    Ok(())
}

fn tempfile_dir() -> Result<std::path::PathBuf> {
    let dir = std::env::temp_dir().join(format!("tap-bench-replay-{}", std::process::id()));
    std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    Ok(dir)
}
