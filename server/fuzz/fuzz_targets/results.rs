//! Any bytes as a worker's batch of tile results (the binary framing of
//! `POST /workers/{id}/results`): decoded into records or refused with an error naming
//! where; nothing panics, and every record's pixels decode or are refused.
#![no_main]

use libfuzzer_sys::fuzz_target;
use tessera_proto::wire::{decode_pixels, decode_results};

fuzz_target!(|data: &[u8]| {
    if let Ok(records) = decode_results(data) {
        for r in records {
            let _ = decode_pixels(r.pixels);
        }
    }
});
