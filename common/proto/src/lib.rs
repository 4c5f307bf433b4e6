//! Tessera's protocol, the floor every other crate stands on: the REST contract between
//! the server and its users (`rest`), the tile protocol between the server and its
//! workers (`wire`), scene bundles (`bundle`), and the two value types the tracer shares
//! with the farm (`Rect`, `SceneWarning`). It depends on no other Tessera crate, so the
//! contract compiles without the tracer and cannot drift between its two ends.

pub mod bundle;
pub mod rect;
pub mod rest;
pub mod warning;
pub mod wire;

pub use rect::Rect;
pub use warning::SceneWarning;
