//! The one error type of the HTTP API: each variant has a stable `code`, an HTTP status and a message naming the field.

use axum::http::{header, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};
use serde::Serialize;

use crate::error_code::ErrorCode;
use crate::job::spec::SpecErrorKind;
use crate::material::MaterialError;
use crate::service::intake::IntakeError;
use crate::service::submission::SubmitError;
use crate::service::{JobState, ServiceError};

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ApiError {
    #[error("`{field}`: {message}")]
    InvalidSpec { field: String, message: String },
    #[error("`{field}`: {message}")]
    UnknownField { field: String, message: String },
    #[error("`{field}`: {message}")]
    MissingField { field: String, message: String },
    #[error("`{field}`: uploaded more than once (`target` and `target0` are the same field, as are `target_mask` and `target_mask0`)")]
    DuplicateField { field: String },
    #[error("the multipart body could not be read: {0}")]
    InvalidMultipart(String),
    #[error("{0}")]
    UnsupportedMediaType(String),
    #[error("{message}")]
    UnknownFormat { field: String, message: String },
    #[error("{message}")]
    InvalidImage { field: String, message: String },
    #[error("{message}")]
    UnsupportedImage { field: String, message: String },
    #[error("{message}")]
    ImageTooLarge { field: String, message: String },
    #[error("`spec.webhook`: {0}")]
    WebhookNotAllowed(String),
    #[error("the request body is larger than the limit of {limit} bytes (server flag --max-upload-bytes)")]
    PayloadTooLarge { limit: u64 },
    #[error("`{field}`: {message}")]
    InvalidQuery { field: String, message: String },
    #[error("the `{field}` header: {message}")]
    InvalidHeader { field: String, message: String },
    #[error("the job queue is full ({capacity} jobs waiting); retry after {retry_after_secs} s")]
    QueueFull {
        capacity: usize,
        retry_after_secs: u64,
    },
    #[error("no job with id `{0}`")]
    JobNotFound(String),
    #[error("job `{id}` has no file `{name}`")]
    FileNotFound { id: String, name: String },
    #[error("no route for {0}")]
    RouteNotFound(String),
    #[error("{method} is not allowed on {path}")]
    MethodNotAllowed { method: String, path: String },
    #[error("the job is {0}; it has not finished yet")]
    JobNotFinished(JobState),
    #[error("{0}")]
    Conflict(String),
    #[error("{0}")]
    IdempotencyKeyReused(String),
    #[error("the server is shutting down; retry later")]
    ShuttingDown,
    #[error("storage cannot keep jobs right now: {0}")]
    StorageUnavailable(String),
    #[error("{0}")]
    InvalidRequest(String),
    #[error("this server speaks HTTP/1.1, not HTTP/2: send the request over HTTP/1.1 (curl: --http1.1 instead of --http2-prior-knowledge)")]
    HttpVersionNotSupported,
    #[error("{0}")]
    RequestTimeout(String),
    #[error("the server holds its limit of {limit} connections; retry in a moment")]
    TooManyConnections { limit: usize },
    #[error("the server holds its limit of {budget} bytes of uploads in memory (server flag --max-buffered-upload-bytes); retry in a moment")]
    UploadsBusy { budget: u64 },
    #[error("{0}")]
    Unauthorized(String),
    #[error("requests from the origin `{0}` are not allowed (server flag --allowed-origins)")]
    OriginNotAllowed(String),
    #[error("the host name `{0}` is not served here (server flag --allowed-hosts)")]
    HostNotAllowed(String),
    #[error("internal error: {0}")]
    Internal(String),
}

/// Longest client-supplied text (a field name, a path, an id) echoed back in an error.
pub const MAX_ECHO_CHARS: usize = 64;

/// `s` cut to `MAX_ECHO_CHARS` characters, marked with "..." when cut: a client must not be able
/// to make error bodies (and log lines) as long as its request.
pub fn echo(s: &str) -> String {
    match s.char_indices().nth(MAX_ECHO_CHARS) {
        Some((i, _)) => format!("{}...", &s[..i]),
        None => s.to_string(),
    }
}

/// `s` cut to four times `MAX_ECHO_CHARS`: a message that quotes a client's host name.
fn echo_long(s: &str) -> String {
    match s.char_indices().nth(4 * MAX_ECHO_CHARS) {
        Some((i, _)) => format!("{}...", &s[..i]),
        None => s.to_string(),
    }
}

/// The body of every error response.
#[derive(Debug, Clone, Serialize)]
pub struct ErrorBody {
    pub code: &'static str,
    pub message: String,
    /// The request field at fault, when there is one (`spec.transfer.lr`, `target1`, ...).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub field: Option<String>,
}

impl ApiError {
    /// The row of the error-code table (`crate::error_code`) this error answers with.
    pub fn error_code(&self) -> ErrorCode {
        match self {
            ApiError::InvalidSpec { .. } => ErrorCode::InvalidSpec,
            ApiError::UnknownField { .. } => ErrorCode::UnknownField,
            ApiError::MissingField { .. } => ErrorCode::MissingField,
            ApiError::DuplicateField { .. } => ErrorCode::DuplicateField,
            ApiError::InvalidMultipart(_) => ErrorCode::InvalidMultipart,
            ApiError::UnsupportedMediaType(_) => ErrorCode::UnsupportedMediaType,
            ApiError::UnknownFormat { .. } => ErrorCode::UnknownFormat,
            ApiError::InvalidImage { .. } => ErrorCode::InvalidImage,
            ApiError::UnsupportedImage { .. } => ErrorCode::UnsupportedImage,
            ApiError::ImageTooLarge { .. } => ErrorCode::ImageTooLarge,
            ApiError::WebhookNotAllowed(_) => ErrorCode::WebhookNotAllowed,
            ApiError::PayloadTooLarge { .. } => ErrorCode::PayloadTooLarge,
            ApiError::InvalidQuery { .. } => ErrorCode::InvalidQuery,
            ApiError::InvalidHeader { .. } => ErrorCode::InvalidHeader,
            ApiError::QueueFull { .. } => ErrorCode::QueueFull,
            ApiError::JobNotFound(_) => ErrorCode::JobNotFound,
            ApiError::FileNotFound { .. } => ErrorCode::FileNotFound,
            ApiError::RouteNotFound(_) => ErrorCode::RouteNotFound,
            ApiError::MethodNotAllowed { .. } => ErrorCode::MethodNotAllowed,
            ApiError::JobNotFinished(_) => ErrorCode::JobNotFinished,
            ApiError::Conflict(_) => ErrorCode::Conflict,
            ApiError::IdempotencyKeyReused(_) => ErrorCode::IdempotencyKeyReused,
            ApiError::ShuttingDown => ErrorCode::ShuttingDown,
            ApiError::StorageUnavailable(_) => ErrorCode::StorageUnavailable,
            ApiError::InvalidRequest(_) => ErrorCode::InvalidRequest,
            ApiError::HttpVersionNotSupported => ErrorCode::HttpVersionNotSupported,
            ApiError::RequestTimeout(_) => ErrorCode::RequestTimeout,
            ApiError::TooManyConnections { .. } => ErrorCode::TooManyConnections,
            ApiError::UploadsBusy { .. } => ErrorCode::UploadsBusy,
            ApiError::Unauthorized(_) => ErrorCode::Unauthorized,
            ApiError::OriginNotAllowed(_) => ErrorCode::OriginNotAllowed,
            ApiError::HostNotAllowed(_) => ErrorCode::HostNotAllowed,
            ApiError::Internal(_) => ErrorCode::InternalError,
        }
    }

    pub fn code(&self) -> &'static str {
        self.error_code().as_str()
    }

    /// The table's status of the code (every code an `ApiError` maps to has one; a test checks).
    pub fn status(&self) -> StatusCode {
        self.error_code()
            .status()
            .and_then(|s| StatusCode::from_u16(s).ok())
            .unwrap_or(StatusCode::INTERNAL_SERVER_ERROR)
    }

    pub fn field(&self) -> Option<&str> {
        match self {
            ApiError::InvalidSpec { field, .. }
            | ApiError::UnknownField { field, .. }
            | ApiError::MissingField { field, .. }
            | ApiError::DuplicateField { field }
            | ApiError::UnknownFormat { field, .. }
            | ApiError::InvalidImage { field, .. }
            | ApiError::UnsupportedImage { field, .. }
            | ApiError::ImageTooLarge { field, .. }
            | ApiError::InvalidQuery { field, .. }
            | ApiError::InvalidHeader { field, .. } => Some(field),
            ApiError::WebhookNotAllowed(_) => Some("spec.webhook"),
            _ => None,
        }
    }

    pub fn body(&self) -> ErrorBody {
        let e = self.clone().clipped();
        ErrorBody {
            code: e.code(),
            message: e.to_string(),
            field: e.field().map(str::to_string),
        }
    }

    /// Client-supplied names cut short (`echo`), server paths cut from internal messages.
    fn clipped(self) -> ApiError {
        use ApiError::*;
        match self {
            UnknownField { field, message } => UnknownField {
                field: echo(&field),
                message,
            },
            DuplicateField { field } => DuplicateField {
                field: echo(&field),
            },
            InvalidQuery { field, message } => InvalidQuery {
                field: echo(&field),
                message,
            },
            InvalidHeader { field, message } => InvalidHeader {
                field: echo(&field),
                message,
            },
            JobNotFound(id) => JobNotFound(echo(&id)),
            FileNotFound { id, name } => FileNotFound {
                id: echo(&id),
                name: echo(&name),
            },
            RouteNotFound(r) => RouteNotFound(echo(&r)),
            MethodNotAllowed { method, path } => MethodNotAllowed {
                method: echo(&method),
                path: echo(&path),
            },
            OriginNotAllowed(o) => OriginNotAllowed(echo(&o)),
            HostNotAllowed(h) => HostNotAllowed(echo(&h)),
            Internal(m) => Internal(crate::service::store::without_paths(&m)),
            StorageUnavailable(m) => StorageUnavailable(crate::service::store::without_paths(&m)),
            WebhookNotAllowed(m) => WebhookNotAllowed(echo_long(&m)),
            other => other,
        }
    }

    /// The error a bare status from below the router stands for (hyper, tower layers): every
    /// answer gets a `{code, message}` body.
    pub fn from_status(status: StatusCode) -> ApiError {
        match status.as_u16() {
            404 => ApiError::RouteNotFound("this path".into()),
            408 => ApiError::RequestTimeout("the request took too long to arrive".into()),
            413 => ApiError::InvalidRequest("the request is too large".into()),
            415 => ApiError::UnsupportedMediaType("this content type is not accepted here".into()),
            431 => ApiError::InvalidRequest("the request headers are too large".into()),
            505 => ApiError::HttpVersionNotSupported,
            s if s >= 500 => ApiError::Internal(format!("the server answered {status}")),
            _ => ApiError::InvalidRequest(format!(
                "the request could not be read ({})",
                status.canonical_reason().unwrap_or("bad request")
            )),
        }
    }

    /// One value of every variant, for the contract test and the snapshots.
    pub fn examples() -> Vec<ApiError> {
        let f = |s: &str| s.to_string();
        vec![
            ApiError::InvalidSpec {
                field: f("spec.transfer.lr"),
                message: f("2 is out of range; a learning rate must be > 0 and <= 1"),
            },
            ApiError::UnknownField {
                field: f("texture"),
                message: f("unknown upload field"),
            },
            ApiError::MissingField {
                field: f("target"),
                message: f("at least one target photo is required"),
            },
            ApiError::DuplicateField {
                field: f("target0"),
            },
            ApiError::InvalidMultipart(f("incomplete field data")),
            ApiError::UnsupportedMediaType(f("POST /jobs takes multipart/form-data")),
            ApiError::UnknownFormat {
                field: f("albedo"),
                message: f("`albedo`: the file is not a PNG, JPEG, BMP or OpenEXR image"),
            },
            ApiError::InvalidImage {
                field: f("normal"),
                message: f("`normal`: the image could not be read"),
            },
            ApiError::UnsupportedImage {
                field: f("normal"),
                message: f("`normal`: the normal map is grayscale"),
            },
            ApiError::ImageTooLarge {
                field: f("target0"),
                message: f("`target0`: the image is 100000x100000 pixels"),
            },
            ApiError::WebhookNotAllowed(f("the host `localhost` resolves to 127.0.0.1, a loopback, private, link-local or otherwise non-public address; webhooks go to public hosts only (a server may allow a host with --webhook-allowed-hosts)")),
            ApiError::PayloadTooLarge { limit: 1024 },
            ApiError::InvalidQuery {
                field: f("state"),
                message: f("unknown state `done`"),
            },
            ApiError::InvalidHeader {
                field: f("Idempotency-Key"),
                message: f("the key must be 1 to 255 visible ASCII characters without spaces (e.g. a UUID)"),
            },
            ApiError::QueueFull {
                capacity: 8,
                retry_after_secs: 30,
            },
            ApiError::JobNotFound(f("4b0c1f4e-0000-4000-8000-000000000000")),
            ApiError::FileNotFound {
                id: f("4b0c1f4e-0000-4000-8000-000000000000"),
                name: f("albedo.png"),
            },
            ApiError::RouteNotFound(f("GET /nope")),
            ApiError::MethodNotAllowed {
                method: f("PUT"),
                path: f("/jobs"),
            },
            ApiError::JobNotFinished(JobState::Running),
            ApiError::Conflict(f("the job is already succeeded")),
            ApiError::IdempotencyKeyReused(f("the Idempotency-Key `order-17` was used for another request (job 4b0c1f4e-0000-4000-8000-000000000000); send a new key for a new job")),
            ApiError::ShuttingDown,
            ApiError::StorageUnavailable(f("the data folder's `jobs.sqlite3` was deleted since the server started; jobs would not survive a restart, so new ones are refused; restart the server")),
            ApiError::InvalidRequest(f("a request with both Transfer-Encoding and Content-Length is ambiguous; send one of them")),
            ApiError::HttpVersionNotSupported,
            ApiError::RequestTimeout(f("the request body arrived slower than 1024 bytes/s (server flag --min-body-rate)")),
            ApiError::TooManyConnections { limit: 512 },
            ApiError::UploadsBusy { budget: 536870912 },
            ApiError::Unauthorized(f("this server needs an API key: send `Authorization: Bearer <key>`")),
            ApiError::OriginNotAllowed(f("https://evil.example")),
            ApiError::HostNotAllowed(f("rebind.example:8080")),
            ApiError::Internal(f("database is locked")),
        ]
    }
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        if self.status().is_server_error() {
            tracing::error!(code = self.code(), "{self}");
        }
        let mut resp = (self.status(), axum::Json(self.body())).into_response();
        let retry = match &self {
            ApiError::QueueFull {
                retry_after_secs, ..
            } => Some(*retry_after_secs),
            ApiError::ShuttingDown
            | ApiError::TooManyConnections { .. }
            | ApiError::UploadsBusy { .. } => Some(5),
            ApiError::StorageUnavailable(_) => Some(30),
            _ => None,
        };
        if matches!(self, ApiError::Unauthorized(_)) {
            resp.headers_mut()
                .insert(header::WWW_AUTHENTICATE, HeaderValue::from_static("Bearer"));
        }
        if let Some(secs) = retry {
            resp.headers_mut()
                .insert(header::RETRY_AFTER, HeaderValue::from(secs));
        }
        resp
    }
}

impl From<MaterialError> for ApiError {
    fn from(e: MaterialError) -> Self {
        let field = e.field().unwrap_or("").to_string();
        let message = e.to_string();
        match e {
            MaterialError::UnknownFormat { .. } => ApiError::UnknownFormat { field, message },
            MaterialError::Corrupt { .. } => ApiError::InvalidImage { field, message },
            MaterialError::TooLarge { .. } => ApiError::ImageTooLarge { field, message },
            MaterialError::Unsupported { .. } => ApiError::UnsupportedImage { field, message },
            MaterialError::Encode { .. } => ApiError::Internal(message),
        }
    }
}

impl From<IntakeError> for ApiError {
    fn from(e: IntakeError) -> Self {
        match e {
            IntakeError::Spec(s) => match s.kind {
                SpecErrorKind::Invalid => ApiError::InvalidSpec {
                    field: s.field,
                    message: s.message,
                },
                SpecErrorKind::UnknownField => ApiError::UnknownField {
                    field: s.field,
                    message: s.message,
                },
                SpecErrorKind::MissingInput => ApiError::MissingField {
                    field: s.field,
                    message: s.message,
                },
            },
            IntakeError::Image(m) => m.into(),
            IntakeError::UnknownField { field, message } => {
                ApiError::UnknownField { field, message }
            }
            IntakeError::DuplicateField { field } => ApiError::DuplicateField { field },
            IntakeError::MissingField { field, message } => {
                ApiError::MissingField { field, message }
            }
        }
    }
}

impl From<ServiceError> for ApiError {
    fn from(e: ServiceError) -> Self {
        match e {
            ServiceError::NotFound(id) => ApiError::JobNotFound(id),
            ServiceError::QueueFull {
                capacity,
                retry_after_secs,
            } => ApiError::QueueFull {
                capacity,
                retry_after_secs,
            },
            ServiceError::NotFinished(s) => ApiError::JobNotFinished(s),
            ServiceError::AlreadyFinished(s) => {
                ApiError::Conflict(format!("the job is already {s}"))
            }
            ServiceError::Stopping => ApiError::Conflict(e.to_string()),
            ServiceError::IdempotencyKeyReused { key, job_id } => {
                ApiError::IdempotencyKeyReused(format!(
                    "the Idempotency-Key `{}` was used for another request (job {job_id}); send a new key for a new job",
                    echo(&key)
                ))
            }
            ServiceError::ShuttingDown => ApiError::ShuttingDown,
            ServiceError::StorageUnavailable(why) => ApiError::StorageUnavailable(why),
            // The database refused a write or read: a storage condition, retried by the client.
            ServiceError::Storage(e) => ApiError::StorageUnavailable(format!("{e:#}")),
            ServiceError::Internal(m) => ApiError::Internal(m),
        }
    }
}

impl From<SubmitError> for ApiError {
    fn from(e: SubmitError) -> Self {
        match e {
            SubmitError::Intake(e) => e.into(),
            SubmitError::WebhookNotAllowed(m) => ApiError::WebhookNotAllowed(m),
            SubmitError::Service(e) => e.into(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_examples_cover_every_http_code_of_the_table() {
        let mut from_examples: Vec<ErrorCode> = ApiError::examples()
            .iter()
            .map(|e| e.error_code())
            .collect();
        from_examples.sort_by_key(|c| c.as_str());
        from_examples.dedup();
        let mut table: Vec<ErrorCode> = ErrorCode::http().collect();
        table.sort_by_key(|c| c.as_str());
        assert_eq!(from_examples, table);
        for e in ApiError::examples() {
            assert_eq!(
                Some(e.status().as_u16()),
                e.error_code().status(),
                "{e:?}: the status comes from the table"
            );
        }
    }
}
