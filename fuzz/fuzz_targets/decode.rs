//! Fuzz target: decoding and validating arbitrary bytes as every wire message must never
//! panic, and whatever decodes must re-encode and decode to the same bytes.

#![no_main]

use libfuzzer_sys::fuzz_target;
use proto::*;

fn check<M: WireMessage + Validate>(bytes: &[u8]) {
    if let Ok(message) = decode::<M>(bytes) {
        let again = encode(&message).expect("a decoded message re-encodes");
        // Compare bytes, not values: a decoded message may hold NaN, which is unequal
        // to itself.
        let decoded = decode::<M>(&again).expect("re-encoded bytes decode");
        assert_eq!(encode(&decoded).expect("re-encodes"), again);
        let ctx = ValidationContext { limits: ValidationLimits::default(), now_ns: 1_765_000_000_000_000_000 };
        let _ = message.validate(&ctx);
    }
}

fuzz_target!(|bytes: &[u8]| {
    // The first byte picks the message type, so every decoder sees the whole corpus.
    let Some((&which, rest)) = bytes.split_first() else { return };
    match which % 8 {
        0 => check::<LeaderCommand>(rest),
        1 => check::<EngageRequest>(rest),
        2 => check::<EngageReply>(rest),
        3 => check::<FollowerState>(rest),
        4 => check::<HapticFeedback>(rest),
        5 => check::<FieldRef>(rest),
        6 => check::<FieldManifest>(rest),
        _ => check::<FieldAnnouncement>(rest),
    }
});
