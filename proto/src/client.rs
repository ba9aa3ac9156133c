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
