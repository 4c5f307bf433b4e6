//! The assembly service: each image whose last tile is in is assembled on a blocking
//! thread (`assemble` does the work), holding its share of `--max-assembly-mb`; the book
//! then marks it done, or the job failed. The server's stop waits for the assemblies
//! running, since their outputs are being written.

use std::sync::{Arc, Mutex};
use tokio::task::JoinSet;

use crate::assemble::{self, MemoryBudget};
use crate::book::{AssemblyInput, BookError, JobBook, Refusal};
use crate::preview::Previews;

pub struct Assembler {
    shared: Arc<Shared>,
    running: Mutex<JoinSet<()>>,
}

/// What an assembly running on its own thread needs.
struct Shared {
    book: Arc<JobBook>,
    /// An image's preview is dropped once the image is: its files are served instead.
    previews: Arc<Previews>,
    /// What assemblies running at once may take: each waits for its share.
    memory: MemoryBudget,
    /// For the images submitted with `denoise`.
    denoiser: Arc<crate::denoiser::Denoiser>,
}

impl Assembler {
    pub fn new(
        book: Arc<JobBook>,
        previews: Arc<Previews>,
        denoiser: Arc<crate::denoiser::Denoiser>,
        max_bytes: u64,
    ) -> Assembler {
        let shared = Arc::new(Shared { book, previews, memory: MemoryBudget::new(max_bytes), denoiser });
        Assembler { shared, running: Mutex::default() }
    }

    /// Assembles a complete image off the request path; the book marks it (and the job,
    /// when it was the last) done, or the job failed.
    pub fn spawn(&self, job: String, image: u32) {
        let st = self.shared.clone();
        let mut running = self.running.lock().unwrap_or_else(|e| e.into_inner());
        while running.try_join_next().is_some() {}
        running.spawn_blocking(move || {
            let (j, i) = (job.clone(), image);
            let Ok(Some(input)) = st.book.call_blocking(move |b| b.assembly_input(&j, i)) else { return };
            // However this ends (a panic included), the image's claim goes with it.
            let _claim = Claim { book: st.book.clone(), job: job.clone(), image };
            let info = match &input {
                AssemblyInput::Tiles(info, _) | AssemblyInput::Adaptive(info, ..) => info,
            };
            let _memory = st.memory.take(crate::tiles::assembly_bytes(info, st.denoiser.scratch_bytes()));
            let (info, written) = match input {
                AssemblyInput::Tiles(info, tiles) => {
                    let r = assemble::assemble_image(st.book.files(), &job, image, &info, &tiles, &st.denoiser);
                    (info, r)
                }
                AssemblyInput::Adaptive(info, sums, aux_tiles) => {
                    let r = assemble::assemble_adaptive(
                        st.book.files(),
                        &job,
                        image,
                        &info,
                        &sums,
                        &aux_tiles,
                        &st.denoiser,
                    );
                    (info, r)
                }
            };
            let result = written.and_then(|denoised_s| {
                let j = job.clone();
                st.book
                    .call_blocking(move |b| b.image_assembled(&j, image, denoised_s))
                    .and_then(|r| r)
                    .map_err(anyhow::Error::from)
            });
            if result.is_ok() {
                st.previews.forget(&job);
            }
            // A job cancelled or removed while its image was written: nothing failed.
            let ended =
                result.as_ref().err().and_then(|e| e.downcast_ref::<BookError>()).is_some_and(|e| {
                    matches!(e, BookError::Refused(Refusal::JobEnded { .. } | Refusal::UnknownJob(_)))
                });
            match result {
                // The job's end is the book's event (`job done`).
                Ok(_) => tracing::info!(job = %job, image = %info.name, "image assembled"),
                Err(_) if ended => {
                    tracing::info!(job = %job, image = %info.name, "the job ended while its image was written")
                }
                Err(e) => {
                    let msg = format!("assembling image `{}` failed: {e:#}", info.name);
                    tracing::error!(job = %job, "{msg}");
                    let (j, m) = (job.clone(), msg.clone());
                    if let Err(e) = st.book.call_blocking(move |b| b.assembly_failed(&j, image, &m)).and_then(|r| r) {
                        tracing::error!(job = %job, "cannot record the failure: {e:#}");
                    }
                }
            }
        });
    }

    /// Waits for the assemblies running (at shutdown, once no request can start one).
    pub async fn finish(&self) {
        let running = std::mem::take(&mut *self.running.lock().unwrap_or_else(|e| e.into_inner()));
        running.join_all().await;
    }
}

/// An image's claim in the book, given up when the assembly ends however it ends (the
/// book's verdict gives it up first; giving it up twice is nothing).
struct Claim {
    book: Arc<JobBook>,
    job: String,
    image: u32,
}

impl Drop for Claim {
    fn drop(&mut self) {
        let (job, image) = (std::mem::take(&mut self.job), self.image);
        let _ = self.book.call_blocking(move |b| b.release_assembly(&job, image));
    }
}
