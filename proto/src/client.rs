//! Client calls on the replay's queryables, shared by the learner, `tap stats` and the benchmarks.

use crate::codec::{decode, encode, Reject, MAX_MESSAGE_BYTES};
use crate::keys::RunKeys;
use crate::messages::{ReplayStats, SampleReply, SampleRequest};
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

/// Asks the replay for a batch; waits up to `request.max_wait_ms` for the rate limiter, plus
/// `slack` for the round trip.
pub async fn sample(
    session: &zenoh::Session,
    keys: &RunKeys,
    request: &SampleRequest,
    slack: Duration,
) -> Result<SampleReply, ClientError> {
    let key = keys.sample();
    let replies = session
        .get(&key)
        .payload(encode(request))
        .congestion_control(CongestionControl::Block)
        .timeout(Duration::from_millis(u64::from(request.max_wait_ms)) + slack)
        .await
        .map_err(|e| ClientError::Zenoh(e.to_string()))?;
    match replies.recv_async().await {
        Ok(reply) => match reply.result() {
            Ok(sample) => Ok(decode(&sample.payload().to_bytes(), MAX_MESSAGE_BYTES)?),
            Err(err) => Err(ClientError::Refused(
                String::from_utf8_lossy(&err.payload().to_bytes()).into_owned(),
            )),
        },
        Err(_) => Err(ClientError::NoReply(key)),
    }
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
