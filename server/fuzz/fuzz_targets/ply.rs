//! Any bytes as a PLY file: read, or refused with an error; nothing panics, and no
//! header's counts make the reader allocate what the file cannot hold.
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let path = std::env::temp_dir().join(format!("tessera-fuzz-{}.ply", std::process::id()));
    std::fs::write(&path, data).unwrap();
    let _ = tessera_tracer::scene::ply::read_ply(&path);
});
