//! The server's Open Image Denoise, for images submitted with `denoise`: loaded at start
//! from `--oidn-lib` (a server told where it is fails at once if it is not there), else
//! looked for once, beside pyoidn, when the first such job comes. The assembly denoises
//! each such image after it is put together (`assemble::assemble_image`).

use std::path::PathBuf;
use std::sync::{Arc, OnceLock};
use tessera_tracer::denoise::Oidn;

pub struct Denoiser {
    dir: Option<PathBuf>,
    /// The filter's scratch bound (`--denoise-mb`).
    max_memory_mb: u32,
    loaded: OnceLock<Result<Arc<Oidn>, String>>,
}

impl Denoiser {
    /// Loads the library now when `dir` is given (an error names the flag).
    pub fn new(dir: Option<PathBuf>, max_memory_mb: u32) -> anyhow::Result<Denoiser> {
        let d = Denoiser { dir, max_memory_mb, loaded: OnceLock::new() };
        if d.dir.is_some() {
            if let Err(e) = d.get() {
                anyhow::bail!("--oidn-lib: {e}");
            }
        }
        Ok(d)
    }

    /// OIDN's `maxMemoryMB` for every denoise.
    pub fn max_memory_mb(&self) -> u32 {
        self.max_memory_mb
    }

    /// What a denoise's scratch may take, in bytes (counted in `--max-assembly-mb`).
    pub fn scratch_bytes(&self) -> u64 {
        u64::from(self.max_memory_mb) << 20
    }

    /// The library, or why there is none (what to install, and the flag). Blocking: the
    /// first call may ask python3 where pyoidn is.
    pub fn get(&self) -> Result<Arc<Oidn>, String> {
        self.loaded.get_or_init(|| Oidn::load(self.dir.as_deref()).map(Arc::new).map_err(|e| e.to_string())).clone()
    }
}
