//! Geometry and acceleration: watertight triangles, unit spheres under affine transforms,
//! per-mesh bottom-level BVHs and the two-level traversal over their instances.

pub mod accel;
pub mod bvh8;
pub mod offset;
pub mod sphere;
pub mod triangle;

pub use accel::{Accel, Hit, Instance, InstanceShape, MeshGeometry, SurfacePoint};

/// Uniform numbers in [0, 1) from a xorshift generator: random geometry for tests.
#[cfg(test)]
pub(crate) fn test_rng(seed: u64) -> impl FnMut() -> f32 {
    let mut s = seed;
    move || {
        s ^= s << 13;
        s ^= s >> 7;
        s ^= s << 17;
        (s >> 40) as f32 / (1u64 << 24) as f32
    }
}
