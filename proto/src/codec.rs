//! Framing and encoding of binary messages, and the reasons a message is rejected.
//!
//! # Format
//! ```text
//! 'T' 'A' 'P' <kind: u8> <protocol version: u16 LE> <bincode 2 body (standard config)>
//! ```
//! [`decode`] checks, in this order: the size limit, the magic, the kind, the version, the body,
//! and then the message's own [`WireMessage::validate`] rules. Each failure is a [`Reject`] with a
//! stable label, counted by a [`RejectCounter`]; nothing panics on bad input.

use crate::PROTOCOL_VERSION;
use serde::{de::DeserializeOwned, Serialize};
use std::collections::BTreeMap;
use std::fmt;

/// Upper bound on any binary message (weights included). Receivers may configure less.
pub const MAX_MESSAGE_BYTES: usize = 256 << 20;

const MAGIC: [u8; 3] = *b"TAP";
const HEADER_BYTES: usize = 6;

/// A message type that travels in a frame.
pub trait WireMessage: Serialize + DeserializeOwned {
    /// The kind byte that tells this message from the others.
    const KIND: u8;
    /// Checks the layout rules bincode cannot express (lengths, ranges, finiteness).
    fn validate(&self) -> Result<(), String>;
}

/// Why an incoming message was refused.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Reject {
    /// Larger than the receiver's limit.
    Oversize {
        /// Payload size.
        bytes: usize,
        /// The receiver's limit.
        limit: usize,
    },
    /// Does not start with the tap header (too short or wrong magic).
    NotTap,
    /// A tap message of another kind than this topic carries.
    WrongKind {
        /// Kind found.
        got: u8,
        /// Kind expected.
        expected: u8,
    },
    /// Another protocol version.
    WrongVersion {
        /// Version found.
        got: u16,
    },
    /// The body does not decode.
    Malformed(String),
    /// The body decodes but breaks a layout rule.
    Invalid(String),
}

impl Reject {
    /// Stable short label, used as the counter key in stats.
    pub fn label(&self) -> &'static str {
        match self {
            Reject::Oversize { .. } => "oversize",
            Reject::NotTap => "not_tap",
            Reject::WrongKind { .. } => "wrong_kind",
            Reject::WrongVersion { .. } => "wrong_version",
            Reject::Malformed(_) => "malformed",
            Reject::Invalid(_) => "invalid",
        }
    }
}

impl fmt::Display for Reject {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Reject::Oversize { bytes, limit } => {
                write!(f, "message of {bytes} bytes exceeds the limit of {limit}")
            }
            Reject::NotTap => write!(f, "not a tap message (missing header)"),
            Reject::WrongKind { got, expected } => {
                write!(f, "message kind {got} where kind {expected} was expected")
            }
            Reject::WrongVersion { got } => write!(
                f,
                "protocol version {got}, this process speaks {PROTOCOL_VERSION}"
            ),
            Reject::Malformed(e) => write!(f, "malformed body: {e}"),
            Reject::Invalid(e) => write!(f, "invalid content: {e}"),
        }
    }
}

impl std::error::Error for Reject {}

/// Encodes a message into a frame.
pub fn encode<M: WireMessage>(message: &M) -> Vec<u8> {
    let mut out = Vec::with_capacity(256);
    out.extend_from_slice(&MAGIC);
    out.push(M::KIND);
    out.extend_from_slice(&PROTOCOL_VERSION.to_le_bytes());
    // Serialising plain data into a Vec cannot fail.
    bincode::serde::encode_into_std_write(message, &mut out, bincode::config::standard())
        .expect("bincode encoding into a Vec");
    out
}

/// Decodes and validates a frame of message type `M`, refusing payloads above `limit` bytes.
pub fn decode<M: WireMessage>(payload: &[u8], limit: usize) -> Result<M, Reject> {
    if payload.len() > limit {
        return Err(Reject::Oversize {
            bytes: payload.len(),
            limit,
        });
    }
    if payload.len() < HEADER_BYTES || payload[..3] != MAGIC {
        return Err(Reject::NotTap);
    }
    if payload[3] != M::KIND {
        return Err(Reject::WrongKind {
            got: payload[3],
            expected: M::KIND,
        });
    }
    let version = u16::from_le_bytes([payload[4], payload[5]]);
    if version != PROTOCOL_VERSION {
        return Err(Reject::WrongVersion { got: version });
    }
    // The size limit also bounds what bincode may allocate for a lying length prefix.
    let config = bincode::config::standard().with_limit::<MAX_MESSAGE_BYTES>();
    let (message, used): (M, usize) =
        bincode::serde::decode_from_slice(&payload[HEADER_BYTES..], config)
            .map_err(|e| Reject::Malformed(e.to_string()))?;
    if used != payload.len() - HEADER_BYTES {
        return Err(Reject::Malformed(format!(
            "{} trailing bytes after the body",
            payload.len() - HEADER_BYTES - used
        )));
    }
    message.validate().map_err(Reject::Invalid)?;
    Ok(message)
}

/// Counts rejected messages by reason.
#[derive(Clone, Debug, Default)]
pub struct RejectCounter {
    counts: BTreeMap<String, u64>,
}

impl RejectCounter {
    /// Counts one rejection and logs it with where it came from.
    pub fn record(&mut self, topic: &str, reject: &Reject) {
        tracing::warn!(topic, reason = reject.label(), "rejected message: {reject}");
        *self.counts.entry(reject.label().to_owned()).or_default() += 1;
    }

    /// Counts by label.
    pub fn counts(&self) -> &BTreeMap<String, u64> {
        &self.counts
    }

    /// All rejections.
    pub fn total(&self) -> u64 {
        self.counts.values().sum()
    }
}

/// Encodes a [`crate::SampleReply::Batch`] from episodes that are already encoded frames, without
/// decoding or copying them into `Episode` values first. The bytes are exactly what [`encode`]
/// makes of the same reply (bincode writes an enum as its variant index, then its fields; a
/// `Vec` as its length, then its elements).
pub fn encode_sample_batch(episode_frames: &[&[u8]], transitions_inserted: u64) -> Vec<u8> {
    let config = bincode::config::standard();
    let size: usize = episode_frames.iter().map(|f| f.len()).sum();
    let mut out = Vec::with_capacity(size + 32);
    out.extend_from_slice(&MAGIC);
    out.push(<crate::SampleReply as WireMessage>::KIND);
    out.extend_from_slice(&PROTOCOL_VERSION.to_le_bytes());
    let push = |out: &mut Vec<u8>, v: u64| {
        bincode::encode_into_std_write(v, out, config).expect("bincode encoding into a Vec");
    };
    push(&mut out, 0); // variant `Batch`
    push(&mut out, episode_frames.len() as u64);
    for frame in episode_frames {
        debug_assert!(
            frame.len() >= HEADER_BYTES && frame[3] == <crate::Episode as WireMessage>::KIND
        );
        out.extend_from_slice(&frame[HEADER_BYTES..]);
    }
    push(&mut out, transitions_inserted);
    out
}
