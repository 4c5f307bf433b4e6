//! What every handler and task shares (`AppState`: the job book, tokens, limits, caches,
//! metrics, the assembler), and how it is opened from a configuration (`open_state`).

use anyhow::Result;
use std::sync::Arc;
use std::time::Duration;

use crate::assembler::Assembler;
use crate::book::{self, BookEvents, JobBook};
use crate::config::{Config, ConfiguredTokens};
use crate::files::DataDir;
use crate::list_cache::ListCache;
use crate::tiles::JobCaps;
use crate::upload::Limits;
use crate::{disk, metrics, preview};

pub struct AppState {
    pub book: Arc<JobBook>,
    pub tokens: crate::credentials::Tokens,
    /// Serving beyond loopback without tokens (`--insecure`): the dashboard says so.
    pub insecure: bool,
    /// Listening beyond loopback. On loopback, routes whose credential is not configured
    /// answer only to loopback host names (`auth::same_origin`).
    pub exposed: bool,
    pub limits: Limits,
    pub caps: JobCaps,
    pub config_tile_size: u32,
    pub previews: Arc<preview::Previews>,
    pub lists: ListCache,
    pub metrics: metrics::Metrics,
    /// The data folder's free space (new jobs are refused when it is low).
    pub disk: disk::DiskWatch,
    /// The assemblies running, and the memory they share.
    pub assembler: Assembler,
    /// Finished images at an exposure and gamma, one at a time.
    pub viewer: crate::viewer::Viewer,
    /// Open Image Denoise, for images submitted with `denoise` (shared with the assembler).
    pub denoiser: Arc<crate::denoiser::Denoiser>,
}

impl AppState {
    pub fn files(&self) -> &DataDir {
        self.book.files()
    }
}

/// Opens the store (unless `owned` is one already opened, its lock held), the data
/// folder (locking it, with the embedded store) and the job book on them. `pool_token`
/// is the worker token the local pool's workers register with.
pub fn open_state(
    config: &Config,
    pool_token: Option<&str>,
    owned: Option<Box<dyn book::Store>>,
) -> Result<(Arc<AppState>, BookEvents)> {
    let t = ConfiguredTokens::of(config)?;
    let exposed = !config.listen.ip().is_loopback();
    crate::config::check_exposure(
        config.listen,
        !t.clients.is_empty() || !t.admins.is_empty(),
        !t.workers.is_empty(),
        config.insecure,
    )?;
    let tokens =
        crate::credentials::Tokens::new(&t.clients, &t.admins, &t.workers, pool_token).with_metrics(&t.metrics);
    if !exposed && tokens.clients_need_token() && tokens.registration_open() {
        tracing::warn!(
            "client tokens but no --worker-token: anyone on this machine may register as a worker (and read \
             bundles); worker routes answer only to loopback names"
        );
    }
    let insecure = exposed && (!tokens.clients_need_token() || t.workers.is_empty());
    let embedded = matches!(config.store, book::StoreSpec::Sqlite(_));
    // PostgreSQL's lock first: only the store's owner opens (and cleans) the folder.
    let owned = match owned {
        Some(s) => Some(s),
        None if !embedded => Some(book::open_store(&config.store, &config.data.join("tessera.sqlite"))?),
        None => None,
    };
    let files = Arc::new(DataDir::open_with(&config.data, embedded)?);
    let store = match owned {
        Some(s) => s,
        None => book::open_store(&config.store, &files.database_path())?,
    };
    let (book, events) = JobBook::open(
        files,
        store,
        Duration::from_millis(config.lease_ms.max(100)),
        config.keep_tiles,
        config.max_adaptive_pixels,
    )?;
    // Half the connections at most to idle workers' held requests: the other half for
    // uploads and clients.
    book.waits().set_max_parked(config.max_connections.max(1) / 2);
    let book = Arc::new(book);
    let previews = Arc::new(preview::Previews::default());
    let denoiser = Arc::new(crate::denoiser::Denoiser::new(config.oidn_lib.clone(), config.denoise_mb)?);
    let assembler = Assembler::new(
        book.clone(),
        previews.clone(),
        denoiser.clone(),
        config.max_assembly_mb.saturating_mul(1 << 20),
    );
    let st = Arc::new(AppState {
        book,
        assembler,
        previews,
        exposed,
        tokens,
        insecure,
        limits: Limits {
            max_upload_bytes: config.max_upload_mb.saturating_mul(1 << 20),
            max_job_bytes: config.max_job_mb.saturating_mul(1 << 20),
            max_files: 100_000,
            max_scene_bytes: config.max_scene_mb.saturating_mul(1 << 20),
            max_unpack_ratio: config.max_unpack_ratio.max(1),
            max_texture_bytes: config.max_texture_mb.saturating_mul(1 << 20),
        },
        caps: JobCaps {
            max_pixel_samples: config.max_pixel_samples,
            max_tiles: config.max_tiles,
            min_tile_side: config.min_tile_size.max(1),
            max_assembly_bytes: config.max_assembly_mb.saturating_mul(1 << 20),
            denoise_scratch_bytes: denoiser.scratch_bytes(),
        },
        config_tile_size: config.tile_size,
        lists: ListCache::new(config.max_list_rate),
        metrics: Default::default(),
        disk: disk::DiskWatch::new(config.data.clone(), config.min_free_mb.saturating_mul(1 << 20)),
        viewer: crate::viewer::Viewer::new(config.max_assembly_mb.saturating_mul(1 << 20)),
        denoiser,
    });
    Ok((st, events))
}
