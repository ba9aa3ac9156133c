//! The tap wire: everything two tap processes must agree on, and nothing else.
//!
//! This crate provides the message types every role exchanges, their binary encoding, the zenoh
//! key expressions they travel on, the validation of whatever arrives, and the set-up of zenoh
//! sessions from command-line arguments. Every process depends on it; it depends on no ML crate.
//!
//! # Layout
//! - [`messages`]: [`Episode`], [`Weights`], [`SampleRequest`] / [`SampleReply`], [`ReplayStats`].
//! - [`codec`]: framing (magic, message kind, protocol version) + bincode body, with a size limit,
//!   and [`Reject`], the counted reason a message was refused.
//! - [`validate`]: shape, range and finiteness checks of decoded messages.
//! - [`keys`]: the key expressions, all under `tap/<run>/`.
//! - [`client`]: calls on the replay's queryables (sampling, stats).
//! - [`net`]: [`ZenohArgs`], shared by every `tap` subcommand, and session opening.
//!
//! # Design
//! Binary messages carry a 6-byte header (`TAP`, a kind byte, a little-endian u16 protocol
//! version) in front of the bincode body, so a receiver can reject a wrong version or a message
//! on the wrong topic before it tries to decode the body. The stats are JSON instead, so that any
//! zenoh client can read them without this crate.
#![deny(missing_docs)]

pub mod client;
pub mod codec;
#[cfg(feature = "fixtures")]
pub mod fixtures;
pub mod keys;
pub mod messages;
pub mod net;
pub mod run_dir;
pub mod validate;

pub use codec::{
    decode, encode, encode_sample_batch, Reject, RejectCounter, WireMessage, MAX_MESSAGE_BYTES,
};
pub use messages::*;
pub use net::ZenohArgs;
pub use run_dir::RunDir;

/// The protocol version every binary message carries. Bump it on any change of a message's
/// layout; receivers reject other versions.
pub const PROTOCOL_VERSION: u16 = 4;
