//! Results as resources: the result links, single output files with their content type, and a ZIP of everything.

use std::path::{Component, Path as FsPath, PathBuf};

use axum::body::Body;
use axum::extract::State;
use axum::http::{header, HeaderValue};
use axum::response::{IntoResponse, Response};
use axum::Json;
use tokio_util::io::ReaderStream;

use super::access::Caller;
use super::jobs::load;
use super::resource::{ResultFileView, ResultResource};
use super::{ApiError, ApiPath, AppState};
use crate::service::files::OutputBody;
use crate::service::{JobRecord, JobState};

/// Results exist only for succeeded jobs; say why otherwise.
fn require_succeeded(job: &JobRecord) -> Result<(), ApiError> {
    match job.state {
        JobState::Succeeded => Ok(()),
        JobState::Queued | JobState::Running => Err(ApiError::JobNotFinished(job.state)),
        other => Err(ApiError::Conflict(format!(
            "the job is {other}; it has no result (previews stay under /jobs/{}/files/)",
            job.id
        ))),
    }
}

pub(super) async fn result(
    State(app): State<AppState>,
    caller: Caller,
    ApiPath(id): ApiPath<String>,
) -> Result<Json<ResultResource>, ApiError> {
    let job = load(&app, &caller, &id)?;
    require_succeeded(&job)?;
    let names = job.files.iter().map(|f| f.name.clone()).collect();
    let sizes = app.service().files().output_sizes(&id, names).await;
    let files = job
        .files
        .iter()
        .zip(sizes)
        .map(|(f, bytes)| ResultFileView {
            name: f.name.clone(),
            media_type: f.media_type.clone(),
            kind: f.kind.clone(),
            url: format!("/jobs/{id}/files/{}", f.name),
            bytes,
        })
        .collect();
    Ok(Json(ResultResource {
        job_id: id.clone(),
        files,
        zip: format!("/jobs/{id}/result.zip"),
        summary: job.summary,
    }))
}

/// A relative path with plain components only: no `..`, no root, no drive, no backslashes.
fn safe_relative(name: &str) -> Option<PathBuf> {
    if name.is_empty() || name.contains('\\') || name.contains('\0') {
        return None;
    }
    let p = PathBuf::from(name);
    p.components()
        .all(|c| matches!(c, Component::Normal(_)))
        .then_some(p)
}

pub fn media_type_for(name: &str) -> &'static str {
    let ext = name
        .rsplit_once('.')
        .map(|(_, e)| e.to_ascii_lowercase())
        .unwrap_or_default();
    match ext.as_str() {
        "png" => "image/png",
        "jpg" | "jpeg" => "image/jpeg",
        "exr" => "image/x-exr",
        "webp" => "image/webp",
        "json" => "application/json",
        "txt" | "log" => "text/plain; charset=utf-8",
        "zip" => "application/zip",
        _ => "application/octet-stream",
    }
}

async fn send_file(
    path: &FsPath,
    media_type: &str,
    download_name: Option<&str>,
) -> Result<Response, std::io::Error> {
    let file = tokio::fs::File::open(path).await?;
    let len = file.metadata().await?.len();
    let mut resp = Body::from_stream(ReaderStream::new(file)).into_response();
    let h = resp.headers_mut();
    h.insert(
        header::CONTENT_TYPE,
        HeaderValue::from_str(media_type)
            .unwrap_or(HeaderValue::from_static("application/octet-stream")),
    );
    h.insert(header::CONTENT_LENGTH, HeaderValue::from(len));
    if let Some(name) = download_name {
        if let Ok(v) = HeaderValue::from_str(&format!("attachment; filename=\"{name}\"")) {
            h.insert(header::CONTENT_DISPOSITION, v);
        }
    }
    Ok(resp)
}

/// Any file under the job's outputs: the listed results, and previews while the job runs.
pub(super) async fn file(
    State(app): State<AppState>,
    caller: Caller,
    ApiPath((id, name)): ApiPath<(String, String)>,
) -> Result<Response, ApiError> {
    let job = load(&app, &caller, &id)?;
    let not_found = || ApiError::FileNotFound {
        id: id.clone(),
        name: name.clone(),
    };
    let rel = safe_relative(&name).ok_or_else(not_found)?;
    let rel: Vec<String> = rel
        .components()
        .map(|c| c.as_os_str().to_string_lossy().to_string())
        .collect();
    let rel = rel.join("/");
    let body = app
        .service()
        .files()
        .output(&id, &rel)
        .await
        .ok_or_else(not_found)?;
    let media_type = job
        .files
        .iter()
        .find(|f| f.name == name)
        .map(|f| f.media_type.clone());
    let media_type = media_type.unwrap_or_else(|| media_type_for(&name).to_string());
    match body {
        OutputBody::File(path) => send_file(&path, &media_type, None)
            .await
            .map_err(|_| not_found()),
        OutputBody::Bytes(bytes) => Ok(send_bytes(bytes, &media_type)),
    }
}

fn send_bytes(bytes: bytes::Bytes, media_type: &str) -> Response {
    let len = bytes.len() as u64;
    let mut resp = Body::from(bytes).into_response();
    let h = resp.headers_mut();
    h.insert(
        header::CONTENT_TYPE,
        HeaderValue::from_str(media_type)
            .unwrap_or(HeaderValue::from_static("application/octet-stream")),
    );
    h.insert(header::CONTENT_LENGTH, HeaderValue::from(len));
    resp
}

pub(super) async fn result_zip(
    State(app): State<AppState>,
    caller: Caller,
    ApiPath(id): ApiPath<String>,
) -> Result<Response, ApiError> {
    let job = load(&app, &caller, &id)?;
    require_succeeded(&job)?;
    let zip_path = app
        .service()
        .files()
        .result_zip(&id)
        .await
        .map_err(|e| ApiError::Internal(format!("writing the zip: {e:#}")))?;
    send_file(&zip_path, "application/zip", Some(&format!("{id}.zip")))
        .await
        .map_err(|e| ApiError::Internal(format!("reading the zip: {e}")))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_plain_relative_names_are_served() {
        assert!(safe_relative("albedo.png").is_some());
        assert!(safe_relative("previews/transfer_0050.png").is_some());
        for bad in ["", "../x", "a/../../b", "/etc/passwd", "a\\b", "./a"] {
            assert!(safe_relative(bad).is_none(), "{bad}");
        }
    }
}
