//! The farm's wire types: what the server and its workers exchange over HTTP, in one
//! place for both sides. Tile pixels travel as raw little-endian f32 RGB sample sums
//! (`encode_pixels`), not JSON.

use serde::{Deserialize, Serialize};

use crate::render::Rect;

pub const API_PREFIX: &str = "/api/v1";

/// A tile upload's header: how long the worker took to render it, in milliseconds (for
/// the server's metrics; never trusted for anything else).
pub const RENDER_MS_HEADER: &str = "x-tessera-render-ms";

#[derive(Debug, Clone, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct RegisterRequest {
    pub hostname: String,
    pub threads: usize,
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
    /// The image's samples per pixel when it is not the camera's own (the cap of an
    /// image rendered to a target error); 0: the camera's.
    #[serde(default)]
    pub num_samples: u32,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum WorkResponse {
    Tile(TileAssignment),
    /// Nothing to do now; ask again after this many milliseconds.
    Idle {
        retry_ms: u64,
    },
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
}
