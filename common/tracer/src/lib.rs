//! Tessera's tracer: scene loading, acceleration, shading, the tile rendering API, images
//! and tone mapping. It knows nothing of the farm; of `tessera-proto` it uses only the
//! value types both sides name (`Rect`, `SceneWarning`, `SamplesPerPixel`).
//!
//! The path of a render: `scene::load_scene` (file → `SceneDesc`) → `World::build`
//! (→ BVHs and render types) → `render::render_rect` (any rectangle and sample range →
//! sample sums) → `render::ImageAccumulator` (pass sums in pass order → image) →
//! `output::finish_outputs`.

pub mod adaptive;
pub mod brdf;
pub mod camera;
pub mod compare;
pub mod denoise;
pub mod envmap;
pub mod exr_zip;
pub mod geometry;
pub mod image;
pub mod lights;
pub mod logging;
pub mod material;
pub mod output;
pub mod passes;
pub mod path;
pub mod render;
pub mod sampling;
pub mod scene;
pub mod texture;
pub mod tonemap;
pub mod whitted;
pub mod world;

pub use image::HdrImage;
pub use render::{render_image, render_rect, ImageAccumulator, Rect};
pub use scene::{load_scene, SceneDesc, SceneError};
pub use world::World;
