//! The one error type of the API: a stable code, the field at fault and a
//! message a person can act on, as the same JSON body on HTTP and WebSocket.

use axum::extract::rejection::{JsonRejection, PathRejection, QueryRejection};
use axum::extract::{FromRequest, FromRequestParts};
use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};
use schemars::JsonSchema;
use serde::Serialize;

use crate::registry::RegistryError;
use crate::session::SessionError;
use crate::wire::ErrorCode;

/// The body of every error response.
#[derive(Debug, Clone, PartialEq, Serialize, JsonSchema)]
pub struct ErrorBody {
    /// Stable, machine-readable: what went wrong, for a program to act on.
    pub code: ErrorCode,
    /// The dotted path of the field at fault (`obstacles[2].radius`), or
    /// null when no one field is.
    pub field: Option<String>,
    pub message: String,
}

/// An error with its HTTP status.
#[derive(Debug, Clone, PartialEq)]
pub struct ApiError {
    pub status: StatusCode,
    pub body: ErrorBody,
    /// Seconds for a `Retry-After` header, when the server knows them.
    pub retry_after: Option<u64>,
}

impl ApiError {
    pub fn new(status: StatusCode, code: ErrorCode, field: Option<String>, message: impl Into<String>) -> Self {
        Self { status, body: ErrorBody { code, field, message: message.into() }, retry_after: None }
    }

    /// No headroom for a newcomer: 503, the reason, and when to try again.
    pub fn over_capacity(r: crate::admission::Refusal) -> Self {
        let mut e = Self::unavailable(ErrorCode::OverCapacity, r.message);
        e.retry_after = Some(r.retry_after.as_secs().max(1));
        e
    }

    /// A value that breaks a rule, named by its field.
    pub fn invalid(field: impl Into<String>, message: impl Into<String>) -> Self {
        Self::new(StatusCode::UNPROCESSABLE_ENTITY, ErrorCode::InvalidField, Some(field.into()), message)
    }

    /// A size limit of the server's configuration.
    pub fn limit(field: impl Into<String>, message: impl Into<String>) -> Self {
        Self::new(StatusCode::UNPROCESSABLE_ENTITY, ErrorCode::LimitExceeded, Some(field.into()), message)
    }

    pub fn session_not_found(id: u64) -> Self {
        Self::new(
            StatusCode::NOT_FOUND,
            ErrorCode::SessionNotFound,
            Some("id".into()),
            format!("no session with id {id}"),
        )
    }

    pub fn not_found(message: impl Into<String>) -> Self {
        Self::new(StatusCode::NOT_FOUND, ErrorCode::NotFound, None, message)
    }

    pub fn conflict(code: ErrorCode, field: Option<String>, message: impl Into<String>) -> Self {
        Self::new(StatusCode::CONFLICT, code, field, message)
    }

    pub fn unavailable(code: ErrorCode, message: impl Into<String>) -> Self {
        Self::new(StatusCode::SERVICE_UNAVAILABLE, code, None, message)
    }

    pub fn rate_limited() -> Self {
        Self::new(StatusCode::TOO_MANY_REQUESTS, ErrorCode::RateLimited, None, "too many commands; slow down and retry")
    }

    pub fn internal(message: impl Into<String>) -> Self {
        Self::new(StatusCode::INTERNAL_SERVER_ERROR, ErrorCode::Internal, None, message)
    }

    /// The message, prefixed with the field, for logs.
    pub fn describe(&self) -> String {
        match &self.body.field {
            Some(f) => format!("{} {f}: {}", self.body.code, self.body.message),
            None => format!("{}: {}", self.body.code, self.body.message),
        }
    }
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        if self.status.is_server_error() && self.body.code == ErrorCode::Internal {
            tracing::error!(code = self.body.code.as_str(), message = %self.body.message, "request failed");
        } else {
            tracing::info!(status = self.status.as_u16(), code = self.body.code.as_str(), field = ?self.body.field, message = %self.body.message, "request rejected");
        }
        let mut r = (self.status, axum::Json(self.body)).into_response();
        // Both limits (session creation, commands) refill within a second.
        let retry_after = self.retry_after.or((self.status == StatusCode::TOO_MANY_REQUESTS).then_some(1));
        if let Some(s) = retry_after {
            r.headers_mut().insert(axum::http::header::RETRY_AFTER, axum::http::HeaderValue::from(s));
        }
        r
    }
}

impl From<SessionError> for ApiError {
    fn from(e: SessionError) -> Self {
        let message = e.to_string();
        match e {
            SessionError::Invalid { field, message } => ApiError::invalid(field, message),
            SessionError::Limit { field, message } => ApiError::limit(field, message),
            SessionError::ObstacleExists { field, .. } => {
                ApiError::conflict(ErrorCode::ObstacleExists, Some(field), message)
            }
            SessionError::ObstacleNotFound(_) => {
                ApiError::new(StatusCode::NOT_FOUND, ErrorCode::ObstacleNotFound, Some("obstacle_id".into()), message)
            }
            SessionError::NotPaused => ApiError::conflict(ErrorCode::NotPaused, None, message),
            SessionError::NotRunning(_) => ApiError::conflict(ErrorCode::SessionNotRunning, None, message),
            SessionError::Busy => ApiError::unavailable(ErrorCode::SessionBusy, message),
        }
    }
}

impl From<RegistryError> for ApiError {
    fn from(e: RegistryError) -> Self {
        let message = e.to_string();
        match e {
            RegistryError::Session(e) => e.into(),
            RegistryError::NotFound(id) => ApiError::session_not_found(id),
            RegistryError::Full(_) => ApiError::unavailable(ErrorCode::TooManySessions, message),
            RegistryError::ShuttingDown => ApiError::unavailable(ErrorCode::ShuttingDown, message),
            RegistryError::Cluster(_) => ApiError::unavailable(ErrorCode::ClusterUnavailable, message),
            RegistryError::OverBudget { what, message } => {
                ApiError::new(StatusCode::SERVICE_UNAVAILABLE, ErrorCode::OverBudget, Some(what.to_string()), message)
            }
            RegistryError::OverCapacity(r) => ApiError::over_capacity(r),
        }
    }
}

/// The serde error with the path of the field at fault, somewhere in a
/// rejection's chain of sources.
fn path_error_in<'a>(
    e: &'a (dyn std::error::Error + 'static),
) -> Option<&'a serde_path_to_error::Error<serde_json::Error>> {
    let mut cur = Some(e);
    while let Some(c) = cur {
        if let Some(p) = c.downcast_ref() {
            return Some(p);
        }
        cur = c.source();
    }
    None
}

impl From<JsonRejection> for ApiError {
    fn from(r: JsonRejection) -> Self {
        match &r {
            JsonRejection::MissingJsonContentType(_) => ApiError::new(
                StatusCode::UNSUPPORTED_MEDIA_TYPE,
                ErrorCode::UnsupportedMediaType,
                None,
                "send the body as JSON with Content-Type: application/json",
            ),
            _ if r.status() == StatusCode::PAYLOAD_TOO_LARGE => ApiError::new(
                StatusCode::PAYLOAD_TOO_LARGE,
                ErrorCode::PayloadTooLarge,
                None,
                "the request body is larger than the server's limit (max_body_bytes)",
            ),
            // serde_path_to_error (inside axum's `Json`) gives the path,
            // which we keep as the field; serde_json says what is wrong
            // and where (`at line L column C`).
            _ => match path_error_in(&r) {
                Some(e) => {
                    let path = e.path().to_string();
                    let field = (!path.is_empty() && path != ".").then_some(path);
                    ApiError::new(StatusCode::BAD_REQUEST, ErrorCode::InvalidJson, field, e.inner().to_string())
                }
                None => ApiError::new(StatusCode::BAD_REQUEST, ErrorCode::InvalidJson, None, r.body_text()),
            },
        }
    }
}

/// A JSON body whose rejections are [`ApiError`]s: exactly one JSON
/// object (no trailing data, not an array or a number), then read into
/// `T`, whose unknown fields are refused.
pub struct ApiJson<T>(pub T);

impl<T: serde::de::DeserializeOwned + JsonSchema + 'static, S: Send + Sync> FromRequest<S> for ApiJson<T> {
    type Rejection = ApiError;

    async fn from_request(req: axum::extract::Request, state: &S) -> Result<Self, ApiError> {
        // axum's `Json` checks the content type and the size, and refuses
        // bad syntax and trailing data.
        let axum::Json(mut value) = axum::Json::<serde_json::Value>::from_request(req, state).await?;
        let kind = match &value {
            serde_json::Value::Object(_) => None,
            serde_json::Value::Array(_) => Some("an array"),
            serde_json::Value::String(_) => Some("a string"),
            serde_json::Value::Number(_) => Some("a number"),
            serde_json::Value::Bool(_) => Some("a boolean"),
            serde_json::Value::Null => Some("null"),
        };
        if let Some(kind) = kind {
            return Err(ApiError::new(
                StatusCode::BAD_REQUEST,
                ErrorCode::InvalidJson,
                None,
                format!("the body must be one JSON object, not {kind}"),
            ));
        }
        crate::wire::conform::conform::<T>(&mut value).map_err(|m| {
            ApiError::new(
                StatusCode::BAD_REQUEST,
                ErrorCode::InvalidJson,
                (!m.path.is_empty()).then_some(m.path),
                m.message,
            )
        })?;
        serde_path_to_error::deserialize(value).map(ApiJson).map_err(|e| {
            let path = e.path().to_string();
            let field = (!path.is_empty() && path != ".").then_some(path);
            ApiError::new(StatusCode::BAD_REQUEST, ErrorCode::InvalidJson, field, e.into_inner().to_string())
        })
    }
}

/// A path whose rejections are [`ApiError`]s.
#[derive(FromRequestParts)]
#[from_request(via(axum::extract::Path), rejection(ApiError))]
pub struct ApiPath<T>(pub T);

impl From<PathRejection> for ApiError {
    fn from(e: PathRejection) -> Self {
        path_error(e)
    }
}

fn path_error(e: PathRejection) -> ApiError {
    use axum::extract::path::ErrorKind;
    // Our routes name their parameters `id`, then `obstacle_id` or `name`.
    let field = match &e {
        PathRejection::FailedToDeserializePathParams(d) => match d.kind() {
            ErrorKind::ParseErrorAtKey { key, .. } | ErrorKind::InvalidUtf8InPathParam { key } => key.clone(),
            ErrorKind::ParseErrorAtIndex { index, .. } => {
                ["id", "obstacle_id"].get(*index).unwrap_or(&"id").to_string()
            }
            _ => "id".to_string(),
        },
        _ => "id".to_string(),
    };
    ApiError::new(
        StatusCode::BAD_REQUEST,
        ErrorCode::InvalidField,
        Some(field),
        format!("bad path parameter: {}", e.body_text()),
    )
}

/// A query string whose rejections are [`ApiError`]s.
#[derive(FromRequestParts)]
#[from_request(via(axum::extract::Query), rejection(ApiError))]
pub struct ApiQuery<T>(pub T);

impl From<QueryRejection> for ApiError {
    fn from(e: QueryRejection) -> Self {
        query_error(e)
    }
}

fn query_error(e: QueryRejection) -> ApiError {
    ApiError::new(StatusCode::BAD_REQUEST, ErrorCode::InvalidField, Some("query".into()), e.body_text())
}
