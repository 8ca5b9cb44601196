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
use crate::jobs::intake::{self, Upload};
use crate::jobs::{JobRecord, JobState, ServiceError};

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
    let multipart = multipart.map_err(|_| {
        let got = headers.get(header::CONTENT_TYPE).and_then(|v| v.to_str().ok()).unwrap_or("no content type");
        ApiError::UnsupportedMediaType(format!(
            "POST /jobs takes multipart/form-data with a `spec` part and image parts (curl -F spec=@spec.json -F target=@photo.jpg ...); got `{got}`"
        ))
    })?;
    let (spec, uploads) = collect(multipart, limit).await?;
    let _permit = app
        .inner
        .decoding
        .acquire()
        .await
        .map_err(|_| ApiError::ShuttingDown)?;
    let worker_app = app.clone();
    let rec = blocking(move || {
        let inner = &worker_app.inner;
        let job = intake::validate_within(
            spec.as_deref(),
            uploads,
            &inner.defaults,
            &inner.limits.decode,
            inner.limits.max_decoded_bytes,
        )?;
        Ok(inner.service.submit_as(job, caller.name.as_deref())?)
    })
    .await?;
    let res = resource(&app, &rec);
    Ok((
        StatusCode::ACCEPTED,
        [(header::LOCATION, res.links.self_.clone())],
        Json(res),
    ))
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
async fn collect(mut mp: Multipart, limit: u64) -> Result<(Option<Bytes>, Vec<Upload>), ApiError> {
    let mut spec = None;
    let mut uploads = Vec::new();
    while let Some(field) = mp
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
        let bytes = field.bytes().await.map_err(|e| multipart_error(e, limit))?;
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
