//! Every message type's decoder on arbitrary bytes: it must return a message or a `Reject`,
//! never panic, loop or allocate beyond the limit; what it accepts must be valid, re-encode,
//! and decode again to the same message.
//!
//! Half of the inputs are taken as they are (the header checks); the other half get a valid
//! header for one message kind in front, so the fuzzer spends its time in the bodies and the
//! validation rules instead of rediscovering the magic bytes.
#![no_main]

use libfuzzer_sys::fuzz_target;
use tap_proto::{
    decode, encode, AckReply, AckRequest, AdmitReply, AdmitRequest, Episode, SampleReply, SampleRequest, Weights,
    WireMessage, PROTOCOL_VERSION,
};

/// The replay's default limit is 64 MiB; a smaller one keeps the fuzzer's inputs exploring.
const LIMIT: usize = 1 << 20;

fn roundtrip<M: WireMessage + PartialEq + std::fmt::Debug>(data: &[u8]) {
    if let Ok(message) = decode::<M>(data, LIMIT) {
        let again = decode::<M>(&encode(&message), usize::MAX)
            .expect("an accepted message re-encodes to a valid frame");
        assert_eq!(again, message);
    }
}

fn framed<M: WireMessage>(body: &[u8]) -> Vec<u8> {
    let mut frame = b"TAP".to_vec();
    frame.push(M::KIND);
    frame.extend_from_slice(&PROTOCOL_VERSION.to_le_bytes());
    frame.extend_from_slice(body);
    frame
}

fuzz_target!(|data: &[u8]| {
    match data.split_first() {
        Some((mode, rest)) if mode % 2 == 1 => match mode / 2 % 8 {
            0 => roundtrip::<Episode>(&framed::<Episode>(rest)),
            1 => roundtrip::<Weights>(&framed::<Weights>(rest)),
            2 => roundtrip::<SampleRequest>(&framed::<SampleRequest>(rest)),
            3 => roundtrip::<SampleReply>(&framed::<SampleReply>(rest)),
            4 => roundtrip::<AdmitRequest>(&framed::<AdmitRequest>(rest)),
            5 => roundtrip::<AdmitReply>(&framed::<AdmitReply>(rest)),
            6 => roundtrip::<AckRequest>(&framed::<AckRequest>(rest)),
            _ => roundtrip::<AckReply>(&framed::<AckReply>(rest)),
        },
        _ => {
            roundtrip::<Episode>(data);
            roundtrip::<Weights>(data);
            roundtrip::<SampleRequest>(data);
            roundtrip::<SampleReply>(data);
            roundtrip::<AdmitRequest>(data);
            roundtrip::<AdmitReply>(data);
            roundtrip::<AckRequest>(data);
            roundtrip::<AckReply>(data);
        }
    }
});
