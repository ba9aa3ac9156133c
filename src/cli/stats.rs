//! `tap stats`: the replay's statistics, from its stats topic.

use anyhow::{anyhow, bail, Context, Result};
use clap::Args;
use std::io::{IsTerminal, Write};
use std::time::{Duration, SystemTime, UNIX_EPOCH};
use tap_proto::keys::RunKeys;
use tap_proto::{ReplayStats, ZenohArgs};

/// Arguments of `tap stats`.
#[derive(Args, Debug)]
pub struct StatsArgs {
    #[command(flatten)]
    zenoh: ZenohArgs,
    /// Run name (default: the run of `--config`, else the run of the one live replay).
    #[arg(long)]
    run: Option<String>,
    /// With `--config`: show its run.
    #[command(flatten)]
    config: tap_run::config_args::OptionalConfigArgs,
    /// Print one snapshot and exit.
    #[arg(long)]
    once: bool,
    /// Print JSON (one object per line) instead of a table.
    #[arg(long)]
    json: bool,
    /// Give up after this many seconds without stats.
    #[arg(long, default_value_t = 10.0)]
    timeout: f64,
}

pub async fn run(args: StatsArgs) -> Result<()> {
    let named = match (&args.run, args.config.load()?) {
        (Some(run), _) => Some(run.clone()),
        (None, Some(config)) => Some(config.run.name),
        (None, None) => None,
    };
    let mut zenoh = args.zenoh.or_local_default();
    let timeout = Duration::from_secs_f64(args.timeout.max(0.1));
    // A client's open waits for its router; give up when the user said.
    zenoh
        .cfg
        .push(format!("connect/timeout_ms:{}", timeout.as_millis()));
    zenoh.cfg.push("connect/exit_on_failure:true".into());
    let session = super::open_session(&zenoh, tap_proto::net::MEMBER_MODE, "stats")
        .await
        .map_err(|e| {
            anyhow!(
                "no stats: nothing answers at {:?} within {:.1} s (is `tap replay` running?): \
                 {e:#}",
                zenoh.connect,
                timeout.as_secs_f64(),
            )
        })?;
    let run = match named {
        Some(run) => run,
        None => the_live_run(&session, timeout, &zenoh.connect).await?,
    };
    let keys = RunKeys::new(&run).map_err(|e| anyhow!(e))?;
    let observer_id = format!("stats-{}", std::process::id());
    let _token = session
        .liveliness()
        .declare_token(keys.alive(tap_proto::keys::Role::Observer, &observer_id))
        .await
        .map_err(|e| anyhow!("declaring the liveliness token: {e}"))?;
    // Every replay of the run: the whole one, or each of its shards, shown summed.
    let subscriber = session
        .declare_subscriber(keys.stats_all())
        .await
        .map_err(|e| anyhow!("subscribing to {}: {e}", keys.stats_all()))?;
    let deadline = tokio::time::Instant::now() + timeout;
    let mut latest = std::collections::BTreeMap::new();
    // The latest snapshots answer a `get`; retry while the connection comes up.
    while latest.is_empty() && tokio::time::Instant::now() < deadline {
        match tap_proto::client::stats_all(&session, &keys, Duration::from_secs(1)).await {
            Ok(all) if !all.is_empty() => latest.extend(all),
            Ok(_) => tokio::time::sleep(Duration::from_millis(200)).await,
            Err(e) => return Err(anyhow!("{}: {e}", keys.stats_all())),
        }
    }
    let mut fresh = !latest.is_empty();
    let mut shown_at: Option<tokio::time::Instant> = None;
    loop {
        if !fresh {
            match tokio::time::timeout(timeout, subscriber.recv_async()).await {
                // Anyone who may publish on the topic can put junk there: skip it, keep
                // watching.
                Ok(Ok(sample)) => match parse(&sample.payload().to_bytes()) {
                    Ok(stats) => {
                        latest.insert(sample.key_expr().as_str().to_owned(), stats);
                    }
                    Err(e) => {
                        tracing::warn!(topic = %sample.key_expr(), "skipping a message: {e:#}");
                        continue;
                    }
                },
                Ok(Err(e)) => bail!("stats subscription closed: {e}"),
                Err(_) => bail!(
                    "no stats from a replay of run `{}` within {:.1} s (is `tap replay --run {}` \
                     running and reachable at {:?}?)",
                    run,
                    timeout.as_secs_f64(),
                    run,
                    zenoh.connect
                ),
            }
            // Shards publish several times a second each: show at most twice a second.
            if shown_at.is_some_and(|t| t.elapsed() < Duration::from_millis(500)) {
                continue;
            }
        }
        fresh = false;
        shown_at = Some(tokio::time::Instant::now());
        let parts: Vec<ReplayStats> = latest.values().cloned().collect();
        let stats = ReplayStats::sum(&parts);
        let mut out = std::io::stdout().lock();
        if args.json {
            writeln!(out, "{}", serde_json::to_string(&stats)?)?;
        } else {
            if !args.once && std::io::stdout().is_terminal() {
                write!(out, "\x1b[2J\x1b[H")?;
            }
            if parts.len() > 1 || parts.iter().any(|p| p.shard.is_some()) {
                write!(out, "{}", render_shards(&parts))?;
            }
            write!(out, "{}", render_table(&stats))?;
        }
        out.flush()?;
        if args.once {
            break;
        }
    }
    let _ = session.close().await;
    Ok(())
}

/// The run of the one replay alive behind `session`, looked for until `timeout`; an error that
/// names the runs when there are several, or says that none is live.
async fn the_live_run(
    session: &zenoh::Session,
    timeout: Duration,
    endpoints: &[String],
) -> Result<String> {
    let deadline = tokio::time::Instant::now() + timeout;
    loop {
        let runs = tap_proto::client::live_runs(session, Duration::from_secs(1))
            .await
            .map_err(|e| anyhow!("looking for live replays: {e}"))?;
        match runs.as_slice() {
            [run] => return Ok(run.clone()),
            [] if tokio::time::Instant::now() < deadline => {
                tokio::time::sleep(Duration::from_millis(200)).await
            }
            [] => bail!(
                "no replay is live at {endpoints:?} within {:.1} s (name a run with --run)",
                timeout.as_secs_f64()
            ),
            several => bail!(
                "replays of {} runs are live ({}): name one with --run",
                several.len(),
                several.join(", ")
            ),
        }
    }
}

fn parse(bytes: &[u8]) -> Result<ReplayStats> {
    serde_json::from_slice(bytes).context("the stats topic carried something that is not stats")
}

fn age(unix_ms: u64) -> String {
    if unix_ms == 0 {
        return "-".into();
    }
    let now = SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_millis() as u64)
        .unwrap_or(0);
    format!("{:.1}s ago", now.saturating_sub(unix_ms) as f64 / 1000.0)
}

/// One line per shard, above the table of their sum.
fn render_shards(parts: &[ReplayStats]) -> String {
    let mut t = format!(
        "{:<10} {:>10} {:>12} {:>12} {:>10} {:>9}\n",
        "shard", "stored", "inserted", "sampled", "inserts/s", "actors"
    );
    for s in parts {
        t.push_str(&format!(
            "{:<10} {:>10} {:>12} {:>12} {:>10.1} {:>9}\n",
            s.shard.as_deref().unwrap_or("whole"),
            s.episodes_stored,
            s.episodes_inserted,
            s.episodes_sampled,
            s.inserts_per_s,
            s.actors.len()
        ));
    }
    t.push('\n');
    t
}

/// The stats as a human-readable table.
pub fn render_table(s: &ReplayStats) -> String {
    let l = &s.rate_limiter;
    let mut t = String::new();
    let mut line = |k: &str, v: String| t.push_str(&format!("{k:<24} {v}\n"));
    line("run", format!("{} (up {:.0} s)", s.run, s.uptime_s));
    if let Some(shards) = &s.shard {
        line("shards", shards.clone());
    }
    line(
        "stored",
        format!(
            "{} episodes, {} / {} transitions",
            s.episodes_stored, s.transitions_stored, s.capacity_transitions
        ),
    );
    line(
        "inserted (all time)",
        format!(
            "{} episodes, {} transitions, {} evicted",
            s.episodes_inserted, s.transitions_inserted, s.episodes_evicted
        ),
    );
    line(
        "sampled (all time)",
        format!(
            "{} episodes in {} batches",
            s.episodes_sampled, s.sample_batches
        ),
    );
    let sampling = match s.sampling.as_str() {
        "fifo" => format!(
            "fifo: each episode once, current policy only ({} discarded as stale)",
            s.episodes_discarded_stale
        ),
        "" => "uniform".to_string(),
        other => format!("{other}: with replacement"),
    };
    line("sampling", sampling);
    line("inserts/s", format!("{:.1} episodes", s.inserts_per_s));
    line("samples/s", format!("{:.1} episodes", s.samples_per_s));
    let ratio = l
        .samples_per_insert
        .map_or("none (min size only)".to_string(), |r| format!("{r:.2}"));
    line(
        "rate limiter",
        format!(
            "samples/insert {ratio}, min size {}, error buffer {:.1}, diff {:.1}",
            l.min_size_to_sample, l.error_buffer, l.diff
        ),
    );
    line(
        "",
        format!(
            "can sample: {}, can insert: {}, waiting samplers: {}",
            l.can_sample, l.can_insert, l.waiting_samplers
        ),
    );
    let rejected = if s.rejected.is_empty() {
        "0".to_string()
    } else {
        let reasons: Vec<_> = s.rejected.iter().map(|(k, v)| format!("{k} {v}")).collect();
        format!("{} ({})", s.rejected_total, reasons.join(", "))
    };
    line("rejected messages", rejected);
    let (gaps, duplicates) = s
        .actors
        .values()
        .fold((0, 0), |(g, d), a| (g + a.seq_gaps, d + a.duplicates));
    line(
        "delivery",
        format!(
            "{gaps} episodes missing from actors' sequences, {duplicates} resends dropped, \
             {} the disk refused",
            s.insert_failures
        ),
    );
    line(
        "storage",
        format!(
            "{} ({} bytes, {} restored, checkpoint {})",
            s.storage.dir,
            s.storage.log_bytes,
            s.storage.restored_episodes,
            age(s.storage.last_checkpoint_unix_ms)
        ),
    );
    let m = &s.storage.memory;
    let mib = |b: u64| b as f64 / (1u64 << 20) as f64;
    line(
        "memory",
        format!(
            "cache {:.1} of {:.1} MiB ({} episodes), index {:.1} MiB, resident {:.1} MiB",
            mib(m.cache_bytes),
            mib(m.cache_limit_bytes),
            m.cache_episodes,
            mib(m.index_bytes),
            mib(m.resident_bytes)
        ),
    );
    line(
        "cache hit rate",
        format!(
            "{:.1}% ({} hits, {} read from the log, {:.1} MiB)",
            100.0 * m.hit_rate(),
            m.cache_hits,
            m.cache_misses,
            mib(m.log_read_bytes)
        ),
    );
    t.push_str(&format!(
        "\n{:<32} {:>6} {:>10} {:>12} {:>8} {:>12} {:>6} {:>6}\n",
        "actor", "alive", "episodes", "transitions", "policy", "last insert", "gaps", "dups"
    ));
    for (id, a) in &s.actors {
        t.push_str(&format!(
            "{:<32} {:>6} {:>10} {:>12} {:>8} {:>12} {:>6} {:>6}\n",
            id,
            if a.alive { "yes" } else { "no" },
            a.episodes,
            a.transitions,
            a.last_policy_version,
            age(a.last_insert_unix_ms),
            a.seq_gaps,
            a.duplicates
        ));
    }
    t
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_table_rounds_its_rates() {
        let mut stats = ReplayStats::default();
        stats.rate_limiter.samples_per_insert = Some(69.628_586_666_666_66);
        stats.rate_limiter.error_buffer = 1_234.567_89;
        stats.inserts_per_s = 37.619_123;
        let table = render_table(&stats);
        assert!(table.contains("samples/insert 69.63,"), "{table}");
        assert!(table.contains("error buffer 1234.6,"), "{table}");
        assert!(table.contains("37.6 episodes"), "{table}");
        stats.actors.insert(
            "a1".into(),
            tap_proto::ActorStats {
                seq_gaps: 3,
                duplicates: 5,
                ..Default::default()
            },
        );
        let table = render_table(&stats);
        assert!(table.contains("3 episodes missing"), "{table}");
        assert!(table.contains("5 resends dropped"), "{table}");
        assert!(
            !table.contains("69.6285") && !table.contains("37.619"),
            "{table}"
        );
    }
}
