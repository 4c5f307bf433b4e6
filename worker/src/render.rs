//! Renders one tile: the world of its job (built once and kept for the job's next
//! tiles; its bundle from the disk cache, else fetched from the server by hash, resumed
//! by byte range when cut) and the tracer on the worker's own thread pool. A panic of
//! the tracer is the tile's failure, not the worker's.

use anyhow::{anyhow, bail, Result};
use std::path::PathBuf;
use std::sync::atomic::AtomicBool;
use std::sync::Arc;

use crate::cache::BundleCache;
use crate::client::{answer, CallError, Client};
use tessera_proto::wire::TileAssignment;
use tessera_tracer::adaptive::{encode_rays, rays_by_tile};
use tessera_tracer::passes::render_aux_rect;
use tessera_tracer::render::render_passes;
use tessera_tracer::{load_scene, World};

/// Worlds kept in memory, most recently used last.
const WORLD_CACHE: usize = 2;

pub(crate) struct Renderer {
    /// The server the bundles come from, with this worker's secret.
    pub client: Client,
    cache: BundleCache,
    /// Built worlds by bundle, scene and resolution scale (its bits; 0: none).
    worlds: Vec<((String, String, u32), Arc<World>)>,
    pool: rayon::ThreadPool,
    max_texture_bytes: u64,
}

impl Renderer {
    pub fn new(client: Client, cache: BundleCache, pool: rayon::ThreadPool, max_texture_bytes: u64) -> Renderer {
        Renderer { client, cache, worlds: Vec::new(), pool, max_texture_bytes }
    }

    /// Renders a tile; `None` when `abandon` was set meanwhile.
    pub fn render(&mut self, a: &TileAssignment, abandon: &AtomicBool) -> Result<Option<Vec<f32>>> {
        let world = self.world(&a.bundle, &a.scene_path, a.scale)?;
        if a.camera as usize >= world.cameras.len() {
            bail!("the scene has no camera {}", a.camera);
        }
        let range = a.samples_start..a.samples_end;
        let count = if a.num_samples > 0 { a.num_samples } else { world.cameras[a.camera as usize].num_samples };
        let out = self.pool.install(|| {
            std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
                let beauty = render_passes(&world, a.camera as usize, a.rect, range, a.pass_samples, count, abandon)?;
                // The render passes over the image's first samples, as `tessera render
                // --passes` traces them (the same sums, so the same EXR).
                let aux = a.aux.then(|| render_aux_rect(&world, a.camera as usize, a.rect, 0..count, count));
                Some((beauty, aux))
            }))
        });
        match out {
            Ok(None) => {
                tracing::info!(job = %a.job_id, tile = a.tile, "tile abandoned: the server took it back");
                Ok(None)
            }
            Ok(Some(((mut px, rays), aux))) => {
                if a.ray_counts {
                    px.extend(rays_by_tile(a.rect, &rays).into_iter().flat_map(encode_rays));
                }
                px.extend(aux.unwrap_or_default());
                Ok(Some(px))
            }
            Err(p) => {
                let msg =
                    p.downcast_ref::<String>().cloned().or_else(|| p.downcast_ref::<&str>().map(|s| s.to_string()));
                bail!("the tracer panicked: {}", msg.unwrap_or_else(|| "unknown panic".into()))
            }
        }
    }

    /// The built world of a job, from memory, the disk cache, or the server.
    /// `scale`: every camera at that many times its resolution, as its job asked (0:
    /// none), exactly as `tessera render --scale` changes them.
    fn world(&mut self, bundle: &str, scene_path: &str, scale: f32) -> Result<Arc<World>> {
        let key = (bundle.to_string(), scene_path.to_string(), scale.to_bits());
        if let Some(pos) = self.worlds.iter().position(|(k, _)| *k == key) {
            let entry = self.worlds.remove(pos);
            let w = entry.1.clone();
            self.worlds.push(entry);
            return Ok(w);
        }
        let dir = self.fetch_bundle(bundle)?;
        let mut desc = load_scene(&dir.join(scene_path))
            .map_err(|e| anyhow!("{}", e.to_string().replace(&format!("{}/", dir.display()), "")))?;
        if scale > 0.0 {
            if !scale.is_finite() || scale > tessera_tracer::scene::desc::MAX_SCALE {
                bail!("a resolution scale of {scale} (at most {})", tessera_tracer::scene::desc::MAX_SCALE);
            }
            for c in &mut desc.cameras {
                c.scale_resolution(scale);
            }
        }
        let budget = self.max_texture_bytes;
        let world = Arc::new(self.pool.install(|| World::build_within(&desc, budget))?);
        self.worlds.push((key, world.clone()));
        if self.worlds.len() > WORLD_CACHE {
            self.worlds.remove(0);
        }
        Ok(world)
    }

    fn fetch_bundle(&self, hash: &str) -> Result<PathBuf> {
        if hash.len() != 64 || !hash.bytes().all(|b| b.is_ascii_hexdigit()) {
            bail!("bad bundle hash `{hash}`");
        }
        let refused = |e: CallError| -> anyhow::Error {
            match e {
                CallError::Unregistered | CallError::Stopped => anyhow!("the server refused the bundle download"),
                CallError::Refused { status, message } => {
                    anyhow!("the server refused the bundle ({status}): {message}")
                }
                CallError::Other(e) => e,
            }
        };
        let mut fetch = |from: u64| -> Result<(u64, Box<dyn std::io::Read>)> {
            let path = format!("/bundles/{hash}");
            let r = if from > 0 {
                match answer(self.client.get(&path).header("Range", format!("bytes={from}-")).call()) {
                    // What was kept is not a prefix the server can extend: start again.
                    Err(CallError::Refused { status: 416, .. }) => answer(self.client.get(&path).call()),
                    r => r,
                }
            } else {
                answer(self.client.get(&path).call())
            };
            let r = r.map_err(refused)?;
            let start = if r.status().as_u16() == 206 { from } else { 0 };
            let body = r.into_body().into_with_config().limit(u64::MAX).reader();
            Ok((start, Box::new(body)))
        };
        self.cache.get(hash, &mut fetch)
    }
}
