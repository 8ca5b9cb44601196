//! The HTTP layer: the axum router over the job service, and nothing else.

pub mod access;
pub mod conn;
pub mod error;
mod events;
mod files;
mod framing;
mod jobs;
pub mod page;
pub mod resource;
mod system;

use std::sync::Arc;
use std::time::Duration;

use axum::extract::{DefaultBodyLimit, FromRequestParts, Path};
use axum::http::request::Parts;
use axum::http::{header, Method, Uri};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};

use axum::Router;

pub use access::{Access, ApiKeys, Caller, OPEN_PATHS};
pub use conn::ConnLimits;
pub use error::{ApiError, ErrorBody};
pub use system::OPENAPI_JSON;

use crate::job::Defaults;
use crate::material::DecodeLimits;
use crate::service::submission::IntakeRules;
use crate::service::JobService;

/// Limits applied to submissions.
#[derive(Debug, Clone, Copy)]
pub struct Limits {
    /// Largest request body of `POST /jobs`, all parts together.
    pub max_upload_bytes: u64,
    /// Declared image dimensions accepted per upload.
    pub decode: DecodeLimits,
    /// Decoded pixel bytes (as the files store them) of all uploads of one submission together.
    pub max_decoded_bytes: u64,
    /// Upload bytes all submissions together may hold in memory at once (at least
    /// `max_upload_bytes`); a submission waits up to `upload_wait` for its share, then gets 503
    /// `uploads_busy` with Retry-After.
    pub max_buffered_upload_bytes: u64,
    pub upload_wait: Duration,
}

/// Submissions validated concurrently (see `Inner::decoding`).
const DECODE_CONCURRENCY: usize = 2;

/// Permits of the upload budget: at least one whole upload, at most what a semaphore holds.
fn upload_budget(limits: &Limits) -> usize {
    let bytes = limits
        .max_buffered_upload_bytes
        .max(limits.max_upload_bytes);
    usize::try_from(bytes)
        .unwrap_or(usize::MAX)
        .min(tokio::sync::Semaphore::MAX_PERMITS)
}

/// What the handlers share.
#[derive(Clone)]
pub struct AppState {
    inner: Arc<Inner>,
}

#[derive(Clone)]
struct Inner {
    service: Arc<JobService>,
    defaults: Defaults,
    manifest: serde_json::Value,
    limits: Limits,
    keep_alive: Duration,
    access: Access,
    /// How submissions are checked (the defaults and decoding limits above).
    intake: Arc<IntakeRules>,
    /// Submissions decoded at the same time: each decode holds a whole image's samples, so a
    /// burst of large uploads must not multiply that.
    decoding: Arc<tokio::sync::Semaphore>,
    /// Bytes of uploads held in memory, one permit a byte (`Limits::max_buffered_upload_bytes`).
    uploads: Arc<tokio::sync::Semaphore>,
}

impl AppState {
    /// `manifest` is the bundle manifest (for `/models`); `defaults` its resolved `defaults`
    /// (possibly adjusted by server flags).
    pub fn new(
        service: Arc<JobService>,
        manifest: serde_json::Value,
        defaults: Defaults,
        limits: Limits,
    ) -> AppState {
        let intake = Arc::new(IntakeRules {
            defaults: defaults.clone(),
            decode: limits.decode,
            max_decoded_bytes: limits.max_decoded_bytes,
        });
        AppState {
            inner: Arc::new(Inner {
                service,
                defaults,
                manifest,
                keep_alive: Duration::from_secs(15),
                access: Access::default(),
                intake,
                decoding: Arc::new(tokio::sync::Semaphore::new(DECODE_CONCURRENCY)),
                uploads: Arc::new(tokio::sync::Semaphore::new(upload_budget(&limits))),
                limits,
            }),
        }
    }

    /// How often an idle event stream sends a keep-alive comment.
    pub fn with_keep_alive(self, every: Duration) -> AppState {
        let mut inner = (*self.inner).clone();
        inner.keep_alive = every;
        AppState {
            inner: Arc::new(inner),
        }
    }

    /// Who may call (API keys, origins, hosts); open to everyone by default.
    pub fn with_access(self, access: Access) -> AppState {
        let mut inner = (*self.inner).clone();
        inner.access = access;
        AppState {
            inner: Arc::new(inner),
        }
    }

    pub(crate) fn service(&self) -> &Arc<JobService> {
        &self.inner.service
    }
}

/// Every (method, path) the router serves, in OpenAPI path syntax. The contract test checks
/// this list, the router and `proto/openapi.yaml` against each other.
pub const ROUTES: &[(&str, &str)] = &[
    ("POST", "/jobs"),
    ("GET", "/jobs"),
    ("GET", "/jobs/{id}"),
    ("DELETE", "/jobs/{id}"),
    ("POST", "/jobs/{id}/cancel"),
    ("GET", "/jobs/{id}/events"),
    ("GET", "/jobs/{id}/webhooks"),
    ("GET", "/jobs/{id}/result"),
    ("GET", "/jobs/{id}/result.zip"),
    ("GET", "/jobs/{id}/files/{name}"),
    ("GET", "/health"),
    ("GET", "/ready"),
    ("GET", "/models"),
    ("GET", "/metrics"),
    ("GET", "/openapi.json"),
    // The web page (`page.rs`).
    ("GET", "/"),
    ("GET", "/ui/app.js"),
    ("GET", "/ui/render.js"),
    ("GET", "/ui/app.css"),
];

pub fn router(state: AppState) -> Router {
    // Uploads of maps and photos are far beyond axum's 2 MB default; the limit is a server flag.
    let upload_limit = usize::try_from(state.inner.limits.max_upload_bytes).unwrap_or(usize::MAX);
    Router::new()
        .route(
            "/jobs",
            get(jobs::list)
                .post(jobs::submit)
                .layer(DefaultBodyLimit::max(upload_limit)),
        )
        .route("/jobs/{id}", get(jobs::get_job).delete(jobs::delete_job))
        .route("/jobs/{id}/cancel", post(jobs::cancel))
        .route("/jobs/{id}/events", get(events::stream))
        .route("/jobs/{id}/webhooks", get(jobs::webhooks))
        .route("/jobs/{id}/result", get(files::result))
        .route("/jobs/{id}/result.zip", get(files::result_zip))
        .route("/jobs/{id}/files/{*name}", get(files::file))
        .route("/health", get(system::health))
        .route("/ready", get(system::ready))
        .route("/models", get(system::models))
        .route("/metrics", get(system::metrics))
        .route("/openapi.json", get(system::openapi))
        .merge(page_routes())
        .fallback(not_found)
        .method_not_allowed_fallback(method_not_allowed)
        .layer(axum::middleware::from_fn_with_state(
            state.clone(),
            access::check,
        ))
        .layer(axum::middleware::map_response(json_errors))
        .layer(tower_http::trace::TraceLayer::new_for_http())
        .with_state(state)
}

fn page_routes() -> Router<AppState> {
    Router::new()
        .route("/", get(page::index))
        .route("/ui/app.js", get(page::app_js))
        .route("/ui/render.js", get(page::render_js))
        .route("/ui/app.css", get(page::app_css))
}

/// Errors made below the handlers (extractor rejections, body limits) come as plain text or
/// empty: give them the `{code, message}` body every other error has, keeping their status.
async fn json_errors(resp: Response) -> Response {
    let status = resp.status();
    let is_json = resp
        .headers()
        .get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .is_some_and(|v| v.starts_with("application/json"));
    if !(status.is_client_error() || status.is_server_error()) || is_json {
        return resp;
    }
    let mut json = ApiError::from_status(status).into_response();
    *json.status_mut() = status;
    for (name, value) in resp.headers() {
        if name != header::CONTENT_TYPE && name != header::CONTENT_LENGTH {
            json.headers_mut().insert(name, value.clone());
        }
    }
    json
}

/// `Path` whose rejection is an `ApiError` (JSON body), like every other answer.
pub(crate) struct ApiPath<T>(pub T);

impl<S: Send + Sync, T: serde::de::DeserializeOwned + Send> FromRequestParts<S> for ApiPath<T> {
    type Rejection = ApiError;

    async fn from_request_parts(parts: &mut Parts, state: &S) -> Result<Self, ApiError> {
        match Path::<T>::from_request_parts(parts, state).await {
            Ok(Path(v)) => Ok(ApiPath(v)),
            Err(e) => Err(ApiError::InvalidQuery {
                field: "path".into(),
                message: e.body_text(),
            }),
        }
    }
}

async fn not_found(method: Method, uri: Uri) -> ApiError {
    ApiError::RouteNotFound(format!("{method} {}", uri.path()))
}

async fn method_not_allowed(method: Method, uri: Uri) -> ApiError {
    ApiError::MethodNotAllowed {
        method: method.to_string(),
        path: uri.path().to_string(),
    }
}
