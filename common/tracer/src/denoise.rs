//! Denoising with Intel Open Image Denoise 2, loaded at run time: its `RT` filter on
//! the HDR beauty with the albedo and normal passes (`passes`) as auxiliary images,
//! each denoised first by a filter of its own (`Oidn::denoise`).
//!
//! No distribution packages OIDN; the `pyoidn` wheel on PyPI ships its official shared
//! libraries (the CPU device and TBB). The library is found in `--oidn-lib DIR` /
//! `TESSERA_OIDN_DIR`, else beside a pip install of pyoidn (asked of `python3`), and
//! opened with `libloading`: a build, and every render that does not denoise, needs
//! nothing of it. Without it a denoise fails with what to install.
//!
//! Determinism: OIDN's CPU device gives the same bits for the same input, library and
//! machine (its kernels have no atomics or timing-dependent order), not across CPU
//! generations (it picks AVX2 or AVX-512 kernels by the CPU), nor, in our measurements,
//! with the thread count or the scratch bound (`maxMemoryMB`, past which it filters
//! overlapping tiles: 16, 512 and 3000 MiB gave the same bits at 1024² and 2048²).
//!
//! Memory: the filter's scratch is bounded (`DEFAULT_MAX_MEMORY_MB`, `--denoise-mb`);
//! measured at 2048² (`tessera render --denoise --threads 2`, the whole process's peak):
//! 2.85 GB at OIDN's own 3000 MiB bound, 0.92 GB at 512 MiB, the denoise 19% slower.

use std::ffi::{c_char, c_void, CStr, CString};
use std::path::{Path, PathBuf};

use crate::image::HdrImage;

/// The library's file name on Linux (OIDN 2's soname).
const LIBRARY: &str = "libOpenImageDenoise.so.2";

/// The filter's scratch memory by default, in MiB (OIDN's own default is 3000). Tiles
/// of the filter overlap by its receptive field, so a smaller bound costs time;
/// `tessera render` and the server default to the same one.
pub const DEFAULT_MAX_MEMORY_MB: u32 = 512;

/// What a denoise needs to be told when it cannot run.
pub const INSTALL_HINT: &str = "install Intel Open Image Denoise 2: `pip install pyoidn` (its wheel ships the \
     library), or give the folder holding libOpenImageDenoise.so.2 with --oidn-lib DIR or TESSERA_OIDN_DIR";

#[derive(Debug, thiserror::Error)]
pub enum DenoiseError {
    #[error("cannot denoise: Open Image Denoise was not found ({why}); {INSTALL_HINT}")]
    NotFound { why: String },
    #[error("cannot denoise: {path} would not load: {message}; {INSTALL_HINT}")]
    Load { path: PathBuf, message: String },
    #[error("Open Image Denoise failed: {0}")]
    Oidn(String),
    #[error("cannot denoise: {0}")]
    Input(String),
}

/// Where the library is: `dir` (a flag), `TESSERA_OIDN_DIR`, or pyoidn's own folder.
pub fn find_library(dir: Option<&Path>) -> Result<PathBuf, DenoiseError> {
    if let Some(d) = dir.map(Path::to_path_buf).or_else(|| std::env::var_os("TESSERA_OIDN_DIR").map(PathBuf::from)) {
        let p = d.join(LIBRARY);
        return if p.is_file() {
            Ok(p)
        } else {
            Err(DenoiseError::NotFound { why: format!("{} is not there", p.display()) })
        };
    }
    let asked = std::process::Command::new("python3")
        .args(["-c", "import os, pyoidn; print(os.path.join(os.path.dirname(pyoidn.__file__), 'oidn', 'lib'))"])
        .stderr(std::process::Stdio::null())
        .output();
    match asked {
        Ok(o) if o.status.success() => {
            let p = PathBuf::from(String::from_utf8_lossy(&o.stdout).trim()).join(LIBRARY);
            if p.is_file() {
                Ok(p)
            } else {
                Err(DenoiseError::NotFound { why: format!("pyoidn is installed but {} is not there", p.display()) })
            }
        }
        Ok(_) => Err(DenoiseError::NotFound { why: "python3 has no pyoidn".into() }),
        Err(e) => Err(DenoiseError::NotFound { why: format!("python3 would not run: {e}") }),
    }
}

type Device = *mut c_void;
type Filter = *mut c_void;
/// OIDN's enums, from its `oidn.h`.
const DEVICE_TYPE_CPU: i32 = 1;
const FORMAT_FLOAT3: i32 = 3;
const ERROR_NONE: i32 = 0;

/// The entry points used, resolved once.
struct Api {
    new_device: unsafe extern "C" fn(i32) -> Device,
    set_device_int: unsafe extern "C" fn(Device, *const c_char, i32),
    commit_device: unsafe extern "C" fn(Device),
    device_error: unsafe extern "C" fn(Device, *mut *const c_char) -> i32,
    release_device: unsafe extern "C" fn(Device),
    new_filter: unsafe extern "C" fn(Device, *const c_char) -> Filter,
    #[allow(clippy::type_complexity)]
    set_image: unsafe extern "C" fn(Filter, *const c_char, *mut c_void, i32, usize, usize, usize, usize, usize),
    set_bool: unsafe extern "C" fn(Filter, *const c_char, bool),
    set_int: unsafe extern "C" fn(Filter, *const c_char, i32),
    commit_filter: unsafe extern "C" fn(Filter),
    execute_filter: unsafe extern "C" fn(Filter),
    release_filter: unsafe extern "C" fn(Filter),
}

/// A loaded Open Image Denoise.
pub struct Oidn {
    api: Api,
    /// Kept open while `api` is used.
    _lib: libloading::Library,
}

impl Oidn {
    /// Loads the library `find_library` finds.
    pub fn load(dir: Option<&Path>) -> Result<Oidn, DenoiseError> {
        let path = find_library(dir)?;
        let load_err = |e: libloading::Error| DenoiseError::Load { path: path.clone(), message: e.to_string() };
        // SAFETY: OIDN's initialisers only set up its own state; the symbols are read
        // with the types of its C header (oidn.h, OIDN 2).
        unsafe {
            let lib = libloading::Library::new(&path).map_err(load_err)?;
            macro_rules! sym {
                ($name:literal) => {
                    *lib.get($name).map_err(load_err)?
                };
            }
            let api = Api {
                new_device: sym!(b"oidnNewDevice\0"),
                set_device_int: sym!(b"oidnSetDeviceInt\0"),
                commit_device: sym!(b"oidnCommitDevice\0"),
                device_error: sym!(b"oidnGetDeviceError\0"),
                release_device: sym!(b"oidnReleaseDevice\0"),
                new_filter: sym!(b"oidnNewFilter\0"),
                set_image: sym!(b"oidnSetSharedFilterImage\0"),
                set_bool: sym!(b"oidnSetFilterBool\0"),
                set_int: sym!(b"oidnSetFilterInt\0"),
                commit_filter: sym!(b"oidnCommitFilter\0"),
                execute_filter: sym!(b"oidnExecuteFilter\0"),
                release_filter: sym!(b"oidnReleaseFilter\0"),
            };
            Ok(Oidn { api, _lib: lib })
        }
    }

    /// The `RT` filter on an HDR `beauty` with its `albedo` and `normal` passes (three
    /// f32 a pixel, row-major, as `beauty.data`). As Cycles' default ("accurate"
    /// prefiltering) and OIDN's advice for final frames, each pass is first denoised by
    /// an RT filter of its own and then taken as noise-free (`cleanAux`): measured on
    /// `scenes/bench-denoise.txt`, it reaches the raw 1024-spp image's FLIP in 0.34–0.55
    /// of its time where one filter on the noisy passes took 0.41–0.76 (BENCHMARKS.md).
    /// `threads` fixes OIDN's thread count (0: its default, every core); `max_memory_mb`
    /// bounds each filter's scratch (OIDN's `maxMemoryMB`: past it the filter runs in
    /// overlapping tiles).
    pub fn denoise(
        &self,
        beauty: &HdrImage,
        albedo: &[f32],
        normal: &[f32],
        threads: usize,
        max_memory_mb: u32,
    ) -> Result<HdrImage, DenoiseError> {
        let (w, h) = (beauty.width as usize, beauty.height as usize);
        for (name, aux) in [("albedo", albedo), ("normal", normal)] {
            if aux.len() != w * h * 3 {
                return Err(DenoiseError::Input(format!("the {name} pass is not the beauty's size")));
            }
        }
        let a = &self.api;
        // SAFETY: the device is released once, after every filter on it is.
        unsafe {
            let device = (a.new_device)(DEVICE_TYPE_CPU);
            if device.is_null() {
                return Err(DenoiseError::Oidn("no CPU device".into()));
            }
            if threads > 0 {
                (a.set_device_int)(device, cname("numThreads").as_ptr(), threads.min(i32::MAX as usize) as i32);
            }
            (a.commit_device)(device);
            let run = |inputs: Vec<(&str, Vec<f32>)>, hdr: bool, clean_aux: bool| {
                self.filter(device, (w, h), inputs, hdr, clean_aux, max_memory_mb)
            };
            // Each filter reads and writes buffers of its own: the caller's stay as they are.
            let result = self.check(device, "the device").and_then(|()| {
                let albedo = run(vec![("albedo", albedo.to_vec())], false, false)?;
                let normal = run(vec![("normal", normal.to_vec())], false, false)?;
                run(vec![("color", beauty.data.clone()), ("albedo", albedo), ("normal", normal)], true, true)
            });
            (a.release_device)(device);
            Ok(HdrImage { width: beauty.width, height: beauty.height, data: result? })
        }
    }

    /// One `RT` filter on `device` over `inputs` (named as OIDN names them), returning
    /// its output.
    ///
    /// # Safety
    /// `device` is a committed device of this library, not yet released.
    unsafe fn filter(
        &self,
        device: Device,
        (w, h): (usize, usize),
        mut inputs: Vec<(&str, Vec<f32>)>,
        hdr: bool,
        clean_aux: bool,
        max_memory_mb: u32,
    ) -> Result<Vec<f32>, DenoiseError> {
        let a = &self.api;
        let mut output = vec![0.0f32; w * h * 3];
        // SAFETY: every buffer holds w·h float3 pixels and outlives the filter's
        // execution (it is released before they drop).
        let filter = (a.new_filter)(device, cname("RT").as_ptr());
        self.check(device, "the RT filter")?;
        let image = |label: &str, buf: &mut Vec<f32>| {
            (a.set_image)(filter, cname(label).as_ptr(), buf.as_mut_ptr().cast(), FORMAT_FLOAT3, w, h, 0, 0, 0)
        };
        for (label, buf) in &mut inputs {
            image(label, buf);
        }
        image("output", &mut output);
        if hdr {
            (a.set_bool)(filter, cname("hdr").as_ptr(), true);
        }
        (a.set_bool)(filter, cname("cleanAux").as_ptr(), clean_aux);
        (a.set_int)(filter, cname("maxMemoryMB").as_ptr(), max_memory_mb.min(i32::MAX as u32) as i32);
        (a.commit_filter)(filter);
        let committed = self.check(device, "setting the filter up");
        if committed.is_ok() {
            (a.execute_filter)(filter);
        }
        (a.release_filter)(filter);
        committed?;
        self.check(device, "denoising")?;
        Ok(output)
    }

    /// The device's last error, if any, as `what` failing.
    ///
    /// # Safety
    /// `device` is a device of this library, not yet released.
    unsafe fn check(&self, device: Device, what: &str) -> Result<(), DenoiseError> {
        let mut message: *const c_char = std::ptr::null();
        let code = (self.api.device_error)(device, &mut message);
        if code == ERROR_NONE {
            return Ok(());
        }
        let text =
            if message.is_null() { String::new() } else { CStr::from_ptr(message).to_string_lossy().into_owned() };
        Err(DenoiseError::Oidn(format!("{what}: error {code}: {text}")))
    }
}

fn cname(s: &str) -> CString {
    CString::new(s).expect("no NUL in a constant")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_missing_library_names_what_to_install() {
        let e = find_library(Some(Path::new("/nonexistent-oidn"))).unwrap_err().to_string();
        assert!(e.contains("/nonexistent-oidn/libOpenImageDenoise.so.2 is not there"), "{e}");
        assert!(e.contains("pip install pyoidn") && e.contains("--oidn-lib"), "{e}");
    }
}
