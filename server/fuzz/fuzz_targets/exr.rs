//! Any bytes as an EXR image (a texture or an environment map): its size read from the
//! header (what the upload's image budget checks), then the image read within
//! `MAX_EXR_PIXELS`; either fails with an error or succeeds, nothing panics, and no
//! header makes the reader allocate past the cap.
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let path = std::env::temp_dir().join(format!("tessera-fuzz-{}.exr", std::process::id()));
    std::fs::write(&path, data).unwrap();
    let _ = tessera_tracer::scene::image_cost::decoded_bytes(&path);
    let _ = tessera_tracer::image::HdrImage::read_exr(&path);
});
