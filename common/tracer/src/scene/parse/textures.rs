//! The `Textures` section in both schemas: the 2020+ `Images/Image` + `TextureMap`, and
//! the 2017–2019 `Texture` (where one element can both colour and bump a surface, so it
//! becomes one or two texture maps).

use glam::Vec3;
use std::collections::HashMap;

use super::Parser;
use crate::scene::desc::{DecalMode, Interpolation, NoiseConversion, TextureDesc, TextureSource, Wrap};
use crate::scene::dom::Element;
use crate::scene::error::SceneError;

/// The texture maps of a scene and the ids objects use to name them.
#[derive(Default)]
pub(super) struct TextureTable {
    pub textures: Vec<TextureDesc>,
    /// `TextureMap` ids (named by an object's `Textures` list).
    pub map_ids: HashMap<String, usize>,
    /// Older `Texture` ids (named by an object's `Texture`): one or two maps each.
    pub old_ids: HashMap<String, Vec<usize>>,
    pub background: Option<usize>,
}

const TEXTURE_MAP_CHILDREN: &[&str] = &[
    "ImageId",
    "DecalMode",
    "Interpolation",
    "Normalizer",
    "BumpFactor",
    "NoiseConversion",
    "NoiseScale",
    "BlackColor",
    "WhiteColor",
    "Scale",
    "Offset",
];

const OLD_TEXTURE_CHILDREN: &[&str] = &[
    "ImageName",
    "Interpolation",
    "DecalMode",
    "Appearance",
    "Normalizer",
    "ScalingFactor",
    "BlackColor",
    "WhiteColor",
    "Offset",
    "Dimension3",
];

impl Parser {
    pub(super) fn textures(
        &mut self,
        tex: &Element,
        images: &HashMap<String, String>,
    ) -> Result<TextureTable, SceneError> {
        let mut table = TextureTable::default();
        for c in &tex.children {
            match c.name.as_str() {
                "Images" => {}
                "TextureMap" => {
                    let t = self.texture_map(c, images)?;
                    let index = table.textures.len();
                    if t.decal == DecalMode::ReplaceBackground {
                        self.set_background(&mut table, c, index);
                    }
                    table.map_ids.insert(self.id_attr(c), index);
                    table.textures.push(t);
                }
                "Texture" => {
                    let maps = self.old_texture(c)?;
                    let first = table.textures.len();
                    let indices: Vec<usize> = (first..first + maps.len()).collect();
                    for (k, t) in maps.into_iter().enumerate() {
                        if t.decal == DecalMode::ReplaceBackground {
                            self.set_background(&mut table, c, first + k);
                        }
                        table.textures.push(t);
                    }
                    table.old_ids.insert(self.id_attr(c), indices);
                }
                _ => self.warn_unknown("Textures", c, &["Images", "TextureMap", "Texture"]),
            }
        }
        Ok(table)
    }

    fn set_background(&mut self, table: &mut TextureTable, el: &Element, index: usize) {
        if table.background.is_some() {
            self.warn(el, "a second background texture replaces the first");
        }
        table.background = Some(index);
    }

    fn decal_mode(&self, el: Option<&Element>) -> Result<DecalMode, SceneError> {
        let Some(el) = el else { return Ok(DecalMode::ReplaceKd) };
        Ok(match el.text.trim() {
            "replace_kd" => DecalMode::ReplaceKd,
            "blend_kd" => DecalMode::BlendKd,
            "replace_ks" => DecalMode::ReplaceKs,
            "replace_all" => DecalMode::ReplaceAll,
            "replace_normal" => DecalMode::ReplaceNormal,
            "bump_normal" => DecalMode::BumpNormal,
            "replace_background" => DecalMode::ReplaceBackground,
            other => {
                return Err(self.err(
                    el,
                    format!(
                        "unknown DecalMode `{other}` (expected replace_kd, blend_kd, replace_ks, replace_all, \
                         replace_normal, bump_normal or replace_background)"
                    ),
                ))
            }
        })
    }

    fn interpolation(&self, el: &Element) -> Result<Interpolation, SceneError> {
        match el.child("Interpolation") {
            None => Ok(Interpolation::Nearest),
            Some(i) => match i.text.trim() {
                "bilinear" => Ok(Interpolation::Bilinear),
                "nearest" => Ok(Interpolation::Nearest),
                other => Err(self.err(i, format!("Interpolation must be nearest or bilinear, found `{other}`"))),
            },
        }
    }

    fn positive(&self, el: &Element, name: &str, default: f32) -> Result<f32, SceneError> {
        let v = self.opt_f32(el, name, default)?;
        if v <= 0.0 {
            return Err(self.err(el.child(name).unwrap_or(el), format!("{name} must be positive, found {v}")));
        }
        Ok(v)
    }

    fn texture_map(&mut self, t: &Element, images: &HashMap<String, String>) -> Result<TextureDesc, SceneError> {
        for ch in &t.children {
            if !TEXTURE_MAP_CHILDREN.contains(&ch.name.as_str()) {
                self.warn_unknown("TextureMap", ch, TEXTURE_MAP_CHILDREN);
            }
        }
        let source = match t.attr("type") {
            Some("image") => {
                let id_el = self.child(t, "ImageId")?;
                let id = id_el.text.trim();
                let path = images.get(id).ok_or_else(|| {
                    self.err(id_el, format!("unknown image id `{id}` (expected an id of Textures/Images/Image)"))
                })?;
                TextureSource::Image {
                    path: self.dir.join(path),
                    interpolation: self.interpolation(t)?,
                    wrap: Wrap::Repeat,
                }
            }
            Some("perlin") => {
                let conversion = match t.child("NoiseConversion") {
                    None => NoiseConversion::Linear,
                    Some(c) => match c.text.trim() {
                        "linear" => NoiseConversion::Linear,
                        "absval" => NoiseConversion::Absval,
                        other => {
                            return Err(
                                self.err(c, format!("NoiseConversion must be linear or absval, found `{other}`"))
                            )
                        }
                    },
                };
                TextureSource::Perlin { conversion, scale: self.positive(t, "NoiseScale", 1.0)? }
            }
            Some("checkerboard") => TextureSource::Checkerboard {
                black: self.opt_vec3(t, "BlackColor", Vec3::ZERO)?,
                white: self.opt_vec3(t, "WhiteColor", Vec3::ONE)?,
                scale: self.positive(t, "Scale", 1.0)?,
                offset: self.opt_f32(t, "Offset", 0.0)?,
            },
            Some("voronoi") => {
                self.unsupported(t, "TextureMap type=\"voronoi\"");
                TextureSource::Perlin { conversion: NoiseConversion::Linear, scale: 1.0 }
            }
            other => {
                return Err(self.err(
                    t,
                    format!("TextureMap type must be image, perlin or checkerboard, found {:?}", other.unwrap_or("")),
                ))
            }
        };
        Ok(TextureDesc {
            id: self.id_attr(t),
            line: t.line,
            source,
            decal: self.decal_mode(t.child("DecalMode"))?,
            normalizer: self.positive(t, "Normalizer", 255.0)?,
            bump_factor: self.opt_f32(t, "BumpFactor", 1.0)?,
            degamma: t.attr("degamma") == Some("true"),
        })
    }

    /// The older `Texture`: ImageName is a path, `perlin` or `checkerboard`; Appearance is the wrap mode
    /// of images (repeat | clamp) and the noise conversion of Perlin (patch | vein).
    fn old_texture(&mut self, t: &Element) -> Result<Vec<TextureDesc>, SceneError> {
        for ch in &t.children {
            if !OLD_TEXTURE_CHILDREN.contains(&ch.name.as_str()) {
                self.warn_unknown("Texture", ch, OLD_TEXTURE_CHILDREN);
            }
        }
        let name_el = self.child(t, "ImageName")?;
        let name = name_el.text.trim();
        if name != "perlin" && name != "checkerboard" {
            self.asset(name_el, name);
        }
        let appearance = t.child("Appearance").map(|a| (a, a.text.trim()));
        let source = if name == "perlin" {
            let conversion = match appearance {
                None | Some((_, "patch")) => NoiseConversion::Linear,
                Some((_, "vein")) => NoiseConversion::Absval,
                Some((a, other)) => {
                    return Err(self.err(a, format!("a Perlin texture's Appearance is patch or vein, found `{other}`")))
                }
            };
            TextureSource::Perlin { conversion, scale: self.positive(t, "ScalingFactor", 1.0)? }
        } else if name == "checkerboard" {
            // 2019's procedural checkerboard: the 2020 TextureMap's, with its scale
            // named ScalingFactor (SCENES.md).
            if let Some((a, _)) = appearance {
                self.warn(a, "ignored: a checkerboard has no Appearance");
            }
            TextureSource::Checkerboard {
                black: self.opt_vec3(t, "BlackColor", Vec3::ZERO)?,
                white: self.opt_vec3(t, "WhiteColor", Vec3::ONE)?,
                scale: self.positive(t, "ScalingFactor", 1.0)?,
                offset: self.opt_f32(t, "Offset", 0.0)?,
            }
        } else {
            let wrap = match appearance {
                None | Some((_, "repeat")) => Wrap::Repeat,
                Some((_, "clamp")) => Wrap::Clamp,
                Some((a, other)) => {
                    return Err(
                        self.err(a, format!("an image texture's Appearance is repeat or clamp, found `{other}`"))
                    )
                }
            };
            TextureSource::Image { path: self.dir.join(name), interpolation: self.interpolation(t)?, wrap }
        };
        let bump = t.attr("bumpmap") == Some("true");
        let bump_factor = match t.attr("bumpmapMultiplier") {
            None => 1.0,
            Some(v) => v
                .trim()
                .parse::<f32>()
                .ok()
                .filter(|f| f.is_finite())
                .ok_or_else(|| self.err(t, format!("bumpmapMultiplier must be a number, found `{v}`")))?,
        };
        let base = TextureDesc {
            id: self.id_attr(t),
            line: t.line,
            source,
            decal: DecalMode::ReplaceKd,
            normalizer: self.positive(t, "Normalizer", 255.0)?,
            bump_factor,
            degamma: t.attr("degamma") == Some("true"),
        };
        let mut out = Vec::new();
        // A bump map with no DecalMode only bumps; with one, it also colours.
        if t.child("DecalMode").is_some() || !bump {
            out.push(TextureDesc { decal: self.decal_mode(t.child("DecalMode"))?, ..base.clone() });
        }
        if bump {
            out.push(TextureDesc { decal: DecalMode::BumpNormal, ..base });
        }
        Ok(out)
    }

    /// An object's texture list: `Textures` ("1 3") or the older single `Texture`.
    pub(super) fn texture_refs(&self, o: &Element, table: &TextureTable) -> Result<Option<Vec<usize>>, SceneError> {
        let mut out = None;
        if let Some(el) = o.child("Textures") {
            let mut list = Vec::new();
            for id in el.text.split_whitespace() {
                let &i = table
                    .map_ids
                    .get(id)
                    .ok_or_else(|| self.err(el, format!("unknown texture id `{id}` (expected a TextureMap id)")))?;
                list.push(i);
            }
            out = Some(list);
        }
        if let Some(el) = o.child("Texture") {
            let id = el.text.trim();
            let list = table.old_ids.get(id).ok_or_else(|| self.err(el, format!("unknown texture id `{id}`")))?.clone();
            out.get_or_insert_with(Vec::new).extend(list);
        }
        Ok(out)
    }
}
