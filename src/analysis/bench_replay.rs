//! `tap bench replay`: insert and sample throughput of an in-process replay over loopback zenoh,
//! with its memory bound (`--memory-mb`), episodes of any size (`--episode-kb`: the tactile
//! tasks' are 53 kB to 204 kB), and a log as large as wanted (`--gb`), sampled warm or after its
//! pages were dropped from the page cache (`--cold`).
//!
//! While the log fills it prints, at every tenth, the process's resident memory beside the
//! log's size: with the frames on disk, the resident memory stays flat while the log grows.

use crate::bench_net::percentile;
use crate::error::{AnalysisError, Result};
use clap::Args;
use std::path::PathBuf;
use std::time::{Duration, Instant};
use tap_proto::keys::RunKeys;
use tap_proto::{encode, Episode, ObsData, ReplayStats, SampleReply, SampleRequest, ZenohArgs};

/// Arguments of `tap bench replay`.
#[derive(Args, Debug)]
pub struct ReplayBenchArgs {
    /// Episodes to insert (ignored with `--gb`).
    #[arg(long, default_value_t = 20_000)]
    episodes: u64,
    /// Fill the log to this many gigabytes (10^9 bytes) instead.
    #[arg(long)]
    gb: Option<f64>,
    /// Transitions per episode.
    #[arg(long, default_value_t = 16)]
    steps: u32,
    /// Bytes per stored episode, in kB (default: CircleSquare-shaped, 2 kB at 16 steps); the
    /// glimpse grows to reach it, as a tactile sensor image would.
    #[arg(long)]
    episode_kb: Option<f64>,
    /// The replay's frame cache, in MiB (`tap replay --memory-mb`).
    #[arg(long, default_value_t = tap_run::config::DEFAULT_REPLAY_MEMORY_MB)]
    memory_mb: u64,
    /// Folder for the episode log (default: a temporary folder, removed afterwards).
    #[arg(long)]
    dir: Option<PathBuf>,
    /// Drop the log from the page cache before sampling, so misses are read from the disk.
    #[arg(long)]
    cold: bool,
    /// Episodes per sample batch.
    #[arg(long, default_value_t = 8)]
    batch: u32,
    /// Seconds of sampling per concurrency level.
    #[arg(long, default_value_t = 3.0)]
    seconds: f64,
    /// Loopback port for the in-process replay.
    #[arg(long, default_value_t = 17447)]
    port: u16,
}

/// Episode `id` of the benchmark: the fixture episode with its glimpse grown to about
/// `episode_bytes` in all.
fn episode(template: &Episode, id: u64) -> Episode {
    let mut e = template.clone();
    e.episode_id = id;
    e
}

fn template(steps: u32, episode_bytes: Option<f64>) -> Episode {
    let mut e = tap_proto::fixtures::episode("bench-actor", 0, steps);
    if let Some(bytes) = episode_bytes {
        let base = encode(&e).len() as f64;
        let per_step = ((bytes - base).max(0.0) / 4.0 / f64::from(steps + 1)).ceil() as usize;
        let side = ((per_step as f64).sqrt().ceil() as usize).max(5);
        let glimpse = &mut e.observations[0];
        glimpse.shape = vec![side as u32, side as u32, 1];
        glimpse.data = ObsData::F32(
            (0..(steps as usize + 1) * side * side)
                .map(|i| (i % 251) as f32 * 1e-2)
                .collect(),
        );
    }
    e
}

/// The process's resident memory in MiB (`/proc/self/status`).
fn resident_mib() -> f64 {
    tap_replay::server::resident_bytes().map_or(0.0, |b| b as f64 / f64::from(1 << 20))
}

/// Asks the kernel to drop the file's cached pages (clean pages only: the log is synced first).
fn drop_from_page_cache(path: &std::path::Path) -> Result<()> {
    use std::os::fd::AsRawFd;
    let file = std::fs::File::open(path).map_err(|e| AnalysisError::file("opening", path, e))?;
    file.sync_all()
        .map_err(|e| AnalysisError::file("syncing", path, e))?;
    // SAFETY: a valid descriptor for the call's duration; the advice reads or writes no memory.
    let rc = unsafe { libc::posix_fadvise(file.as_raw_fd(), 0, 0, libc::POSIX_FADV_DONTNEED) };
    if rc != 0 {
        return Err(AnalysisError::file(
            "dropping from the page cache",
            path,
            std::io::Error::from_raw_os_error(rc),
        ));
    }
    Ok(())
}

async fn stats(client: &zenoh::Session, keys: &RunKeys) -> Result<ReplayStats> {
    for _ in 0..100 {
        if let Ok(Some(s)) = tap_proto::client::stats(client, keys, Duration::from_secs(2)).await {
            return Ok(s);
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    Err(AnalysisError::Measurement(
        "the in-process replay published no stats".into(),
    ))
}

/// `tap bench replay`.
pub async fn run(args: ReplayBenchArgs) -> Result<()> {
    let temp = tempfile::tempdir_in(args.dir.clone().unwrap_or_else(std::env::temp_dir))
        .map_err(|e| AnalysisError::file("creating", &std::env::temp_dir(), e))?;
    let dir = temp.path().to_path_buf();
    let endpoint = format!("tcp/127.0.0.1:{}", args.port);
    let run = "bench";
    let keys = RunKeys::new(run).map_err(AnalysisError::RunName)?;
    let server_session = ZenohArgs::listen_on(&endpoint)
        .open(tap_proto::net::RENDEZVOUS_MODE)
        .await?;
    let config = tap_replay::server::ReplayConfig {
        run: run.into(),
        id: "bench-replay".into(),
        dir: dir.clone(),
        capacity_transitions: u64::MAX,
        memory_bytes: args.memory_mb << 20,
        rate_limiter: Default::default(),
        checkpoint_every: Duration::from_secs(3600),
        stats_every: Duration::from_millis(250),
        max_message_bytes: 64 << 20,
        seed: 0,
        sampling: tap_replay::server::Sampling::Uniform,
        shard: None,
    };
    let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
    let server = tokio::spawn(tap_replay::server::run(config, server_session, async {
        let _ = stop_rx.await;
    }));
    let client = ZenohArgs::connect_to(&endpoint)
        .open(tap_proto::net::MEMBER_MODE)
        .await?;
    let slack = Duration::from_secs(10);
    let before = stats(&client, &keys).await?;
    let idle_mib = resident_mib();

    let template = template(args.steps, args.episode_kb.map(|kb| kb * 1e3));
    let bytes = encode(&template).len() as u64;
    let episodes = match args.gb {
        Some(gb) => ((gb * 1e9) / bytes as f64).ceil() as u64,
        None => args.episodes,
    };
    println!(
        "replay bench: {episodes} episodes of {} steps, {bytes} B each ({:.2} GB), cache {} MiB, \
         log in {}",
        args.steps,
        (episodes * bytes) as f64 / 1e9,
        args.memory_mb,
        dir.display()
    );
    println!("  before the first insert: resident {idle_mib:.0} MiB");
    let publisher = client
        .declare_publisher(keys.episodes("bench-actor"))
        .congestion_control(zenoh::qos::CongestionControl::Block)
        .await
        .map_err(AnalysisError::zenoh("declaring the episode publisher"))?;
    let progress = indicatif::ProgressBar::new(episodes);
    let started = Instant::now();
    let tenth = episodes.div_ceil(10).max(1);
    let mut peak_mib: f64 = 0.0;
    for id in 0..episodes {
        // Each episode its own number: the replay stores a resent number once.
        publisher
            .put(encode(&episode(&template, id)))
            .await
            .map_err(AnalysisError::zenoh("publishing an episode"))?;
        progress.inc(1);
        if (id + 1) % tenth == 0 || id + 1 == episodes {
            let rss = resident_mib();
            peak_mib = peak_mib.max(rss);
            if let Ok(s) = stats(&client, &keys).await {
                let m = &s.storage.memory;
                // Printed whether or not the bar is drawn (it is hidden off a terminal).
                progress.suspend(|| {
                    println!(
                    "  {:>5.1}% published: log {:.2} GB, resident {rss:.0} MiB (cache {:.0} MiB, \
                     index {:.1} MiB), {:.0} episodes/s",
                    100.0 * (id + 1) as f64 / episodes as f64,
                    s.storage.log_bytes as f64 / 1e9,
                    m.cache_bytes as f64 / f64::from(1 << 20),
                    m.index_bytes as f64 / f64::from(1 << 20),
                    (id + 1) as f64 / started.elapsed().as_secs_f64()
                    )
                });
            }
        }
    }
    progress.finish_and_clear();
    let sent = started.elapsed().as_secs_f64();
    let probe = SampleRequest {
        batch_size: 1,
        max_wait_ms: 0,
        samples_per_insert: None,
        min_policy_version: None,
    };
    let expected = before.transitions_inserted + episodes * u64::from(args.steps);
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
    let s = stats(&client, &keys).await?;
    println!(
        "insert: {:.0} episodes/s stored ({:.0}/s published, {:.0} MB/s), logged to disk; \
         resident peak {peak_mib:.0} MiB, log {:.2} GB",
        episodes as f64 / stored,
        episodes as f64 / sent,
        (episodes * bytes) as f64 / stored / 1e6,
        s.storage.log_bytes as f64 / 1e9
    );
    if args.cold {
        drop_from_page_cache(&dir.join("episodes.log"))?;
        println!("  the log's pages dropped from the page cache");
    }
    let request = SampleRequest {
        batch_size: args.batch,
        max_wait_ms: 1000,
        samples_per_insert: None,
        min_policy_version: None,
    };
    for concurrency in [1usize, 4] {
        let before = stats(&client, &keys).await?.storage.memory;
        let started = Instant::now();
        let mut latencies_ms = Vec::new();
        while started.elapsed().as_secs_f64() < args.seconds {
            let calls: Vec<_> = (0..concurrency)
                .map(|_| {
                    let (client, keys, request) = (client.clone(), keys.clone(), request.clone());
                    tokio::spawn(async move {
                        let t = Instant::now();
                        let reply =
                            tap_proto::client::sample(&client, &keys, &request, slack).await;
                        (reply, t.elapsed().as_secs_f64() * 1e3)
                    })
                })
                .collect();
            for call in calls {
                let (reply, ms) = call.await?;
                match reply? {
                    SampleReply::Batch { episodes, .. } => {
                        if episodes.len() != args.batch as usize {
                            return Err(AnalysisError::Measurement(format!(
                                "a batch of {} episodes, not {}",
                                episodes.len(),
                                args.batch
                            )));
                        }
                        latencies_ms.push(ms);
                    }
                    SampleReply::NotReady { reason } => {
                        return Err(AnalysisError::Measurement(format!(
                            "the replay refused a sample: {reason}"
                        )))
                    }
                }
            }
        }
        let dt = started.elapsed().as_secs_f64();
        // Let the stats catch up with the last batch.
        tokio::time::sleep(Duration::from_millis(300)).await;
        let after = stats(&client, &keys).await?.storage.memory;
        let (hits, misses) = (
            after.cache_hits - before.cache_hits,
            after.cache_misses - before.cache_misses,
        );
        latencies_ms.sort_by(f64::total_cmp);
        let batches = latencies_ms.len() as u64;
        println!(
            "sample: batches of {} episodes, {concurrency} in flight: {:.0} batches/s ({:.0} \
             episodes/s, {:.0} MB/s, decoded and validated), p50 {:.2} ms, p99 {:.2} ms; cache \
             hit rate {:.1}% ({:.0} MB read from the log); resident {:.0} MiB",
            args.batch,
            batches as f64 / dt,
            (batches * u64::from(args.batch)) as f64 / dt,
            (batches * u64::from(args.batch) * bytes) as f64 / dt / 1e6,
            percentile(&latencies_ms, 0.5),
            percentile(&latencies_ms, 0.99),
            100.0 * hits as f64 / (hits + misses).max(1) as f64,
            (after.log_read_bytes - before.log_read_bytes) as f64 / 1e6,
            resident_mib()
        );
    }
    let _ = stop_tx.send(());
    server.await??;
    Ok(())
}
