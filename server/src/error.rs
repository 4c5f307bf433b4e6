//! The API's one error type: a status code and a JSON body
//! `{"error": {"code", "message", "details"}}`, and the extractors whose rejections
//! (a malformed JSON body, a path segment of the wrong type, a body past its limit) are
//! that error too, so that no answer of the API is axum's plain text.

use axum::extract::multipart::MultipartRejection;
use axum::extract::rejection::{BytesRejection, JsonRejection, PathRejection, QueryRejection};
use axum::extract::{FromRequest, FromRequestParts};
use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};
use axum::Json;
use serde_json::{json, Value};

#[derive(Debug)]
pub struct ApiError {
    pub status: StatusCode,
    pub code: &'static str,
    pub message: String,
    pub details: Value,
}

impl ApiError {
    pub fn new(status: StatusCode, code: &'static str, message: impl Into<String>) -> Self {
        ApiError { status, code, message: message.into(), details: Value::Null }
    }
    pub fn with_details(mut self, details: Value) -> Self {
        self.details = details;
        self
    }
    pub fn bad_request(message: impl Into<String>) -> Self {
        Self::new(StatusCode::BAD_REQUEST, "bad_request", message)
    }
    pub fn not_found(message: impl Into<String>) -> Self {
        Self::new(StatusCode::NOT_FOUND, "not_found", message)
    }
    pub fn unprocessable(code: &'static str, message: impl Into<String>) -> Self {
        Self::new(StatusCode::UNPROCESSABLE_ENTITY, code, message)
    }
    pub fn too_large(message: impl Into<String>) -> Self {
        Self::new(StatusCode::PAYLOAD_TOO_LARGE, "too_large", message)
    }
    /// 401 with `WWW-Authenticate: Bearer` (RFC 6750).
    pub fn unauthorized(message: impl Into<String>) -> Self {
        Self::new(StatusCode::UNAUTHORIZED, "unauthorized", message)
    }
    pub fn forbidden(message: impl Into<String>) -> Self {
        Self::new(StatusCode::FORBIDDEN, "forbidden", message)
    }
    pub fn conflict(message: impl Into<String>) -> Self {
        Self::new(StatusCode::CONFLICT, "conflict", message)
    }
    pub fn internal(e: impl std::fmt::Display) -> Self {
        tracing::error!("internal error: {e}");
        Self::new(StatusCode::INTERNAL_SERVER_ERROR, "internal", e.to_string())
    }
}

/// Longest piece of a request an error quotes back.
pub const MAX_QUOTE: usize = 200;

/// `text` as an error quotes it: at most `MAX_QUOTE` bytes (on a character boundary),
/// then how long it was. A 60 MiB name in a request is not sent back in the answer.
pub fn quoted(text: &str) -> String {
    if text.len() <= MAX_QUOTE {
        return text.to_string();
    }
    let mut end = MAX_QUOTE;
    while !text.is_char_boundary(end) {
        end -= 1;
    }
    format!("{}… ({} bytes)", &text[..end], text.len())
}

/// Longest message an error carries; past it the message is cut (a safety net: the
/// messages that quote a request quote it with `quoted`).
const MAX_MESSAGE: usize = 16 << 10;

impl From<anyhow::Error> for ApiError {
    fn from(e: anyhow::Error) -> Self {
        ApiError::internal(format!("{e:#}"))
    }
}

impl IntoResponse for ApiError {
    fn into_response(mut self) -> Response {
        if self.message.len() > MAX_MESSAGE {
            let mut end = MAX_MESSAGE;
            while !self.message.is_char_boundary(end) {
                end -= 1;
            }
            let total = self.message.len();
            self.message.truncate(end);
            self.message.push_str(&format!("… (cut from {total} bytes)"));
        }
        // The reason, on the request's own span (its id): a refused scene says what is
        // wrong with it to the operator too; other refusals only at debug.
        if self.status.is_server_error() {
            tracing::error!(code = self.code, "{}", self.message);
        } else if self.status == StatusCode::UNPROCESSABLE_ENTITY {
            tracing::info!(code = self.code, "refused: {}", self.message);
        } else {
            tracing::debug!(code = self.code, "refused: {}", self.message);
        }
        let body = json!({ "error": { "code": self.code, "message": self.message, "details": self.details } });
        let mut r = (self.status, Json(body)).into_response();
        if self.status == StatusCode::UNAUTHORIZED {
            r.headers_mut()
                .insert(axum::http::header::WWW_AUTHENTICATE, axum::http::HeaderValue::from_static("Bearer"));
        }
        r
    }
}

/// An axum rejection as the API's error: its status and its words.
fn rejected(status: StatusCode, text: String) -> ApiError {
    let code = match status {
        StatusCode::PAYLOAD_TOO_LARGE => "too_large",
        StatusCode::UNSUPPORTED_MEDIA_TYPE => "unsupported_media_type",
        StatusCode::UNPROCESSABLE_ENTITY => "invalid_body",
        _ => "bad_request",
    };
    ApiError::new(status, code, text)
}

/// 408: a body that fell behind its pace (`body_pace`).
/// The longest label a user gives a thing (a job's name, a reason), in characters.
pub const MAX_LABEL_CHARS: usize = 200;

/// A label a user gives (a job's name, a worker's reason): at most `MAX_LABEL_CHARS` as
/// sent, one line without control characters or bidirectional overrides (which would
/// reorder the rest of a list's row in a terminal or a page); trimmed.
pub fn checked_label(what: &str, text: &str) -> Result<String, ApiError> {
    if text.chars().count() > MAX_LABEL_CHARS {
        return Err(ApiError::bad_request(format!("{what} is longer than {MAX_LABEL_CHARS} characters")));
    }
    let bidi = |c: char| matches!(c, '\u{202a}'..='\u{202e}' | '\u{2066}'..='\u{2069}');
    if text.chars().any(|c| c.is_control() || bidi(c)) {
        return Err(ApiError::bad_request(format!(
            "{what} holds a control character (a line break, a tab, a direction override): give one plain line"
        )));
    }
    Ok(text.trim().to_string())
}

pub fn too_slow(text: String) -> ApiError {
    ApiError::new(StatusCode::REQUEST_TIMEOUT, "too_slow", text)
}

macro_rules! rejection_is_api_error {
    ($($t:ty),*) => {$(
        impl From<$t> for ApiError {
            fn from(r: $t) -> Self {
                if crate::body_pace::is_too_slow(&r) {
                    return too_slow(r.body_text());
                }
                rejected(r.status(), r.body_text())
            }
        }
    )*};
}
rejection_is_api_error!(JsonRejection, PathRejection, QueryRejection, BytesRejection, MultipartRejection);

/// `axum::Json`, refused with the API's error.
#[derive(FromRequest)]
#[from_request(via(axum::Json), rejection(ApiError))]
pub struct JsonBody<T>(pub T);

/// `axum::extract::Path`, refused with the API's error.
#[derive(FromRequestParts)]
#[from_request(via(axum::extract::Path), rejection(ApiError))]
pub struct PathParams<T>(pub T);

/// `axum::extract::Query`, refused with the API's error.
#[derive(FromRequestParts)]
#[from_request(via(axum::extract::Query), rejection(ApiError))]
pub struct QueryParams<T>(pub T);

/// A whole body as bytes (within the route's limit), refused with the API's error.
#[derive(FromRequest)]
#[from_request(rejection(ApiError))]
pub struct RawBody(pub axum::body::Bytes);

/// A multipart body, refused with the API's error when it is not one.
#[derive(FromRequest)]
#[from_request(rejection(ApiError))]
pub struct MultipartBody(pub axum::extract::Multipart);

/// 405 for a route that exists with other methods.
pub async fn method_not_allowed() -> ApiError {
    ApiError::new(StatusCode::METHOD_NOT_ALLOWED, "method_not_allowed", "this route does not take that method")
}

/// Runs blocking work (a parse, a hash, a store commit) off the runtime's threads; a
/// panic in it is an internal error, not a lost connection.
pub async fn blocking<T: Send + 'static>(f: impl FnOnce() -> T + Send + 'static) -> Result<T, ApiError> {
    tokio::task::spawn_blocking(f).await.map_err(ApiError::internal)
}
