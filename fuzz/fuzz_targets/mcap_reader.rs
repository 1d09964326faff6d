//! Any bytes as a recording: the reader returns messages, an error, or an end, never a panic,
//! and its memory stays bounded (no record or chunk beyond `MAX_RECORD_BYTES`, nothing
//! allocated that the input does not hold). Seeds: `fuzz/corpus/mcap_reader/`.
#![no_main]

use agvloc_record::Reader;
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let Ok(mut r) = Reader::from_bytes(data.to_vec(), "fuzz.mcap") else {
        return;
    };
    let mut n = 0usize;
    for m in r.by_ref() {
        if m.is_err() {
            break;
        }
        n += 1;
        assert!(n <= data.len(), "more messages than bytes");
    }
    let _ = r.damage();
});
