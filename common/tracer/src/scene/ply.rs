//! PLY meshes through the `ply-rs-bw` crate (ASCII and binary, either endianness):
//! positions, optional normals and `u v`, faces of three or four vertices (quads split).

use glam::{Vec2, Vec3};
use ply_rs_bw::parser::{Parser, Reader};
use ply_rs_bw::ply::{DefaultElement, Property, PropertyAccess, PropertyAccessResult};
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

/// One vertex, read straight into place (ply-rs' generic elements are a map per vertex:
/// hundreds of bytes each, which a million-triangle mesh cannot afford).
#[derive(Clone, Copy)]
struct Vertex {
    p: [f32; 3],
    n: [f32; 3],
    uv: [f32; 2],
    /// A position, normal or uv property that is not a scalar.
    bad: bool,
}

impl PropertyAccess for Vertex {
    fn new() -> Self {
        Vertex { p: [0.0; 3], n: [0.0; 3], uv: [0.0; 2], bad: false }
    }
    fn set_property(&mut self, key: &str, property: Property) -> PropertyAccessResult {
        let slot = match key {
            "x" => &mut self.p[0],
            "y" => &mut self.p[1],
            "z" => &mut self.p[2],
            "nx" => &mut self.n[0],
            "ny" => &mut self.n[1],
            "nz" => &mut self.n[2],
            "u" | "s" => &mut self.uv[0],
            "v" | "t" => &mut self.uv[1],
            _ => return PropertyAccessResult::Ignored,
        };
        match scalar(&property) {
            Some(x) => *slot = x as f32,
            None => self.bad = true,
        }
        PropertyAccessResult::Set
    }
}

/// One face: up to four indices kept inline; `count` says how many the file gave.
#[derive(Clone, Copy)]
struct Face {
    idx: [i64; 4],
    count: usize,
    /// The index list is missing or not a list of integers.
    bad: bool,
}

impl PropertyAccess for Face {
    fn new() -> Self {
        Face { idx: [0; 4], count: 0, bad: true }
    }
    fn set_property(&mut self, key: &str, property: Property) -> PropertyAccessResult {
        if key != "vertex_indices" && key != "vertex_index" {
            return PropertyAccessResult::Ignored;
        }
        fn fill<T: Copy + Into<i64>>(f: &mut Face, v: &[T]) {
            f.count = v.len();
            for (slot, &x) in f.idx.iter_mut().zip(v) {
                *slot = x.into();
            }
            f.bad = false;
        }
        match &property {
            Property::ListChar(v) => fill(self, v),
            Property::ListUChar(v) => fill(self, v),
            Property::ListShort(v) => fill(self, v),
            Property::ListUShort(v) => fill(self, v),
            Property::ListInt(v) => fill(self, v),
            Property::ListUInt(v) => fill(self, v),
            _ => self.bad = true,
        }
        PropertyAccessResult::Set
    }
}

/// Checks a PLY file's header against the file's size without reading its payload: a
/// header claiming more elements than the file could hold (at least one byte a value in
/// ASCII, a scalar's size in binary) is refused. What an upload checks; `read_ply` would
/// find the same on a worker, after the job was accepted.
pub fn check_ply_header(path: &Path) -> Result<(), SceneError> {
    use ply_rs_bw::ply::{Encoding, PropertyType, ScalarType};
    let err = |m: String| SceneError::file(path, m);
    let file = std::fs::File::open(path).map_err(|e| err(format!("cannot open PLY file: {e}")))?;
    let size = file.metadata().map_err(|e| err(format!("cannot read PLY file: {e}")))?.len();
    // A header is a few hundred bytes; reading stops at 1 MiB whatever the file says.
    let mut reader = Reader::new(std::io::BufReader::new(std::io::Read::take(file, 1 << 20)));
    let header = Parser::<DefaultElement>::new()
        .read_header(&mut reader)
        .map_err(|e| err(format!("malformed PLY header: {e}")))?;
    for name in ["vertex", "face"] {
        if !header.elements.contains_key(name) {
            return Err(err(format!("PLY has no `{name}` element")));
        }
    }
    let bytes = |t: &ScalarType| match t {
        ScalarType::Char | ScalarType::UChar => 1u128,
        ScalarType::Short | ScalarType::UShort => 2,
        ScalarType::Int | ScalarType::UInt | ScalarType::Float => 4,
        ScalarType::Double => 8,
    };
    let mut need = 0u128;
    for (_, e) in &header.elements {
        let each: u128 = e
            .properties
            .values()
            .map(|p| match (&header.encoding, &p.data_type) {
                // A digit and a separator.
                (Encoding::Ascii, _) => 2,
                (_, PropertyType::Scalar(t)) => bytes(t),
                (_, PropertyType::List(count, _)) => bytes(count),
            })
            .sum();
        need += e.count as u128 * each;
        if need > size as u128 {
            return Err(err(format!(
                "the header claims {} `{}` elements, which need at least {need} bytes, but the file has {size}",
                e.count, e.name
            )));
        }
    }
    Ok(())
}

/// Reads a PLY file; every failure names the file and what was wrong.
pub fn read_ply(path: &Path) -> Result<PlyMesh, SceneError> {
    let err = |m: String| SceneError::file(path, m);
    let file = std::fs::File::open(path).map_err(|e| err(format!("cannot open PLY file: {e}")))?;
    let mut reader = Reader::new(std::io::BufReader::with_capacity(1 << 20, file));
    let malformed = |e: ply_rs_bw::parser::ParseError| err(format!("malformed or truncated PLY: {e}"));
    let header = Parser::<Vertex>::new().read_header(&mut reader).map_err(malformed)?;
    let (mut vertices, mut faces) = (None, None);
    let has = |name: &str| header.elements.get("vertex").is_some_and(|v| v.properties.contains_key(name));
    let (has_normals, has_uvs) = (has("nx"), has("u") || has("s"));
    for k in ["x", "y", "z"] {
        if header.elements.contains_key("vertex") && !has(k) {
            return Err(err(format!("PLY vertices lack `{k}`")));
        }
    }
    // Elements must be read in the header's order; others are read and dropped.
    for (_, element) in &header.elements {
        match element.name.as_str() {
            "vertex" => {
                vertices = Some(
                    Parser::<Vertex>::new()
                        .read_payload_for_element(&mut reader, element, &header)
                        .map_err(malformed)?,
                )
            }
            "face" => {
                faces = Some(
                    Parser::<Face>::new().read_payload_for_element(&mut reader, element, &header).map_err(malformed)?,
                )
            }
            _ => {
                Parser::<DefaultElement>::new()
                    .read_payload_for_element(&mut reader, element, &header)
                    .map_err(malformed)?;
            }
        }
    }
    let vertices = vertices.ok_or_else(|| err("PLY has no `vertex` element".into()))?;
    let faces = faces.ok_or_else(|| err("PLY has no `face` element".into()))?;

    let mut mesh = PlyMesh { positions: Vec::with_capacity(vertices.len()), ..Default::default() };
    for (i, v) in vertices.iter().enumerate() {
        if v.bad {
            return Err(err(format!("vertex {i}: a position, normal or uv property is not a scalar")));
        }
        if let Some(k) = (0..3).find(|&k| !v.p[k].is_finite()) {
            return Err(err(format!("vertex {i}: `{}` is not finite ({})", ["x", "y", "z"][k], v.p[k])));
        }
        mesh.positions.push(Vec3::from_array(v.p));
    }
    // A NaN normal is repaired later (the face normal is used), not rejected.
    if has_normals {
        mesh.normals = Some(vertices.iter().map(|v| Vec3::from_array(v.n)).collect());
    }
    if has_uvs {
        mesh.uvs = Some(vertices.iter().map(|v| Vec2::from_array(v.uv)).collect());
    }
    drop(vertices);
    let n = mesh.positions.len() as i64;
    mesh.triangles.reserve(faces.len());
    for (i, f) in faces.iter().enumerate() {
        if f.bad {
            return Err(err(format!("face {i} has no vertex_indices list of integers")));
        }
        let idx = &f.idx[..f.count.min(4)];
        if let Some(&bad) = idx.iter().find(|&&k| k < 0 || k >= n) {
            return Err(err(format!("face {i}: vertex index {bad} out of range (the file has {n} vertices)")));
        }
        let idx: [u32; 4] = f.idx.map(|k| k as u32);
        match f.count {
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

    /// A header that claims far more than the file holds is an error, found without
    /// allocating for the claim (the process's peak memory is the check).
    #[test]
    fn huge_claimed_counts_are_errors_not_allocations() {
        let d = tempfile::tempdir().unwrap();
        for format in ["ascii", "binary_little_endian"] {
            let header = format!(
                "ply\nformat {format} 1.0\nelement vertex 2147483648\nproperty float x\nproperty float y\n\
                 property float z\nelement face 2147483648\nproperty list uchar int vertex_indices\nend_header\n"
            );
            let p = write(d.path(), "huge.ply", format!("{header}0 0 0\n").as_bytes());
            let before = peak_rss_kib();
            let e = read_ply(&p).expect_err("a truncated PLY must be refused");
            assert!(e.to_string().contains("huge.ply"), "{e}");
            let grew = peak_rss_kib().saturating_sub(before);
            assert!(grew < 64 * 1024, "{format}: reading grew peak memory by {grew} KiB");
        }
    }

    #[test]
    fn headers_are_checked_against_the_file_size() {
        let d = tempfile::tempdir().unwrap();
        let huge = "ply\nformat binary_little_endian 1.0\nelement vertex 2147483648\nproperty float x\n\
                    property float y\nproperty float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n";
        let e = check_ply_header(&write(d.path(), "huge.ply", huge.as_bytes())).unwrap_err().to_string();
        assert!(e.contains("huge.ply") && e.contains("2147483648 `vertex`"), "{e}");
        assert!(check_ply_header(&write(d.path(), "ok.ply", &binary(true))).is_ok());
        let e = check_ply_header(&write(d.path(), "junk.ply", b"not a ply")).unwrap_err().to_string();
        assert!(e.contains("malformed PLY header"), "{e}");
    }

    fn peak_rss_kib() -> u64 {
        let s = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
        s.lines().find(|l| l.starts_with("VmHWM:")).and_then(|l| l.split_whitespace().nth(1)?.parse().ok()).unwrap_or(0)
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
