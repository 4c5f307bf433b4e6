//! `tessera gen`: procedural stress scenes in the CENG795 format, to show how build
//! time, memory and render time grow with size. A displaced sphere of N triangles (one
//! PLY mesh), and a forest: one displaced-sphere "tree" of T triangles placed N times by
//! MeshInstance, on a jittered grid with its own rotation and scale each.

use anyhow::{bail, Result};
use clap::Subcommand;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use crate::ply_out::write_ply;

#[derive(Subcommand, Debug)]
pub enum GenCommand {
    /// A bumpy sphere of about TRIANGLES triangles.
    Sphere {
        #[arg(long, default_value_t = 1_000_000)]
        triangles: usize,
        #[arg(long)]
        out: PathBuf,
        #[arg(long, default_value_t = 800)]
        resolution: u32,
    },
    /// INSTANCES copies of one tree of about TRIANGLES triangles over a ground plane.
    Forest {
        #[arg(long, default_value_t = 10_000)]
        instances: usize,
        #[arg(long, default_value_t = 10_000)]
        triangles: usize,
        #[arg(long)]
        out: PathBuf,
        #[arg(long, default_value_t = 800)]
        resolution: u32,
    },
}

/// A UV sphere of `rows` × `cols` quads (two triangles each, fans at the poles), its
/// radius displaced by a few waves so that no two triangles are alike.
struct Bumpy {
    rows: usize,
    cols: usize,
}

impl Bumpy {
    fn with_triangles(n: usize) -> Bumpy {
        let rows = ((n as f64 / 4.0).sqrt().round() as usize).max(2);
        Bumpy { rows, cols: (n / (2 * rows)).max(3) }
    }
    fn vertex_count(&self) -> usize {
        (self.rows - 1) * self.cols + 2
    }
    fn triangle_count(&self) -> usize {
        2 * self.cols * (self.rows - 1)
    }
    fn vertex(&self, k: usize) -> [f32; 3] {
        let (theta, phi) = if k == 0 {
            (0.0, 0.0)
        } else if k == self.vertex_count() - 1 {
            (std::f64::consts::PI, 0.0)
        } else {
            let (r, c) = ((k - 1) / self.cols + 1, (k - 1) % self.cols);
            (std::f64::consts::PI * r as f64 / self.rows as f64, std::f64::consts::TAU * c as f64 / self.cols as f64)
        };
        let bump = 1.0 + 0.06 * (7.0 * theta).sin() * (9.0 * phi).sin() + 0.02 * (23.0 * theta + 17.0 * phi).sin();
        [(bump * theta.sin() * phi.cos()) as f32, (bump * theta.cos()) as f32, (bump * theta.sin() * phi.sin()) as f32]
    }
    fn triangles(&self, emit: &mut dyn FnMut([u32; 3]) -> std::io::Result<()>) -> std::io::Result<()> {
        let (rows, cols) = (self.rows, self.cols);
        let ring = |r: usize, c: usize| (1 + (r - 1) * cols + c % cols) as u32;
        let south = (self.vertex_count() - 1) as u32;
        for c in 0..cols {
            emit([0, ring(1, c + 1), ring(1, c)])?;
            emit([south, ring(rows - 1, c), ring(rows - 1, c + 1)])?;
        }
        for r in 1..rows - 1 {
            for c in 0..cols {
                emit([ring(r, c), ring(r, c + 1), ring(r + 1, c)])?;
                emit([ring(r, c + 1), ring(r + 1, c + 1), ring(r + 1, c)])?;
            }
        }
        Ok(())
    }
    fn write(&self, path: &Path) -> Result<()> {
        write_ply(
            path,
            self.vertex_count(),
            self.triangle_count(),
            |emit| (0..self.vertex_count()).try_for_each(|k| emit(self.vertex(k))),
            |emit| self.triangles(emit),
        )
    }
}

/// A counter-based generator: the same scene for the same arguments, everywhere.
fn hash01(i: u64, salt: u64) -> f32 {
    let mut x = i.wrapping_mul(0x9e37_79b9_7f4a_7c15) ^ salt.wrapping_mul(0xbf58_476d_1ce4_e5b9);
    x ^= x >> 31;
    x = x.wrapping_mul(0x94d0_49bb_1331_11eb);
    x ^= x >> 29;
    (x >> 40) as f32 / (1u64 << 24) as f32
}

fn header(camera: (&str, &str), resolution: u32, name: &str) -> String {
    format!(
        "<Scene>\n  <MaxRecursionDepth>1</MaxRecursionDepth>\n  <BackgroundColor>40 50 70</BackgroundColor>\n\
         <Cameras><Camera id=\"1\" type=\"lookAt\"><Position>{}</Position><GazePoint>{}</GazePoint><Up>0 1 0</Up>\
         <FovY>45</FovY><NearDistance>1</NearDistance><ImageResolution>{resolution} {resolution}</ImageResolution>\
         <ImageName>{name}.png</ImageName></Camera></Cameras>\n\
         <Lights><AmbientLight>60 60 60</AmbientLight><DirectionalLight id=\"1\"><Direction>-1 -2 -1</Direction>\
         <Radiance>2 2 1.8</Radiance></DirectionalLight></Lights>\n\
         <Materials><Material id=\"1\"><AmbientReflectance>0.5 0.5 0.5</AmbientReflectance>\
         <DiffuseReflectance>90 110 70</DiffuseReflectance><SpecularReflectance>20 20 20</SpecularReflectance>\
         <PhongExponent>20</PhongExponent></Material>\
         <Material id=\"2\"><AmbientReflectance>0.5 0.5 0.5</AmbientReflectance>\
         <DiffuseReflectance>80 70 60</DiffuseReflectance></Material></Materials>\n",
        camera.0, camera.1
    )
}

pub fn run(cmd: GenCommand) -> Result<()> {
    let (path, instances, triangles) = match cmd {
        GenCommand::Sphere { triangles, out, resolution } => (sphere(triangles, &out, resolution)?, 1, triangles),
        GenCommand::Forest { instances, triangles, out, resolution } => {
            (forest(instances, triangles, &out, resolution)?, instances, triangles)
        }
    };
    println!("{}: {instances} × about {triangles} triangles", path.display());
    Ok(())
}

/// Writes a displaced sphere of about `triangles` triangles; returns its XML's path.
pub fn sphere(triangles: usize, out: &Path, resolution: u32) -> Result<PathBuf> {
    if triangles < 16 {
        bail!("--triangles must be at least 16");
    }
    std::fs::create_dir_all(out)?;
    let sphere = Bumpy::with_triangles(triangles);
    let name = format!("sphere_{}", sphere.triangle_count());
    sphere.write(&out.join(format!("{name}.ply")))?;
    let mut xml = header(("0 0.6 3.2", "0 0 0"), resolution, &name);
    let _ = write!(
        xml,
        "<Objects><Mesh id=\"1\" shadingMode=\"smooth\"><Material>1</Material><Faces plyFile=\"{name}.ply\"/></Mesh></Objects>\n</Scene>\n"
    );
    finish(out, &name, &xml)
}

/// Writes a forest of `instances` trees of about `triangles` triangles; returns its XML.
pub fn forest(instances: usize, triangles: usize, out: &Path, resolution: u32) -> Result<PathBuf> {
    if instances == 0 || triangles < 16 {
        bail!("--instances must be at least 1 and --triangles at least 16");
    }
    std::fs::create_dir_all(out)?;
    let tree = Bumpy::with_triangles(triangles);
    let name = format!("forest_{instances}x{}", tree.triangle_count());
    let ply = format!("{name}_tree.ply");
    tree.write(&out.join(&ply))?;
    // Trees 3 units apart on a square grid, each jittered, turned and scaled.
    let side = (instances as f64).sqrt().ceil() as usize;
    let extent = side as f32 * 3.0;
    let mut xml = header(
        (&format!("{} {} {}", -0.1 * extent, 0.35 * extent, -0.1 * extent), &format!("{0} 0 {0}", extent * 0.5)),
        resolution,
        &name,
    );
    xml.push_str("<Transformations>\n");
    for i in 0..instances {
        let (gx, gz) = ((i % side) as f32 * 3.0, (i / side) as f32 * 3.0);
        let (jx, jz) = (hash01(i as u64, 1) - 0.5, hash01(i as u64, 2) - 0.5);
        let s = 0.7 + 0.6 * hash01(i as u64, 3);
        let _ = writeln!(
            xml,
            "<Scaling id=\"{i}\">{s} {} {s}</Scaling><Rotation id=\"{i}\">{} 0 1 0</Rotation><Translation id=\"{i}\">{} {} {}</Translation>",
            s * 1.6,
            360.0 * hash01(i as u64, 4),
            gx + jx,
            s * 1.6,
            gz + jz
        );
    }
    let _ = write!(
        xml,
        "</Transformations>\n<VertexData>-10 0 -10\n{0} 0 -10\n{0} 0 {0}\n-10 0 {0}</VertexData>\n<Objects>\n\
         <Mesh id=\"ground\"><Material>2</Material><Faces>1 3 2\n1 4 3</Faces></Mesh>\n\
         <Mesh id=\"tree\" shadingMode=\"smooth\"><Material>1</Material>\
         <Transformations>s0 r0 t0</Transformations><Faces plyFile=\"{ply}\"/></Mesh>\n",
        extent + 10.0
    );
    // The mesh itself is the first tree; instances are the rest.
    for i in 1..instances {
        let _ = writeln!(
            xml,
            "<MeshInstance id=\"t{i}\" baseMeshId=\"tree\" resetTransform=\"true\"><Transformations>s{i} r{i} t{i}</Transformations></MeshInstance>"
        );
    }
    xml.push_str("</Objects>\n</Scene>\n");
    finish(out, &name, &xml)
}

fn finish(out: &Path, name: &str, xml: &str) -> Result<PathBuf> {
    let path = out.join(format!("{name}.xml"));
    std::fs::write(&path, xml).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
    Ok(path)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bumpy_spheres_have_the_triangles_they_promise_and_are_closed() {
        for n in [16usize, 1000, 100_000] {
            let s = Bumpy::with_triangles(n);
            if n >= 1000 {
                assert!((s.triangle_count() as f64 / n as f64 - 1.0).abs() < 0.1, "{n}: {}", s.triangle_count());
            }
            // Closed: every edge is shared by exactly two triangles, in opposite directions.
            let mut edges = std::collections::HashMap::new();
            let mut count = 0;
            s.triangles(&mut |t| {
                count += 1;
                for k in 0..3 {
                    *edges.entry((t[k], t[(k + 1) % 3])).or_insert(0) += 1;
                }
                Ok(())
            })
            .unwrap();
            assert_eq!(count, s.triangle_count());
            assert!(edges.iter().all(|(&(a, b), &c)| c == 1 && edges.get(&(b, a)) == Some(&1)), "{n}: not closed");
        }
    }
}
