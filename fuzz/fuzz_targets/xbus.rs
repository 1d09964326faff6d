//! Any bytes into the XBus frame decoder, and every frame's payload into the MTData2 parser:
//! no panic, no hang, bounded memory (the decoder's buffer is fixed).
#![no_main]

use agvloc_protocols::xbus::{parse_mtdata2, FrameDecoder, MAX_DATA};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let mut d = FrameDecoder::default();
    for &b in data {
        d.push(b);
        while let Some(f) = d.next_frame() {
            assert!(f.data.len() <= MAX_DATA);
            let _ = parse_mtdata2(f.data);
        }
    }
    let _ = parse_mtdata2(data);
});
