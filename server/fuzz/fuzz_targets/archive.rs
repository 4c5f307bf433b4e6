//! Any bytes as an uploaded archive (the first byte picks zip, tar or tar.gz): unpacked
//! within the limits, or refused with an error; nothing panics and nothing is written
//! outside the upload's folder.
#![no_main]

use libfuzzer_sys::fuzz_target;
use tessera_server::upload::{Limits, Upload};

fuzz_target!(|data: &[u8]| {
    let Some((&kind, body)) = data.split_first() else { return };
    let name = ["a.zip", "a.tar", "a.tar.gz"][kind as usize % 3];
    let root = std::env::temp_dir().join(format!("tessera-fuzz-archive-{}", std::process::id()));
    std::fs::create_dir_all(&root).unwrap();
    let archive = root.join("in");
    std::fs::write(&archive, body).unwrap();
    let limits = Limits {
        max_upload_bytes: 1 << 24,
        max_job_bytes: 1 << 24,
        max_files: 1000,
        max_scene_bytes: 1 << 20,
        max_unpack_ratio: 100,
        max_texture_bytes: 1 << 24,
    };
    let mut up = Upload::new(&root, limits).unwrap();
    let _ = up.unpack_archive(&archive, name);
    drop(up);
    // Only `in` may be left: the upload's folder went with it, and nothing escaped.
    let left: Vec<_> = std::fs::read_dir(&root).unwrap().map(|e| e.unwrap().file_name()).collect();
    assert_eq!(left, vec![std::ffi::OsString::from("in")], "files left outside the upload");
});
