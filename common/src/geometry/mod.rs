//! Geometry and acceleration: watertight triangles, unit spheres under affine transforms,
//! per-mesh bottom-level BVHs and the two-level traversal over their instances.

pub mod accel;
pub mod offset;
pub mod sphere;
pub mod traversal;
pub mod triangle;

pub use accel::{Accel, Hit, Instance, InstanceShape, MeshGeometry, SurfacePoint};
