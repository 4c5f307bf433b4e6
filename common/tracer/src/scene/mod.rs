//! Scene description: the CENG795 XML format read into plain data (`desc`), with its
//! element tree (`dom`), PLY reader (`ply`), errors (`error`) and what its images cost
//! decoded (`image_cost`).

pub mod desc;
pub mod dom;
pub mod error;
pub mod image_cost;
pub mod parse;
pub mod ply;
pub mod relocate;

pub use desc::SceneDesc;
pub use error::{SceneError, SceneWarning};
pub use parse::{load_scene, parse_scene, parse_scene_outline, referenced_files};
