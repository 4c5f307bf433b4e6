//! Errors and warnings of scene loading: each names the file and the place in it, and
//! what was expected (a warning for an unknown element also suggests the known name it
//! is closest to).

use std::path::PathBuf;

#[derive(Debug, thiserror::Error)]
pub enum SceneError {
    #[error("{}:{line}:{column}: malformed XML: {message}", file.display())]
    Xml { file: PathBuf, line: usize, column: usize, message: String },
    #[error("{}:{line}: <{element}>: {message}", file.display())]
    Element { file: PathBuf, line: usize, element: String, message: String },
    #[error("{}: {message}", file.display())]
    File { file: PathBuf, message: String },
    #[error("{}: unsupported feature: {feature}", file.display())]
    Unsupported { file: PathBuf, feature: String },
}

impl SceneError {
    pub fn file(file: impl Into<PathBuf>, message: impl Into<String>) -> Self {
        SceneError::File { file: file.into(), message: message.into() }
    }
}

pub use tessera_proto::SceneWarning;

/// The known name closest to `name`, if it is close enough to be a typo: an edit
/// distance (ignoring case) of at most a third of the name, and at least 1.
pub fn closest_name<'a>(name: &str, known: &[&'a str]) -> Option<&'a str> {
    let lower = name.to_ascii_lowercase();
    let limit = (name.chars().count() / 3).max(1);
    known
        .iter()
        .map(|k| (strsim::levenshtein(&lower, &k.to_ascii_lowercase()), *k))
        .filter(|(d, _)| *d <= limit)
        .min_by_key(|(d, _)| *d)
        .map(|(_, k)| k)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn typos_find_the_known_name() {
        let known = ["Cameras", "Lights", "Materials", "Objects"];
        assert_eq!(closest_name("Lihgts", &known), Some("Lights"));
        assert_eq!(closest_name("lights", &known), Some("Lights"));
        assert_eq!(closest_name("Fog", &known), None);
        assert_eq!(closest_name("NumSample", &["NumSamples", "ImageName"]), Some("NumSamples"));
        assert_eq!(closest_name("PointLigth", &["PointLight", "AreaLight"]), Some("PointLight"));
    }
}
