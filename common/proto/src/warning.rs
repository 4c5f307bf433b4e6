//! A scene warning as data: the tracer's parser makes them, the farm keeps a job's
//! warnings and the command line and dashboard show them.

use serde::{Deserialize, Serialize};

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
