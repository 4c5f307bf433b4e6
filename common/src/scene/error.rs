//! Errors of scene loading: each names the file and the place in it, and what was expected.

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
