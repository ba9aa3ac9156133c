//! Every message type's decoder on arbitrary bytes: it must return a message or a `Reject`,
//! never panic, loop or allocate beyond the limit; what it accepts must be valid, re-encode,
//! and decode again to the same message.
#![no_main]

use libfuzzer_sys::fuzz_target;
use tap_proto::{
    decode, encode, AdmitReply, AdmitRequest, Episode, SampleReply, SampleRequest, Weights,
    WireMessage,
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

fuzz_target!(|data: &[u8]| {
    roundtrip::<Episode>(data);
    roundtrip::<Weights>(data);
    roundtrip::<SampleRequest>(data);
    roundtrip::<SampleReply>(data);
    roundtrip::<AdmitRequest>(data);
    roundtrip::<AdmitReply>(data);
});
