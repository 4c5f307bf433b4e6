//! `tessera export`: the scene's triangles in world space, every instance expanded, as
//! one PLY; and optionally the first camera's primary rays (one per pixel centre) as raw
//! little-endian f32 `ox oy oz dx dy dz` — so that other tracers (Embree, Mitsuba) can be
//! timed on exactly the same geometry and rays. Spheres are not triangles and are left
//! out (and counted).

use anyhow::{Context, Result};
use glam::{Mat4, Vec3};
use std::io::{BufWriter, Write};
use std::path::Path;

use tessera_tracer::scene::desc::MeshDesc;
use tessera_tracer::{load_scene, World};

use crate::ply_out::write_ply;

pub fn run(scene: &Path, ply: &Path, rays: Option<&Path>) -> Result<()> {
    let desc = load_scene(scene)?;
    // Every placement of every mesh, with its world transform.
    let placed: Vec<(&MeshDesc, Mat4)> = desc
        .meshes
        .iter()
        .map(|m| (m, m.transform))
        .chain(desc.instances.iter().map(|i| (&desc.meshes[i.mesh], i.transform)))
        .collect();
    let vertices: usize = placed.iter().map(|(m, _)| m.positions.len()).sum();
    let triangles: usize = placed.iter().map(|(m, _)| m.triangles.len()).sum();
    write_ply(
        ply,
        vertices,
        triangles,
        |emit| {
            for (m, xf) in &placed {
                for &p in &m.positions {
                    emit(xf.transform_point3(p).to_array())?;
                }
            }
            Ok(())
        },
        |emit| {
            let mut base = 0u32;
            for (m, _) in &placed {
                for t in &m.triangles {
                    emit(t.map(|i| i + base))?;
                }
                base += m.positions.len() as u32;
            }
            Ok(())
        },
    )?;
    println!(
        "{}: {triangles} triangles, {vertices} vertices from {} placements{}",
        ply.display(),
        placed.len(),
        if desc.spheres.is_empty() { String::new() } else { format!(" ({} spheres left out)", desc.spheres.len()) }
    );
    if let Some(path) = rays {
        let world = World::build_without_unsupported(&desc)?;
        let cam = world.cameras.first().context("the scene has no camera")?;
        let file = std::fs::File::create(path).with_context(|| format!("cannot create {}", path.display()))?;
        let mut w = BufWriter::new(file);
        for y in 0..cam.height {
            for x in 0..cam.width {
                let (o, d) = cam.ray(x as f32 + 0.5, y as f32 + 0.5);
                let o: Vec3 = world.frame.to_file(o);
                for v in [o.x, o.y, o.z, d.x, d.y, d.z] {
                    w.write_all(&v.to_le_bytes())?;
                }
            }
        }
        w.flush()?;
        println!("{}: {} rays of camera {} (f32 ox oy oz dx dy dz)", path.display(), cam.width * cam.height, cam.id);
    }
    Ok(())
}
