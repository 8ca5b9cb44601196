//! Job routes: submit (multipart), list, get, cancel, delete.

use axum::body::Bytes;
use axum::extract::multipart::{MultipartError, MultipartRejection};
use axum::extract::rejection::QueryRejection;
use axum::extract::{Multipart, Query, State};
use axum::http::{header, HeaderMap, StatusCode};
use axum::response::IntoResponse;
use axum::Json;
use serde::Deserialize;

use super::access::Caller;
use super::resource::{JobList, JobResource};
use super::{ApiError, ApiPath, AppState};
use crate::service::intake::{self, Upload};
use crate::service::submission::Submission;
use crate::service::{Idempotency, JobRecord, JobState, ServiceError, Submitted};

/// The job, if `caller` may see it: another key's job is "not found", like a job that does
/// not exist, so ids of others' jobs cannot even be confirmed.
/// Store lookups are indexed single-row queries (well under a millisecond on a local SQLite
/// file or a nearby PostgreSQL), so handlers make them inline rather than hopping to the
/// blocking pool.
pub(super) fn load(app: &AppState, caller: &Caller, id: &str) -> Result<JobRecord, ApiError> {
    app.service()
        .store()
        .get(id)
        .map_err(|e| ApiError::Internal(e.to_string()))?
        .filter(|rec| caller.sees(rec.owner.as_deref()))
        .ok_or_else(|| ApiError::JobNotFound(id.into()))
}

pub(super) fn resource(app: &AppState, rec: &JobRecord) -> JobResource {
    let position = if rec.state == JobState::Queued {
        app.service().queue_position(&rec.id)
    } else {
        None
    };
    JobResource::new(rec, position)
}

async fn blocking<T: Send + 'static>(
    f: impl FnOnce() -> Result<T, ApiError> + Send + 'static,
) -> Result<T, ApiError> {
    tokio::task::spawn_blocking(f)
        .await
        .map_err(|e| ApiError::Internal(format!("a blocking task failed: {e}")))?
}

pub(super) async fn submit(
    State(app): State<AppState>,
    caller: Caller,
    headers: HeaderMap,
    multipart: Result<Multipart, MultipartRejection>,
) -> Result<impl IntoResponse, ApiError> {
    let limit = app.inner.limits.max_upload_bytes;
    // Refuse a declared oversize body before reading any of it.
    let declared = headers
        .get(header::CONTENT_LENGTH)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.parse::<u64>().ok());
    if declared.is_some_and(|n| n > limit) {
        return Err(ApiError::PayloadTooLarge { limit });
    }
    // Held until the submission is answered: the uploads are in memory until then.
    let mut share = UploadShare::new(&app);
    share.grow_to(declared.unwrap_or(0)).await?;
    let multipart = multipart.map_err(|_| {
        let got = headers.get(header::CONTENT_TYPE).and_then(|v| v.to_str().ok()).unwrap_or("no content type");
        ApiError::UnsupportedMediaType(format!(
            "POST /jobs takes multipart/form-data with a `spec` part and image parts (curl -F spec=@spec.json -F target=@photo.jpg ...); got `{got}`"
        ))
    })?;
    let key = idempotency_key(&headers)?;
    let (spec, uploads) = collect(multipart, limit, &mut share).await?;
    let bytes =
        spec.as_ref().map_or(0, |s| s.len()) + uploads.iter().map(|u| u.bytes.len()).sum::<usize>();
    app.service().metrics().upload(bytes as u64);
    let idem = key.map(|key| Idempotency {
        request_sha256: request_digest(spec.as_deref(), &uploads),
        key,
    });
    let submission = Submission {
        spec: spec.map(|b| b.to_vec()),
        uploads,
        owner: caller.name.clone(),
        idempotency: idem,
    };
    let done = app
        .service()
        .submit_request(submission, app.inner.intake.clone(), &app.inner.decoding)
        .await?;
    Ok(submitted(&app, &done))
}

/// 202 for a new job; 200 with `Idempotent-Replayed: true` for the job an earlier request with
/// the same Idempotency-Key made.
fn submitted(app: &AppState, s: &Submitted) -> axum::response::Response {
    let res = resource(app, &s.job);
    let location = [(header::LOCATION, res.links.self_.clone())];
    if s.replayed {
        (
            StatusCode::OK,
            location,
            [("idempotent-replayed", "true")],
            Json(res),
        )
            .into_response()
    } else {
        (StatusCode::ACCEPTED, location, Json(res)).into_response()
    }
}

/// Longest accepted Idempotency-Key.
pub const MAX_IDEMPOTENCY_KEY: usize = 255;

/// The `Idempotency-Key` header: 1 to 255 visible ASCII characters.
fn idempotency_key(headers: &HeaderMap) -> Result<Option<String>, ApiError> {
    let Some(v) = headers.get("idempotency-key") else {
        return Ok(None);
    };
    let bad = |message: String| ApiError::InvalidHeader {
        field: "Idempotency-Key".into(),
        message,
    };
    let v = v
        .to_str()
        .map_err(|_| bad("the key must be visible ASCII characters".into()))?;
    if v.is_empty() || v.len() > MAX_IDEMPOTENCY_KEY || !v.bytes().all(|b| b.is_ascii_graphic()) {
        return Err(bad(format!(
            "the key must be 1 to {MAX_IDEMPOTENCY_KEY} visible ASCII characters without spaces (e.g. a UUID)"
        )));
    }
    Ok(Some(v.to_string()))
}

/// sha256 of what a submission says: the spec text and every upload's field name and bytes, in
/// order, each length-prefixed. Multipart boundaries and part headers do not count, so the same
/// files sent again by another client library are the same request.
fn request_digest(spec: Option<&[u8]>, uploads: &[Upload]) -> String {
    use sha2::{Digest, Sha256};
    let mut h = Sha256::new();
    let mut part = |name: &[u8], bytes: &[u8]| {
        h.update((name.len() as u64).to_le_bytes());
        h.update(name);
        h.update((bytes.len() as u64).to_le_bytes());
        h.update(bytes);
    };
    if let Some(spec) = spec {
        part(b"spec", spec);
    }
    for u in uploads {
        part(u.field.as_bytes(), &u.bytes);
    }
    hex::encode(h.finalize())
}

fn multipart_error(e: MultipartError, limit: u64) -> ApiError {
    // A body that arrived too slowly surfaces as a read error somewhere down the chain.
    let mut cause: Option<&(dyn std::error::Error + 'static)> = Some(&e);
    while let Some(c) = cause {
        if let Some(slow) = c.downcast_ref::<super::conn::BodyTooSlow>() {
            return ApiError::RequestTimeout(slow.to_string());
        }
        cause = c.source();
    }
    if e.status() == StatusCode::PAYLOAD_TOO_LARGE {
        ApiError::PayloadTooLarge { limit }
    } else {
        ApiError::InvalidMultipart(e.body_text())
    }
}

/// All parts of the body: the `spec` text and the uploads, in order.
/// A submission's share of the server's upload budget (`Limits::max_buffered_upload_bytes`):
/// reserved from the declared Content-Length before any byte is read, so concurrent submissions
/// never hold parts of the budget while each waits for the rest, and grown as a body without a
/// length arrives.
struct UploadShare {
    budget: std::sync::Arc<tokio::sync::Semaphore>,
    held: Option<tokio::sync::OwnedSemaphorePermit>,
    bytes: u64,
    total: u64,
    wait: std::time::Duration,
}

impl UploadShare {
    fn new(app: &AppState) -> UploadShare {
        UploadShare {
            budget: app.inner.uploads.clone(),
            held: None,
            bytes: 0,
            total: app.inner.limits.max_buffered_upload_bytes,
            wait: app.inner.limits.upload_wait,
        }
    }

    /// Hold at least `bytes` of the budget, waiting up to the limit's time for it.
    async fn grow_to(&mut self, bytes: u64) -> Result<(), ApiError> {
        if bytes <= self.bytes {
            return Ok(());
        }
        let more = u32::try_from(bytes - self.bytes).unwrap_or(u32::MAX);
        let permit = tokio::time::timeout(self.wait, self.budget.clone().acquire_many_owned(more))
            .await
            .map_err(|_| ApiError::UploadsBusy { budget: self.total })?
            .map_err(|_| ApiError::ShuttingDown)?;
        match &mut self.held {
            Some(held) => held.merge(permit),
            None => self.held = Some(permit),
        }
        self.bytes += u64::from(more);
        Ok(())
    }
}

async fn collect(
    mut mp: Multipart,
    limit: u64,
    share: &mut UploadShare,
) -> Result<(Option<Bytes>, Vec<Upload>), ApiError> {
    let mut spec = None;
    let mut uploads = Vec::new();
    let mut read = 0u64;
    while let Some(mut field) = mp
        .next_field()
        .await
        .map_err(|e| multipart_error(e, limit))?
    {
        let name = field.name().map(str::to_string).ok_or_else(|| {
            ApiError::InvalidMultipart(
                "a part has no name (Content-Disposition: form-data; name=...)".into(),
            )
        })?;
        // Refused before its bytes are read: an unknown part may be anything, of any size.
        if name != "spec" && intake::InputKind::from_field(&name).is_none() {
            return Err(intake::unknown_field(&name).into());
        }
        let mut buf = bytes::BytesMut::new();
        while let Some(chunk) = field.chunk().await.map_err(|e| multipart_error(e, limit))? {
            read += chunk.len() as u64;
            share.grow_to(read).await?;
            buf.extend_from_slice(&chunk);
        }
        let bytes = buf.freeze();
        if name == "spec" {
            if spec.replace(bytes).is_some() {
                return Err(ApiError::DuplicateField { field: name });
            }
        } else {
            uploads.push(Upload { field: name, bytes });
        }
    }
    Ok((spec, uploads))
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub(super) struct ListQuery {
    state: Option<String>,
    limit: Option<String>,
    cursor: Option<String>,
}

pub const DEFAULT_PAGE: u32 = 20;
pub const MAX_PAGE: u32 = 100;

pub(super) async fn list(
    State(app): State<AppState>,
    caller: Caller,
    query: Result<Query<ListQuery>, QueryRejection>,
) -> Result<Json<JobList>, ApiError> {
    let Query(q) = query.map_err(|e| ApiError::InvalidQuery {
        field: "query".into(),
        message: format!(
            "{}; the parameters are state, limit and cursor",
            e.body_text()
        ),
    })?;
    // An empty `state=` is not a state: the contract's enum has no empty value.
    let state = match q.state.as_deref() {
        None => None,
        Some(s) => Some(JobState::parse(s).ok_or_else(|| ApiError::InvalidQuery {
            field: "state".into(),
            message: format!(
                "unknown state `{s}`; use queued, running, succeeded, failed or canceled"
            ),
        })?),
    };
    let limit = match q.limit.as_deref() {
        None => DEFAULT_PAGE,
        Some(s) => s
            .parse::<u32>()
            .ok()
            .filter(|n| (1..=MAX_PAGE).contains(n))
            .ok_or_else(|| ApiError::InvalidQuery {
                field: "limit".into(),
                message: format!("`{s}` is not a page size; use 1 to {MAX_PAGE}"),
            })?,
    };
    let before = match q.cursor.as_deref() {
        None | Some("") => None,
        Some(s) => Some(s.parse::<i64>().ok().filter(|n| *n > 0).ok_or_else(|| {
            ApiError::InvalidQuery {
                field: "cursor".into(),
                message: "not a cursor returned by this API (`next_cursor`)".into(),
            }
        })?),
    };
    // One extra row tells whether another page exists.
    let mut rows = app
        .service()
        .store()
        .list(state, caller.filter(), before, limit + 1)
        .map_err(|e| ApiError::Internal(e.to_string()))?;
    let more = rows.len() > limit as usize;
    rows.truncate(limit as usize);
    let next_cursor = if more {
        rows.last().map(|r| r.seq.to_string())
    } else {
        None
    };
    Ok(Json(JobList {
        jobs: rows.iter().map(|r| resource(&app, r)).collect(),
        next_cursor,
    }))
}

pub(super) async fn get_job(
    State(app): State<AppState>,
    caller: Caller,
    ApiPath(id): ApiPath<String>,
) -> Result<Json<JobResource>, ApiError> {
    let rec = load(&app, &caller, &id)?;
    Ok(Json(resource(&app, &rec)))
}

/// `GET /jobs/{id}/webhooks`: the job's webhook and every delivery attempt, oldest first.
pub(super) async fn webhooks(
    State(app): State<AppState>,
    caller: Caller,
    ApiPath(id): ApiPath<String>,
) -> Result<Json<serde_json::Value>, ApiError> {
    let rec = load(&app, &caller, &id)?;
    let store = app.service().store();
    let mut events = Vec::new();
    let mut after = 0;
    loop {
        let batch = store
            .events_after(&id, after, 500)
            .map_err(|e| ApiError::Internal(e.to_string()))?;
        let Some(last) = batch.last() else { break };
        after = last.id;
        events.extend(batch);
    }
    Ok(Json(serde_json::json!({
        "webhook": rec.spec.webhook,
        "deliveries": crate::service::webhook::deliveries(&events),
    })))
}

pub(super) async fn cancel(
    State(app): State<AppState>,
    caller: Caller,
    ApiPath(id): ApiPath<String>,
) -> Result<Json<JobResource>, ApiError> {
    load(&app, &caller, &id)?;
    match app.service().cancel(&id) {
        Ok(rec) => Ok(Json(resource(&app, &rec))),
        // Canceling twice is harmless: answer with the job as it is.
        Err(ServiceError::AlreadyFinished(JobState::Canceled)) => {
            Ok(Json(resource(&app, &load(&app, &caller, &id)?)))
        }
        Err(e) => Err(e.into()),
    }
}

pub(super) async fn delete_job(
    State(app): State<AppState>,
    caller: Caller,
    ApiPath(id): ApiPath<String>,
) -> Result<StatusCode, ApiError> {
    load(&app, &caller, &id)?;
    let svc = app.service().clone();
    blocking(move || Ok(svc.delete(&id)?)).await?;
    Ok(StatusCode::NO_CONTENT)
}
