//! A rectangle of an image in pixels: what a tile is, to the tracer that renders it and
//! to the farm that plans, leases and assembles it.

use serde::{Deserialize, Serialize};

/// A rectangle of an image, in pixels from the top-left corner.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct Rect {
    pub x: u32,
    pub y: u32,
    pub width: u32,
    pub height: u32,
}

impl Rect {
    pub fn full(width: u32, height: u32) -> Self {
        Rect { x: 0, y: 0, width, height }
    }
    pub fn area(&self) -> usize {
        self.width as usize * self.height as usize
    }
}
