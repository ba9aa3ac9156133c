//! Client calls on the replay's queryables, shared by the learner, `tap stats` and the benchmarks.

use crate::codec::{decode, encode, Reject, WireMessage, MAX_MESSAGE_BYTES};
use crate::keys::RunKeys;
use crate::messages::{
    AckReply, AckRequest, AdmitReply, AdmitRequest, ReplayStats, SampleReply, SampleRequest,
};
use std::time::Duration;
use zenoh::qos::CongestionControl;

/// Why a call on the replay failed.
#[derive(Debug, thiserror::Error)]
pub enum ClientError {
    /// zenoh refused or failed the query.
    #[error("zenoh: {0}")]
    Zenoh(String),
    /// No replay answered within the timeout.
    #[error("no replay answered on `{0}`")]
    NoReply(String),
    /// The replay answered with an error (it rejected the request).
    #[error("the replay refused the request: {0}")]
    Refused(String),
    /// The answer was not a valid message.
    #[error("invalid reply: {0}")]
    Invalid(String),
}

impl From<Reject> for ClientError {
    fn from(r: Reject) -> Self {
        ClientError::Invalid(r.to_string())
    }
}

/// One query with a binary request; the first reply, decoded.
async fn query<Req: WireMessage, Rep: WireMessage>(
    session: &zenoh::Session,
    key: String,
    request: &Req,
    timeout: Duration,
    reply_limit: usize,
) -> Result<Rep, ClientError> {
    let replies = session
        .get(&key)
        .payload(encode(request))
        .congestion_control(CongestionControl::Block)
        .timeout(timeout)
        .await
        .map_err(|e| ClientError::Zenoh(e.to_string()))?;
    match replies.recv_async().await {
        Ok(reply) => match reply.result() {
            Ok(sample) => Ok(decode(&sample.payload().to_bytes(), reply_limit)?),
            Err(err) => Err(ClientError::Refused(
                String::from_utf8_lossy(&err.payload().to_bytes()).into_owned(),
            )),
        },
        Err(_) => Err(ClientError::NoReply(key)),
    }
}

/// The runs whose replay servers are alive now (their liveliness tokens), sorted.
pub async fn live_runs(
    session: &zenoh::Session,
    timeout: Duration,
) -> Result<Vec<String>, ClientError> {
    let replies = session
        .liveliness()
        .get(crate::keys::LIVE_REPLAYS)
        .timeout(timeout)
        .await
        .map_err(|e| ClientError::Zenoh(e.to_string()))?;
    let mut runs = std::collections::BTreeSet::new();
    while let Ok(reply) = replies.recv_async().await {
        if let Ok(sample) = reply.result() {
            if let Some(run) = crate::keys::run_of(sample.key_expr().as_str()) {
                runs.insert(run.to_owned());
            }
        }
    }
    Ok(runs.into_iter().collect())
}

/// Asks the replay for a batch; waits up to `request.max_wait_ms` for the rate limiter, plus
/// `slack` for the round trip.
pub async fn sample(
    session: &zenoh::Session,
    keys: &RunKeys,
    request: &SampleRequest,
    slack: Duration,
) -> Result<SampleReply, ClientError> {
    let timeout = Duration::from_millis(u64::from(request.max_wait_ms)) + slack;
    query(session, keys.sample(), request, timeout, MAX_MESSAGE_BYTES).await
}

/// Asks the replay for permission to insert `request.episodes` episodes; waits up to
/// `request.max_wait_ms` for room, plus `slack` for the round trip.
pub async fn admit(
    session: &zenoh::Session,
    keys: &RunKeys,
    request: &AdmitRequest,
    slack: Duration,
) -> Result<AdmitReply, ClientError> {
    let timeout = Duration::from_millis(u64::from(request.max_wait_ms)) + slack;
    query(session, keys.admit(), request, timeout, 1 << 16).await
}

/// Asks the replay how many of an actor process's episodes it has received.
pub async fn acknowledged(
    session: &zenoh::Session,
    keys: &RunKeys,
    request: &AckRequest,
    timeout: Duration,
) -> Result<AckReply, ClientError> {
    query(session, keys.ack(), request, timeout, 1 << 16).await
}

/// The replay's latest stats snapshot (`None` if it has published none yet).
pub async fn stats(
    session: &zenoh::Session,
    keys: &RunKeys,
    timeout: Duration,
) -> Result<Option<ReplayStats>, ClientError> {
    let key = keys.stats();
    let replies = session
        .get(&key)
        .timeout(timeout)
        .await
        .map_err(|e| ClientError::Zenoh(e.to_string()))?;
    match replies.recv_async().await {
        Ok(reply) => match reply.result() {
            Ok(sample) => {
                let bytes = sample.payload().to_bytes();
                if bytes.is_empty() {
                    return Ok(None);
                }
                serde_json::from_slice(&bytes)
                    .map(Some)
                    .map_err(|e| ClientError::Invalid(e.to_string()))
            }
            Err(err) => Err(ClientError::Refused(
                String::from_utf8_lossy(&err.payload().to_bytes()).into_owned(),
            )),
        },
        Err(_) => Err(ClientError::NoReply(key)),
    }
}

/// The latest stats of every replay of the run: the whole replay's, or each shard's of a
/// sharded one (the first answer names how many shards there are; each is then asked on its own
/// key), with the key each answered on. Shards that do not answer are left out.
pub async fn stats_all(
    session: &zenoh::Session,
    keys: &RunKeys,
    timeout: Duration,
) -> Result<Vec<(String, ReplayStats)>, ClientError> {
    let replies = session
        .get(keys.stats_all())
        .timeout(timeout)
        .await
        .map_err(|e| ClientError::Zenoh(e.to_string()))?;
    let mut first = None;
    while let Ok(reply) = replies.recv_async().await {
        if let Ok(sample) = reply.result() {
            if let Ok(stats) = serde_json::from_slice::<ReplayStats>(&sample.payload().to_bytes()) {
                first = Some((sample.key_expr().as_str().to_owned(), stats));
                break;
            }
        }
    }
    let Some((key, stats)) = first else {
        return Ok(Vec::new());
    };
    let count = stats
        .shard
        .as_deref()
        .and_then(|s| s.parse::<crate::keys::Shard>().ok())
        .map_or(1, |s| s.count());
    if count == 1 {
        return Ok(vec![(key, stats)]);
    }
    let shards = crate::keys::Shard::all(count).map_err(ClientError::Invalid)?;
    let asks = shards.iter().map(|&shard| {
        let keys = keys.with_shard(shard);
        async move { (keys.stats(), self::stats(session, &keys, timeout).await) }
    });
    Ok(futures::future::join_all(asks)
        .await
        .into_iter()
        .filter_map(|(key, answer)| Some((key, answer.ok()??)))
        .collect())
}

/// Samples a replay split into shards in proportion to the episodes each stores, so that a
/// batch is uniform over all of them; with one shard, it is [`sample`].
///
/// The shards' sizes come from their stats, refreshed every second. A shard that does not
/// answer counts as empty until it answers again, so a dead shard stops only its share. A batch
/// whose shards do not all answer keeps what came (the shards counted it as sampled) and the
/// next call asks only for the rest.
pub struct ShardedSampler {
    shards: Vec<ShardView>,
    rng: rand_pcg::Pcg64,
    refreshed: Option<std::time::Instant>,
    carried: Vec<crate::Episode>,
}

struct ShardView {
    keys: RunKeys,
    stored: u64,
    transitions_inserted: u64,
}

/// How often [`ShardedSampler`] asks the shards how many episodes they hold.
const SHARD_SIZES_EVERY: Duration = Duration::from_secs(1);

impl ShardedSampler {
    /// A sampler over the `count` shards of `keys`'s run, drawing with `seed`.
    pub fn new(keys: &RunKeys, count: u32, seed: u64) -> Result<Self, String> {
        let shards = crate::keys::Shard::all(count)?
            .into_iter()
            .map(|shard| ShardView {
                keys: keys.with_shard(shard),
                stored: 0,
                transitions_inserted: 0,
            })
            .collect();
        Ok(Self {
            shards,
            rng: rand_pcg::Pcg64::new(0x5a4d_0001 ^ u128::from(seed), 0xa02b),
            refreshed: None,
            carried: Vec::new(),
        })
    }

    /// Episodes each shard held at the last refresh (0: empty or not answering).
    pub fn sizes(&self) -> Vec<u64> {
        self.shards.iter().map(|s| s.stored).collect()
    }

    async fn refresh(&mut self, session: &zenoh::Session) {
        let asks = self
            .shards
            .iter()
            .map(|shard| stats(session, &shard.keys, Duration::from_millis(500)));
        let answers = futures::future::join_all(asks).await;
        for (shard, answer) in self.shards.iter_mut().zip(answers) {
            match answer {
                Ok(Some(s)) => {
                    shard.stored = s.episodes_stored;
                    shard.transitions_inserted =
                        shard.transitions_inserted.max(s.transitions_inserted);
                }
                _ => shard.stored = 0,
            }
        }
        self.refreshed = Some(std::time::Instant::now());
    }

    /// One batch of `request.batch_size` episodes drawn across the shards (see the type's
    /// documentation); `transitions_inserted` is the sum over the shards.
    pub async fn sample(
        &mut self,
        session: &zenoh::Session,
        request: &SampleRequest,
        slack: Duration,
    ) -> Result<SampleReply, ClientError> {
        if self.shards.len() == 1 {
            return sample(session, &self.shards[0].keys, request, slack).await;
        }
        if self
            .refreshed
            .is_none_or(|at| at.elapsed() >= SHARD_SIZES_EVERY)
        {
            self.refresh(session).await;
        }
        let want = (request.batch_size as usize).saturating_sub(self.carried.len());
        let sizes = self.sizes();
        let total: u64 = sizes.iter().sum();
        if total == 0 {
            // Nothing known to sample: wait as a single replay would, then say why.
            tokio::time::sleep(Duration::from_millis(
                u64::from(request.max_wait_ms).min(1000),
            ))
            .await;
            self.refreshed = None;
            return Ok(SampleReply::NotReady {
                reason: format!("no shard of {} holds episodes", self.shards.len()),
            });
        }
        // Each episode of the batch from shard i with probability stored_i / total.
        let mut counts = vec![0u32; self.shards.len()];
        for _ in 0..want {
            let mut pick = rand::Rng::gen_range(&mut self.rng, 0..total);
            for (i, &size) in sizes.iter().enumerate() {
                if pick < size {
                    counts[i] += 1;
                    break;
                }
                pick -= size;
            }
        }
        let asks = self
            .shards
            .iter()
            .zip(&counts)
            .filter(|(_, &n)| n > 0)
            .map(|(shard, &n)| {
                let request = SampleRequest {
                    batch_size: n,
                    ..request.clone()
                };
                let keys = shard.keys.clone();
                async move { sample(session, &keys, &request, slack).await }
            });
        let asked: Vec<usize> = (0..self.shards.len()).filter(|&i| counts[i] > 0).collect();
        let answers = futures::future::join_all(asks).await;
        let mut missing = Vec::new();
        for (i, answer) in asked.into_iter().zip(answers) {
            match answer {
                Ok(SampleReply::Batch {
                    episodes,
                    transitions_inserted,
                }) => {
                    let shard = &mut self.shards[i];
                    shard.transitions_inserted =
                        shard.transitions_inserted.max(transitions_inserted);
                    self.carried.extend(episodes);
                }
                Ok(SampleReply::NotReady { reason }) => {
                    missing.push(format!("shard {i}: {reason}"));
                }
                Err(e) => {
                    // Not answering: empty until a refresh finds it again.
                    self.shards[i].stored = 0;
                    missing.push(format!("shard {i}: {e}"));
                }
            }
        }
        if self.carried.len() < request.batch_size as usize {
            return Ok(SampleReply::NotReady {
                reason: missing.join("; "),
            });
        }
        Ok(SampleReply::Batch {
            episodes: std::mem::take(&mut self.carried),
            transitions_inserted: self.shards.iter().map(|s| s.transitions_inserted).sum(),
        })
    }
}
