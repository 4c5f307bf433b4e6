//! PLY meshes through the `ply-rs-bw` crate (ASCII and binary, either endianness):
//! positions, optional normals and `u v`, faces of three or four vertices (quads split).

use glam::{Vec2, Vec3};
use ply_rs_bw::parser::Parser;
use ply_rs_bw::ply::{DefaultElement, Property};
use std::path::Path;

use super::error::SceneError;

/// A PLY file's geometry, indices 0-based into its own vertices.
#[derive(Debug, Default)]
pub struct PlyMesh {
    pub positions: Vec<Vec3>,
    pub normals: Option<Vec<Vec3>>,
    pub uvs: Option<Vec<Vec2>>,
    pub triangles: Vec<[u32; 3]>,
}

fn scalar(p: &Property) -> Option<f64> {
    Some(match *p {
        Property::Char(v) => v as f64,
        Property::UChar(v) => v as f64,
        Property::Short(v) => v as f64,
        Property::UShort(v) => v as f64,
        Property::Int(v) => v as f64,
        Property::UInt(v) => v as f64,
        Property::Float(v) => v as f64,
        Property::Double(v) => v,
        _ => return None,
    })
}

fn index_list(p: &Property) -> Option<Vec<i64>> {
    Some(match p {
        Property::ListChar(v) => v.iter().map(|&x| x as i64).collect(),
        Property::ListUChar(v) => v.iter().map(|&x| x as i64).collect(),
        Property::ListShort(v) => v.iter().map(|&x| x as i64).collect(),
        Property::ListUShort(v) => v.iter().map(|&x| x as i64).collect(),
        Property::ListInt(v) => v.iter().map(|&x| x as i64).collect(),
        Property::ListUInt(v) => v.iter().map(|&x| x as i64).collect(),
        _ => return None,
    })
}

/// Reads a PLY file; every failure names the file and what was wrong.
pub fn read_ply(path: &Path) -> Result<PlyMesh, SceneError> {
    let err = |m: String| SceneError::file(path, m);
    let file = std::fs::File::open(path).map_err(|e| err(format!("cannot open PLY file: {e}")))?;
    let mut reader = std::io::BufReader::new(file);
    let ply = Parser::<DefaultElement>::new()
        .read_ply(&mut reader)
        .map_err(|e| err(format!("malformed or truncated PLY: {e}")))?;
    let vertices = ply.payload.get("vertex").ok_or_else(|| err("PLY has no `vertex` element".into()))?;
    let faces = ply.payload.get("face").ok_or_else(|| err("PLY has no `face` element".into()))?;

    let get = |v: &DefaultElement, key: &str, i: usize| -> Result<Option<f32>, SceneError> {
        match v.get(key) {
            None => Ok(None),
            Some(p) => {
                let x = scalar(p).ok_or_else(|| err(format!("vertex {i}: property `{key}` is not a scalar")))? as f32;
                Ok(Some(x))
            }
        }
    };
    let mut mesh = PlyMesh { positions: Vec::with_capacity(vertices.len()), ..Default::default() };
    let has_normals = vertices.first().is_some_and(|v| v.contains_key("nx"));
    let has_uvs = vertices.first().is_some_and(|v| v.contains_key("u") || v.contains_key("s"));
    let mut normals = Vec::new();
    let mut uvs = Vec::new();
    for (i, v) in vertices.iter().enumerate() {
        let coord = |k: &str| -> Result<f32, SceneError> {
            let x = get(v, k, i)?.ok_or_else(|| err(format!("vertex {i} lacks `{k}`")))?;
            if !x.is_finite() {
                return Err(err(format!("vertex {i}: `{k}` is not finite ({x})")));
            }
            Ok(x)
        };
        mesh.positions.push(Vec3::new(coord("x")?, coord("y")?, coord("z")?));
        if has_normals {
            // A NaN normal is repaired later (the face normal is used), not rejected.
            let n = Vec3::new(
                get(v, "nx", i)?.unwrap_or(0.0),
                get(v, "ny", i)?.unwrap_or(0.0),
                get(v, "nz", i)?.unwrap_or(0.0),
            );
            normals.push(n);
        }
        if has_uvs {
            let u = get(v, "u", i)?.or(get(v, "s", i)?).unwrap_or(0.0);
            let w = get(v, "v", i)?.or(get(v, "t", i)?).unwrap_or(0.0);
            uvs.push(Vec2::new(u, w));
        }
    }
    if has_normals {
        mesh.normals = Some(normals);
    }
    if has_uvs {
        mesh.uvs = Some(uvs);
    }
    let n = mesh.positions.len() as i64;
    for (i, f) in faces.iter().enumerate() {
        let list = f
            .get("vertex_indices")
            .or_else(|| f.get("vertex_index"))
            .ok_or_else(|| err(format!("face {i} has no vertex_indices list")))?;
        let idx = index_list(list).ok_or_else(|| err(format!("face {i}: vertex_indices is not an integer list")))?;
        if let Some(&bad) = idx.iter().find(|&&k| k < 0 || k >= n) {
            return Err(err(format!("face {i}: vertex index {bad} out of range (the file has {n} vertices)")));
        }
        let idx: Vec<u32> = idx.iter().map(|&k| k as u32).collect();
        match idx.len() {
            3 => mesh.triangles.push([idx[0], idx[1], idx[2]]),
            4 => {
                mesh.triangles.push([idx[0], idx[1], idx[2]]);
                mesh.triangles.push([idx[0], idx[2], idx[3]]);
            }
            k => return Err(err(format!("face {i} has {k} vertices; only triangles and quads are supported"))),
        }
    }
    Ok(mesh)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::io::Write;

    fn write(dir: &Path, name: &str, bytes: &[u8]) -> std::path::PathBuf {
        let p = dir.join(name);
        std::fs::File::create(&p).unwrap().write_all(bytes).unwrap();
        p
    }

    fn binary(little: bool) -> Vec<u8> {
        let fmt = if little { "binary_little_endian" } else { "binary_big_endian" };
        let mut b = format!(
            "ply\nformat {fmt} 1.0\nelement vertex 4\nproperty float x\nproperty float y\nproperty float z\n\
             property float nx\nproperty float ny\nproperty float nz\nproperty float u\nproperty float v\n\
             element face 1\nproperty list uint8 int vertex_indices\nend_header\n"
        )
        .into_bytes();
        let verts = [[0.0f32, 0., 0.], [1., 0., 0.], [1., 1., 0.], [0., 1., 0.]];
        for v in verts {
            for x in v.iter().chain(&[0.0f32, 0., 1.]).chain(&[v[0], v[1]]) {
                b.extend(if little { x.to_le_bytes() } else { x.to_be_bytes() });
            }
        }
        b.push(4);
        for i in [0i32, 1, 2, 3] {
            b.extend(if little { i.to_le_bytes() } else { i.to_be_bytes() });
        }
        b
    }

    #[test]
    fn reads_binary_both_endians_with_quads_normals_uvs() {
        let d = tempfile::tempdir().unwrap();
        for little in [true, false] {
            let p = write(d.path(), "q.ply", &binary(little));
            let m = read_ply(&p).unwrap();
            assert_eq!(m.positions.len(), 4);
            assert_eq!(m.triangles, vec![[0, 1, 2], [0, 2, 3]]);
            assert_eq!(m.normals.as_ref().unwrap()[2], Vec3::Z);
            assert_eq!(m.uvs.as_ref().unwrap()[2], Vec2::new(1.0, 1.0));
        }
    }

    #[test]
    fn reads_ascii_uchar_uint_and_int32() {
        let d = tempfile::tempdir().unwrap();
        for (count, index) in [("uchar", "uint"), ("uint8", "int32"), ("uchar", "int")] {
            let text = format!(
                "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n\
                 element face 1\nproperty list {count} {index} vertex_index\nend_header\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n"
            );
            let p = write(d.path(), "a.ply", text.as_bytes());
            let m = read_ply(&p).unwrap();
            assert_eq!(m.triangles, vec![[0, 1, 2]]);
            assert!(m.normals.is_none() && m.uvs.is_none());
        }
    }

    #[test]
    fn truncated_and_missing_files_are_errors() {
        let d = tempfile::tempdir().unwrap();
        let mut b = binary(true);
        b.truncate(b.len() - 6);
        let p = write(d.path(), "t.ply", &b);
        let e = read_ply(&p).unwrap_err().to_string();
        assert!(e.contains("t.ply") && e.contains("truncated"), "{e}");
        let e = read_ply(&d.path().join("none.ply")).unwrap_err().to_string();
        assert!(e.contains("none.ply") && e.contains("cannot open"), "{e}");
    }

    #[test]
    fn out_of_range_index_is_an_error() {
        let d = tempfile::tempdir().unwrap();
        let text = "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n\
                    element face 1\nproperty list uchar int vertex_indices\nend_header\n0 0 0\n1 0 0\n0 1 0\n3 0 1 7\n";
        let p = write(d.path(), "r.ply", text.as_bytes());
        let e = read_ply(&p).unwrap_err().to_string();
        assert!(e.contains("out of range"), "{e}");
    }
}
