//! Benchmark scene lists: one scene per line, `NAME PATH [key=value ...]`, paths relative
//! to the list file, `#` starting a comment. Keys: `scale=` (of the resolution),
//! `reference=` (an image to judge against: a PNG or EXR the course shipped), `camera=`,
//! `reference_set=KEY=VALUE` (a `--set` for the converged reference's render alone, such
//! as a sampler of less variance: an unbiased estimator of the same image, whose own
//! noise then weighs less in the errors it measures).

use anyhow::{bail, Context, Result};
use std::path::{Path, PathBuf};

#[derive(Debug, Clone, PartialEq)]
pub struct BenchScene {
    pub name: String,
    pub path: PathBuf,
    pub scale: f32,
    /// The course's image, when there is one; otherwise a converged render is made.
    pub reference: Option<PathBuf>,
    pub camera: Option<String>,
    /// `--set` settings of the converged reference's render.
    pub reference_set: Vec<String>,
}

impl BenchScene {
    /// A scene at its own size and camera, judged against a converged render.
    fn new(name: String, path: PathBuf) -> Self {
        BenchScene { name, path, scale: 1.0, reference: None, camera: None, reference_set: Vec::new() }
    }
}

/// Reads `inputs`: list files (`.txt`) are expanded, XML files stand for themselves.
pub fn read_inputs(inputs: &[PathBuf]) -> Result<Vec<BenchScene>> {
    let mut scenes = Vec::new();
    for input in inputs {
        if input.extension().is_some_and(|e| e == "txt") {
            let text = std::fs::read_to_string(input).with_context(|| format!("cannot read {}", input.display()))?;
            scenes.extend(parse_list(&text, input)?);
        } else {
            let name = input.file_stem().and_then(|s| s.to_str()).unwrap_or("scene").to_string();
            scenes.push(BenchScene::new(name, input.clone()));
        }
    }
    let mut names = std::collections::HashSet::new();
    for s in &scenes {
        if !names.insert(s.name.clone()) {
            bail!("two benchmark scenes are named `{}`: names must be unique", s.name);
        }
    }
    Ok(scenes)
}

pub fn parse_list(text: &str, file: &Path) -> Result<Vec<BenchScene>> {
    let dir = file.parent().unwrap_or(Path::new("."));
    let mut out = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let line = line.split('#').next().unwrap_or("").trim();
        if line.is_empty() {
            continue;
        }
        let at = || format!("{}:{}", file.display(), i + 1);
        let mut words = line.split_whitespace();
        let (Some(name), Some(path)) = (words.next(), words.next()) else {
            bail!("{}: expected `NAME PATH [key=value ...]`", at());
        };
        let mut scene = BenchScene::new(name.to_string(), dir.join(path));
        for kv in words {
            let (k, v) = kv.split_once('=').with_context(|| format!("{}: expected key=value, not `{kv}`", at()))?;
            match k {
                "scale" => {
                    scene.scale = v
                        .parse()
                        .ok()
                        .filter(|s: &f32| *s > 0.0 && *s <= 16.0)
                        .with_context(|| format!("{}: scale must be a number in (0, 16], not `{v}`", at()))?
                }
                "reference" => scene.reference = Some(dir.join(v)),
                "camera" => scene.camera = Some(v.to_string()),
                "reference_set" if v.contains('=') => scene.reference_set.push(v.to_string()),
                "reference_set" => bail!("{}: reference_set takes KEY=VALUE (a --set), not `{v}`", at()),
                _ => bail!("{}: unknown key `{k}` (known: scale, reference, camera, reference_set)", at()),
            }
        }
        if scene.reference.is_some() && !scene.reference_set.is_empty() {
            bail!("{}: reference_set= is for a converged reference, not the course's image", at());
        }
        if scene.reference.is_some() && scene.scale != 1.0 {
            bail!("{}: a scene judged against the course's image renders at its size: drop scale=", at());
        }
        out.push(scene);
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lists_resolve_paths_and_reject_bad_lines() {
        let f = Path::new("/b/list.txt");
        let s = parse_list("# c\na x.xml scale=0.5\nb ../y.xml reference=r.png camera=2 # note\n", f).unwrap();
        assert_eq!(s[0].path, Path::new("/b/x.xml"));
        assert_eq!(s[0].scale, 0.5);
        assert_eq!(s[1].reference.as_deref(), Some(Path::new("/b/r.png")));
        assert_eq!(s[1].camera.as_deref(), Some("2"));
        let s = parse_list("c z.xml reference_set=sampler=importance", f).unwrap();
        assert_eq!(s[0].reference_set, ["sampler=importance"]);
        for bad in [
            "a",
            "a x.xml scale=0",
            "a x.xml foo=1",
            "a x.xml reference=r.png scale=0.5",
            "a x.xml reference_set=importance",
            "a x.xml reference=r.png reference_set=sampler=importance",
        ] {
            let e = parse_list(bad, f).unwrap_err().to_string();
            assert!(e.starts_with("/b/list.txt:1:"), "{e}");
        }
    }
}
