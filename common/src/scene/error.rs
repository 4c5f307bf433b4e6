//! Errors and warnings of scene loading: each names the file and the place in it, and
//! what was expected (a warning for an unknown element also suggests the known name it
//! is closest to).

use serde::{Deserialize, Serialize};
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

/// Something in a scene that is read but ignored or changed: an unknown element, a value
/// capped, a second definition replacing the first. Data, so that it can travel (the
/// farm keeps a job's warnings and shows them).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct SceneWarning {
    /// The scene file, as the caller named it.
    pub file: String,
    pub line: usize,
    pub element: String,
    pub message: String,
    /// For an unknown element: the known one its name is closest to.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub suggestion: Option<String>,
}

impl std::fmt::Display for SceneWarning {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}:{}: <{}>: {}", self.file, self.line, self.element, self.message)?;
        if let Some(s) = &self.suggestion {
            write!(f, " (did you mean <{s}>?)")?;
        }
        Ok(())
    }
}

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
