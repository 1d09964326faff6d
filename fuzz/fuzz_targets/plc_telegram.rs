//! Any bytes as a datagram and as a TCP stream of PLC telegrams: no panic, and whatever is
//! accepted passed every check (finite, in range).
#![no_main]

use agvloc_protocols::plc_telegram::{decode, Limits, StreamDecoder};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let limits = Limits::default();
    let check = |t: &agvloc_protocols::plc_telegram::Telegram| {
        for i in 0..4 {
            assert!(t.steer_deg[i].is_finite() && t.steer_deg[i].abs() <= limits.max_steer_deg);
            assert!(t.speed_mps[i].is_finite() && t.speed_mps[i].abs() <= limits.max_speed_mps);
        }
    };
    if let Ok(t) = decode(data, &limits) {
        check(&t);
    }
    let mut s = StreamDecoder::new(limits);
    for &b in data {
        if let Some(Ok(t)) = s.push(b) {
            check(&t);
        }
    }
});
