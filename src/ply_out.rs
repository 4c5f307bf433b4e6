//! Binary little-endian PLY output: vertices as float x y z, faces as uchar-counted int
//! triangles — the form every tracer and viewer reads.

use anyhow::{Context, Result};
use std::io::{BufWriter, Write};
use std::path::Path;

/// Streams a triangle mesh to `path`: `vertices` and `triangles` are called once each.
pub fn write_ply(
    path: &Path,
    vertex_count: usize,
    triangle_count: usize,
    vertices: impl FnOnce(&mut dyn FnMut([f32; 3]) -> std::io::Result<()>) -> std::io::Result<()>,
    triangles: impl FnOnce(&mut dyn FnMut([u32; 3]) -> std::io::Result<()>) -> std::io::Result<()>,
) -> Result<()> {
    let file = std::fs::File::create(path).with_context(|| format!("cannot create {}", path.display()))?;
    let mut w = BufWriter::with_capacity(1 << 20, file);
    let io = |e: std::io::Error| anyhow::anyhow!("{}: {e}", path.display());
    write!(
        w,
        "ply\nformat binary_little_endian 1.0\ncomment written by tessera\nelement vertex {vertex_count}\n\
         property float x\nproperty float y\nproperty float z\nelement face {triangle_count}\n\
         property list uchar int vertex_indices\nend_header\n"
    )
    .map_err(io)?;
    vertices(&mut |v| {
        for c in v {
            w.write_all(&c.to_le_bytes())?;
        }
        Ok(())
    })
    .map_err(io)?;
    triangles(&mut |t| {
        w.write_all(&[3])?;
        for i in t {
            w.write_all(&(i as i32).to_le_bytes())?;
        }
        Ok(())
    })
    .map_err(io)?;
    w.flush().map_err(io)
}
