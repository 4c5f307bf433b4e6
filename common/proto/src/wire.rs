//! The farm's wire types: what the server and its workers exchange over HTTP, in one
//! place for both sides. Tile pixels travel as raw little-endian f32 RGB sample sums
//! (`encode_pixels`), not JSON.
//!
//! # The protocol (JSON under /api/v1, tile pixels as raw little-endian f32)
//! | call | what | answers |
//! |---|---|---|
//! | `POST /workers` `{hostname, threads, protocol}`, `Authorization: Bearer WORKER_TOKEN` | register | `{worker_id, secret, lease_ms}`; 401 without the worker token (when the server has one); 409 `protocol` when `protocol` is not the server's `wire::PROTOCOL` (a worker of another release, which stops with the message rather than have its results refused by size) |
//! | `POST /workers/{id}/work` (no body) | lease the next tile | `{"kind":"tile", job_id, tile, bundle, scene_path, camera, rect, samples_start, samples_end, pass_samples, num_samples}` or `{"kind":"idle", retry_ms}`; `pass_samples` > 0: the samples are passes of that length and the result holds each pass's sums in turn; `num_samples` > 0: the image's sample count (an adaptive image's cap) in place of the camera's; `ray_counts`: the result ends with each grid tile's rays (`adaptive::encode_rays`, left to right) |
//! | `POST /workers/{id}/work` `{work, wait_ms}` | a batched lease of about `work` pixel-samples; with `wait_ms`, held up to that long (≤ 20 s) until tiles are queued | `{"kind":"tiles", tiles: [tile…], waited}` (at least one; `waited`: the request was held before they were queued) or `{"kind":"idle", retry_ms}` (`retry_ms` 0 after a held request's wait) |
//! | `POST /workers/{id}/results[?work=N[&wait_ms=M]][&rendering_job=J&rendering_tile=T]` | results of several tiles (and the tile being rendered now), each a record: four little-endian u32 (job id length, tile, pixel bytes, render µs), the job id, the pixels (`wire::encode_results`; at most 1024 records and 12 MiB of pixels) | `{results: [{job_id, tile, status, duplicate, code, message}…], next, drop}`: each status as the tile's `PUT` would have had it; `next` the batch `N` asked for (with `wait_ms`, held as a request for work would be, after the results are stored); `drop` tiles taken back (their image's time is up); 400 for a body that is not records; extends every lease the worker holds |
//! | `POST /workers/{id}/heartbeat` `{tiles, rendering}` | extend the leases held; `rendering` the tile being rendered now | `{drop}`: tiles to abandon (job ended, lease moved on) |
//! | `PUT /workers/{id}/jobs/{job}/tiles/{tile}` | a result: `rect.width × rect.height × 3` f32 sample sums (per pass, when the tile has `pass_samples`), then two f32 per grid tile of rays when it has `ray_counts` | 200 (`duplicate` if already done); 401 unknown worker; 409 not the lease holder or job ended; 422 wrong size or values not finite and ≥ 0 (the tile is queued again) |
//! | `POST /workers/{id}/jobs/{job}/tiles/{tile}/failure` `{error}` | the worker could not render it | `{job_failed}`; 409 if it does not hold the tile |
//! | `DELETE /workers/{id}` | sign off: the tiles held go back to the queue | 204 |
//! | `GET /bundles/{sha256}` | the job's files as a canonical tar | the tar; the worker checks its hash; 401 without a secret, 404 to a caller who may not see it |
//!
//! Every call after registration sends `Authorization: Bearer SECRET`, that worker's own
//! (401 otherwise). Types in this module. 401 means "register again" (the server
//! forgot the worker: silent for ten leases), except on registration itself, where the
//! worker stops and names `--worker-token`;
//! any other 4xx is final for that call; connection errors and 5xx (a standby's 503
//! included) are retried with backoff, on the next server of `--server`'s list. A worker whose results for a job fail or are refused three times gets no more
//! of that job's tiles.

use serde::{Deserialize, Serialize};

use crate::rect::Rect;

pub const API_PREFIX: &str = "/api/v1";

/// A tile upload's header: how long the worker took to render it, in milliseconds (for
/// the server's metrics; never trusted for anything else).
pub const RENDER_MS_HEADER: &str = "x-tessera-render-ms";

/// The worker protocol's version, which a worker registers with: it changes when a worker
/// of one release would misread a server of another, which then refuses it by name
/// rather than its results by size. 2: an adaptive image's tiles report their rays. 3:
/// a tile may carry its image's resolution scale. 4: a tile may carry its image's render
/// passes (`TileAssignment::aux`).
pub const PROTOCOL: u32 = 4;

#[derive(Debug, Clone, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct RegisterRequest {
    pub hostname: String,
    pub threads: usize,
    /// `PROTOCOL` of the worker's release (absent, 0, from workers before it was sent).
    #[serde(default)]
    pub protocol: u32,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct RegisterResponse {
    pub worker_id: String,
    /// What every later call of this worker sends as `Authorization: Bearer SECRET`.
    pub secret: String,
    /// A tile not heartbeated within this many milliseconds is handed to another worker.
    pub lease_ms: u64,
}

/// One unit of work: a rectangle of one camera's image over one pass of samples.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct TileAssignment {
    pub job_id: String,
    pub tile: u32,
    /// The job's scene bundle (a tar of the XML and its assets), by content hash.
    pub bundle: String,
    /// The XML's path inside the bundle.
    pub scene_path: String,
    pub camera: u32,
    pub rect: Rect,
    pub samples_start: u32,
    pub samples_end: u32,
    /// Non-zero for an image rendered to a target error: the samples are passes of this
    /// many (the last may be shorter), and the result is each pass's sums in turn
    /// (`render::render_passes`), `rect.width × rect.height × 3` f32 per pass.
    #[serde(default)]
    pub pass_samples: u32,
    /// The image's samples per pixel: the camera's, a submit's `samples`, or the cap of
    /// an image rendered to a target error (0, from servers before protocol 3: the
    /// camera's).
    #[serde(default)]
    pub num_samples: u32,
    /// Whether the result ends with the rays of each grid tile of the rectangle
    /// (`adaptive::encode_rays`, left to right): the tiles of an image rendered to a
    /// target error, whose allocation weighs a tile's samples by their cost.
    #[serde(default)]
    pub ray_counts: bool,
    /// The image's resolution scale when its job asked for one (`scale`: every camera
    /// at that many times its resolution, `CameraDesc::scale_resolution`); 0: the
    /// scene's own.
    #[serde(default)]
    pub scale: f32,
    /// Whether the result ends with the render passes' sums of the rectangle
    /// (`tessera_tracer::passes::render_aux_rect` over the image's first samples:
    /// `AUX_FLOATS` f32 a pixel, row-major): the first tile of each rectangle of an
    /// image whose job asked for passes.
    #[serde(default)]
    pub aux: bool,
}

/// A request for work (the body of `POST /workers/{id}/work`; an empty body asks for
/// one tile, answered with `WorkResponse::Tile`).
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct WorkRequest {
    /// Pixel-samples of work wanted: about `LEASE_TARGET` of this worker's rendering, by
    /// its own measure. The answer is a batch of tiles (`WorkResponse::Tiles`) of about
    /// this much work, at least one tile; 0 asks for one.
    #[serde(default)]
    pub work: u64,
    /// Milliseconds the server may hold the request while nothing is queued, answering
    /// as soon as tiles are (a long poll; at most `MAX_WORK_WAIT`). An idle farm then
    /// starts a job at once, with one request a worker every `MAX_WORK_WAIT` rather
    /// than an ask every fraction of a second. 0 answers at once.
    #[serde(default)]
    pub wait_ms: u64,
}

/// The longest a request for work is held waiting for tiles (`WorkRequest::wait_ms`):
/// well inside the worker's call timeout and the 30 s of a Kubernetes grace period.
pub const MAX_WORK_WAIT: std::time::Duration = std::time::Duration::from_secs(20);

/// How much work a worker asks for at once: enough that a big worker on small tiles
/// asks and uploads about once every two seconds rather than hundreds of times a
/// second (SCALING.md), short beside the lease so a batch in hand is heartbeated long
/// before it could run out.
pub const LEASE_TARGET: std::time::Duration = std::time::Duration::from_secs(2);

#[derive(Debug, Clone, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum WorkResponse {
    Tile(TileAssignment),
    /// A batched lease: tiles to render in this order.
    Tiles {
        tiles: Vec<TileAssignment>,
        /// The request was held before these were queued (`WorkRequest::wait_ms`): the
        /// farm had nothing for a while, so asking ahead is likely to be in vain.
        #[serde(default)]
        waited: bool,
    },
    /// Nothing to do now; ask again after this many milliseconds.
    Idle {
        retry_ms: u64,
    },
}

/// One tile's result in a batch upload (`POST /workers/{id}/results`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ResultRecord<'a> {
    pub job_id: &'a str,
    pub tile: u32,
    /// How long the worker took to render it, in microseconds (for the server's
    /// metrics; never trusted for anything else).
    pub render_us: u32,
    /// As a single tile's upload: RGB little-endian f32 sums (`encode_pixels`).
    pub pixels: &'a [u8],
}

/// The most results one batch upload carries.
pub const MAX_RESULTS_PER_UPLOAD: usize = 1024;
/// The most pixel bytes one batch upload carries: the largest tile's (1024² × 12).
pub const MAX_RESULTS_PIXEL_BYTES: usize = 12 << 20;
/// The longest job id a result record may name.
pub const MAX_JOB_ID_BYTES: usize = 64;
/// A result record's header: the job id's length, the tile, the pixels' length and the
/// render time, each a little-endian u32; the job id (UTF-8) and the pixels follow.
pub const RESULT_HEADER_BYTES: usize = 16;

/// A batch upload's body: the records one after another, each its header, job id and
/// pixels. Binary rather than JSON: pixels are most of it, and need no encoding.
pub fn encode_results(records: &[ResultRecord]) -> Vec<u8> {
    let size = records.iter().map(|r| RESULT_HEADER_BYTES + r.job_id.len() + r.pixels.len()).sum();
    let mut out = Vec::with_capacity(size);
    for r in records {
        for word in [r.job_id.len() as u32, r.tile, r.pixels.len() as u32, r.render_us] {
            out.extend_from_slice(&word.to_le_bytes());
        }
        out.extend_from_slice(r.job_id.as_bytes());
        out.extend_from_slice(r.pixels);
    }
    out
}

/// Reads a batch upload's body back, checking every length against what is left (a
/// hostile body gets an error naming the record, never a panic or an allocation).
pub fn decode_results(mut body: &[u8]) -> Result<Vec<ResultRecord<'_>>, String> {
    let mut out = Vec::new();
    while !body.is_empty() {
        let n = out.len();
        if n == MAX_RESULTS_PER_UPLOAD {
            return Err(format!("more than {MAX_RESULTS_PER_UPLOAD} results in one upload"));
        }
        let Some((head, rest)) = body.split_first_chunk::<RESULT_HEADER_BYTES>() else {
            return Err(format!("result {n}: a header of {} bytes, not {RESULT_HEADER_BYTES}", body.len()));
        };
        let word = |i: usize| u32::from_le_bytes(head[i..i + 4].try_into().expect("4 bytes")) as usize;
        let (id_len, tile, px_len, render_us) = (word(0), word(4) as u32, word(8), word(12) as u32);
        if id_len == 0 || id_len > MAX_JOB_ID_BYTES {
            return Err(format!("result {n}: a job id of {id_len} bytes (1 to {MAX_JOB_ID_BYTES})"));
        }
        if rest.len() < id_len + px_len {
            return Err(format!("result {n}: {} bytes left for a record of {}", rest.len(), id_len + px_len));
        }
        let (id, rest) = rest.split_at(id_len);
        let job_id = std::str::from_utf8(id).map_err(|_| format!("result {n}: the job id is not UTF-8"))?;
        let (pixels, rest) = rest.split_at(px_len);
        out.push(ResultRecord { job_id, tile, render_us, pixels });
        body = rest;
    }
    Ok(out)
}

/// What became of one result of a batch upload.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct ResultOutcome {
    pub job_id: String,
    pub tile: u32,
    /// The status a single tile's upload would have had: 200 kept (or a duplicate of a
    /// tile already done), 404, 409 or 422 refused for good, 5xx to send again.
    pub status: u16,
    #[serde(default)]
    pub duplicate: bool,
    /// Why it was refused (the error body's code and message).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub code: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub message: Option<String>,
}

/// The answer to a batch upload: one outcome per result, in order, and, when the upload
/// asked for more (`?work=N`), the next batch, as `POST /workers/{id}/work` would answer
/// `{"work": N}`: a worker with work in hand makes one request per batch, not two.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct ResultsResponse {
    pub results: Vec<ResultOutcome>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub next: Option<WorkResponse>,
    /// Tiles the worker should drop unrendered (as a heartbeat's `drop`): taken back
    /// because their image's time limit is up.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub drop: Vec<TileKey>,
}

/// A tile of a job, as workers name the tiles they hold.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq, Eq, Hash)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct TileKey {
    pub job_id: String,
    pub tile: u32,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct HeartbeatRequest {
    pub tiles: Vec<TileKey>,
    /// The tile the worker is rendering now, among `tiles` (absent: none, or a worker
    /// that does not say): the dashboard outlines it, not the tiles fetched ahead.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub rendering: Option<TileKey>,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct HeartbeatResponse {
    /// Tiles the worker should drop: their job was cancelled or their lease was lost.
    pub drop: Vec<TileKey>,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct TileFailure {
    pub error: String,
}

/// Tile pixels as little-endian f32 bytes.
pub fn encode_pixels(px: &[f32]) -> Vec<u8> {
    px.iter().flat_map(|v| v.to_le_bytes()).collect()
}

pub fn decode_pixels(bytes: &[u8]) -> Option<Vec<f32>> {
    if !bytes.len().is_multiple_of(4) {
        return None;
    }
    Some(bytes.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pixels_round_trip_bit_for_bit() {
        let px = [0.0f32, -0.0, 1.5, f32::MIN_POSITIVE, 3.4e38];
        let back = decode_pixels(&encode_pixels(&px)).unwrap();
        assert_eq!(px.map(f32::to_bits).to_vec(), back.iter().map(|v| v.to_bits()).collect::<Vec<_>>());
        assert!(decode_pixels(&[1, 2, 3]).is_none());
    }

    #[test]
    fn result_batches_round_trip_and_bad_bodies_are_errors() {
        let (a, b) = (encode_pixels(&[1.0, 2.0, 3.0]), encode_pixels(&[]));
        let records = [
            ResultRecord { job_id: "j-000001", tile: 7, render_us: 1500, pixels: &a },
            ResultRecord { job_id: "j-000002", tile: 0, render_us: 0, pixels: &b },
        ];
        let body = encode_results(&records);
        assert_eq!(decode_results(&body).unwrap(), records);
        assert_eq!(decode_results(&[]).unwrap(), []);
        // A body cut anywhere but between records is an error.
        let first = RESULT_HEADER_BYTES + "j-000001".len() + a.len();
        for cut in (1..body.len()).filter(|&c| c != first) {
            assert!(decode_results(&body[..cut]).is_err(), "cut at {cut}");
        }
        let mut huge = body.clone();
        huge[8..12].copy_from_slice(&u32::MAX.to_le_bytes());
        assert!(decode_results(&huge).unwrap_err().contains("result 0"));
        let mut long_id = body.clone();
        long_id[..4].copy_from_slice(&1000u32.to_le_bytes());
        assert!(decode_results(&long_id).unwrap_err().contains("job id of 1000 bytes"));
        let many = encode_results(&vec![records[1]; MAX_RESULTS_PER_UPLOAD + 1]);
        assert!(decode_results(&many).unwrap_err().contains("more than"));
    }
}
