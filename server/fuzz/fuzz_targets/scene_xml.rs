//! Any bytes as a scene XML: parsing (with and without meshes), listing its assets and
//! building its world either fail with an error or succeed; nothing panics or hangs.
#![no_main]

use libfuzzer_sys::fuzz_target;
use std::path::Path;

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else { return };
    let path = Path::new("/nonexistent/fuzz/scene.xml");
    let _ = tessera_tracer::scene::referenced_files(path, text);
    if let Ok(desc) = tessera_tracer::scene::parse_scene_outline(path, text) {
        let _ = tessera_tracer::World::build(&desc);
    }
});
