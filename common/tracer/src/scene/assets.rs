//! The files a scene references (PLY meshes, images, environment maps), read from the XML
//! alone, so that an upload can be checked for missing files before anything is built.

use std::path::Path;

use super::dom::{parse_document, Element};
use super::error::SceneError;

#[derive(Debug, Clone, PartialEq, Eq)]
pub struct AssetRef {
    /// As written in the file, relative to the XML's folder.
    pub path: String,
    pub line: usize,
    pub element: String,
}

fn walk(el: &Element, out: &mut Vec<AssetRef>) {
    let mut push = |p: &str, el: &Element| {
        let p = p.trim();
        if !p.is_empty() {
            out.push(AssetRef { path: p.to_string(), line: el.line, element: el.name.clone() });
        }
    };
    match el.name.as_str() {
        "Faces" => {
            for a in ["plyFile", "binaryFile"] {
                if let Some(p) = el.attr(a) {
                    push(p, el);
                }
            }
        }
        "VertexData" | "TexCoordData" => {
            if let Some(p) = el.attr("binaryFile") {
                push(p, el);
            }
        }
        "Image" | "EnvMapName" | "BackgroundTexture" | "LightSource" => push(&el.text, el),
        "ImageName" if el.text.trim() != "perlin" => {
            // Camera/ImageName is an output, Texture/ImageName an input; only the
            // parent tells them apart, and the walk below passes only textures here.
            push(&el.text, el)
        }
        _ => {}
    }
    for c in &el.children {
        if c.name == "ImageName" && el.name == "Camera" {
            continue;
        }
        walk(c, out);
    }
}

/// Lists every file the scene references, in document order, without duplicates.
pub fn referenced_files(file: &Path, text: &str) -> Result<Vec<AssetRef>, SceneError> {
    let root = parse_document(file, text)?;
    let mut out = Vec::new();
    walk(&root, &mut out);
    let mut seen = std::collections::HashSet::new();
    out.retain(|a| seen.insert(a.path.clone()));
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lists_meshes_images_and_maps_but_not_outputs() {
        let xml = r#"<Scene><Cameras><Camera><ImageName>out.png</ImageName></Camera></Cameras>
            <Textures><Images><Image id="1">textures/a.jpg</Image></Images>
            <Texture><ImageName>perlin</ImageName></Texture><Texture><ImageName>t/b.png</ImageName></Texture></Textures>
            <Lights><SphericalDirectionalLight><EnvMapName>env.exr</EnvMapName></SphericalDirectionalLight></Lights>
            <Objects><Mesh><Faces plyFile="ply/m.ply"/></Mesh><Mesh><Faces plyFile="ply/m.ply"/></Mesh></Objects></Scene>"#;
        let refs: Vec<String> =
            referenced_files(Path::new("s.xml"), xml).unwrap().into_iter().map(|a| a.path).collect();
        assert_eq!(refs, ["textures/a.jpg", "t/b.png", "env.exr", "ply/m.ply"]);
    }
}
