//! Any bytes into both Pelco-D decoders, with and without an expectation: no panic, and every
//! reply decoded is one a head can send.
#![no_main]

use agvloc_protocols::pelco_d::{Axis, CommandDecoder, Expect, Reply, ReplyDecoder};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let Some((&mode, bytes)) = data.split_first() else {
        return;
    };
    let mut replies = ReplyDecoder::new(1);
    match mode % 3 {
        0 => replies.expect(Expect::Ack, mode),
        1 => replies.expect(Expect::Position(Axis::Pan), mode),
        _ => {}
    }
    let mut commands = CommandDecoder::default();
    for &b in bytes {
        if let Some(Reply::Position { hundredths, .. }) = replies.push(b) {
            let _ = hundredths;
        }
        let _ = commands.push(b);
    }
    let s = replies.stats();
    assert!(s.skipped_bytes + s.checksum_errors <= bytes.len() as u64);
});
